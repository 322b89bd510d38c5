"""Several named ROIs on one reference: a list kept on the mesh (add, rename, remove, select, set from the
selection or a vertex group; undo and saving keep it), transferred in one run that shares the pairwise stage. The
first ROI writes the usual outputs, the others '<output>.<name>', each exactly what a run with that ROI alone
writes; names whose outputs would pass Blender's 63 bytes are refused."""

import json

import numpy as np
import pytest
from addon_helpers import SMALL, group_weights, point_attribute

pytestmark = pytest.mark.bpy


@pytest.fixture(scope="module")
def head_faces(collection):
    """(f,) face ids on the reference: the geodesic ball holding 12 % of the area around the head's tip."""
    from core.synthetic import ball_roi_faces

    ref = collection.shapes[0]
    return ball_roi_faces(ref.vertices, ref.faces, ref.landmarks["head"], 0.12)


def _stored(obj, name: str) -> np.ndarray | None:
    """Face ids flagged in face attribute `name`, read from Object Mode data (None: no such attribute)."""
    attr = obj.data.attributes.get(name)
    if attr is None:
        return None
    values = np.zeros(len(obj.data.polygons), dtype=np.int32)
    attr.data.foreach_get("value", values)
    return np.flatnonzero(values)


def _select_faces(obj, faces: np.ndarray) -> None:
    """Select exactly `faces` in the Object Mode data (as a script would)."""
    chosen = np.zeros(len(obj.data.polygons), dtype=bool)
    chosen[faces] = True
    obj.data.polygons.foreach_set("select", chosen)


def _true_roi(collection, faces: np.ndarray, i: int) -> np.ndarray:
    """(N_i,) bool: vertices of shape i whose true counterpart on the reference lies on one of `faces`."""
    ref_roi = np.zeros(len(collection.shapes[0].vertices), dtype=bool)
    ref_roi[collection.shapes[0].faces[faces].ravel()] = True
    return ref_roi[collection.truth(i, 0)]


def _roifmap_names(obj) -> set[str]:
    return {g.name for g in obj.vertex_groups} | {a.name for a in obj.data.attributes if a.name.startswith("roifmap")}


def _roi_outputs(obj, group: str, weight: str) -> tuple[np.ndarray, np.ndarray]:
    return group_weights(obj, group), point_attribute(obj, weight)


def test_two_rois_in_one_run_write_what_runs_with_each_roi_alone_write(
    bpy, api, scene, collection, roi_faces, head_faces
):
    reference, targets = scene  # its ROI (the left arm) stored as before ROIs had names
    mine = targets[0].vertex_groups.new(name="mine")  # the user's own data, which nothing may touch
    mine.add([0, 1, 2], 0.5, "REPLACE")

    # the arm alone
    assert api.roi_names(reference) == ["ROI"]
    report = api.refine_and_transfer(reference, targets, settings=SMALL)
    assert report.ok, report.summary()
    arm = {o.name: (*_roi_outputs(o, "roifmap_roi", "roifmap_roi_weight"), point_attribute(o, "roifmap_match"))
           for o in targets}

    # a second ROI, the head, set from the selected faces
    _select_faces(reference, head_faces)
    assert api.set_roi_from_selection(reference, "head") == len(head_faces)
    assert api.roi_names(reference) == ["ROI", "head"]
    np.testing.assert_array_equal(_stored(reference, "roifmap_roi_faces"), roi_faces)  # the first stays where it was
    np.testing.assert_array_equal(_stored(reference, "roifmap_roi_faces.head"), head_faces)

    # both in one run (the operator, blocking here)
    bpy.context.view_layer.objects.active = targets[1]
    targets[1].select_set(True)
    assert bpy.ops.roifmap.refine_and_transfer() == {"FINISHED"}
    assert bpy.context.view_layer.objects.active == targets[1] and targets[1].select_get()
    assert reference.mode == "OBJECT"
    head = {}
    for i, obj in enumerate(targets, start=1):
        names = _roifmap_names(obj)
        assert {"roifmap_roi", "roifmap_roi_weight", "roifmap_roi.head", "roifmap_roi_weight.head"} <= names
        assert not any(n.startswith("roifmap_roi_faces") for n in _roifmap_names(obj))  # inputs stay on the ref
        # the first ROI's outputs are exactly those of the run with the arm alone
        group, weight, match = arm[obj.name]
        np.testing.assert_array_equal(group_weights(obj, "roifmap_roi"), group)
        np.testing.assert_array_equal(point_attribute(obj, "roifmap_roi_weight"), weight)
        np.testing.assert_array_equal(point_attribute(obj, "roifmap_match"), match)
        head[obj.name] = _roi_outputs(obj, "roifmap_roi.head", "roifmap_roi_weight.head")
        # the head's group agrees with the true head, its weight is high there
        truth = _true_roi(collection, head_faces, i)
        got = head[obj.name][0] > 0
        assert (got & truth).sum() / (got | truth).sum() > 0.8, obj.name
        assert head[obj.name][1][truth].mean() > head[obj.name][1][~truth].mean() + 0.5
        # the head's refinement read every pairwise edge of the arm's (shared stage): all marked cached
        rois = json.loads(obj["roifmap_run"])["rois"]
        assert [(r["name"], r["group"], r["weight"]) for r in rois] == [
            ("ROI", "roifmap_roi", "roifmap_roi_weight"),
            ("head", "roifmap_roi.head", "roifmap_roi_weight.head"),
        ]
        edges = rois[1]["pairwise_edges"]
        assert edges and {e["status"] for e in edges} == {"cached"}, edges
        assert "reference" in {e["with"] for e in edges}
    # on the reference, the head's group is the ROI's own vertices
    head_vertices = np.unique(collection.shapes[0].faces[head_faces])
    np.testing.assert_array_equal(np.flatnonzero(group_weights(reference, "roifmap_roi.head")), head_vertices)

    # Clear results removes every ROI's outputs, never the stored ROIs nor the user's data
    assert bpy.ops.roifmap.clear_results() == {"FINISHED"}
    for obj in targets:
        assert _roifmap_names(obj) - {"mine"} == set(), obj.name
    assert _roifmap_names(reference) == {"roifmap_roi_faces", "roifmap_roi_faces.head"}
    np.testing.assert_allclose(group_weights(targets[0], "mine")[:4], [0.5, 0.5, 0.5, 0])

    # the head alone: removing the first ROI makes it the first, written under the usual names
    api.remove_roi(reference, "ROI")
    assert api.roi_names(reference) == ["head"]
    np.testing.assert_array_equal(_stored(reference, "roifmap_roi_faces"), head_faces)
    assert _stored(reference, "roifmap_roi_faces.head") is None
    report = api.refine_and_transfer(reference, targets, settings=SMALL)
    assert report.ok, report.summary()
    for obj in targets:
        group, weight = _roi_outputs(obj, "roifmap_roi", "roifmap_roi_weight")
        np.testing.assert_array_equal(group, head[obj.name][0])
        np.testing.assert_array_equal(weight, head[obj.name][1])
        assert "roifmap_roi.head" not in obj.vertex_groups


def test_the_roi_list_adds_renames_removes_and_survives_undo_and_saving(
    bpy, api, scene, collection, head_faces, tmp_path
):
    reference, _ = scene
    me = reference.data
    assert api.roi_names(reference) == ["ROI"] and len(me.roifmap_rois) == 0  # a ROI from before names
    bpy.ops.ed.undo_push(message="scene ready")
    assert bpy.ops.roifmap.roi_add("EXEC_DEFAULT", True, name="head") == {"FINISHED"}
    assert api.roi_names(reference) == ["ROI", "head"] and me.roifmap_rois_index == 1
    assert api.active_roi(reference) == "head"
    # the panel's buttons act on the highlighted ROI: from a vertex group, select
    faces = collection.shapes[0].faces
    inside = np.unique(faces[head_faces])
    reference.vertex_groups.new(name="head_group").add(inside.tolist(), 1.0, "REPLACE")
    props = bpy.context.scene.roifmap
    props.roi_vertex_group = "head_group"
    assert bpy.ops.roifmap.set_roi_from_vertex_group("EXEC_DEFAULT", True) == {"FINISHED"}
    wholly = np.flatnonzero(np.isin(faces, inside).all(axis=1))  # the faces with every vertex in the group
    np.testing.assert_array_equal(_stored(reference, "roifmap_roi_faces.head"), wholly)
    first = _stored(reference, "roifmap_roi_faces")
    _select_faces(reference, np.arange(3))
    assert bpy.ops.roifmap.select_roi() == {"FINISHED"}
    selected = np.zeros(len(reference.data.polygons), dtype=bool)
    reference.data.polygons.foreach_get("select", selected)
    np.testing.assert_array_equal(np.flatnonzero(selected), wholly)
    np.testing.assert_array_equal(_stored(reference, "roifmap_roi_faces"), first)  # the first ROI untouched

    # rename: the faces move with the name; names too long for Blender (in bytes), taken or empty are refused
    bpy.ops.ed.undo_push(message="head set")
    assert bpy.ops.roifmap.roi_rename("EXEC_DEFAULT", True, new_name="face") == {"FINISHED"}
    assert api.roi_names(reference) == ["ROI", "face"]
    np.testing.assert_array_equal(_stored(reference, "roifmap_roi_faces.face"), wholly)
    assert _stored(reference, "roifmap_roi_faces.head") is None
    room = 63 - len("roifmap_roi_weight.")  # the longest output name a ROI after the first makes
    for name in ("x" * 64, "x" * (room + 1), "é" * (room // 2 + 1)):  # "é" takes 2 bytes
        with pytest.raises(RuntimeError, match="63"):
            bpy.ops.roifmap.roi_rename(new_name=name)
        with pytest.raises(api.RoifmapError, match="too long"):
            api.add_roi(reference, name)
    for name, why in (("ROI", "already"), ("", "needs a name"), (" x", "space")):
        with pytest.raises(RuntimeError, match=why):
            bpy.ops.roifmap.roi_rename(new_name=name)
    assert api.roi_names(reference) == ["ROI", "face"]
    for name in ("n" * room, "é" * (room // 2)):
        api.rename_roi(reference, api.roi_names(reference)[1], name)
        assert api.roi_names(reference)[1] == name
        np.testing.assert_array_equal(_stored(reference, f"roifmap_roi_faces.{name}"), wholly)
    # in Edit Mode too (the faces live in the edit mesh there), and the user stays in Edit Mode
    bpy.context.view_layer.objects.active = reference
    reference.select_set(True)
    bpy.ops.object.mode_set(mode="EDIT")
    assert bpy.ops.roifmap.roi_rename(new_name="face") == {"FINISHED"}
    assert reference.mode == "EDIT" and bpy.context.view_layer.objects.active == reference
    bpy.ops.object.mode_set(mode="OBJECT")
    assert api.roi_names(reference) == ["ROI", "face"]
    np.testing.assert_array_equal(_stored(reference, "roifmap_roi_faces.face"), wholly)
    assert not [a.name for a in reference.data.attributes if a.name.startswith("roifmap_roi_faces.é")]
    # an output name made too long by its ROI's name is refused at the run, naming it
    props.out_roi_weight = "w" * 60
    with pytest.raises(api.RoifmapError, match="'face' is too long"):
        api.prepare(reference, props.target_objects(), outputs=props.outputs())
    props.out_roi_weight = "roifmap_roi_weight"
    # a ROI without faces is refused at the run
    api.add_roi(reference, "empty")
    with pytest.raises(api.RoifmapError, match="ROI 'empty' has no faces"):
        api.prepare(reference, props.target_objects())
    bpy.ops.roifmap.roi_remove()  # the highlighted one: "empty"
    assert api.roi_names(reference) == ["ROI", "face"]

    # saving and reloading keep the list and the faces
    path = tmp_path / "rois.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    reference = bpy.data.objects["reference"]
    assert api.roi_names(reference) == ["ROI", "face"]
    np.testing.assert_array_equal(_stored(reference, "roifmap_roi_faces.face"), wholly)

    # undo goes back through the rename, then the list
    bpy.ops.ed.undo_push(message="reloaded")
    bpy.ops.roifmap.roi_remove("EXEC_DEFAULT", True)  # the highlighted one, "face"
    assert api.roi_names(reference) == ["ROI"] and _stored(reference, "roifmap_roi_faces.face") is None
    np.testing.assert_array_equal(_stored(reference, "roifmap_roi_faces"), first)
    bpy.ops.ed.undo()
    reference = bpy.data.objects["reference"]
    assert api.roi_names(reference) == ["ROI", "face"]
    np.testing.assert_array_equal(_stored(reference, "roifmap_roi_faces.face"), wholly)

    # removing the first ROI makes the next one the first: its faces move to the usual attribute
    reference.data.roifmap_rois_index = 0
    bpy.ops.roifmap.roi_remove()
    assert api.roi_names(reference) == ["face"]
    np.testing.assert_array_equal(_stored(reference, "roifmap_roi_faces"), wholly)
    assert _stored(reference, "roifmap_roi_faces.face") is None


def test_the_worker_process_refines_every_roi_as_the_blocking_run_does(bpy, api, scene, head_faces):
    import time

    reference, targets = scene
    _select_faces(reference, head_faces)
    api.set_roi_from_selection(reference, "head")
    assert api.refine_and_transfer(reference, targets, settings=SMALL).ok
    blocking = {o.name: _roi_outputs(o, "roifmap_roi.head", "roifmap_roi_weight.head") for o in targets}
    api.clear_results([reference, *targets])

    job = api.prepare(reference, targets, settings=SMALL)
    run = api.WorkerRun(job)  # what the modal operator drives
    try:
        deadline, progress = time.monotonic() + 120.0, []
        while run.poll() is None and time.monotonic() < deadline:
            progress.append(run.progress)
            time.sleep(0.05)
        assert run.poll() == "done", run.error
        assert progress == sorted(progress) and run.progress == 1.0
        report = api.apply(job, run.result())
    finally:
        run.close()
    assert report.ok, report.summary()
    for obj in targets:
        group, weight = _roi_outputs(obj, "roifmap_roi.head", "roifmap_roi_weight.head")
        np.testing.assert_array_equal(group, blocking[obj.name][0])
        np.testing.assert_array_equal(weight, blocking[obj.name][1])
        edges = json.loads(obj["roifmap_run"])["rois"][1]["pairwise_edges"]
        assert edges and {e["status"] for e in edges} == {"cached"}


def test_without_the_disk_cache_the_rois_of_a_run_still_share_the_pairwise_stage(bpy, api, scene, head_faces):
    reference, targets = scene
    _select_faces(reference, head_faces)
    api.set_roi_from_selection(reference, "head")
    prefs = bpy.context.preferences.addons[api.ROOT_PACKAGE].preferences
    prefs.use_disk_cache = False
    try:
        assert api.cache_dir() is None
        assert api.refine_and_transfer(reference, targets, settings=SMALL).ok
    finally:
        prefs.use_disk_cache = True
    for obj in targets:
        first, head = json.loads(obj["roifmap_run"])["rois"]
        assert {e["status"] for e in json.loads(obj["roifmap_run"])["pairwise_edges"]} == {"computed"}
        assert head["pairwise_edges"] and {e["status"] for e in head["pairwise_edges"]} == {"cached"}


def test_the_panel_lists_the_rois_with_their_buttons(bpy, addon, api, scene, head_faces):
    import importlib

    from test_addon_registration import FakeLayout, _draw_all

    reference, _ = scene
    log = _draw_all(bpy, addon)
    assert ("label", "ROI") in log and ("list", "roifmap_rois") not in log  # a ROI from before names: one line
    assert {("operator", f"roifmap.roi_{op}") for op in ("add", "remove", "rename")} <= set(log)
    _select_faces(reference, head_faces)
    api.set_roi_from_selection(reference, "head")
    log = _draw_all(bpy, addon)
    assert ("list", "roifmap_rois") in log
    assert ("label", f"{len(head_faces)} faces in ROI 'head' on reference") in log  # the highlighted one
    ui = importlib.import_module(f"{addon.__name__}.roifmap_addon.ui")
    log, me = [], reference.data
    for k, item in enumerate(me.roifmap_rois):
        ui.ROIFMAP_UL_rois.draw_item(None, bpy.context, FakeLayout(bpy, log), me, item, 0, me, "roifmap_rois_index", k)
    assert [text for _, text in log] == ["ROI", "usual outputs", "head", ".head"]
