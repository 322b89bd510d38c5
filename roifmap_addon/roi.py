"""The ROIs of the reference: named regions, each stored from the selected faces or a vertex group, read, selected,
renamed and removed. They live on the mesh, so they survive mode changes, undo and saving: the list of names in
``Mesh.roifmap_rois`` (props.py; the active one in ``Mesh.roifmap_rois_index``), the faces of the first ROI in
mesh_io.ROI_ATTRIBUTE (as files from before named ROIs have it: such a mesh has one ROI, named DEFAULT_ROI), those of
the others in ``<ROI_ATTRIBUTE>.<name>`` (mesh_io.roi_attribute).

Every function takes ``roi``: the ROI's name, or None for the first one (what a reference with a single ROI has).
A run transfers every ROI of the reference; the first writes the usual outputs, the others
``<output>.<name>`` (OutputOptions.roi_outputs), which is why a name is refused when such a name would pass
Blender's 63 bytes.
"""

from __future__ import annotations

import numpy as np

from . import mesh_io
from .options import MAX_NAME_BYTES, OutputOptions
from .report import RoifmapError, require_mesh

DEFAULT_ROI = "ROI"  # the name of the first ROI when none was given (and of a ROI stored before ROIs had names)


# ---------------------------------------------------------------------------------------------- the list


def roi_names(obj) -> list[str]:
    """The names of the ROIs of mesh `obj`, the first first (empty: none). A mesh whose ROI was stored before ROIs
    had names (ROI_ATTRIBUTE only) has one, DEFAULT_ROI."""
    require_mesh(obj, "reference")
    names = [item.name for item in obj.data.roifmap_rois]
    if not names and mesh_io.read_roi(obj) is not None:
        names = [DEFAULT_ROI]
    return names


def active_roi(obj) -> str | None:
    """The name of the ROI highlighted in the panel's list of `obj` (None: the list is empty or implicit, which
    means the first ROI)."""
    items = obj.data.roifmap_rois
    if not len(items):
        return None
    return items[max(0, min(obj.data.roifmap_rois_index, len(items) - 1))].name


def check_roi_name(name: str, outputs: OutputOptions | None = None, taken=()) -> None:
    """RoifmapError unless `name` can name a ROI: not empty, no leading or trailing spaces, not in `taken`, and
    every name made from it (its stored faces, and as a ROI after the first its outputs '<roi group>.<name>' and
    '<roi weight>.<name>' of `outputs`, the defaults if None) within Blender's 63 bytes."""
    outputs = outputs or OutputOptions()
    if not name.strip():
        raise RoifmapError("a ROI needs a name")
    if name != name.strip():
        raise RoifmapError(f"ROI name '{name}' starts or ends with a space")
    if name in taken:
        raise RoifmapError(f"there is a ROI named '{name}' already")
    derived = [mesh_io.roi_attribute(False, name), *outputs.roi_outputs(name)]
    longest = max(derived, key=lambda n: len(n.encode("utf-8")))
    size = len(longest.encode("utf-8"))
    if size > MAX_NAME_BYTES:
        room = MAX_NAME_BYTES - (size - len(name.encode("utf-8")))
        raise RoifmapError(
            f"ROI name '{name}' is too long: its output '{longest}' would take {size} bytes and Blender's names hold "
            f"at most {MAX_NAME_BYTES}; use at most {room} bytes (UTF-8) for the ROI's name"
        )


def _make_explicit(obj) -> None:
    """List a ROI stored before ROIs had names (ROI_ATTRIBUTE, an empty list) as DEFAULT_ROI, before the list
    changes."""
    items = obj.data.roifmap_rois
    if not len(items) and mesh_io.read_roi(obj) is not None:
        items.add().name = DEFAULT_ROI


def _attribute(obj, roi: str | None) -> str:
    """Where ROI `roi` (None: the first) of `obj` is stored; RoifmapError when it has no ROI of that name."""
    if roi is None:
        return mesh_io.ROI_ATTRIBUTE
    names = roi_names(obj)
    if roi not in names:
        listed = ", ".join(f"'{n}'" for n in names) or "none"
        raise RoifmapError(f"{obj.name} has no ROI named '{roi}' (its ROIs: {listed})")
    return mesh_io.roi_attribute(names.index(roi) == 0, roi)


def add_roi(obj, name: str | None = None, outputs: OutputOptions | None = None) -> str:
    """Add a ROI without faces to the list of `obj` and make it the active one; returns its name (default:
    DEFAULT_ROI for the first, else 'ROI_<k>'). RoifmapError for a name check_roi_name refuses."""
    require_mesh(obj, "reference")
    _make_explicit(obj)
    names = roi_names(obj)
    if name is None:
        name = DEFAULT_ROI if not names else next(f"ROI_{k}" for k in range(2, len(names) + 3)
                                                  if f"ROI_{k}" not in names)
    check_roi_name(name, outputs, names)
    items = obj.data.roifmap_rois
    items.add().name = name
    obj.data.roifmap_rois_index = len(items) - 1
    return name


def rename_roi(obj, roi: str, new: str, outputs: OutputOptions | None = None) -> None:
    """Rename ROI `roi` of `obj` to `new` (its stored faces move with it). Outputs an earlier run wrote under the old
    name stay on the targets until Clear results. RoifmapError for a name check_roi_name refuses."""
    require_mesh(obj, "reference")
    names = roi_names(obj)
    if roi not in names:
        _attribute(obj, roi)  # raises, naming the ROIs there are
    if new == roi:
        return
    check_roi_name(new, outputs, [n for n in names if n != roi])
    _make_explicit(obj)
    k = names.index(roi)
    if k > 0:
        _move_faces(obj, mesh_io.roi_attribute(False, roi), mesh_io.roi_attribute(False, new))
    obj.data.roifmap_rois[k].name = new


def remove_roi(obj, roi: str) -> None:
    """Remove ROI `roi` of `obj` from its list, with its stored faces; when it was the first, the next one becomes
    the first (its faces move to ROI_ATTRIBUTE, and the next run writes it under the usual output names)."""
    require_mesh(obj, "reference")
    attribute = _attribute(obj, roi)
    names = roi_names(obj)
    _make_explicit(obj)
    k = names.index(roi)
    mesh_io.remove_roi(obj, attribute)
    if k == 0 and len(names) > 1:
        _move_faces(obj, mesh_io.roi_attribute(False, names[1]), mesh_io.ROI_ATTRIBUTE)
    me = obj.data
    me.roifmap_rois.remove(k)
    me.roifmap_rois_index = max(0, min(me.roifmap_rois_index, len(me.roifmap_rois) - 1))


def _move_faces(obj, source: str, target: str) -> None:
    flags = mesh_io.read_roi(obj, source)
    if flags is not None:
        mesh_io.write_roi(obj, flags, target)
        mesh_io.remove_roi(obj, source)


def run_rois(obj) -> list[tuple[str, np.ndarray]]:
    """(name, (P,) bool face flags or None when it has no faces) of every ROI of `obj`, the first first."""
    names = roi_names(obj)
    return [(name, mesh_io.read_roi(obj, mesh_io.roi_attribute(k == 0, name))) for k, name in enumerate(names)]


# ---------------------------------------------------------------------------------------------- faces of one ROI


def _store(obj, faces: np.ndarray, roi: str | None) -> None:
    if roi is not None and roi not in roi_names(obj):
        add_roi(obj, roi)
    mesh_io.write_roi(obj, faces, _attribute(obj, roi))


def set_roi_from_selection(obj, roi: str | None = None) -> int:
    """Store the selected faces of mesh `obj` (Edit Mode: the live selection) as its ROI `roi` (None: the first;
    a new name adds a ROI); returns their number.

    The ROI is an int face attribute (mesh_io.roi_attribute), so it survives mode changes, undo and saving.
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
    _store(obj, faces, roi)
    return int(faces.sum())


def set_roi_from_vertex_group(obj, name: str, threshold: float = 0.5, roi: str | None = None) -> int:
    """Store as ROI `roi` (None: the first; a new name adds a ROI) the faces of `obj` whose every vertex has
    weight >= `threshold` in vertex group `name`."""
    require_mesh(obj, "reference")
    weights = mesh_io.read_vertex_group(obj, name)
    if weights is None:
        raise RoifmapError(f"{obj.name} has no vertex group '{name}'")
    faces = mesh_io.faces_in_vertex_group(obj, weights, threshold)
    if not faces.any():
        raise RoifmapError(f"{obj.name}: no face has all its vertices in '{name}' with weight >= {threshold}")
    _store(obj, faces, roi)
    return int(faces.sum())


def roi_faces(obj, roi: str | None = None) -> np.ndarray:
    """(R,) int64 polygon ids of the stored ROI `roi` (None: the first) of `obj` (empty if none)."""
    require_mesh(obj, "reference")
    flags = mesh_io.read_roi(obj, _attribute(obj, roi))
    return np.zeros(0, dtype=np.int64) if flags is None else np.flatnonzero(flags)


def select_roi(obj, roi: str | None = None) -> int:
    """Select exactly the stored faces of ROI `roi` (None: the first) of `obj` (in its current mode); returns
    their number."""
    require_mesh(obj, "reference")
    flags = mesh_io.read_roi(obj, _attribute(obj, roi))
    if flags is None or not flags.any():
        which = "" if roi is None else f" '{roi}'"
        raise RoifmapError(f"{obj.name} has no stored ROI{which}; use Set ROI from selected faces first")
    mesh_io.select_faces(obj, flags)
    return int(flags.sum())


def clear_roi(obj, roi: str | None = None) -> bool:
    """Remove the stored faces of ROI `roi` (None: the first) of `obj`, which stays in the list (remove_roi takes
    it out); True if it had faces."""
    require_mesh(obj, "reference")
    return mesh_io.remove_roi(obj, _attribute(obj, roi))
