"""Blender robustness of Refine and transfer (issue 6, item 4): modifiers, linked duplicates, targets in Edit Mode,
cancel then rerun, save and reload, and the user's own data, selection and mode.

Covered elsewhere, not repeated here: non-mesh targets and references (test_addon_run
test_non_mesh_objects_and_empty_selections_are_refused, test_addon_roi test_roi_on_a_non_mesh_reference_is_refused),
the reference among the targets (test_addon_run test_bad_input_is_reported_and_nothing_is_written, test_addon_modal
test_bad_input_never_starts_a_worker), a target deleted mid-run (test_addon_modal
test_objects_removed_during_the_run_are_reported), Esc writing nothing (test_addon_modal
test_escape_cancels_and_leaves_every_object_as_it_was), undo after a run (test_addon_run
test_rerun_is_idempotent_and_one_undo_step_removes_the_outputs), same-named user data (test_addon_run
test_same_named_user_data_is_left_alone_unless_overwrite).
"""

import json
import re

import numpy as np
import pytest
import test_addon_modal
from addon_helpers import SMALL, group_weights, point_attribute
from test_addon_modal import ESC, _drive

pytestmark = pytest.mark.bpy
operator = test_addon_modal.operator  # the modal tests' stand-in for the operator instance, as a fixture here

OUTPUT_ATTRIBUTES = {
    "roifmap_roi_weight",
    "roifmap_color",
    "roifmap_roi_color",
    "roifmap_match",
    "roifmap_confidence",
    "roifmap_point_face",
    "roifmap_point_bary",
}
OWNED = {"vgroup:roifmap_roi"} | {f"attr:{name}" for name in OUTPUT_ATTRIBUTES}


def _outputs(obj) -> set[str]:
    return {g.name for g in obj.vertex_groups} | {a.name for a in obj.data.attributes if a.name.startswith("roifmap")}


def _written_once(obj) -> None:
    """Every output exists exactly once on the mesh of `obj` (no 'roifmap_color.001'), and roifmap owns them."""
    assert _outputs(obj) - {"roifmap_roi_faces"} >= {"roifmap_roi", *OUTPUT_ATTRIBUTES}, obj.name
    assert not any("." in name for name in _outputs(obj)), _outputs(obj)
    assert [g.name for g in obj.vertex_groups].count("roifmap_roi") == 1
    assert set(json.loads(obj.data["roifmap_owned"])) == OWNED


def _true_roi(collection, faces: np.ndarray, i: int) -> np.ndarray:
    """(N_i,) bool: vertices of shape i whose true counterpart on the reference lies on one of `faces`."""
    ref_roi = np.zeros(len(collection.shapes[0].vertices), dtype=bool)
    ref_roi[collection.shapes[0].faces[faces].ravel()] = True
    return ref_roi[collection.truth(i, 0)]


def _match_error(collection, roi_faces, obj, i: int) -> float:
    """Mean geodesic error (in units of sqrt(area)) of the written match of shape i inside the true ROI."""
    from core.evaluate import mean_geodesic_error

    ref = collection.shapes[0]
    mask = _true_roi(collection, roi_faces, i)
    match = point_attribute(obj, "roifmap_match")
    return mean_geodesic_error(ref.vertices, ref.faces, match, collection.truth(i, 0), mask=mask)


def _set_roi(reference, faces: np.ndarray) -> None:
    flags = np.zeros(len(reference.data.polygons), dtype=np.int32)
    flags[faces] = 1
    reference.data.attributes["roifmap_roi_faces"].data.foreach_set("value", flags)


def _selection(me) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertex, edge and face selection flags of mesh `me` (Object Mode data)."""
    out = []
    for elements in (me.vertices, me.edges, me.polygons):
        flags = np.zeros(len(elements), dtype=bool)
        elements.foreach_get("select", flags)
        out.append(flags)
    return tuple(out)


def _roi_selection(me, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The vertex, edge and face flags of exactly `faces` (ids) and their vertices and edges, from Python loops."""
    verts, edges, polys = (
        np.zeros(len(me.vertices), bool),
        np.zeros(len(me.edges), bool),
        np.zeros(len(me.polygons), bool),
    )
    for f in faces.tolist():
        polys[f] = True
        for loop in range(me.polygons[f].loop_start, me.polygons[f].loop_start + me.polygons[f].loop_total):
            verts[me.loops[loop].vertex_index] = edges[me.loops[loop].edge_index] = True
    return verts, edges, polys


def _same(got: dict, expected: dict, name: str) -> None:
    """The arrays of `got` equal those of `expected`, its other values too (keys of `got` only)."""
    for key, value in got.items():
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(value, expected[key], err_msg=f"{name} {key}")
        else:
            assert value == expected[key], (name, key)


def test_modifiers_are_not_applied_and_the_report_says_what_they_change(bpy, api, scene, collection, roi_faces):
    reference, targets = scene
    targets[1].modifiers.new("Rig", "ARMATURE")  # no armature object: changes nothing, so nothing to say
    job = api.prepare(reference, targets, settings=SMALL)
    assert job.warnings == []

    reference.modifiers.new("Decimate", "DECIMATE").ratio = 0.5
    targets[0].modifiers.new("Subdivision", "SUBSURF").levels = 1
    targets[1].modifiers.new("Displace", "DISPLACE").strength = 0.2
    job = api.prepare(reference, targets, settings=SMALL)
    sizes = [len(s.vertices) for s in collection.shapes]
    assert job.n_vertices == sizes
    for (vertices, triangles), shape in zip(job.shapes, collection.shapes, strict=True):
        np.testing.assert_allclose(vertices, shape.vertices, atol=1e-5)  # the base mesh, undisplaced
        assert len(triangles) == len(shape.faces)
    (decimate, subdivision, displace) = job.warnings
    made = re.match(r"reference: its modifiers \(Decimate\) make (\d+) vertices of the mesh's (\d+); ", decimate)
    assert made and int(made[1]) < sizes[0] and int(made[2]) == sizes[0]
    assert f"the run used the {sizes[0]} vertices of the base mesh, without modifiers" in decimate
    me = targets[0].data  # one level of subdivision adds a vertex per edge and per face
    made = len(me.vertices) + len(me.edges) + len(me.polygons)
    assert subdivision.startswith(f"shape_1: its modifiers (Subdivision) make {made} vertices of the mesh's {sizes[1]}")
    assert displace.startswith("shape_2: its modifiers (Rig, Displace) move the vertices; the run used the undeformed")

    report = api.refine_and_transfer(reference, targets, settings=SMALL)
    assert report.ok and report.warnings[:3] == job.warnings
    for i, obj in enumerate([reference, *targets]):
        assert len(obj.data.vertices) == sizes[i] and len(obj.modifiers) == (1, 1, 2)[i]  # nothing applied
        for name in OUTPUT_ATTRIBUTES:
            assert len(obj.data.attributes[name].data) == sizes[i]
        if i:
            assert _match_error(collection, roi_faces, obj, i) < 0.05, obj.name


def test_linked_duplicates_are_refined_once_and_reported(bpy, api, scene):
    reference, targets = scene
    copies = {}
    for obj in (targets[0], reference, targets[1]):  # linked duplicates: new objects, the same mesh
        copies[obj.name] = obj.copy()
        bpy.context.scene.collection.objects.link(copies[obj.name])
    of_shape_1, of_reference, outside = copies["shape_1"], copies["reference"], copies["shape_2"]
    listed = [targets[0], of_shape_1, targets[1], of_reference]  # `outside` shares shape_2's mesh, not listed

    report = api.refine_and_transfer(reference, listed, settings=SMALL)

    assert report.written == ["reference", "shape_1", "shape_2"]
    assert report.failed == {
        of_shape_1.name: "it shares the mesh 'shape_1' with shape_1, and outputs live on the mesh, so it is refined "
        "once (make it single-user to refine it on its own: Object > Relations > Make Single User)",
        of_reference.name: "it shares the mesh 'reference' with the reference reference, and outputs live on the "
        "mesh, so it is refined once (make it single-user to refine it on its own: Object > Relations > Make Single "
        "User)",
    }
    assert f"shape_2: its mesh 'shape_2' is also used by {outside.name}, which change too" in report.warnings
    for obj in (reference, *targets):
        _written_once(obj)
        assert len(obj.data.color_attributes) == 2
        assert json.loads(obj["roifmap_run"])["shapes"] == ["reference", "shape_1", "shape_2"]
    for copy in copies.values():
        assert "roifmap_run" not in copy  # refined through the object it shares its mesh with, not on its own

    # carrying a weight through the maps writes each mesh once too (ADD twice would give 0.8)
    group = reference.vertex_groups.new(name="half")
    group.add(list(range(len(reference.data.vertices))), 0.4, "REPLACE")
    report = api.transfer_attribute(reference, [targets[0], of_shape_1], "half", mode="ADD")
    assert report.written == ["shape_1"] and "no roifmap run with reference" in report.failed[of_shape_1.name]
    np.testing.assert_allclose(group_weights(targets[0], "roifmap_half"), 0.4, rtol=1e-6)

    with pytest.raises(api.RoifmapError, match=f"no target can be written: {of_reference.name}: it shares the mesh"):
        api.prepare(reference, [of_reference])


def test_targets_in_edit_mode_are_read_live_and_modes_and_selections_are_restored(
    bpy, api, scene, collection, roi_faces
):
    import bmesh

    reference, targets = scene
    shape_1 = collection.shapes[1]
    # the Object Mode mesh of shape_1 is stale: scrambled positions and a loose vertex, fixed in Edit Mode only
    me = targets[0].data
    rng = np.random.default_rng(0)
    me.vertices.foreach_set("co", rng.permutation(shape_1.vertices).astype(np.float32).ravel())
    me.vertices.add(1)
    for obj in (reference, *targets):
        obj.select_set(obj in targets)
    bpy.context.view_layer.objects.active = targets[0]
    bpy.ops.object.mode_set(mode="EDIT")
    reference.select_set(True)  # selected, but in Object Mode: it must stay there
    bm = bmesh.from_edit_mesh(me)
    bm.verts.ensure_lookup_table()
    bmesh.ops.delete(bm, geom=[bm.verts[-1]], context="VERTS")
    bm.verts.ensure_lookup_table()
    for vertex, co in zip(bm.verts, shape_1.vertices, strict=True):
        vertex.co = co
    selections = {}
    for k, obj in enumerate(targets):
        edit = bmesh.from_edit_mesh(obj.data)
        for seq in (edit.verts, edit.edges, edit.faces):
            for element in seq:
                element.select = False
        for face in edit.faces:
            if face.index % (5 + k) == 0:
                face.select_set(True)
        edit.select_flush_mode()
        bmesh.update_edit_mesh(obj.data)
        selections[obj.name] = [[e.select for e in seq] for seq in (edit.verts, edit.edges, edit.faces)]
    assert len(me.vertices) == len(shape_1.vertices) + 1  # not flushed yet

    assert bpy.ops.roifmap.refine_and_transfer() == {"FINISHED"}

    assert [o.mode for o in (reference, *targets)] == ["OBJECT", "EDIT", "EDIT"]
    assert bpy.context.view_layer.objects.active == targets[0]
    assert {o.name for o in bpy.context.selected_objects} == {"reference", "shape_1", "shape_2"}
    for obj in targets:
        edit = bmesh.from_edit_mesh(obj.data)
        assert [[e.select for e in seq] for seq in (edit.verts, edit.edges, edit.faces)] == selections[obj.name]
    edit = bmesh.from_edit_mesh(me)
    np.testing.assert_allclose([v.co[:] for v in edit.verts], shape_1.vertices, atol=1e-5)  # the user's edits
    bpy.ops.object.mode_set(mode="OBJECT")
    assert len(me.vertices) == len(shape_1.vertices)
    for name in OUTPUT_ATTRIBUTES:
        assert len(me.attributes[name].data) == len(shape_1.vertices)
    assert _match_error(collection, roi_faces, targets[0], 1) < 0.05  # matched the edited geometry, not the stale

    # a script left shape_2 in Edit Mode with another object active (context.mode is then OBJECT)
    for obj in (reference, *targets):
        obj.select_set(obj == targets[1])
    bpy.context.view_layer.objects.active = targets[1]
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.context.view_layer.objects.active = reference
    assert bpy.context.mode == "OBJECT"
    report = api.refine_and_transfer(reference, targets, settings=SMALL)
    assert report.ok
    assert [o.mode for o in (reference, *targets)] == ["OBJECT", "OBJECT", "EDIT"]
    assert bpy.context.view_layer.objects.active == reference
    assert [o.name for o in bpy.context.selected_objects] == ["shape_2"]


def test_cancel_then_rerun_keeps_the_previous_outputs_and_then_writes_once(
    bpy, api, operator, scene, collection, roi_faces
):
    from core.synthetic import ball_roi_faces

    reference, targets = scene
    api.refine_and_transfer(reference, targets, settings=SMALL)
    first = {o.name: (group_weights(o, "roifmap_roi"), point_attribute(o, "roifmap_match")) for o in targets}

    def unchanged():
        for obj in targets:
            np.testing.assert_array_equal(group_weights(obj, "roifmap_roi"), first[obj.name][0])
            np.testing.assert_array_equal(point_attribute(obj, "roifmap_match"), first[obj.name][1])
            _written_once(obj)

    ref = collection.shapes[0]
    other_roi = ball_roi_faces(ref.vertices, ref.faces, ref.landmarks["arm_r"], 0.08)
    _set_roi(reference, other_roi)

    def stop(fraction, message):
        raise api.core.Cancelled("stopped by the test")

    with pytest.raises(api.core.Cancelled):  # a script's progress callback stops the blocking run
        api.refine_and_transfer(reference, targets, settings=SMALL, progress=stop)
    unchanged()

    state = bpy.context.window_manager.roifmap_state
    assert operator.start(bpy.context) == {"RUNNING_MODAL"}
    assert _drive(bpy.context, operator, until=lambda: state.progress > 0)[0] is None  # still running
    operator.modal(bpy.context, ESC)
    assert _drive(bpy.context, operator, timeout=30.0)[0] == {"CANCELLED"}
    unchanged()

    assert operator.start(bpy.context) == {"RUNNING_MODAL"}
    assert _drive(bpy.context, operator)[0] == {"FINISHED"}
    for i, obj in enumerate(targets, start=1):
        _written_once(obj)
        got, truth = group_weights(obj, "roifmap_roi") > 0, _true_roi(collection, other_roi, i)
        assert (got & truth).sum() / (got | truth).sum() > 0.8, obj.name  # the new ROI, not mixed with the old
        assert json.loads(obj["roifmap_run"])["roi_faces_triangles"] == len(other_roi)
    assert ("INFO", "roifmap (reference): written: reference, shape_1, shape_2") in operator.reports


def test_outputs_survive_save_and_reload_and_a_rerun_replaces_them(bpy, api, scene, tmp_path):
    reference, targets = scene
    mine = targets[1].data.attributes.new("roifmap_confidence", "FLOAT", "POINT")  # the user's, same name
    mine.data.foreach_set("value", np.full(len(targets[1].data.vertices), 0.25, dtype=np.float32))
    report = api.refine_and_transfer(reference, targets, settings=SMALL)
    assert report.written == ["reference", "shape_1"] and "was not written by roifmap" in report.failed["shape_2"]

    def snapshot(obj):
        return {
            "group": group_weights(obj, "roifmap_roi"),
            **{name: point_attribute(obj, name) for name in OUTPUT_ATTRIBUTES},
            "run": obj["roifmap_run"],
            "owned": obj.data["roifmap_owned"],
            "names": _outputs(obj),
        }

    before = {name: snapshot(bpy.data.objects[name]) for name in ("reference", "shape_1")}
    path = tmp_path / "run.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    assert "shape_1" not in bpy.data.objects
    bpy.ops.wm.open_mainfile(filepath=str(path))

    objs = [bpy.data.objects[name] for name in ("reference", "shape_1", "shape_2")]
    for obj in objs[:2]:
        _same(snapshot(obj), before[obj.name], obj.name)
    np.testing.assert_array_equal(point_attribute(objs[2], "roifmap_confidence"), 0.25)
    assert _outputs(objs[2]) == {"roifmap_confidence"} and "roifmap_run" not in objs[2]

    # spoil the outputs; a Replace rerun in the reloaded file writes them again, in place
    objs[1].vertex_groups["roifmap_roi"].add(list(range(len(objs[1].data.vertices))), 1.0, "REPLACE")
    objs[1].data.attributes["roifmap_match"].data.foreach_set("value", np.zeros(len(objs[1].data.vertices), np.int32))
    report = api.refine_and_transfer(objs[0], objs[1:], settings=SMALL)
    assert report.written == ["reference", "shape_1"]
    assert "attribute 'roifmap_confidence' exists and was not written by roifmap" in report.failed["shape_2"]
    for obj in objs[:2]:
        _written_once(obj)
        after = snapshot(obj)
        assert after.pop("run") != before[obj.name]["run"]  # a new record (its date), in place of the old
        _same(after, before[obj.name], obj.name)
        assert len(obj.data.color_attributes) == 2 and json.loads(obj["roifmap_run"])["reference"] == "reference"
    np.testing.assert_array_equal(point_attribute(objs[2], "roifmap_confidence"), 0.25)


def test_the_users_groups_attributes_selection_and_mode_are_kept(bpy, api, scene):
    import bmesh

    reference, targets = scene
    target = targets[1]
    n = len(target.data.vertices)
    rng = np.random.default_rng(1)
    weights = {"user_a": rng.uniform(0.1, 1.0, n).round(2), "user_b": (np.arange(n) % 2).astype(float)}
    for name, values in weights.items():
        group = target.vertex_groups.new(name=name)
        for level in np.unique(values[values > 0]):
            group.add(np.flatnonzero(values == level).tolist(), float(level), "REPLACE")
    target.vertex_groups.active_index = 0  # the group the user paints
    values = rng.normal(size=n).astype(np.float32)
    attr = target.data.attributes.new("user_attr", "FLOAT", "POINT")
    attr.data.foreach_set("value", values)
    target.data.attributes.active = attr
    me = targets[0].data  # the user selected and hid some of shape_1 in Edit Mode, then went back to Object Mode
    bpy.context.view_layer.objects.active = targets[0]
    bpy.ops.object.mode_set(mode="EDIT")
    bm = bmesh.from_edit_mesh(me)
    for face in bm.faces:
        face.select_set(face.index % 7 == 0)
    for vertex in bm.verts:
        if vertex.index % 13 == 0:
            vertex.select_set(True)
        if vertex.index % 11 == 0:
            vertex.hide_set(True)
    bmesh.update_edit_mesh(me)
    bpy.ops.object.mode_set(mode="OBJECT")
    selection = _selection(me)
    assert all(flags.any() and not flags.all() for flags in selection)
    # the user weight-paints shape_2 when the run starts
    for obj in (reference, *targets):
        obj.select_set(obj == target)
    bpy.context.view_layer.objects.active = target
    bpy.ops.object.mode_set(mode="WEIGHT_PAINT")

    assert bpy.ops.roifmap.refine_and_transfer() == {"FINISHED"}

    assert target.mode == "WEIGHT_PAINT" and bpy.context.view_layer.objects.active == target
    assert [o.name for o in bpy.context.selected_objects] == ["shape_2"]
    assert target.vertex_groups.active.name == "user_a"
    bpy.ops.object.mode_set(mode="OBJECT")
    assert [g.name for g in target.vertex_groups][:2] == ["user_a", "user_b"]  # indices unchanged
    for name, expected in weights.items():
        np.testing.assert_allclose(group_weights(target, name), expected, atol=1e-6)
    np.testing.assert_array_equal(point_attribute(target, "user_attr"), values)
    assert target.data.attributes.active.name == "user_attr"
    for got, expected in zip(_selection(me), selection, strict=True):
        np.testing.assert_array_equal(got, expected)
    hidden = np.zeros(len(me.vertices), dtype=bool)
    me.vertices.foreach_get("hide", hidden)
    np.testing.assert_array_equal(hidden, np.arange(len(me.vertices)) % 11 == 0)  # hide_set(True) on those
    _written_once(target)


def test_select_roi_on_a_mesh_made_by_a_script_works_in_object_mode(bpy, api, scene, roi_faces):
    # the scene's meshes come from Mesh.from_pydata and never entered Edit Mode: in bpy 5.0.1 their edge selection
    # layer has the wrong type, and writing through it crashed Blender
    reference, _ = scene
    assert reference.mode == "OBJECT" and api.select_roi(reference) == len(roi_faces)
    for got, expected in zip(_selection(reference.data), _roi_selection(reference.data, roi_faces), strict=True):
        np.testing.assert_array_equal(got, expected)
