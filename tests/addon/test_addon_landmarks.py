"""Landmark pairs (issue 15 item 3), against the real bpy module: picked on the Reference and a target in Edit Mode
together, stored on the target's mesh (through mode switches, undo and saving), listed, selected and removed by the
operators; bad selections refused with the object named; and the Done-when figure: targets made by mirroring the
reference, which the automatic match confuses with its mirror image, reach the ear's ROI precision with three pairs.

Suzanne subdivided once is the reference, its +x ear the ROI (as in test_addon_partial_scale). A mirrored target is
the reference with x -> -x and its faces reversed (outward normals, as a mirror gives), keeping the vertex ids, so the
truth is the identity: the true ROI of the mirrored target is the reference's ROI vertices, and the true image of its
vertex q is the reference's vertex q. Suzanne is symmetric: the mirror image lies on the reference itself, with each
vertex where its mirror partner was, so without landmarks the ear lands on the other ear.
"""

import json
from types import SimpleNamespace

import numpy as np
import pytest
from addon_helpers import SMALL, add_polygons, group_weights, mesh_arrays, point_attribute, suzanne_with_ear

pytestmark = pytest.mark.bpy

EAR_X = 0.95  # ROI faces: centre beyond this x (Suzanne's +x ear)
CUT_X = -0.05  # the partial target keeps the polygons beyond this x of the mirrored copy's unmirrored side
MIRROR = np.array([-1.0, 1.0, 1.0])
STAGES = ("initial", "pairwise", "groupwise", "roi")
# the three landmarks: the reference vertices farthest along these directions, all on the +x side (the ear's)
LANDMARK_DIRECTIONS = np.array([[1.0, 0.0, 0.0], [0.5, -0.3, 0.8], [0.4, -0.8, -0.45]])


def _mirrored(bpy, name, vertices, polygons, shift=(3.0, 0.0, 0.0)):
    """The mesh mirrored (x -> -x, polygons reversed), its vertex ids kept, moved aside by `shift`."""
    return add_polygons(bpy, name, vertices * MIRROR + np.asarray(shift), [p[::-1] for p in polygons])


def _landmarks(vertices) -> np.ndarray:
    """(3,) reference vertex ids: the farthest along each of LANDMARK_DIRECTIONS."""
    return np.array([int(np.argmax(vertices @ d)) for d in LANDMARK_DIRECTIONS])


def _edit_together(bpy, objects, picks) -> None:
    """Put `objects` in Edit Mode together (the first active) and select exactly the vertex ids picks[k] (a list) on
    objects[k], in vertex select mode."""
    import bmesh  # importable once bpy is

    if bpy.context.mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    bpy.ops.object.select_all(action="DESELECT")
    for obj in objects:
        obj.select_set(True)
    bpy.context.view_layer.objects.active = objects[0]
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.context.tool_settings.mesh_select_mode = (True, False, False)
    for obj, ids in zip(objects, picks, strict=True):
        bm = bmesh.from_edit_mesh(obj.data)
        for elements in (bm.verts, bm.edges, bm.faces):
            for element in elements:
                element.select = False
        bm.verts.ensure_lookup_table()
        for v in ids:
            bm.verts[v].select = True
        bm.select_flush_mode()
        bmesh.update_edit_mesh(obj.data)


def _selected(obj) -> list[int]:
    """Selected vertex ids, read from Object Mode data."""
    flags = np.zeros(len(obj.data.vertices), dtype=bool)
    obj.data.vertices.foreach_get("select", flags)
    return np.flatnonzero(flags).tolist()


class _Recorder:
    """The labels and operators a panel draws (bpy draws no UI headless)."""

    def __init__(self):
        self.labels, self.operators = [], []

    def label(self, text="", **_kw):
        self.labels.append(text)

    def operator(self, idname, **_kw):
        self.operators.append(idname)
        return SimpleNamespace()

    def row(self, **_kw):
        return self

    column = row


@pytest.fixture
def pair_scene(bpy):
    """The reference, two mirrored targets in the list and an object outside it, in Object Mode."""
    ref, vertices, polygons, _ = suzanne_with_ear(bpy, EAR_X)
    first = _mirrored(bpy, "mirror_a", vertices, polygons)
    second = _mirrored(bpy, "mirror_b", vertices, polygons, shift=(-3.0, 0.0, 0.0))
    stranger = _mirrored(bpy, "stranger", vertices, polygons, shift=(0.0, 3.0, 0.0))
    props = bpy.context.scene.roifmap
    props.reference = ref
    for obj in (first, second):
        props.targets.add().object = obj
    bpy.context.view_layer.update()
    return ref, first, second, stranger


def test_a_pair_picked_in_edit_mode_is_stored_through_modes_undo_and_saving(bpy, api, pair_scene, tmp_path):
    ref, first, _, _ = pair_scene
    bpy.context.scene.roifmap.targets_index = 1
    _edit_together(bpy, [ref, first], [[10], [12]])
    bpy.ops.ed.undo_push(message="selection")
    assert bpy.ops.roifmap.landmark_add("EXEC_DEFAULT", True) == {"FINISHED"}
    assert api.landmark_pairs(first) == [(10, 12)]  # read from the live edit mesh
    assert api.landmark_reference(first) == ref.data.name
    assert api.prepare(ref, [first], partial=False).landmarks == {"mirror_a": [[10, 12]]}  # a run started here
    _edit_together(bpy, [ref, first], [[20], [21]])
    bpy.ops.roifmap.landmark_add("EXEC_DEFAULT", True)
    assert bpy.context.scene.roifmap.targets_index == 0  # the panel lists the pairs of the target just used
    bpy.ops.object.mode_set(mode="OBJECT")
    assert api.landmark_pairs(first) == [(10, 12), (20, 21)]  # pairs are listed by target vertex
    bpy.ops.object.mode_set(mode="EDIT")
    assert api.landmark_pairs(first) == [(10, 12), (20, 21)]

    # undo in Edit Mode takes the last pair back, redo brings it again
    bpy.ops.ed.undo_push(message="both pairs")
    _edit_together(bpy, [ref, first], [[30], [31]])
    bpy.ops.ed.undo_push(message="third selection")
    bpy.ops.roifmap.landmark_add("EXEC_DEFAULT", True)
    first = bpy.data.objects["mirror_a"]
    assert len(api.landmark_pairs(first)) == 3
    bpy.ops.ed.undo()
    first = bpy.data.objects["mirror_a"]
    assert api.landmark_pairs(first) == [(10, 12), (20, 21)]
    bpy.ops.object.mode_set(mode="OBJECT")

    path = tmp_path / "landmarks.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    first = bpy.data.objects["mirror_a"]
    assert api.landmark_pairs(first) == [(10, 12), (20, 21)]
    assert api.landmark_reference(first) == bpy.data.objects["suzanne"].data.name


def test_bad_selections_are_refused_with_the_object_named(bpy, api, pair_scene):
    ref, first, second, stranger = pair_scene
    cases = [
        ([ref, first], [[1, 2], [3]], "suzanne \\(the Reference\\) has 2 vertices selected"),
        ([ref, first], [[1], [3, 4, 5]], "mirror_a \\(the target\\) has 3 vertices selected"),
        ([ref, first], [[1], []], "no vertex is selected on a target"),
        ([ref, first, second], [[1], [3], [4]], "several targets \\(mirror_a, mirror_b\\)"),
        ([ref, stranger], [[1], [3]], "stranger has selected vertices but is neither the Reference nor in the target"),
        ([first, second], [[1], [3]], "the Reference suzanne is not in Edit Mode"),
    ]
    for objects, picks, message in cases:
        _edit_together(bpy, objects, picks)
        with pytest.raises(RuntimeError, match=message):
            bpy.ops.roifmap.landmark_add()
    _edit_together(bpy, [ref, first], [[1], [3]])
    bpy.ops.roifmap.landmark_add()
    _edit_together(bpy, [ref, first], [[1], [4]])  # the reference vertex is paired already
    with pytest.raises(RuntimeError, match="landmark pair 1 already holds vertex 1 of suzanne"):
        bpy.ops.roifmap.landmark_add()
    bpy.ops.object.mode_set(mode="OBJECT")
    assert api.landmark_pairs(first) == [(1, 3)] and not api.landmark_pairs(second)
    with pytest.raises(api.RoifmapError, match="mirror_b has no vertex 100000"):
        api.add_landmark_pair(ref, second, 0, 100000)


def test_pairs_are_listed_selected_and_removed(bpy, api, addon, pair_scene):
    ref, first, second, _ = pair_scene
    for r, t in ((5, 50), (6, 40), (7, 60)):
        api.add_landmark_pair(ref, first, r, t)
    assert api.landmark_pairs(first) == [(6, 40), (5, 50), (7, 60)]
    props = bpy.context.scene.roifmap
    props.targets_index = 0
    from importlib import import_module

    ui = import_module(f"{addon.__name__}.roifmap_addon.ui")
    drawn = _Recorder()
    ui.ROIFMAP_PT_landmarks.draw(SimpleNamespace(layout=drawn), bpy.context)
    assert "mirror_a: 3 pairs (Reference vertex, target vertex)" in drawn.labels
    assert [label.split(":")[0] for label in drawn.labels[1:]] == ["1", "2", "3"]
    assert drawn.operators.count("roifmap.landmark_select") == 3 == drawn.operators.count("roifmap.landmark_remove")

    _edit_together(bpy, [ref, first], [[0, 1, 2], [3]])
    bpy.ops.roifmap.landmark_select(index=1)
    bpy.ops.object.mode_set(mode="OBJECT")
    assert _selected(ref) == [5] and _selected(first) == [50]
    bpy.ops.roifmap.landmark_select(index=2)  # in Object Mode too
    assert _selected(ref) == [7] and _selected(first) == [60]

    bpy.ops.roifmap.landmark_remove(index=0)
    assert api.landmark_pairs(first) == [(5, 50), (7, 60)]
    with pytest.raises(RuntimeError, match="mirror_a has no landmark pair 3"):
        bpy.ops.roifmap.landmark_remove(index=2)
    props.targets_index = 1  # the operators act on the highlighted target
    bpy.ops.roifmap.landmark_clear()
    assert len(api.landmark_pairs(first)) == 2
    props.targets_index = 0
    bpy.ops.roifmap.landmark_clear()
    assert api.landmark_pairs(first) == [] and "roifmap_landmarks" not in first.data.attributes
    assert api.landmark_reference(first) is None


def test_a_pair_whose_vertex_no_longer_exists_is_reported_and_skipped(bpy, api, pair_scene):
    import bmesh

    ref, first, second, _ = pair_scene
    last = len(ref.data.vertices) - 1
    api.add_landmark_pair(ref, first, 3, 4)
    api.add_landmark_pair(ref, first, last, 5)
    bm = bmesh.new()
    bm.from_mesh(ref.data)
    bm.verts.ensure_lookup_table()
    bmesh.ops.delete(bm, geom=[bm.verts[last]], context="VERTS")
    bm.to_mesh(ref.data)
    bm.free()
    # a target's pairs picked against another reference mesh are left out too
    other = _mirrored(bpy, "other_reference", *mesh_arrays(ref), shift=(0.0, -3.0, 0.0))
    api.add_landmark_pair(other, second, 3, 4)
    job = api.prepare(ref, [first, second], partial=False)
    assert job.landmarks == {"mirror_a": [[3, 4]]}
    assert f"mirror_a: landmark pair 2 is skipped: vertex {last} of suzanne no longer exists" in "\n".join(job.warnings)
    assert any(w.startswith("mirror_b: its 1 landmark pairs were picked on the mesh 'other_reference'")
               for w in job.warnings)


@pytest.fixture(scope="module")
def mirrored_runs(addon, api):
    """Runs with and without three landmark pairs on two mirrored targets: the whole reference mirrored (matched as
    a full shape) and its mirrored +x half (a partial scan, holding the ear); what the tests check, read at once
    (other tests reset the scene)."""
    import bpy

    bpy.ops.wm.read_homefile(use_empty=True)
    ref, vertices, polygons, roi = suzanne_with_ear(bpy, EAR_X)
    full = _mirrored(bpy, "mirror", vertices, polygons)
    keep = [p for p in polygons if (vertices[p, 0] > CUT_X).all()]
    kept = np.unique(np.concatenate([np.asarray(p) for p in keep]))
    new = np.full(len(vertices), -1)
    new[kept] = np.arange(len(kept))
    half = _mirrored(bpy, "mirror_half", vertices[kept], [new[p].tolist() for p in keep], shift=(-3.0, 0.0, 0.0))
    targets, kinds = [full, half], {"mirror": False, "mirror_half": True}
    truth = {"mirror": np.arange(len(vertices)), "mirror_half": kept}  # target vertex -> its reference vertex
    lm = _landmarks(vertices)
    assert (vertices[lm, 0] > CUT_X).all()  # the half holds them
    out = {"vertices": vertices, "polygons": polygons, "roi": roi, "truth": truth, "landmark_ids": lm}
    for name, pairs in (("plain", False), ("landmarks", True)):
        for obj in targets:
            api.clear_landmarks(obj)
            if pairs:
                for r in lm:
                    api.add_landmark_pair(ref, obj, int(r), int(np.flatnonzero(truth[obj.name] == r)[0]))
        report = api.refine_and_transfer(ref, targets, settings=SMALL, partial=kinds)
        result = api.last_result()
        out[name] = {"report": report}
        for i, obj in enumerate(targets, start=1):
            out[name][obj.name] = {
                "roi": group_weights(obj, "roifmap_roi") > 0,
                "match": point_attribute(obj, "roifmap_match").astype(np.int64),
                "record": json.loads(obj["roifmap_run"]),
                "maps": {stage: (result.vertex_map(i, 0, stage), result.vertex_map(0, i, stage)) for stage in STAGES},
            }
    return out


def _ring(faces: list[list[int]], v: int) -> set[int]:
    """Vertex v and its neighbours (the vertices of the polygons around it)."""
    return {u for p in faces if v in p for u in p}


def test_three_landmark_pairs_match_the_mirrored_reference_full_and_partial(mirrored_runs):
    vertices, roi = mirrored_runs["vertices"], mirrored_runs["roi"]
    size = float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))  # Suzanne's diagonal
    figures = {}
    for name, truth in mirrored_runs["truth"].items():
        true_roi = roi[truth]  # the reference's ROI, carried to the target through the kept vertex ids
        rows = np.flatnonzero(true_roi)
        for run in ("plain", "landmarks"):
            written = mirrored_runs[run][name]
            precision = float((written["roi"] & true_roi).sum() / max(written["roi"].sum(), 1))
            recall = float((written["roi"] & true_roi).sum() / true_roi.sum())
            # ROI precision can look fine on a twisted map: the ROI vertices' images against their true images
            distance = float(np.linalg.norm(vertices[written["match"][rows]] - vertices[truth[rows]], axis=1).mean())
            figures[(name, run)] = (precision, recall, distance / size)
    print("ear precision, recall, mean distance of the ROI's images / diagonal:", figures)
    for name in mirrored_runs["truth"]:
        precision, recall, distance = figures[(name, "landmarks")]
        assert precision >= 0.9 and recall >= 0.8, (name, figures)
        assert distance < 0.02, (name, figures)
        assert figures[(name, "plain")][0] < 0.5 and figures[(name, "plain")][2] > 0.2, (name, figures)


def test_each_landmark_maps_within_one_ring_of_its_partner_at_every_stage(mirrored_runs):
    polygons, lm = mirrored_runs["polygons"], mirrored_runs["landmark_ids"]
    for name, truth in mirrored_runs["truth"].items():
        written = mirrored_runs["landmarks"][name]
        on_target = np.full(len(mirrored_runs["vertices"]), -1)
        on_target[truth] = np.arange(len(truth))
        partners = on_target[lm]
        target_faces = [on_target[p].tolist() for p in polygons if (on_target[p] >= 0).all()]
        for stage, (p2p_i0, p2p_0i) in written["maps"].items():
            assert all(p2p_i0[t] in _ring(polygons, r) for r, t in zip(lm, partners, strict=True)), (name, stage)
            assert all(p2p_0i[r] in _ring(target_faces, t) for r, t in zip(lm, partners, strict=True)), (name, stage)
        used = sorted(zip(lm.tolist(), partners.tolist(), strict=True), key=lambda pair: pair[1])
        assert written["record"]["landmarks"] == [list(pair) for pair in used]
        assert mirrored_runs["plain"][name]["record"]["landmarks"] == []


def test_the_worker_process_receives_the_pairs(bpy, api):
    """The modal operator's worker process (api.WorkerRun) matches with the pairs as the blocking run does: the
    mirrored reference's ear lands on its own ear."""
    import time

    ref, vertices, polygons, roi = suzanne_with_ear(bpy, EAR_X)
    mirror = _mirrored(bpy, "mirror", vertices, polygons)
    lm = _landmarks(vertices)
    for r in lm:
        api.add_landmark_pair(ref, mirror, int(r), int(r))
    job = api.prepare(ref, [mirror], settings=SMALL, partial=False)
    run = api.WorkerRun(job)
    try:
        deadline = time.perf_counter() + 300
        while run.poll() is None and time.perf_counter() < deadline:
            time.sleep(0.2)
        assert run.status == "done", run.error
        arrays = run.result()
    finally:
        run.close()
    p2p = arrays["map_i0_roi_1"]
    np.testing.assert_array_equal(p2p[lm], lm)
    assert np.isin(p2p[np.flatnonzero(roi)], np.flatnonzero(roi)).mean() >= 0.9
