"""Landmark pairs: a vertex of the reference and its partner on a target, picked by hand (both meshes in Edit Mode
together, one vertex selected on each), which steer that target's match and keep their partners at every stage
(core.refine_collection's ``landmarks``: the fit of a full shape, the orientation and RANSAC of a partial scan). A
mirrored target, which the automatic match confuses with its mirror image, is matched with two or three.

The pairs of a target live on its mesh: the INT point attribute LANDMARKS_ATTRIBUTE holds, on each of its landmark
vertices, the partner's reference vertex id + 1 (0 elsewhere), and the ID property REFERENCE_KEY the name of the
reference mesh they were picked on. An attribute, not an ID property, because Edit Mode's undo restores the mesh's
attributes but not its ID properties (checked on bpy 5.0.1); saving keeps both, a target vertex keeps its pair
through edits of the mesh, and Clear results leaves them. Pairs are listed by target vertex id. A run reads them
(run_landmarks); a pair whose reference vertex no longer exists (that mesh was edited since) is skipped and
reported with the object's name.
"""

from __future__ import annotations

import bmesh
import numpy as np

from . import mesh_io
from .report import RoifmapError, require_mesh

LANDMARKS_ATTRIBUTE = "roifmap_landmarks"
REFERENCE_KEY = "roifmap_landmarks_reference"


def _partners(obj) -> np.ndarray | None:
    """(N,) int64: per vertex of `obj`, its partner's reference vertex id + 1 (0: none), or None without pairs
    (Edit Mode: the live edit mesh)."""
    return mesh_io.read_int_attribute(obj, LANDMARKS_ATTRIBUTE, "POINT")


def _write_partners(obj, values: np.ndarray) -> None:
    """Store (N,) partner ids + 1 on `obj` (in its current mode); none left removes the attribute and the name."""
    me = obj.data
    if not values.any():
        if REFERENCE_KEY in me:
            del me[REFERENCE_KEY]
    if obj.mode == "EDIT":
        bm = bmesh.from_edit_mesh(me)
        layers = bm.verts.layers.int
        layer = layers.get(LANDMARKS_ATTRIBUTE)
        if not values.any():
            if layer is not None:
                layers.remove(layer)
        else:
            layer = layers.new(LANDMARKS_ATTRIBUTE) if layer is None else layer
            for vertex, value in zip(bm.verts, values.tolist(), strict=True):
                vertex[layer] = value
        bmesh.update_edit_mesh(me, loop_triangles=False, destructive=False)
        return
    attr = me.attributes.get(LANDMARKS_ATTRIBUTE)
    if not values.any():
        if attr is not None:
            me.attributes.remove(attr)
        return
    if attr is None:
        attr = me.attributes.new(LANDMARKS_ATTRIBUTE, "INT", "POINT")
    attr.data.foreach_set("value", values.astype(np.int32))
    me.update()


def landmark_pairs(target) -> list[tuple[int, int]]:
    """The landmark pairs stored on mesh object `target`: (reference vertex, target vertex) each, by target vertex
    id (empty: none)."""
    require_mesh(target, "target")
    values = _partners(target)
    if values is None:
        return []
    return [(int(values[t]) - 1, int(t)) for t in np.flatnonzero(values > 0)]


def landmark_reference(target) -> str | None:
    """The name of the reference mesh the pairs of `target` were picked on (None: it has none)."""
    require_mesh(target, "target")
    name = target.data.get(REFERENCE_KEY)
    return None if name is None or not landmark_pairs(target) else str(name)


def add_landmark_pair(reference, target, reference_vertex: int, target_vertex: int) -> int:
    """Store on `target` the pair (vertex `reference_vertex` of `reference`, vertex `target_vertex` of `target`);
    returns its index in landmark_pairs(target). RoifmapError, naming the object: a vertex id outside its mesh, a
    vertex already in a pair of `target`, `target` holding pairs picked on another reference mesh, or an attribute
    of the user's named LANDMARKS_ATTRIBUTE on it."""
    require_mesh(reference, "reference")
    require_mesh(target, "target")
    if target.data == reference.data:
        raise RoifmapError(f"{target.name} uses the reference's mesh '{reference.data.name}': a landmark pair needs "
                           "two meshes")
    for obj, vertex in ((reference, reference_vertex), (target, target_vertex)):
        count = _vertex_count(obj)
        if not isinstance(vertex, (int, np.integer)) or not 0 <= vertex < count:
            raise RoifmapError(f"{obj.name} has no vertex {vertex!r} (its vertices are 0 to {count - 1})")
    attr = target.data.attributes.get(LANDMARKS_ATTRIBUTE)
    if attr is not None and (attr.domain, attr.data_type) != ("POINT", "INT"):
        raise RoifmapError(f"{target.name} has an attribute '{LANDMARKS_ATTRIBUTE}' of its own ({attr.domain} "
                           f"{attr.data_type}): rename it to store landmark pairs")
    picked_on = landmark_reference(target)
    if picked_on is not None and picked_on != reference.data.name:
        raise RoifmapError(f"{target.name} holds landmark pairs picked on the mesh '{picked_on}', not on the "
                           f"reference's mesh '{reference.data.name}': clear its landmarks first")
    for k, (r, t) in enumerate(landmark_pairs(target)):
        if r == reference_vertex or t == target_vertex:
            which = f"vertex {r} of {reference.name}" if r == reference_vertex else f"vertex {t} of {target.name}"
            raise RoifmapError(f"{target.name}: landmark pair {k + 1} already holds {which}; remove it first")
    values = _partners(target)
    values = np.zeros(_vertex_count(target), dtype=np.int64) if values is None else values
    values[target_vertex] = reference_vertex + 1
    _write_partners(target, values)
    target.data[REFERENCE_KEY] = reference.data.name
    return int((values[:target_vertex] > 0).sum())


def remove_landmark_pair(target, index: int) -> None:
    """Remove pair `index` (0-based, as in landmark_pairs) of `target`."""
    pairs = landmark_pairs(target)
    if not 0 <= index < len(pairs):
        raise RoifmapError(f"{target.name} has no landmark pair {index + 1} (it has {len(pairs)})")
    values = _partners(target)
    values[pairs[index][1]] = 0
    _write_partners(target, values)


def clear_landmarks(target) -> int:
    """Remove every landmark pair of `target`; returns how many it had."""
    count = len(landmark_pairs(target))
    if count:
        _write_partners(target, np.zeros(_vertex_count(target), dtype=np.int64))
    return count


# ---------------------------------------------------------------------------------------------- Edit Mode selection


def _vertex_count(obj) -> int:
    """The number of vertices of `obj` (Edit Mode: the live edit mesh's)."""
    return len(bmesh.from_edit_mesh(obj.data).verts) if obj.mode == "EDIT" else len(obj.data.vertices)


def selected_vertices(obj) -> np.ndarray:
    """(s,) int64 ids of the selected vertices of `obj` (Edit Mode: the live selection, ids as the mesh will have
    them once it leaves Edit Mode)."""
    if obj.mode == "EDIT":
        bm = bmesh.from_edit_mesh(obj.data)
        return np.fromiter((k for k, v in enumerate(bm.verts) if v.select), dtype=np.int64)
    flags = np.empty(len(obj.data.vertices), dtype=bool)
    obj.data.vertices.foreach_get("select", flags)
    return np.flatnonzero(flags)


def add_landmark_pair_from_selection(reference, targets, objects) -> tuple[object, int]:
    """Add the pair of the one vertex selected on `reference` and the one selected on a target, both in Edit Mode
    together (multi-object editing); returns (that target, the pair's index).

    objects: the objects in Edit Mode (the operator passes context.objects_in_mode). Refused with RoifmapError
    naming the object: the reference not among them or without exactly one selected vertex; an object with selected
    vertices that is neither the reference nor in `targets`; no target, or more than one, with selected vertices;
    that target without exactly one.
    """
    require_mesh(reference, "reference")
    objects = [obj for obj in objects if obj.type == "MESH"]
    if reference not in objects:
        raise RoifmapError(f"the Reference {reference.name} is not in Edit Mode: select it and one target, press Tab, "
                           "and select one vertex on each")
    picked = _one_vertex(reference, "the Reference")
    chosen = []
    for obj in objects:
        if obj == reference or not len(selected_vertices(obj)):
            continue
        if obj not in targets:
            raise RoifmapError(f"{obj.name} has selected vertices but is neither the Reference nor in the target "
                               "list: add it to the targets, or deselect its vertices")
        chosen.append(obj)
    if not chosen:
        raise RoifmapError("no vertex is selected on a target: put the Reference and one target in Edit Mode "
                           "together and select one vertex on each")
    if len(chosen) > 1:
        names = ", ".join(sorted(obj.name for obj in chosen))
        raise RoifmapError(f"vertices are selected on several targets ({names}): select one vertex on one target")
    target = chosen[0]
    return target, add_landmark_pair(reference, target, picked, _one_vertex(target, "the target"))


def _one_vertex(obj, role: str) -> int:
    ids = selected_vertices(obj)
    if len(ids) != 1:
        raise RoifmapError(f"{obj.name} ({role}) has {len(ids)} vertices selected: select exactly one")
    return int(ids[0])


def select_landmark(reference, target, index: int) -> None:
    """Select exactly the two vertices of pair `index` of `target`: its vertex on `reference` and on `target`
    (each in its current mode; in Edit Mode the live selection)."""
    pairs = landmark_pairs(target)
    if not 0 <= index < len(pairs):
        raise RoifmapError(f"{target.name} has no landmark pair {index + 1} (it has {len(pairs)})")
    for obj, vertex in zip((reference, target), pairs[index], strict=True):
        if vertex >= _vertex_count(obj):
            raise RoifmapError(f"{target.name}: landmark pair {index + 1} names vertex {vertex} of {obj.name}, which "
                               "no longer exists (the mesh was edited): remove the pair")
    for obj, vertex in zip((reference, target), pairs[index], strict=True):
        _select_only(obj, vertex)


def _select_only(obj, vertex: int) -> None:
    me = obj.data
    if obj.mode == "EDIT":
        bm = bmesh.from_edit_mesh(me)
        mesh_io.deselect_all(bm)
        bm.verts.ensure_lookup_table()
        bm.verts[vertex].select = True
        bm.select_flush_mode()
        bmesh.update_edit_mesh(me, loop_triangles=False, destructive=False)
        return
    for elements in (me.vertices, me.edges, me.polygons):
        elements.foreach_set("select", np.zeros(len(elements), dtype=bool))
    me.vertices[vertex].select = True
    me.update()


# ---------------------------------------------------------------------------------------------- a run's landmarks


def run_landmarks(reference, targets) -> tuple[dict[str, list[tuple[int, int]]], list[str]]:
    """({target name: its usable pairs (reference vertex, target vertex)}, warnings) for a run of `targets` against
    `reference` (base meshes, as the run reads them: prepare flushes Edit Mode first). Skipped, with a warning naming
    the object: every pair of a target whose pairs were picked on another reference mesh, and a pair whose vertex no
    longer exists."""
    out, warnings = {}, []
    n_reference = len(reference.data.vertices)
    for target in targets:
        pairs = landmark_pairs(target)
        if not pairs:
            continue
        picked_on = landmark_reference(target)
        if picked_on is not None and picked_on != reference.data.name:
            warnings.append(f"{target.name}: its {len(pairs)} landmark pairs were picked on the mesh '{picked_on}', "
                            f"not on the reference's mesh '{reference.data.name}'; not used")
            continue
        usable = []
        for k, (r, t) in enumerate(pairs):
            if r < n_reference:
                usable.append((r, t))
                continue
            warnings.append(f"{target.name}: landmark pair {k + 1} is skipped: vertex {r} of {reference.name} no "
                            "longer exists (the mesh was edited since the pair was picked)")
        if usable:
            out[target.name] = usable
    return out, warnings
