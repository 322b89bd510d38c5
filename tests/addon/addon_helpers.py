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
