"""The ROI of the reference: stored from the selected faces or a vertex group, read, selected and removed. It lives
on the mesh (mesh_io.ROI_ATTRIBUTE), so it survives mode changes, undo and saving.
"""

from __future__ import annotations

import numpy as np

from . import mesh_io
from .report import RoifmapError, require_mesh


def set_roi_from_selection(obj) -> int:
    """Store the selected faces of mesh `obj` (Edit Mode: the live selection) as its ROI; returns their number.

    The ROI is an int face attribute (mesh_io.ROI_ATTRIBUTE), so it survives mode changes, undo and saving.
    Refused with RoifmapError, any ROI stored before being kept: nothing selected; in Object Mode, every face
    selected (what a new primitive or an imported mesh has: the selection was never made, so it is no ROI; in
    Edit Mode selecting everything is the user's choice and is stored).
    """
    require_mesh(obj, "reference")
    faces = mesh_io.selected_faces(obj)
    if not faces.any():
        raise RoifmapError(
            f"{obj.name}: no faces selected; select the ROI faces in Edit Mode (a face counts when all its "
            "vertices are selected; hidden faces never count)"
        )
    if obj.mode != "EDIT" and faces.all():
        raise RoifmapError(
            f"every face of {obj.name} is selected and it is not in Edit Mode (a new or imported mesh has every face "
            "selected): select the ROI faces in Edit Mode, then Set ROI from selected faces"
        )
    mesh_io.write_roi(obj, faces)
    return int(faces.sum())


def set_roi_from_vertex_group(obj, name: str, threshold: float = 0.5) -> int:
    """Store as ROI the faces of `obj` whose every vertex has weight >= `threshold` in vertex group `name`."""
    require_mesh(obj, "reference")
    weights = mesh_io.read_vertex_group(obj, name)
    if weights is None:
        raise RoifmapError(f"{obj.name} has no vertex group '{name}'")
    faces = mesh_io.faces_in_vertex_group(obj, weights, threshold)
    if not faces.any():
        raise RoifmapError(f"{obj.name}: no face has all its vertices in '{name}' with weight >= {threshold}")
    mesh_io.write_roi(obj, faces)
    return int(faces.sum())


def roi_faces(obj) -> np.ndarray:
    """(R,) int64 polygon ids of the stored ROI of `obj` (empty if none)."""
    require_mesh(obj, "reference")
    flags = mesh_io.read_roi(obj)
    return np.zeros(0, dtype=np.int64) if flags is None else np.flatnonzero(flags)


def select_roi(obj) -> int:
    """Select exactly the stored ROI faces of `obj` (in its current mode); returns their number."""
    require_mesh(obj, "reference")
    flags = mesh_io.read_roi(obj)
    if flags is None or not flags.any():
        raise RoifmapError(f"{obj.name} has no stored ROI; use Set ROI from selected faces first")
    mesh_io.select_faces(obj, flags)
    return int(flags.sum())


def clear_roi(obj) -> bool:
    """Remove the stored ROI of `obj`; True if it had one."""
    require_mesh(obj, "reference")
    return mesh_io.remove_roi(obj)
