"""The ROI: an Edit Mode face selection stored on the reference, kept through mode changes, undo and saving,
shown back by Select ROI; or made from a vertex group; bad requests leave the stored ROI as it was."""

import numpy as np
import pytest
from addon_helpers import add_mesh, group_weights

pytestmark = pytest.mark.bpy


def _edit_select(bpy, obj, faces: np.ndarray) -> None:
    """Enter Edit Mode on `obj` and select exactly `faces` (ids), in face select mode."""
    import bmesh  # importable once bpy is

    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.context.tool_settings.mesh_select_mode = (False, False, True)
    bm = bmesh.from_edit_mesh(obj.data)
    wanted = set(faces.tolist())
    for f in bm.faces:
        f.select_set(f.index in wanted)
    bmesh.update_edit_mesh(obj.data)


def _stored(obj) -> np.ndarray:
    """Face ids flagged in the stored ROI attribute, read from Object Mode data."""
    attr = obj.data.attributes["roifmap_roi_faces"]
    values = np.zeros(len(obj.data.polygons), dtype=np.int32)
    attr.data.foreach_get("value", values)
    return np.flatnonzero(values)


def _selected_faces(obj) -> np.ndarray:
    sel = np.zeros(len(obj.data.polygons), dtype=bool)
    obj.data.polygons.foreach_get("select", sel)
    return np.flatnonzero(sel)


@pytest.fixture
def reference(bpy, collection):
    ref = collection.shapes[0]
    obj = add_mesh(bpy, "reference", ref.vertices, ref.faces)
    bpy.context.scene.roifmap.reference = obj
    return obj


def test_edit_mode_selection_is_stored_and_survives_modes_undo_and_saving(bpy, api, reference, roi_faces, tmp_path):
    _edit_select(bpy, reference, roi_faces)
    bpy.ops.ed.undo_push(message="selection")
    bpy.ops.roifmap.set_roi_from_selection("EXEC_DEFAULT", True)
    assert reference.mode == "EDIT"  # the operator leaves the user in Edit Mode
    np.testing.assert_array_equal(api.roi_faces(reference), roi_faces)  # read from the live edit mesh

    bpy.ops.object.mode_set(mode="OBJECT")
    np.testing.assert_array_equal(_stored(reference), roi_faces)

    # a later undoable step, undone, keeps the ROI; undoing the Set ROI step itself removes it
    bpy.ops.ed.undo_push(message="before cube")
    bpy.ops.mesh.primitive_cube_add()
    bpy.ops.ed.undo_push(message="cube")
    bpy.ops.ed.undo()
    reference = bpy.data.objects["reference"]
    assert "Cube" not in bpy.data.objects
    np.testing.assert_array_equal(_stored(reference), roi_faces)

    path = tmp_path / "roi.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    reference = bpy.data.objects["reference"]
    np.testing.assert_array_equal(_stored(reference), roi_faces)
    assert bpy.context.scene.roifmap.reference == reference


def test_select_roi_shows_the_stored_roi_back(bpy, api, reference, roi_faces):
    _edit_select(bpy, reference, roi_faces)
    bpy.ops.roifmap.set_roi_from_selection()
    bpy.ops.mesh.select_all(action="SELECT")
    bpy.ops.object.mode_set(mode="OBJECT")
    assert len(_selected_faces(reference)) == len(reference.data.polygons)

    bpy.ops.roifmap.select_roi()
    assert reference.mode == "EDIT"  # Select ROI on the active reference opens Edit Mode to show it
    bpy.ops.object.mode_set(mode="OBJECT")
    np.testing.assert_array_equal(_selected_faces(reference), roi_faces)
    # vertices selected are exactly those of the ROI faces
    sel_v = np.zeros(len(reference.data.vertices), dtype=bool)
    reference.data.vertices.foreach_get("select", sel_v)
    expected = np.unique(np.array([list(reference.data.polygons[f].vertices) for f in roi_faces]))
    np.testing.assert_array_equal(np.flatnonzero(sel_v), expected)

    # the same inside Edit Mode, from another selection
    _edit_select(bpy, reference, np.arange(5))
    assert api.select_roi(reference) == len(roi_faces)
    bpy.ops.object.mode_set(mode="OBJECT")
    np.testing.assert_array_equal(_selected_faces(reference), roi_faces)


def test_empty_selection_is_refused_and_keeps_the_stored_roi(bpy, api, reference, roi_faces):
    _edit_select(bpy, reference, roi_faces)
    bpy.ops.roifmap.set_roi_from_selection()
    _edit_select(bpy, reference, np.zeros(0, dtype=int))
    with pytest.raises(RuntimeError, match="no faces selected"):
        bpy.ops.roifmap.set_roi_from_selection()
    bpy.ops.object.mode_set(mode="OBJECT")
    np.testing.assert_array_equal(_stored(reference), roi_faces)


def test_select_roi_without_a_stored_roi_reports(bpy, reference):
    with pytest.raises(RuntimeError, match="has no stored ROI"):
        bpy.ops.roifmap.select_roi()


def test_roi_from_a_vertex_group_takes_the_faces_wholly_inside(bpy, api, reference, collection):
    ref = collection.shapes[0]
    inside = ref.vertices[:, 1] > 0.6  # the left side of the creature: arm_l
    group = reference.vertex_groups.new(name="left")
    group.add(np.flatnonzero(inside).tolist(), 1.0, "REPLACE")
    bpy.context.scene.roifmap.roi_vertex_group = "left"
    bpy.ops.roifmap.set_roi_from_vertex_group()
    expected = np.flatnonzero(inside[ref.faces].all(axis=1))
    assert len(expected) > 0
    np.testing.assert_array_equal(_stored(reference), expected)

    bpy.context.scene.roifmap.roi_vertex_group = "missing"
    with pytest.raises(RuntimeError, match="no vertex group 'missing'"):
        bpy.ops.roifmap.set_roi_from_vertex_group()
    np.testing.assert_array_equal(_stored(reference), expected)


def test_roi_on_a_non_mesh_reference_is_refused(bpy, api):
    empty = bpy.data.objects.new("empty", None)
    bpy.context.scene.collection.objects.link(empty)
    with pytest.raises(api.RoifmapError, match="empty is a empty object, not a mesh"):
        api.set_roi_from_selection(empty)


class _Reporter:
    """A stand-in for an operator instance: collects report() calls (bpy.ops shows only ERROR ones, as exceptions)."""

    def __init__(self):
        self.reports = []

    def report(self, level, message):
        self.reports.append((next(iter(level)), message))


def test_set_roi_uses_the_mesh_in_edit_mode_and_makes_it_the_reference(bpy, addon, reference, collection, roi_faces):
    import importlib

    ops = importlib.import_module(f"{addon.__name__}.roifmap_addon.ops")
    flags = np.zeros(len(reference.data.polygons), dtype=np.int32)
    flags[roi_faces] = 1
    reference.data.attributes.new("roifmap_roi_faces", "INT", "FACE").data.foreach_set("value", flags)
    s = collection.shapes[1]
    other = add_mesh(bpy, "other", s.vertices, s.faces)
    bpy.context.scene.roifmap.targets.add().object = other
    # a mesh in Edit Mode with nothing selected: refused, and the Reference stays
    _edit_select(bpy, other, np.zeros(0, dtype=int))
    op = _Reporter()
    assert ops.ROIFMAP_OT_set_roi_from_selection.execute(op, bpy.context) == {"CANCELLED"}
    assert op.reports == [("ERROR", op.reports[0][1])] and "other: no faces selected" in op.reports[0][1]
    assert bpy.context.scene.roifmap.reference == reference
    picked = np.arange(0, 300, 3)
    # the Reference field still names "reference", but the user edits "other" and selects its faces there
    _edit_select(bpy, other, picked)
    assert bpy.context.scene.roifmap.reference == reference and bpy.context.mode == "EDIT_MESH"

    op = _Reporter()
    assert ops.ROIFMAP_OT_set_roi_from_selection.execute(op, bpy.context) == {"FINISHED"}

    assert bpy.context.scene.roifmap.reference == other
    assert [t.object for t in bpy.context.scene.roifmap.targets] == []  # a reference cannot also be a target
    assert any(level == "INFO" and "other is now the Reference" in message for level, message in op.reports), op.reports
    assert other.mode == "EDIT" and bpy.context.view_layer.objects.active == other
    bpy.ops.object.mode_set(mode="OBJECT")
    np.testing.assert_array_equal(_stored(other), picked)
    np.testing.assert_array_equal(_stored(reference), roi_faces)  # the former reference's ROI is left as it was


def test_object_mode_refuses_a_selection_of_every_face(bpy, api):
    bpy.ops.mesh.primitive_monkey_add()  # a fresh primitive: Object Mode, every face selected
    monkey = bpy.context.active_object
    bpy.context.scene.roifmap.reference = monkey
    assert monkey.mode == "OBJECT"
    with pytest.raises(RuntimeError, match="every face of Suzanne is selected"):
        bpy.ops.roifmap.set_roi_from_selection()
    with pytest.raises(api.RoifmapError, match="every face of Suzanne is selected"):
        api.set_roi_from_selection(monkey)
    assert "roifmap_roi_faces" not in monkey.data.attributes

    # a part of the faces, selected in Object Mode data (as a script would), is stored as it is
    chosen = np.zeros(len(monkey.data.polygons), dtype=bool)
    chosen[::4] = True
    monkey.data.polygons.foreach_set("select", chosen)
    bpy.ops.roifmap.set_roi_from_selection()
    np.testing.assert_array_equal(_stored(monkey), np.flatnonzero(chosen))


def test_the_panels_threshold_decides_which_faces_of_the_group_join_the_roi(bpy, api, reference, collection):
    ref = collection.shapes[0]
    rng = np.random.default_rng(0)
    weights = np.where(ref.vertices[:, 1] > 0.4, rng.uniform(0.0, 1.0, len(ref.vertices)), 0.0)
    group = reference.vertex_groups.new(name="soft")
    for v in np.flatnonzero(weights > 0):
        group.add([int(v)], float(weights[v]), "REPLACE")
    props = bpy.context.scene.roifmap
    props.roi_vertex_group = "soft"
    stored = {}
    for threshold in (0.2, 0.5, 0.8):
        props.roi_vertex_group_threshold = threshold
        bpy.ops.roifmap.set_roi_from_vertex_group()
        stored[threshold] = _stored(reference)
        # a face joins when every one of its vertices has at least the threshold's weight (both as Blender keeps
        # them, in float32)
        kept, cut = group_weights(reference, "soft"), props.roi_vertex_group_threshold
        np.testing.assert_array_equal(stored[threshold], np.flatnonzero((kept[ref.faces] >= cut).all(axis=1)))
        assert api.set_roi_from_vertex_group(reference, "soft", cut) == len(stored[threshold])
    assert len(stored[0.2]) > len(stored[0.5]) > len(stored[0.8]) > 0
    assert set(stored[0.5]) <= set(stored[0.2]) and set(stored[0.8]) <= set(stored[0.5])
