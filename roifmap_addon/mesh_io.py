"""bpy reading and writing for roifmap: mesh arrays for the core, the stored ROI, and the outputs roifmap owns.

Everything works on explicit objects. Reads work in Object and Edit Mode (Edit Mode data comes from bmesh or
``update_from_editmode``, notes §8.1); writes of vertex groups and attributes need Object Mode (callers wrap
them in :func:`object_mode`). Vertex-group names and attributes live on the mesh, so ownership (what roifmap
created and may replace or remove) is recorded on the mesh too, as a JSON list in ``mesh["roifmap_owned"]``.
When roifmap is allowed to overwrite the user's own same-named data, it first puts the original aside in a hidden
attribute (``.roifmap_kept_<k>``, listed in ``mesh["roifmap_kept"]``): the user's attribute itself, renamed, or a
copy of the user's vertex group weights; :func:`remove_owned` puts it back.

Geometry is always the base mesh (``obj.data``), never the evaluated one: vertex groups and attributes are
indexed on the base mesh's vertices, and modifiers such as Subdivision change their number.
:func:`modifier_effect` tells what the modifiers would have changed, so the run can say so.
"""

from __future__ import annotations

import json
import zlib
from contextlib import contextmanager

import bmesh
import bpy
import numpy as np

ROI_ATTRIBUTE = "roifmap_roi_faces"  # int FACE attribute on the reference: 1 inside the (first) ROI


def roi_attribute(first: bool, name: str) -> str:
    """Where a named ROI of the reference is stored: the first ROI in ROI_ATTRIBUTE (as files from before named
    ROIs have it), the others in '<ROI_ATTRIBUTE>.<name>'."""
    return ROI_ATTRIBUTE if first else f"{ROI_ATTRIBUTE}.{name}"


def is_roi_attribute(name: str) -> bool:
    """Whether `name` is where roifmap stores a ROI (an input: never written or removed as an output)."""
    return name == ROI_ATTRIBUTE or name.startswith(ROI_ATTRIBUTE + ".")
OWNED_KEY = "roifmap_owned"
KEPT_KEY = "roifmap_kept"  # JSON {"vgroup:<name>" | "attr:<name>": hidden attribute holding the user's original}
KEPT_PREFIX = ".roifmap_kept_"  # a leading dot hides an attribute from Blender's lists
RUN_KEY = "roifmap_run"

# Point attribute types a transfer can carry: foreach key and values per vertex.
ATTRIBUTE_LAYOUT = {
    "FLOAT": ("value", 1, np.float32),
    "INT": ("value", 1, np.int32),
    "INT8": ("value", 1, np.int32),
    "BOOLEAN": ("value", 1, bool),
    "FLOAT2": ("vector", 2, np.float32),
    "FLOAT_VECTOR": ("vector", 3, np.float32),
    "FLOAT_COLOR": ("color", 4, np.float32),
    "BYTE_COLOR": ("color", 4, np.float32),
}


# ---------------------------------------------------------------------------------------------- geometry


def mesh_arrays(obj) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World-space geometry of `obj`'s base mesh, triangulated for the core.

    Returns vertices (N, 3) float64 (world space: partial matching compares sizes, so object scale counts),
    triangles (T, 3) int64 indexing them, and triangle_polygon (T,) int64, the polygon each triangle came from.
    """
    if obj.mode == "EDIT":
        obj.update_from_editmode()
    me = obj.data
    co = np.empty(3 * len(me.vertices), dtype=np.float32)
    me.vertices.foreach_get("co", co)
    matrix = np.array(obj.matrix_world, dtype=np.float64)
    vertices = co.reshape(-1, 3).astype(np.float64) @ matrix[:3, :3].T + matrix[:3, 3]
    me.calc_loop_triangles()
    tris = np.empty(3 * len(me.loop_triangles), dtype=np.int32)
    me.loop_triangles.foreach_get("vertices", tris)
    tri_poly = np.empty(len(me.loop_triangles), dtype=np.int32)
    me.loop_triangles.foreach_get("polygon_index", tri_poly)
    return vertices, tris.reshape(-1, 3).astype(np.int64), tri_poly.astype(np.int64)


def local_vertices(obj) -> np.ndarray:
    """(N, 3) float64 object-space vertex positions."""
    if obj.mode == "EDIT":
        obj.update_from_editmode()
    co = np.empty(3 * len(obj.data.vertices), dtype=np.float32)
    obj.data.vertices.foreach_get("co", co)
    return co.reshape(-1, 3).astype(np.float64)


def mesh_fingerprint(obj) -> dict:
    """What identifies the geometry of `obj`'s base mesh as last flushed (Edit Mode changes count once they reach
    the mesh): the vertex and polygon counts and a checksum of the local coordinates and the polygons' vertex ids.
    Object space, so moving the object changes nothing; cheap enough for the panel to compare at every redraw."""
    me = obj.data
    co = np.empty(3 * len(me.vertices), dtype=np.float32)
    me.vertices.foreach_get("co", co)
    loops = np.empty(len(me.loops), dtype=np.int32)
    me.loops.foreach_get("vertex_index", loops)
    checksum = zlib.crc32(loops.tobytes(), zlib.crc32(co.tobytes()))
    return {"vertices": len(me.vertices), "polygons": len(me.polygons), "crc32": int(checksum)}


def modifier_effect(obj) -> tuple[list[str], int, bool]:
    """What the viewport modifiers of `obj` make of its base mesh: (names of the modifiers shown in the viewport,
    vertex count of the evaluated mesh, whether the evaluated vertices lie elsewhere than the base mesh's (only
    checked when the counts agree)). ([], N, False) when no modifier is shown."""
    names = [m.name for m in obj.modifiers if m.show_viewport]
    base = local_vertices(obj)
    if not names:
        return [], len(base), False
    evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get()).data
    if len(evaluated.vertices) != len(base):
        return names, len(evaluated.vertices), False
    co = np.empty(3 * len(base), dtype=np.float32)
    evaluated.vertices.foreach_get("co", co)
    size = float(np.ptp(base, axis=0).max()) if len(base) else 0.0
    moved = bool(np.abs(co.reshape(-1, 3) - base).max(initial=0.0) > 1e-5 * max(size, 1e-12))
    return names, len(base), moved


def polygon_vertex_ids(me) -> tuple[np.ndarray, np.ndarray]:
    """(L,) vertex id of every loop and (L,) polygon id of every loop of mesh `me` (Object Mode data)."""
    loop_vertex = np.empty(len(me.loops), dtype=np.int32)
    me.loops.foreach_get("vertex_index", loop_vertex)
    totals = np.empty(len(me.polygons), dtype=np.int32)
    me.polygons.foreach_get("loop_total", totals)
    return loop_vertex.astype(np.int64), np.repeat(np.arange(len(me.polygons)), totals)


# ---------------------------------------------------------------------------------------------- ROI faces


def selected_faces(obj) -> np.ndarray:
    """(P,) bool: which polygons are selected (Edit Mode: the live bmesh selection)."""
    me = obj.data
    if obj.mode == "EDIT":
        bm = bmesh.from_edit_mesh(me)
        return np.fromiter((f.select for f in bm.faces), dtype=bool, count=len(bm.faces))
    sel = np.empty(len(me.polygons), dtype=bool)
    me.polygons.foreach_get("select", sel)
    return sel


def read_int_attribute(obj, name: str, domain: str) -> np.ndarray | None:
    """(N,) int64: the INT attribute `name` of `obj` on `domain` ("POINT" or "FACE"), read from the live edit mesh
    in Edit Mode, or None if it has none."""
    me = obj.data
    if obj.mode == "EDIT":
        bm = bmesh.from_edit_mesh(me)
        elements = bm.verts if domain == "POINT" else bm.faces
        layer = elements.layers.int.get(name)
        if layer is None:
            return None
        return np.fromiter((e[layer] for e in elements), dtype=np.int64, count=len(elements))
    attr = me.attributes.get(name)
    if attr is None or attr.domain != domain or attr.data_type != "INT":
        return None
    values = np.empty(len(me.vertices) if domain == "POINT" else len(me.polygons), dtype=np.int32)
    attr.data.foreach_get("value", values)
    return values.astype(np.int64)


def read_roi(obj, attribute: str = ROI_ATTRIBUTE) -> np.ndarray | None:
    """(P,) bool: the stored ROI face flags of `obj` (in `attribute`: see roi_attribute), or None if it has none."""
    flags = read_int_attribute(obj, attribute, "FACE")
    return None if flags is None else flags > 0


def write_roi(obj, faces: np.ndarray, attribute: str = ROI_ATTRIBUTE) -> None:
    """Store the (P,) bool face flags `faces` as the ROI of `obj` (an int FACE attribute, `attribute`, kept by
    edits, undo and saving)."""
    me = obj.data
    if obj.mode == "EDIT":
        bm = bmesh.from_edit_mesh(me)
        layer = bm.faces.layers.int.get(attribute) or bm.faces.layers.int.new(attribute)
        for face, inside in zip(bm.faces, faces.tolist(), strict=True):
            face[layer] = int(inside)
        bmesh.update_edit_mesh(me, loop_triangles=False, destructive=False)
        return
    attr = me.attributes.get(attribute)
    if attr is not None and (attr.domain != "FACE" or attr.data_type != "INT"):
        me.attributes.remove(attr)
        attr = None
    if attr is None:
        attr = me.attributes.new(attribute, "INT", "FACE")
    attr.data.foreach_set("value", faces.astype(np.int32))
    me.update()


def remove_roi(obj, attribute: str = ROI_ATTRIBUTE) -> bool:
    """Remove the stored ROI of `obj` (in `attribute`); True if there was one."""
    me = obj.data
    if obj.mode == "EDIT":
        bm = bmesh.from_edit_mesh(me)
        layer = bm.faces.layers.int.get(attribute)
        if layer is None:
            return False
        bm.faces.layers.int.remove(layer)
        bmesh.update_edit_mesh(me, loop_triangles=False, destructive=False)
        return True
    attr = me.attributes.get(attribute)
    if attr is None:
        return False
    me.attributes.remove(attr)
    return True


def deselect_all(bm) -> None:
    """Clear the selection of every vertex, edge and face of an Edit Mode BMesh."""
    for elements in (bm.verts, bm.edges, bm.faces):
        for element in elements:
            element.select = False


def select_faces(obj, faces: np.ndarray) -> None:
    """Make exactly the (P,) bool `faces` selected (with their edges and vertices), in either mode."""
    me = obj.data
    if obj.mode == "EDIT":
        bm = bmesh.from_edit_mesh(me)
        deselect_all(bm)
        for face, inside in zip(bm.faces, faces.tolist(), strict=True):
            if inside:
                face.select_set(True)
        bm.select_flush_mode()
        bmesh.update_edit_mesh(me, loop_triangles=False, destructive=False)
        return
    _drop_broken_edge_selection(me)
    loop_vertex, loop_poly = polygon_vertex_ids(me)
    loop_edge = np.empty(len(me.loops), dtype=np.int32)
    me.loops.foreach_get("edge_index", loop_edge)
    in_roi = faces[loop_poly]
    verts = np.zeros(len(me.vertices), dtype=bool)
    verts[loop_vertex[in_roi]] = True
    edges = np.zeros(len(me.edges), dtype=bool)
    edges[loop_edge[in_roi]] = True
    me.vertices.foreach_set("select", verts)
    me.edges.foreach_set("select", edges)
    me.polygons.foreach_set("select", faces.astype(bool))
    me.update()


def _drop_broken_edge_selection(me) -> None:
    """Remove the edge selection layer when it has the wrong type, which Blender recreates on the next write.

    In bpy 5.0.1, Mesh.update(calc_edges=True) (so every mesh from Mesh.from_pydata) leaves '.select_edge' as an
    INT32_2D layer, and writing edge selection through it crashes Blender (its selection is garbage anyway).
    """
    layer = me.attributes.get(".select_edge")
    if layer is not None and layer.data_type != "BOOLEAN":
        me.attributes.remove(layer)


def faces_in_vertex_group(obj, weights: np.ndarray, threshold: float) -> np.ndarray:
    """(P,) bool: polygons whose every vertex has (N,) `weights` >= threshold."""
    if obj.mode == "EDIT":
        obj.update_from_editmode()
    loop_vertex, loop_poly = polygon_vertex_ids(obj.data)
    outside = np.zeros(len(obj.data.polygons), dtype=bool)
    np.logical_or.at(outside, loop_poly, weights[loop_vertex] < threshold)
    return ~outside


# ---------------------------------------------------------------------------------------------- ownership


def owned(me) -> set[str]:
    """What roifmap created on mesh `me`: entries 'vgroup:<name>' and 'attr:<name>'."""
    raw = me.get(OWNED_KEY)
    return set(json.loads(raw)) if isinstance(raw, str) else set()


def set_owned(me, entries: set[str]) -> None:
    if entries:
        me[OWNED_KEY] = json.dumps(sorted(entries))
    elif OWNED_KEY in me:
        del me[OWNED_KEY]


def clash(obj, kind: str, name: str, *, overwrite: bool) -> str | None:
    """Why roifmap may not write a `kind` ('vgroup' or 'attr') called `name` on `obj`, or None if it may.

    Data roifmap did not create is refused unless `overwrite`; a vertex group and an attribute can never share
    a name (Blender refuses the attribute), and Blender's own attributes are never touched.
    """
    me = obj.data
    mine = owned(me)
    attr = me.attributes.get(name)
    group = obj.vertex_groups.get(name)
    if name.startswith(".") or (attr is not None and (attr.is_required or attr.is_internal)):
        return f"'{name}' is one of Blender's own attribute names"
    if is_roi_attribute(name):
        return f"'{name}' is where roifmap stores a ROI"
    if kind == "vgroup":
        if attr is not None:
            return f"an attribute named '{name}' exists (a vertex group cannot share its name)"
        if group is not None and f"vgroup:{name}" not in mine and not overwrite:
            return f"vertex group '{name}' exists and was not written by roifmap"
    else:
        if group is not None:
            return f"a vertex group named '{name}' exists (an attribute cannot share its name)"
        if attr is not None and f"attr:{name}" not in mine and not overwrite:
            return f"attribute '{name}' exists and was not written by roifmap"
    return None


def _claim(me, kind: str, name: str) -> None:
    set_owned(me, owned(me) | {f"{kind}:{name}"})


def kept(me) -> dict[str, str]:
    """The user's data roifmap overwrote on mesh `me`: entry ('vgroup:<name>', 'attr:<name>') -> hidden attribute."""
    raw = me.get(KEPT_KEY)
    return dict(json.loads(raw)) if isinstance(raw, str) else {}


def _set_kept(me, entries: dict[str, str]) -> None:
    if entries:
        me[KEPT_KEY] = json.dumps(entries, sort_keys=True)
    elif KEPT_KEY in me:
        del me[KEPT_KEY]


def _kept_name(me) -> str:
    taken = set(kept(me).values())
    k = 0
    while f"{KEPT_PREFIX}{k}" in taken or me.attributes.get(f"{KEPT_PREFIX}{k}") is not None:
        k += 1
    return f"{KEPT_PREFIX}{k}"


def _keep_vertex_group(obj, group) -> None:
    """Copy the weights of the user's vertex group `group` to a hidden FLOAT point attribute (-1: not a member)."""
    me = obj.data
    weights = np.full(len(me.vertices), -1.0, dtype=np.float32)
    index = group.index
    for vertex in me.vertices:
        for element in vertex.groups:
            if element.group == index:
                weights[vertex.index] = element.weight
    hidden = _kept_name(me)
    me.attributes.new(hidden, "FLOAT", "POINT").data.foreach_set("value", weights)
    _set_kept(me, kept(me) | {f"vgroup:{group.name}": hidden})


def _keep_attribute(me, attr) -> None:
    """Put the user's attribute `attr` aside, unchanged (type, domain, values), under a hidden name."""
    name, hidden = attr.name, _kept_name(me)
    attr.name = hidden
    _set_kept(me, kept(me) | {f"attr:{name}": hidden})


# ---------------------------------------------------------------------------------------------- writing


def read_vertex_group(obj, name: str) -> np.ndarray | None:
    """(N,) float64 weights of vertex group `name` (0 for vertices not in it), or None if there is none."""
    group = obj.vertex_groups.get(name)
    if group is None:
        return None
    if obj.mode == "EDIT":
        obj.update_from_editmode()
    index = group.index
    weights = np.zeros(len(obj.data.vertices))
    for vertex in obj.data.vertices:
        for element in vertex.groups:
            if element.group == index:
                weights[vertex.index] = element.weight
    return weights


def write_vertex_group(obj, name: str, weights: np.ndarray, mode: str = "REPLACE") -> None:
    """Write (N,) weights in [0, 1] to vertex group `name` (created if absent), combined with its current
    weights by `mode` (results.combine); vertices with weight 0 leave the group. Object Mode only."""
    from .results import combine

    group = obj.vertex_groups.get(name)
    old = read_vertex_group(obj, name) if group is not None and mode != "REPLACE" else None
    if group is not None and f"vgroup:{name}" not in owned(obj.data):  # the user's: keep a copy to restore
        _keep_vertex_group(obj, group)
    if group is None:
        active = obj.vertex_groups.active_index
        group = obj.vertex_groups.new(name=name)
        if active >= 0:  # new() makes the group active; the user's active group (weight paint target) stays
            obj.vertex_groups.active_index = active
    new = combine(old, np.asarray(weights, dtype=np.float64), mode).astype(np.float32)
    group.remove(range(len(new)))
    # one add() call per distinct weight: a binary ROI is a single call
    levels, inverse = np.unique(new, return_inverse=True)
    for level_id, level in enumerate(levels):
        if level > 0:
            group.add(np.flatnonzero(inverse == level_id).tolist(), float(level), "REPLACE")
    _claim(obj.data, "vgroup", name)


def read_point_attribute(obj, name: str) -> tuple[str, np.ndarray] | None:
    """(data_type, (N, width) values) of POINT attribute `name`, or None if absent; ValueError for other domains
    or types a transfer cannot carry."""
    me = obj.data
    attr = me.attributes.get(name)
    if attr is None:
        return None
    if attr.domain != "POINT":
        raise ValueError(f"{obj.name}: attribute '{name}' is on the {attr.domain} domain; only POINT ones transfer")
    if attr.data_type not in ATTRIBUTE_LAYOUT:
        raise ValueError(f"{obj.name}: attribute '{name}' has type {attr.data_type}, which cannot be transferred")
    key, width, dtype = ATTRIBUTE_LAYOUT[attr.data_type]
    values = np.empty(width * len(me.vertices), dtype=dtype)
    attr.data.foreach_get(key, values)
    return attr.data_type, values.reshape(len(me.vertices), width)


def write_point_attribute(obj, name: str, data_type: str, values: np.ndarray) -> None:
    """Write (N,) or (N, width) `values` to POINT attribute `name` of type `data_type` (recreated when its type or
    domain differ). Object Mode only."""
    write_attribute(obj, name, data_type, values, "POINT")


def write_attribute(obj, name: str, data_type: str, values: np.ndarray, domain: str) -> None:
    """Write `values` (one row per element of `domain`, POINT or FACE) to attribute `name` of type `data_type`
    (recreated when its type or domain differ). The user's same-named attribute is put aside first, to restore
    (callers check mesh_io.clash before). Object Mode only."""
    me = obj.data
    attr = me.attributes.get(name)
    if attr is not None and f"attr:{name}" not in owned(me):  # the user's: put it aside, to restore
        _keep_attribute(me, attr)
        attr = None
    if attr is not None and (attr.data_type != data_type or attr.domain != domain):
        me.attributes.remove(attr)
        attr = None
    if attr is None:
        attr = me.attributes.new(name, data_type, domain)
        if attr is None:  # Blender returns None when a vertex group has the name (clash() rules this out)
            raise ValueError(f"{obj.name}: Blender refused to create attribute '{name}'")
    key, _, dtype = ATTRIBUTE_LAYOUT[data_type]
    attr.data.foreach_set(key, np.ascontiguousarray(values, dtype=dtype).ravel())
    _claim(me, "attr", name)


FACE_SETS = ".sculpt_face_set"  # where Blender keeps sculpt face sets (an INT FACE attribute)
FACE_TYPES = ("INT", "INT8", "BOOLEAN")  # face data a transfer carries (by majority of the matched faces)


def face_source_name(name: str) -> str:
    """The attribute behind a face-data name: 'face_sets' (or 'Face Sets') means Blender's face sets."""
    return FACE_SETS if name.lower().replace(" ", "_") in ("face_sets", "face_set") else name


def read_face_attribute(obj, name: str) -> tuple[str, np.ndarray] | None:
    """(data_type, (P,) values) of FACE attribute `name` ('material_index' gives all 0 when the mesh has none:
    every face uses the first material), or None if absent; ValueError for a FACE attribute of another type."""
    me = obj.data
    if obj.mode == "EDIT":
        obj.update_from_editmode()
    attr = me.attributes.get(name)
    if attr is None or attr.domain != "FACE":
        if name == "material_index" and attr is None:
            return "INT", np.zeros(len(me.polygons), dtype=np.int32)
        return None
    if attr.data_type not in FACE_TYPES:
        raise ValueError(
            f"{obj.name}: face attribute '{name}' has type {attr.data_type}; face data transfer as integers or "
            "booleans (the value of most matched faces)"
        )
    _, _, dtype = ATTRIBUTE_LAYOUT[attr.data_type]
    values = np.empty(len(me.polygons), dtype=dtype)
    attr.data.foreach_get("value", values)
    return attr.data_type, values


def set_active_color(obj, name: str) -> bool:
    """Make colour attribute `name` the active one (what Solid/Attribute shading and Workbench show)."""
    colors = obj.data.color_attributes
    attr = colors.get(name)
    if attr is None:
        return False
    colors.active_color = attr
    return True


def remove_owned(obj) -> tuple[list[str], list[str]]:
    """Remove every vertex group and attribute roifmap created on `obj`, and the run record; put back the user's
    own data that an overwriting run replaced (the vertex group keeps its place and gets its weights back; the
    attribute is the user's own, renamed back). Nothing else is touched. Returns (names removed, names restored).
    Object Mode only."""
    me = obj.data
    removed, restored = [], []
    originals = kept(me)
    for entry in sorted(owned(me) | set(originals)):
        kind, name = entry.split(":", 1)
        hidden = originals.get(entry)
        backup = me.attributes.get(hidden) if hidden else None
        if kind == "vgroup":
            group = obj.vertex_groups.get(name)
            if backup is not None:
                weights = np.empty(len(me.vertices), dtype=np.float32)
                backup.data.foreach_get("value", weights)
                me.attributes.remove(backup)
                _restore_vertex_group(obj, group, name, weights)
                restored.append(name)
            elif group is not None and hidden is None:  # roifmap's own (if the copy was lost, the user's stays)
                obj.vertex_groups.remove(group)
                removed.append(name)
        else:
            attr = me.attributes.get(name)
            if attr is not None and entry in owned(me) and (hidden is None or backup is not None):
                me.attributes.remove(attr)
                removed.append(name)
            backup = me.attributes.get(hidden) if hidden else None  # references die when a layer is removed
            if backup is not None and me.attributes.get(name) is None:
                backup.name = name
                restored.append(name)
    set_owned(me, set())
    _set_kept(me, {})
    if RUN_KEY in obj:
        del obj[RUN_KEY]
    me.update()
    return removed, restored


def _restore_vertex_group(obj, group, name: str, weights: np.ndarray) -> None:
    """Give vertex group `name` (`group`, or created again if the user removed it) exactly the (N,) `weights`
    (-1: not a member), in place, so its index and lock stay."""
    if group is None:
        active = obj.vertex_groups.active_index
        group = obj.vertex_groups.new(name=name)
        if active >= 0:
            obj.vertex_groups.active_index = active
    group.remove(range(len(weights)))
    levels, inverse = np.unique(weights, return_inverse=True)
    for level_id, level in enumerate(levels):
        if level >= 0:
            group.add(np.flatnonzero(inverse == level_id).tolist(), float(level), "REPLACE")


# ---------------------------------------------------------------------------------------------- modes


@contextmanager
def object_mode():
    """Leave Edit (or a paint) Mode on every mesh object of the view layer for the duration, then put back exactly
    the meshes that were in it, and the selection and active object.

    mode_set works on the active object and, entering a mode, on every selected object of its type, while a
    script may leave an object in Edit Mode that is neither active nor selected: so each object is left on its
    own, and the mode is entered again with exactly those objects selected.
    """
    view_layer = bpy.context.view_layer
    modes = {obj: obj.mode for obj in view_layer.objects if obj.type == "MESH" and obj.mode != "OBJECT"}
    if not modes:
        yield
        return
    view_layer.update()  # objects linked since the last update are missing from view_layer.objects until then
    active = view_layer.objects.active
    selected = {obj for obj in view_layer.objects if obj.select_get()}
    for obj in modes:
        if obj.mode != "OBJECT":  # leaving one object's mode leaves it on every object sharing it
            view_layer.objects.active = obj
            bpy.ops.object.mode_set(mode="OBJECT")
    try:
        yield
    finally:
        present = {obj: mode for obj, mode in modes.items() if obj.name in view_layer.objects}
        for mode in dict.fromkeys(present.values()):
            group = [obj for obj, m in present.items() if m == mode]
            for obj in view_layer.objects:
                obj.select_set(obj in group)
            view_layer.objects.active = active if active in group else group[0]
            bpy.ops.object.mode_set(mode=mode)
        for obj in view_layer.objects:
            obj.select_set(obj in selected)
        view_layer.objects.active = active if active is None or active.name in view_layer.objects else None
