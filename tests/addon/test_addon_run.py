"""Refine and transfer, end to end on a generated collection: the outputs, their accuracy against ground truth,
idempotent reruns, one undo step, write modes, ownership of same-named data, bad input, cleaning of mesh defects,
Clear results (restoring the user's data an overwrite replaced), and carrying other reference data through the
maps."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from addon_helpers import SMALL, add_mesh, group_weights, point_attribute

pytestmark = pytest.mark.bpy

OUTPUT_TYPES = {
    "roifmap_roi_weight": "FLOAT",
    "roifmap_color": "FLOAT_COLOR",
    "roifmap_roi_color": "FLOAT_COLOR",
    "roifmap_match": "INT",
    "roifmap_confidence": "FLOAT",
    "roifmap_point_face": "INT",
    "roifmap_point_bary": "FLOAT_VECTOR",
}


def _true_roi(collection, roi_faces, i: int) -> np.ndarray:
    """(N_i,) bool: vertices of shape i whose true counterpart on the reference lies on an ROI face."""
    ref_roi = np.zeros(len(collection.shapes[0].vertices), dtype=bool)
    ref_roi[collection.shapes[0].faces[roi_faces].ravel()] = True
    return ref_roi[collection.truth(i, 0)]


def _outputs(obj) -> set[str]:
    return {g.name for g in obj.vertex_groups} | {a.name for a in obj.data.attributes if a.name.startswith("roifmap")}


def test_operator_writes_every_output_with_the_right_names_lengths_and_accuracy(bpy, scene, collection, roi_faces):
    reference, targets = scene
    # the user works in Edit Mode on the reference with one target also selected
    for obj in (reference, targets[0]):
        obj.select_set(True)
    bpy.context.view_layer.objects.active = reference
    bpy.ops.object.mode_set(mode="EDIT")

    assert bpy.ops.roifmap.refine_and_transfer() == {"FINISHED"}

    assert reference.mode == "EDIT"
    assert bpy.context.view_layer.objects.active == reference
    assert {o.name for o in bpy.context.selected_objects} == {"reference", "shape_1"}
    bpy.ops.object.mode_set(mode="OBJECT")
    for i, obj in enumerate([reference, *targets]):
        n = len(obj.data.vertices)
        assert _outputs(obj) == {"roifmap_roi", "roifmap_roi_faces", *OUTPUT_TYPES} - (
            set() if i == 0 else {"roifmap_roi_faces"}
        )
        for name, data_type in OUTPUT_TYPES.items():
            attr = obj.data.attributes[name]
            assert (attr.domain, attr.data_type, len(attr.data)) == ("POINT", data_type, n), (obj.name, name)
        assert obj.data.color_attributes.active_color_name == "roifmap_color"
        match = point_attribute(obj, "roifmap_match")
        assert match.min() >= 0 and match.max() < len(reference.data.vertices)
        confidence = point_attribute(obj, "roifmap_confidence")
        assert confidence.min() >= 0 and confidence.max() <= 1
        record = json.loads(obj["roifmap_run"])
        assert record["reference"] == "reference" and record["role"] == ("reference" if i == 0 else "target")
        assert record["core_version"] and record["date"][:2] == "20"
        assert record["settings"]["cclb_k"] == SMALL["cclb_k"]
        if i == 0:
            np.testing.assert_array_equal(match, np.arange(n))
            continue
        # the ROI group agrees with the true ROI, and the matches are close to the truth inside it
        truth_roi = _true_roi(collection, roi_faces, i)
        got = group_weights(obj, "roifmap_roi") > 0
        iou = (got & truth_roi).sum() / (got | truth_roi).sum()
        assert iou > 0.8, (obj.name, iou)
        ref = collection.shapes[0]
        from core.evaluate import mean_geodesic_error

        err = mean_geodesic_error(ref.vertices, ref.faces, match, collection.truth(i, 0), mask=truth_roi)
        assert err < 0.05, (obj.name, err)
        weight = point_attribute(obj, "roifmap_roi_weight")
        assert weight[truth_roi].mean() > weight[~truth_roi].mean() + 0.5


def test_rerun_is_idempotent_and_one_undo_step_removes_the_outputs(bpy, scene):
    reference, targets = scene
    bpy.ops.ed.undo_push(message="scene ready")
    bpy.ops.roifmap.refine_and_transfer("EXEC_DEFAULT", True)
    first = {o.name: (_outputs(o), point_attribute(o, "roifmap_match")) for o in targets}
    bpy.ops.roifmap.refine_and_transfer("EXEC_DEFAULT", True)
    for obj in targets:
        names, match = first[obj.name]
        assert _outputs(obj) == names  # no "roifmap_color.001" and the like
        np.testing.assert_array_equal(point_attribute(obj, "roifmap_match"), match)
        assert len(obj.data.color_attributes) == 2

    bpy.ops.ed.undo()
    for name in ("shape_1", "shape_2"):
        assert _outputs(bpy.data.objects[name]) == first[name][0]  # back to after the first run
    bpy.ops.ed.undo()
    for name in ("reference", "shape_1", "shape_2"):
        obj = bpy.data.objects[name]
        assert not any(n.startswith("roifmap_") and n != "roifmap_roi_faces" for n in _outputs(obj))
        assert "roifmap_run" not in obj
    assert "roifmap_roi_faces" in bpy.data.objects["reference"].data.attributes  # the ROI is input, it stays


def test_same_named_user_data_is_left_alone_unless_overwrite(bpy, api, scene):
    reference, targets = scene
    mine = targets[0].vertex_groups.new(name="roifmap_roi")
    mine.add([0, 1, 2], 0.25, "REPLACE")
    report = api.refine_and_transfer(reference, targets, settings=SMALL)
    assert report.failed.keys() == {"shape_1"}
    assert "vertex group 'roifmap_roi' exists and was not written by roifmap" in report.failed["shape_1"]
    assert "shape_1" in report.summary() and "shape_2" in report.summary()
    np.testing.assert_allclose(group_weights(targets[0], "roifmap_roi")[:4], [0.25, 0.25, 0.25, 0])
    assert group_weights(targets[0], "roifmap_roi").sum() == pytest.approx(0.75)
    assert "roifmap_match" not in targets[0].data.attributes  # nothing at all written on the refused target
    assert "roifmap_match" in targets[1].data.attributes

    report = api.refine_and_transfer(reference, targets, settings=SMALL, outputs=api.OutputOptions(overwrite=True))
    assert report.ok and report.written == ["reference", "shape_1", "shape_2"]
    assert group_weights(targets[0], "roifmap_roi").max() == 1.0  # replaced by the ROI

    # a user's attribute with an output's name, and an attribute/vertex-group name clash
    targets[1].data.attributes.new("user_attr", "FLOAT", "POINT")
    clash = api.OutputOptions(confidence="user_attr")
    report = api.refine_and_transfer(reference, targets, settings=SMALL, outputs=clash)
    assert "attribute 'user_attr' exists and was not written by roifmap" in report.failed["shape_2"]
    groups = api.OutputOptions(roi_group="roifmap_match", match="roifmap_match_b")
    with pytest.raises(api.RoifmapError, match="an attribute named 'roifmap_match' exists"):
        api.refine_and_transfer(reference, targets, settings=SMALL, outputs=groups)


def test_write_modes_on_the_tools_own_group(bpy, api, scene, collection):
    reference, targets = scene
    ref = collection.shapes[0]
    api.refine_and_transfer(reference, targets, settings=SMALL)
    first = group_weights(targets[0], "roifmap_roi")

    # a second, disjoint ROI: the right arm
    from core.synthetic import ball_roi_faces

    other = ball_roi_faces(ref.vertices, ref.faces, ref.landmarks["arm_r"], 0.08)
    flags = np.zeros(len(ref.faces), dtype=np.int32)
    flags[other] = 1
    reference.data.attributes["roifmap_roi_faces"].data.foreach_set("value", flags)

    api.refine_and_transfer(reference, targets, settings=SMALL, outputs=api.OutputOptions(write_mode="ADD"))
    added = group_weights(targets[0], "roifmap_roi")
    api.refine_and_transfer(reference, targets, settings=SMALL)  # Replace
    second = group_weights(targets[0], "roifmap_roi")
    assert (first > 0).sum() > 0 and (second > 0).sum() > 0
    assert ((first > 0) & (second > 0)).sum() < 0.1 * (first > 0).sum()  # the two ROIs barely touch
    np.testing.assert_array_equal(added > 0, (first > 0) | (second > 0))
    api.refine_and_transfer(reference, targets, settings=SMALL, outputs=api.OutputOptions(write_mode="MAX"))
    np.testing.assert_array_equal(group_weights(targets[0], "roifmap_roi") > 0, second > 0)


def test_outputs_follow_the_chosen_stage(bpy, api, scene):
    reference, targets = scene
    for stage in ("pairwise", "roi"):
        api.refine_and_transfer(reference, targets, settings=SMALL, outputs=api.OutputOptions(stage=stage))
        run = api.last_result()
        for i, obj in enumerate(targets, start=1):
            np.testing.assert_array_equal(point_attribute(obj, "roifmap_match"), run.vertex_map(i, 0, stage))
        assert json.loads(targets[0]["roifmap_run"])["outputs"]["stage"] == stage
    api.refine_and_transfer(reference, targets, settings=SMALL)  # "auto": the roi stage on full shapes
    assert json.loads(targets[0]["roifmap_run"])["stage_used"] == "roi"
    roi_map = api.last_result().vertex_map(1, 0, "roi")
    np.testing.assert_array_equal(point_attribute(targets[0], "roifmap_match"), roi_map)
    with pytest.raises(api.RoifmapError, match="stage must be one of"):
        api.refine_and_transfer(reference, targets, settings=SMALL, outputs=api.OutputOptions(stage="initial"))


@pytest.mark.parametrize(
    "case, message",
    [
        ("no_targets", "Add target meshes"),
        ("reference_is_target", "reference is the reference; it cannot also be a target"),
        ("no_roi", "reference has no ROI"),
    ],
)
def test_bad_input_is_reported_and_nothing_is_written(bpy, scene, case, message):
    reference, targets = scene
    props = bpy.context.scene.roifmap
    if case == "no_targets":
        props.targets.clear()
    elif case == "reference_is_target":
        props.targets.add().object = reference
    else:
        reference.data.attributes.remove(reference.data.attributes["roifmap_roi_faces"])
    with pytest.raises(RuntimeError, match=message):
        bpy.ops.roifmap.refine_and_transfer()
    for obj in (reference, *targets):
        assert "roifmap_run" not in obj
        assert not any(n.startswith("roifmap_") and n != "roifmap_roi_faces" for n in _outputs(obj))


def test_non_mesh_objects_and_empty_selections_are_refused(bpy, api, scene):
    reference, targets = scene
    empty = bpy.data.objects.new("empty", None)
    bpy.context.scene.collection.objects.link(empty)
    with pytest.raises(api.RoifmapError, match="target empty is a empty object, not a mesh"):
        api.refine_and_transfer(reference, [targets[0], empty], settings=SMALL)
    assert "roifmap_run" not in targets[0]

    props = bpy.context.scene.roifmap
    props.targets.clear()
    for obj in bpy.context.view_layer.objects:
        obj.select_set(False)
    with pytest.raises(RuntimeError, match="Nothing selected"):
        bpy.ops.roifmap.target_add_selected()
    empty.select_set(True)
    reference.select_set(True)
    with pytest.raises(RuntimeError, match="No target added"):
        bpy.ops.roifmap.target_add_selected()
    targets[1].select_set(True)
    targets[0].select_set(True)
    bpy.ops.roifmap.target_add_selected()
    assert [t.object.name for t in props.targets] == ["shape_1", "shape_2"]


def test_clear_results_removes_only_what_roifmap_wrote(bpy, api, scene):
    reference, targets = scene
    user_group = targets[0].vertex_groups.new(name="user_group")
    user_group.add([5], 1.0, "REPLACE")
    targets[0].data.attributes.new("user_attr", "FLOAT", "POINT")
    api.refine_and_transfer(reference, targets, settings=SMALL)
    bpy.ops.roifmap.clear_results()
    assert _outputs(targets[0]) == {"user_group"}
    assert "user_attr" in targets[0].data.attributes
    assert _outputs(targets[1]) == set()
    assert _outputs(reference) == {"roifmap_roi_faces"}
    assert "roifmap_run" not in targets[0] and "roifmap_owned" not in targets[0].data


def test_other_reference_data_travel_through_the_maps(bpy, api, scene, collection):
    reference, targets = scene
    ref = collection.shapes[0]
    # a smooth weight (height along the body axis) and a colour attribute on the reference
    height = (ref.vertices[:, 0] - ref.vertices[:, 0].min()) / np.ptp(ref.vertices[:, 0])
    group = reference.vertex_groups.new(name="height")
    for level in np.unique(np.round(height, 2)):
        group.add(np.flatnonzero(np.round(height, 2) == level).tolist(), float(level), "REPLACE")
    paint = reference.data.attributes.new("paint", "FLOAT_COLOR", "POINT")
    rgba = np.hstack([np.repeat(height[:, None], 3, axis=1), np.ones((len(height), 1))]).astype(np.float32)
    paint.data.foreach_set("color", rgba.ravel())
    with pytest.raises(api.RoifmapError, match="no vertex group or point attribute 'nothing', nor face data"):
        api.transfer_attribute(reference, targets, "nothing")
    report = api.transfer_attribute(reference, targets, "height")
    assert report.failed.keys() == {"shape_1", "shape_2"}  # no run yet
    assert "run Refine and transfer first" in report.failed["shape_1"]

    api.refine_and_transfer(reference, targets, settings=SMALL)
    report = api.transfer_attribute(reference, targets, "height")
    assert report.ok
    api.transfer_attribute(reference, targets, "paint", output="paint_on_target")
    for i, obj in enumerate(targets, start=1):
        true_height = np.round(height, 2)[collection.truth(i, 0)]
        got = group_weights(obj, "roifmap_height")
        assert np.corrcoef(got, true_height)[0, 1] > 0.95
        colour = point_attribute(obj, "paint_on_target")
        assert obj.data.attributes["paint_on_target"].data_type == "FLOAT_COLOR"
        assert np.corrcoef(colour[:, 0], height[collection.truth(i, 0)])[0, 1] > 0.95
    # the user's data called like an output are never replaced
    targets[0].vertex_groups.new(name="roifmap_paint")
    report = api.transfer_attribute(reference, targets, "height", output="roifmap_paint")
    assert "was not written by roifmap" in report.failed["shape_1"]


def test_partial_scans_get_zero_confidence_where_the_reference_has_no_counterpart(bpy, api):
    from core.synthetic import ball_roi_faces, make_collection

    col = make_collection(3, 800, seed=5, partial=True)
    objs = [add_mesh(bpy, f"s{i}", s.vertices, s.faces) for i, s in enumerate(col.shapes)]
    ref = col.shapes[0]
    flags = np.zeros(len(ref.faces), dtype=np.int32)
    flags[ball_roi_faces(ref.vertices, ref.faces, ref.landmarks["head"], 0.15)] = 1
    objs[0].data.attributes.new("roifmap_roi_faces", "INT", "FACE").data.foreach_set("value", flags)

    report = api.refine_and_transfer(objs[0], objs[1:], settings=SMALL, partial=True)
    assert report.ok
    arrays = api.last_result().arrays
    for i, obj in enumerate(objs[1:], start=1):
        record = json.loads(obj["roifmap_run"])
        assert record["partial"] is True and record["stage_used"] == "roi"  # "auto" on partial scans too
        match = point_attribute(obj, "roifmap_match")
        np.testing.assert_array_equal(match, api.last_result().vertex_map(i, 0, "roi"))
        confidence = point_attribute(obj, "roifmap_confidence")
        covered = arrays[f"covered_{i}"]
        assert covered.shape == (len(ref.vertices),) and not covered.all()  # the scans were cut
        assert (confidence[~covered[match]] == 0).all()
        assert confidence[covered[match]].mean() > 0.2


def _cleaning_lines(report, name: str) -> list[str]:
    """The report's lines (run warnings and every target's) that say what was cleaned on object `name`."""
    lines = report.warnings + [w for t in report.targets for w in t.warnings]
    words = ("welded", "dropped", "connected components", "belong to no face")
    return [line for line in lines if line.startswith(f"{name}:") and any(w in line for w in words)]


def test_cleanable_defects_are_cleaned_reported_once_and_a_bad_target_blocks_no_other(bpy, api, collection, roi_faces):
    ref, s1, s2 = collection.shapes
    # shape_1: a duplicate vertex (a seam: one face uses a copy of vertex a) and an extra island far away
    a = int(s1.faces[0, 0])
    v1 = np.vstack([s1.vertices, s1.vertices[a], s1.vertices[:4] + 50.0])
    f1 = s1.faces.copy()
    f1[0, 0] = len(s1.vertices)
    island = len(s1.vertices) + 1 + np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])
    f1 = np.vstack([f1, island])
    # shape_2: a loose vertex, and a degenerate face (a vertex used twice) on existing vertices
    v2 = np.vstack([s2.vertices, [[9.0, 9.0, 9.0]]])
    b, c = (int(x) for x in s2.faces[0, :2])
    f2 = np.vstack([s2.faces, [[b, c, b]]])
    reference = add_mesh(bpy, "reference", ref.vertices, ref.faces)
    flags = np.zeros(len(ref.faces), dtype=np.int32)
    flags[roi_faces] = 1
    reference.data.attributes.new("roifmap_roi_faces", "INT", "FACE").data.foreach_set("value", flags)
    shape_1 = add_mesh(bpy, "shape_1", v1, f1)
    shape_2 = add_mesh(bpy, "shape_2", v2, f2)
    bad = add_mesh(bpy, "bad", np.eye(3), np.array([[0, 1, 2]]))  # a single triangle: nothing to match
    points = add_mesh(bpy, "points", np.eye(3), np.zeros((0, 3), dtype=int))  # no face at all
    geometry = {o.name: (_coordinates(o), len(o.data.polygons)) for o in (shape_1, shape_2, bad, points)}

    report = api.refine_and_transfer(reference, [shape_1, shape_2, bad, points], settings=SMALL)

    assert report.failed.keys() == {"bad", "points"}, report.failed
    assert "single face" in report.failed["bad"] and "no faces" in report.failed["points"], report.failed
    assert report.written == ["reference", "shape_1", "shape_2"]
    for obj in (bad, points):
        assert "roifmap_run" not in obj and not obj.vertex_groups and not _outputs(obj)
    for obj in (shape_1, shape_2, bad, points):  # the meshes themselves are never changed
        np.testing.assert_array_equal(_coordinates(obj), geometry[obj.name][0])
        assert len(obj.data.polygons) == geometry[obj.name][1]
    for obj, words in ((shape_1, ("welded 1 duplicate", "2 connected components")), (shape_2, ("belong to no face",
                                                                                               "degenerate"))):
        lines = _cleaning_lines(report, obj.name)
        assert len(lines) == 1, lines  # reported once per object
        assert all(w in lines[0] for w in words), lines[0]
        assert len(obj.data.attributes["roifmap_match"].data) == len(obj.data.vertices)  # every vertex gets outputs
    assert _cleaning_lines(report, "reference") == []
    # the matching itself is as good as on the clean shapes
    for i, obj in ((1, shape_1), (2, shape_2)):
        n = len(collection.shapes[i].vertices)
        truth_roi = _true_roi(collection, roi_faces, i)
        got = group_weights(obj, "roifmap_roi")[:n] > 0
        iou = (got & truth_roi).sum() / (got | truth_roi).sum()
        assert iou > 0.8, (obj.name, iou)


def _coordinates(obj) -> np.ndarray:
    co = np.zeros(3 * len(obj.data.vertices), dtype=np.float32)
    obj.data.vertices.foreach_get("co", co)
    return co.reshape(-1, 3)


def test_clear_results_restores_the_users_data_that_overwrite_replaced(bpy, api, scene, tmp_path):
    reference, targets = scene
    target = targets[0]
    n = len(target.data.vertices)
    rng = np.random.default_rng(7)
    first = target.vertex_groups.new(name="user_first")
    first.add([3], 1.0, "REPLACE")
    mine = target.vertex_groups.new(name="roifmap_roi")  # the user's own group, with the output's name
    members = np.flatnonzero(rng.random(n) < 0.3)
    weights = np.zeros(n)
    weights[members] = rng.uniform(0.1, 0.9, len(members)).round(2)
    for level in np.unique(weights[members]):
        mine.add(np.flatnonzero(weights == level).tolist(), float(level), "REPLACE")
    mine.lock_weight = True
    confidence = rng.normal(size=n).astype(np.float32)  # the user's attribute, same name and type as an output
    target.data.attributes.new("roifmap_confidence", "FLOAT", "POINT").data.foreach_set("value", confidence)
    corners = len(target.data.loops)
    paint = rng.random(4 * corners).astype(np.float32)  # same name as an output, another type and domain
    target.data.attributes.new("roifmap_color", "FLOAT_COLOR", "CORNER").data.foreach_set("color", paint)

    report = api.refine_and_transfer(reference, targets, settings=SMALL, outputs=api.OutputOptions(overwrite=True))
    assert report.ok
    assert group_weights(target, "roifmap_roi").max() == 1.0  # overwritten by the transferred ROI
    assert target.data.attributes["roifmap_color"].domain == "POINT"
    # the run's outputs (and what they replaced) survive Edit Mode and save/reload before the user clears them
    bpy.context.view_layer.objects.active = target
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.object.mode_set(mode="OBJECT")
    path = tmp_path / "overwritten.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    target = bpy.data.objects["shape_1"]

    bpy.ops.roifmap.clear_results()

    assert [g.name for g in target.vertex_groups] == ["user_first", "roifmap_roi"]  # still there, same place
    np.testing.assert_allclose(group_weights(target, "roifmap_roi"), weights, atol=1e-6)
    in_group = np.array([any(g.group == 1 for g in v.groups) for v in target.data.vertices])
    np.testing.assert_array_equal(in_group, weights > 0)  # the same members
    assert target.vertex_groups["roifmap_roi"].lock_weight
    np.testing.assert_allclose(group_weights(target, "user_first"), np.eye(n)[3])
    attr = target.data.attributes["roifmap_confidence"]
    assert (attr.domain, attr.data_type) == ("POINT", "FLOAT")
    np.testing.assert_array_equal(point_attribute(target, "roifmap_confidence"), confidence)
    attr = target.data.attributes["roifmap_color"]
    assert (attr.domain, attr.data_type) == ("CORNER", "FLOAT_COLOR")
    got = np.zeros(4 * corners, dtype=np.float32)
    attr.data.foreach_get("color", got)
    np.testing.assert_array_equal(got, paint)
    # what roifmap created is gone, and nothing of its own is left behind (no hidden copies, no records)
    left = {a.name for a in target.data.attributes if "roifmap" in a.name}
    assert left == {"roifmap_confidence", "roifmap_color"}, left
    assert "roifmap_run" not in target and not any(k.startswith("roifmap") for k in target.data.keys())
    assert _outputs(bpy.data.objects["shape_2"]) == set()


def test_a_rerun_with_another_roi_reuses_every_pairwise_edge_and_writes_a_fresh_runs_maps(bpy, api, scene, collection):
    """Issue 15 item 1: the pairwise stage is kept by content in the extension's cache; a run with another ROI
    reads it (every edge marked cached in the run record) and writes what a run with empty caches writes."""
    from core.synthetic import ball_roi_faces

    reference, targets = scene
    cache = Path(api.cache_dir())
    shutil.rmtree(cache / "pairwise", ignore_errors=True)
    api.refine_and_transfer(reference, targets)
    first = [json.loads(t["roifmap_run"])["pairwise_edges"] for t in targets]
    assert all(e["status"] == "computed" for edges in first for e in edges) and all(first)
    ref = collection.shapes[0]
    flags = np.zeros(len(ref.faces), dtype=np.int32)
    flags[ball_roi_faces(ref.vertices, ref.faces, ref.landmarks["head"], 0.1)] = 1
    reference.data.attributes["roifmap_roi_faces"].data.foreach_set("value", flags)
    api.refine_and_transfer(reference, targets)
    again = [json.loads(t["roifmap_run"])["pairwise_edges"] for t in targets]
    assert [len(e) for e in again] == [len(e) for e in first]
    assert all(e["status"] == "cached" for edges in again for e in edges)
    written = {t.name: point_attribute(t, "roifmap_match") for t in targets}
    shutil.rmtree(cache, ignore_errors=True)  # a fresh run: no spectra, no edges kept
    api.refine_and_transfer(reference, targets)
    assert all(e["status"] == "computed" for t in targets for e in json.loads(t["roifmap_run"])["pairwise_edges"])
    for t in targets:
        np.testing.assert_array_equal(point_attribute(t, "roifmap_match"), written[t.name])
