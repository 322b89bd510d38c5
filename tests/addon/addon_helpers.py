"""Helpers of the bpy-layer tests: building mesh objects and reading Blender data independently of the add-on."""

from __future__ import annotations

import numpy as np

# Small bases keep a run on three ~1000-vertex shapes at a few seconds; the chain is the same as with the
# paper's sizes.
SMALL = {"fit_k": 20, "zoomout_k_final": 30, "cclb_k": 20, "cclb_m": 10, "lmh_k": 10, "lmh_m": 5}


def add_mesh(bpy, name: str, vertices: np.ndarray, faces: np.ndarray):
    """A mesh object linked to the scene's collection."""
    me = bpy.data.meshes.new(name)
    me.from_pydata(vertices.tolist(), [], faces.tolist())
    me.update()
    obj = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def point_attribute(obj, name: str) -> np.ndarray:
    """(N,) or (N, width) values of a POINT attribute, read independently of the add-on's code."""
    attr = obj.data.attributes[name]
    width = {"FLOAT": 1, "INT": 1, "FLOAT_COLOR": 4, "FLOAT_VECTOR": 3}[attr.data_type]
    key = {"FLOAT_COLOR": "color", "FLOAT_VECTOR": "vector"}.get(attr.data_type, "value")
    values = np.zeros(width * len(obj.data.vertices), dtype=np.int32 if attr.data_type == "INT" else np.float32)
    attr.data.foreach_get(key, values)
    return values if width == 1 else values.reshape(-1, width)


def group_weights(obj, name: str) -> np.ndarray:
    """(N,) weights of a vertex group (0 outside), read through VertexGroup.weight."""
    group = obj.vertex_groups[name]
    out = np.zeros(len(obj.data.vertices))
    for v in obj.data.vertices:
        if any(g.group == group.index for g in v.groups):
            out[v.index] = group.weight(v.index)
    return out


def mesh_arrays(obj) -> tuple[np.ndarray, list[list[int]]]:
    """(vertices (N, 3) local, polygons as lists of vertex ids) of a mesh object, read with the data API."""
    me = obj.data
    vertices = np.zeros(3 * len(me.vertices))
    me.vertices.foreach_get("co", vertices)
    return vertices.reshape(-1, 3), [list(p.vertices) for p in me.polygons]


def part_of(vertices: np.ndarray, polygons, keep_vertex: np.ndarray):
    """The polygons all of whose vertices `keep_vertex` (N,) bool keeps, on their own vertices:
    (vertices, polygons, kept ids (M,) into the input's vertices)."""
    keep = [p for p in polygons if keep_vertex[p].all()]
    kept = np.unique(np.concatenate([np.asarray(p) for p in keep]))
    new = np.full(len(vertices), -1)
    new[kept] = np.arange(len(kept))
    return vertices[kept], [new[p].tolist() for p in keep], kept


def add_polygons(bpy, name: str, vertices, polygons):
    """A mesh object of any polygons, linked to the scene's collection."""
    me = bpy.data.meshes.new(name)
    me.from_pydata(np.asarray(vertices).tolist(), [], polygons)
    me.update()
    obj = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def suzanne_with_ear(bpy, ear_x: float = 0.95, levels: int = 1):
    """The reference of the Suzanne tests: Suzanne subdivided `levels` times, the faces whose centre lies beyond
    x = ear_x (its +x ear) stored as the ROI. Returns (object, vertices (N, 3), polygons, ROI vertices (N,) bool)."""
    bpy.ops.mesh.primitive_monkey_add()
    ref = bpy.context.active_object
    ref.name = "suzanne"
    if levels:
        modifier = ref.modifiers.new("subdivision", "SUBSURF")
        modifier.levels = levels
        bpy.ops.object.modifier_apply(modifier=modifier.name)
    vertices, polygons = mesh_arrays(ref)
    centres = np.array([vertices[p].mean(axis=0) for p in polygons])
    flags = (centres[:, 0] > ear_x).astype(np.int32)
    ref.data.attributes.new("roifmap_roi_faces", "INT", "FACE").data.foreach_set("value", flags)
    roi = np.zeros(len(vertices), dtype=bool)
    roi[np.concatenate([p for p, f in zip(polygons, flags, strict=True) if f])] = True
    return ref, vertices, polygons, roi
