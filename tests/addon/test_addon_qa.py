"""Visual QA: Show colormap switches every 3D view to the active colour attribute; the contact sheet renders the
collection with Workbench, headless, without changing the scene."""

import json

import numpy as np
import pytest
from addon_helpers import add_mesh

pytestmark = pytest.mark.bpy

ORANGE = np.array([0.95, 0.33, 0.05])


def _two_meshes(bpy, collection):
    """The reference and one instance, each with a roifmap_roi_color half orange (x > centre) and half grey, and
    a second colour attribute that is the active one."""
    objs = []
    for name, shape in zip(("reference", "shape_1"), collection.shapes, strict=False):
        obj = add_mesh(bpy, name, shape.vertices, shape.faces)
        x = shape.vertices[:, 0]
        rgba = np.where((x > np.median(x))[:, None], [*ORANGE, 1.0], [0.6, 0.6, 0.6, 1.0]).astype(np.float32)
        roi = obj.data.color_attributes.new("roifmap_roi_color", "FLOAT_COLOR", "POINT")
        roi.data.foreach_set("color", rgba.ravel())
        other = obj.data.color_attributes.new("mine", "FLOAT_COLOR", "POINT")
        obj.data.color_attributes.active_color = other
        objs.append(obj)
    return objs


def test_show_colormap_sets_solid_attribute_shading_and_the_active_colour(bpy, collection):
    objs = _two_meshes(bpy, collection)
    props = bpy.context.scene.roifmap
    props.reference = objs[0]
    props.targets.add().object = objs[1]
    bpy.ops.roifmap.show_colormap(which="ROI")
    views = [a.spaces.active for a in bpy.context.screen.areas if a.type == "VIEW_3D"]
    assert views
    for space in views:
        assert (space.shading.type, space.shading.color_type) == ("SOLID", "VERTEX")
    for obj in objs:
        assert obj.data.color_attributes.active_color_name == "roifmap_roi_color"


def test_contact_sheet_renders_every_object_and_leaves_the_scene_unchanged(bpy, api, collection, tmp_path):
    objs = _two_meshes(bpy, collection)
    counts = (len(bpy.data.objects), len(bpy.data.scenes), len(bpy.data.meshes), len(bpy.data.cameras))
    path = api.contact_sheet(objs, str(tmp_path / "sheet.png"), cell=160)

    assert (len(bpy.data.objects), len(bpy.data.scenes), len(bpy.data.meshes), len(bpy.data.cameras)) == counts
    for obj in objs:
        assert obj.data.color_attributes.active_color_name == "mine"  # restored
    image = bpy.data.images.load(path)
    width, height = image.size
    assert width == 2 * 160 and height > 160
    pixels = np.zeros(width * height * 4, dtype=np.float32)
    image.pixels.foreach_get(pixels)
    rgb = pixels.reshape(height, width, 4)[:, :, :3]
    orange = (rgb[:, :, 0] > 0.5) & (rgb[:, :, 2] < 0.5 * rgb[:, :, 0]) & (rgb[:, :, 0] > rgb[:, :, 1] + 0.2)
    # each cell shows its shape coloured by the ROI attribute: orange pixels in both halves of the sheet
    assert orange[:, : width // 2].sum() > 50 and orange[:, width // 2 :].sum() > 50
    background = (rgb > 0.95).all(axis=2)
    assert 0.2 < background.mean() < 0.98


def test_contact_sheet_without_meshes_is_refused(bpy, api, tmp_path):
    with pytest.raises(api.RoifmapError, match="no mesh objects"):
        api.contact_sheet([], str(tmp_path / "x.png"))


def _views(bpy) -> list:
    return [a.spaces.active.shading for a in bpy.context.screen.areas if a.type == "VIEW_3D"]


def _look(bpy, objs) -> tuple:
    """What Show Colormap changes: every view's shading and each mesh's active colour attribute."""
    shading = tuple((s.type, s.color_type) for s in _views(bpy))
    return shading, tuple(o.data.color_attributes.active_color_name for o in objs)


@pytest.fixture
def shown_scene(bpy, collection):
    """Two meshes with both colour outputs, the user's own colour attribute active on one and none on the other,
    the views in the user's own shading."""
    objs = _two_meshes(bpy, collection)
    for obj in objs:
        obj.data.color_attributes.new("roifmap_color", "FLOAT_COLOR", "POINT")
        obj.data.color_attributes.active_color = obj.data.color_attributes["mine"]
    objs[1].data.color_attributes.active_color = None
    props = bpy.context.scene.roifmap
    props.reference = objs[0]
    props.targets.add().object = objs[1]
    for shading in _views(bpy):
        shading.type, shading.color_type = "SOLID", "OBJECT"
    return objs


def test_show_colormap_pressed_again_puts_back_the_shading_and_active_colours(bpy, shown_scene):
    objs = shown_scene
    before = _look(bpy, objs)
    assert before[1] == ("mine", "")
    for which, name in (("COLORMAP", "roifmap_color"), ("ROI", "roifmap_roi_color")):
        bpy.ops.roifmap.show_colormap(which=which)
        assert _look(bpy, objs) == ((("SOLID", "VERTEX"),) * len(before[0]), (name, name))
        bpy.ops.roifmap.show_colormap(which=which)
        assert _look(bpy, objs) == before

    # from the colormap to the ROI and back: what comes back is still the user's own view
    bpy.ops.roifmap.show_colormap(which="COLORMAP")
    bpy.ops.roifmap.show_colormap(which="ROI")
    assert _look(bpy, objs)[1] == ("roifmap_roi_color",) * 2
    bpy.ops.roifmap.show_colormap(which="ROI")
    assert _look(bpy, objs) == before


def test_show_colormap_after_a_change_by_hand_shows_again_and_then_puts_back_that_change(bpy, shown_scene):
    objs = shown_scene
    bpy.ops.roifmap.show_colormap(which="ROI")
    for shading in _views(bpy):  # the user leaves the colours for the material preview
        shading.type = "MATERIAL"
    changed = _look(bpy, objs)
    bpy.ops.roifmap.show_colormap(which="ROI")  # shows the ROI again rather than undoing a view no longer shown
    assert all((s.type, s.color_type) == ("SOLID", "VERTEX") for s in _views(bpy))
    bpy.ops.roifmap.show_colormap(which="ROI")
    assert _look(bpy, objs) == changed


def test_view_state_round_trips_through_json(bpy, api, shown_scene):
    objs = shown_scene
    before = _look(bpy, objs)
    state = json.loads(json.dumps(api.view_state(objs)))
    api.show_colormap(objs, "roifmap_roi_color")
    assert api.showing(objs, "roifmap_roi_color") and not api.showing(objs, "roifmap_color")
    assert api.restore_view(state) == len(before[0])
    assert _look(bpy, objs) == before and not api.showing(objs, "roifmap_roi_color")
