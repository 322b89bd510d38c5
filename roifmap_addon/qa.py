"""Visual QA: show_colormap (the colour outputs in every 3D view; view_state and restore_view put back what it
changed) and contact_sheet (a Workbench render of the shapes side by side, coloured by the transferred ROI).
"""

from __future__ import annotations

import os

import bpy
import numpy as np

from . import mesh_io
from .options import OutputOptions
from .report import RoifmapError
from .writing import read_run_record


def _view3d_spaces():
    """(key, area, space) of every 3D view on screen; key names the view ("<screen>/<area index>") for view_state."""
    for wm in bpy.data.window_managers:
        for window in wm.windows:
            for k, area in enumerate(window.screen.areas):
                if area.type == "VIEW_3D":
                    yield f"{window.screen.name}/{k}", area, area.spaces.active


def show_colormap(objects, attribute: str | None = None) -> int:
    """Make `attribute` (default: each object's recorded colour output) the active colour attribute of `objects`
    and switch every 3D view to Solid shading coloured by attribute. Returns the number of views switched."""
    for obj in objects:
        if obj is None or obj.type != "MESH":
            continue
        record = read_run_record(obj)
        name = attribute or (record["outputs"]["color"] if record else OutputOptions.color)
        mesh_io.set_active_color(obj, name)
        obj.data.update()
    count = 0
    for _key, area, space in _view3d_spaces():
        space.shading.type = "SOLID"
        space.shading.color_type = "VERTEX"  # the UI's "Attribute": shows the active colour attribute
        area.tag_redraw()
        count += 1
    return count


def _meshes(objects) -> list:
    return [obj for obj in objects if obj is not None and obj.type == "MESH"]


def view_state(objects) -> dict:
    """What show_colormap changes, for restore_view to put back: every 3D view's shading (type, colour type) and
    the active colour attribute of each mesh of `objects` (None when it has none). Names only, JSON-able."""
    return {
        "views": {key: [space.shading.type, space.shading.color_type] for key, _area, space in _view3d_spaces()},
        "meshes": {obj.data.name: obj.data.color_attributes.active_color_name or None for obj in _meshes(objects)},
    }


def restore_view(state: dict) -> int:
    """Put back the shading and active colour attributes recorded by view_state; views and meshes gone since, and
    colour attributes removed since, are skipped. Returns the number of views restored."""
    for name, active in state.get("meshes", {}).items():
        me = bpy.data.meshes.get(name)
        if me is None:
            continue
        colors = me.color_attributes
        if active is None:
            colors.active_color = None
        elif colors.get(active) is not None:
            colors.active_color = colors[active]
        me.update()
    views = state.get("views", {})
    count = 0
    for key, area, space in _view3d_spaces():
        if key in views:
            space.shading.type, space.shading.color_type = views[key]
            area.tag_redraw()
            count += 1
    return count


def showing(objects, attribute: str) -> bool:
    """Whether every 3D view shows the active colour attribute in Solid shading and `attribute` is the active one on
    each mesh of `objects` that has it (what show_colormap(objects, attribute) leaves)."""
    views = [space.shading for _key, _area, space in _view3d_spaces()]
    if not views or any((v.type, v.color_type) != ("SOLID", "VERTEX") for v in views):
        return False
    return all(
        obj.data.color_attributes.active_color_name == attribute
        for obj in _meshes(objects)
        if obj.data.color_attributes.get(attribute) is not None
    )


def _facing_camera(world: np.ndarray, obj, weight_name: str) -> np.ndarray:
    """(3, 3) rotation turning the ROI of `obj` (its vertices with `weight_name` >= 0.5; world (N, 3)) towards the
    contact sheet's camera (-Y); the identity when it has no such ROI."""
    from mathutils import Vector

    weight = mesh_io.read_point_attribute(obj, weight_name)
    if weight is None or weight[0] != "FLOAT" or not (weight[1][:, 0] >= 0.5).any():
        return np.eye(3)
    direction = world[weight[1][:, 0] >= 0.5].mean(axis=0) - world.mean(axis=0)
    if not np.linalg.norm(direction) > 0:
        return np.eye(3)
    return np.array(Vector(direction).rotation_difference(Vector((0.0, -1.0, 0.0))).to_matrix())


def contact_sheet(
    objects, path: str, *, attribute: str | None = None, cell: int = 320, columns: int | None = None
) -> str:
    """Render `objects` side by side with Workbench, coloured by colour attribute `attribute` (default: each
    object's recorded ROI colour output), and save the PNG at `path`. Returns the absolute path.

    Works headless on CPU. The objects are not changed: linked copies are laid out in a temporary scene (each
    scaled to one cell and turned so that its ROI (roi_weight output >= 0.5) faces the camera, name written under
    it) and removed afterwards; the meshes' active colour attributes are restored.
    """
    from mathutils import Matrix, Vector

    meshes = [o for o in objects if o is not None and o.type == "MESH"]
    if not meshes:
        raise RoifmapError("contact sheet: no mesh objects given")
    if path.startswith("//") and not bpy.data.filepath:
        raise RoifmapError(f"contact sheet: {path} is relative to the .blend file; save it first or pick a folder")
    path = os.path.abspath(bpy.path.abspath(path))
    if not path.lower().endswith(".png"):
        path += ".png"
    os.makedirs(os.path.dirname(path), exist_ok=True)
    columns = columns or int(np.ceil(np.sqrt(len(meshes))))
    rows = int(np.ceil(len(meshes) / columns))
    scene = bpy.data.scenes.new("roifmap_contact_sheet")
    world = bpy.data.worlds.new("roifmap_contact_sheet")
    world.color = (1.0, 1.0, 1.0)
    scene.world = world
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.display.shading.light = "STUDIO"
    scene.display.shading.color_type = "VERTEX"
    scene.view_settings.view_transform = "Standard"
    scene.render.resolution_x, scene.render.resolution_y = columns * cell, int(rows * cell * 1.15)
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.render.filepath = path
    created_objects, created_curves, restore = [], [], []
    try:
        for k, obj in enumerate(meshes):
            record = read_run_record(obj)
            name = attribute or (record["outputs"]["roi_color"] if record else OutputOptions.roi_color)
            colors = obj.data.color_attributes
            restore.append((obj.data, colors.active_color_name))
            mesh_io.set_active_color(obj, name)
            matrix = np.array(obj.matrix_world)
            points = mesh_io.local_vertices(obj) @ matrix[:3, :3].T + matrix[:3, 3]
            weight_name = record["outputs"]["roi_weight"] if record else OutputOptions.roi_weight
            turn = _facing_camera(points, obj, weight_name)
            turned = (points - points.mean(axis=0)) @ turn.T
            lo, hi = turned.min(axis=0), turned.max(axis=0)
            cx, cz = (k % columns) * 1.2, -(k // columns) * 1.2 * 1.15
            placement = (
                Matrix.Translation((cx, 0.0, cz))
                @ Matrix.Scale(1.0 / max(float((hi - lo).max()), 1e-12), 4)
                @ Matrix.Translation(Vector(-(lo + hi) / 2))
                @ Matrix(turn).to_4x4()
                @ Matrix.Translation(Vector(-points.mean(axis=0)))
                @ obj.matrix_world
            )
            copy = bpy.data.objects.new(f"roifmap_sheet_{obj.name}", obj.data)
            copy.matrix_world = placement
            scene.collection.objects.link(copy)
            created_objects.append(copy)
            curve = bpy.data.curves.new(f"roifmap_sheet_label_{k}", "FONT")
            curve.body, curve.align_x, curve.size = obj.name, "CENTER", 0.09
            label = bpy.data.objects.new(curve.name, curve)
            label.location = (cx, -0.6, cz - 0.62)
            label.rotation_euler = (np.pi / 2, 0.0, 0.0)
            scene.collection.objects.link(label)
            created_curves.append(curve)
            created_objects.append(label)
        camera_data = bpy.data.cameras.new("roifmap_sheet_camera")
        camera_data.type = "ORTHO"
        camera_data.ortho_scale = 1.2 * max(columns, rows * 1.15)
        camera = bpy.data.objects.new("roifmap_sheet_camera", camera_data)
        camera.location = ((columns - 1) * 0.6, -10.0, -(rows - 1) * 0.6 * 1.15 - 0.05)
        camera.rotation_euler = (np.pi / 2, 0.0, 0.0)
        scene.collection.objects.link(camera)
        scene.camera = camera
        created_objects.append(camera)
        bpy.ops.render.render(write_still=True, scene=scene.name)
    finally:
        for me, name in restore:
            if name and me.color_attributes.get(name) is not None:
                me.color_attributes.active_color = me.color_attributes[name]
        for obj in created_objects:
            data = obj.data
            bpy.data.objects.remove(obj)
            if isinstance(data, bpy.types.Camera):
                bpy.data.cameras.remove(data)
        for curve in created_curves:
            bpy.data.curves.remove(curve)
        bpy.data.scenes.remove(scene)
        bpy.data.worlds.remove(world)
    if not os.path.isfile(path):
        raise RoifmapError(f"contact sheet: the render did not write {path}")
    return path
