"""Transfer More: carry any vertex group, point attribute or face data (material index, face sets, integer face
attributes) of the reference to the targets through the maps of their latest run, or of a loaded maps.npz file
(maps_io), like the Data Transfer modifier without needing aligned meshes.

Point data are interpolated through the precise point maps the run stores on every target (OutputOptions
point_face / point_bary: a reference triangle and the barycentric weights of its corners per vertex); values
that cannot be interpolated (integers, booleans) take the corner of largest weight. ``interpolate=False`` copies
the value of the matched vertex (the match attribute). Face data take, per target face, the value most of its
corners land on (the reference polygons of their points). Modes: REPLACE, ADD (clipped to 1), MAX, MIX (old +
factor * (new - old)).
"""

from __future__ import annotations

import numpy as np

from .. import core
from . import maps_io, mesh_io, results
from .report import RoifmapError, RunReport, TargetReport, require_mesh
from .writing import read_run_record, triangles_fingerprint

MAX_NAME_BYTES = 63  # Blender truncates longer names of vertex groups and attributes
_INTERPOLABLE = ("FLOAT", "FLOAT2", "FLOAT_VECTOR", "FLOAT_COLOR", "BYTE_COLOR")


def _source(reference, name: str):
    """(kind, data_type, values) of `name` on the reference: kind 'vgroup' (N_0,), 'attr' (N_0, w) POINT or
    'face' (P_0,) FACE data."""
    weights = mesh_io.read_vertex_group(reference, name)
    if weights is not None:
        return "vgroup", "FLOAT", weights
    face_name = mesh_io.face_source_name(name)
    attr = reference.data.attributes.get(face_name)
    try:
        if (attr is not None and attr.domain == "FACE") or (attr is None and face_name == "material_index"):
            data_type, values = mesh_io.read_face_attribute(reference, face_name)
            return "face", data_type, values
        point = mesh_io.read_point_attribute(reference, name)
    except ValueError as exc:
        raise RoifmapError(str(exc)) from exc
    if point is None:
        raise RoifmapError(
            f"{reference.name} has no vertex group or point attribute '{name}', nor face data of that name "
            "(material_index, face_sets or an integer face attribute)"
        )
    return "attr", point[0], point[1]


def _default_output(name: str) -> str:
    face_name = mesh_io.face_source_name(name)
    return "roifmap_face_sets" if face_name == mesh_io.FACE_SETS else f"roifmap_{name}"


def _run_link(obj, reference, record, reference_mesh) -> tuple[maps_io.MapLink | None, str | None, list[str]]:
    """The target's maps of its latest run (its match and point-map attributes): (link, reason it has none,
    warnings)."""
    n_ref = len(reference.data.vertices)
    match = mesh_io.read_point_attribute(obj, record["outputs"]["match"])
    if match is None or match[1].max(initial=-1) >= n_ref or match[1].min(initial=0) < 0:
        return None, "its match attribute is missing or does not fit the reference's vertices", []
    link = maps_io.MapLink(match=match[1][:, 0].astype(np.int64))
    triangles, tri_poly = reference_mesh
    face_name, bary_name = record["outputs"].get("point_face"), record["outputs"].get("point_bary")
    faces = mesh_io.read_point_attribute(obj, face_name) if face_name else None
    bary = mesh_io.read_point_attribute(obj, bary_name) if bary_name else None
    if faces is None or bary is None or faces[0] != "INT" or bary[0] != "FLOAT_VECTOR":
        return link, None, [f"{obj.name}: no point maps stored by its run; copied the matched vertices' values"]
    if record.get("reference_faces") != triangles_fingerprint(triangles):
        return link, None, [
            f"{obj.name}: the reference's faces changed since its run; copied the matched vertices' values "
            "(run again to interpolate)"
        ]
    link.faces, link.bary = faces[1][:, 0].astype(np.int64), bary[1].astype(np.float64)
    link.triangles, link.triangle_face = triangles, tri_poly
    return link, None, []


def _point_values(kind, data_type, values, link, interpolate: bool) -> np.ndarray:
    if link.faces is None or not interpolate:
        return values[link.match]
    if kind == "vgroup" or data_type in _INTERPOLABLE:
        return results.interpolate(values, link.triangles, link.faces, link.bary)
    return values[results.nearest_corner(link.triangles, link.faces, link.bary)]


def _face_values(obj, values, link, reference_mesh) -> np.ndarray:
    """(P,) the value of most corners of each target face: the reference polygon each corner's point lies on."""
    if link.faces is not None and link.triangle_face is not None:
        ref_poly = link.triangle_face[link.faces]
    else:  # the matched vertex, as a corner of one of its triangles
        triangles, tri_poly = reference_mesh
        ref_poly = tri_poly[core.pointmap.corner_points(link.match, triangles)[0]]
    loop_vertex, loop_poly = mesh_io.polygon_vertex_ids(obj.data)
    return results.face_majority(np.asarray(values)[ref_poly[loop_vertex]].astype(np.int64), loop_poly,
                                 len(obj.data.polygons))


def transfer_attribute(
    reference,
    targets,
    name: str,
    *,
    output: str | None = None,
    mode: str = "REPLACE",
    factor: float = 1.0,
    interpolate: bool = True,
    overwrite: bool = False,
    maps: maps_io.LoadedMaps | None = None,
) -> RunReport:
    """Carry vertex group, point attribute or face data `name` of `reference` to every target.

    The maps: those of the target's latest run with this reference (its match and point-map attributes), or
    `maps` from maps_io.load_maps (a maps.npz file). Point data: interpolated through the point maps (module doc),
    or with interpolate=False (or maps without point maps) the matched vertex's value. Face data ('material_index',
    'face_sets' or an INT/INT8/BOOLEAN face attribute): the value most corners of a target face land on, always
    replaced. Output: same kind, domain and type, called `output` (default 'roifmap_<name>'; never more than 63
    bytes). Vertex groups and FLOAT attributes combine by `mode` (REPLACE, ADD, MAX, MIX with `factor`); other
    float types mix or are replaced; other types are replaced. Data not written by roifmap are refused unless
    `overwrite` (then kept to be restored by clear_results)."""
    require_mesh(reference, "reference")
    if mode not in results.TRANSFER_MODES:
        raise RoifmapError(f"mode must be one of {results.TRANSFER_MODES}, got {mode!r}")
    if not 0.0 <= float(factor) <= 1.0:
        raise RoifmapError(f"the mix factor must lie in [0, 1], got {factor}")
    output = output or _default_output(name)
    if len(output.encode("utf-8")) > MAX_NAME_BYTES:
        raise RoifmapError(f"the output name '{output}' is over Blender's {MAX_NAME_BYTES} bytes: choose another")
    with mesh_io.object_mode():  # Edit Mode data are stale; the mode and selection come back after
        return _transfer(reference, targets, name, output, mode, factor, interpolate, overwrite, maps)


def _transfer(reference, targets, name, output, mode, factor, interpolate, overwrite, maps) -> RunReport:
    kind, data_type, source = _source(reference, name)
    if maps is not None and maps.reference != reference.name:
        raise RoifmapError(f"the loaded maps are for the reference {maps.reference}, not {reference.name}")
    if maps is not None and maps.n_reference != len(reference.data.vertices):
        raise RoifmapError(
            f"{reference.name}: the loaded maps were made for {maps.n_reference} vertices, the mesh has "
            f"{len(reference.data.vertices)}; load the file again"
        )
    _, triangles, tri_poly = mesh_io.mesh_arrays(reference)
    reference_mesh = (triangles, tri_poly)
    report = RunReport(reference=reference.name, targets=[], warnings=list(maps.warnings) if maps else [])
    plan = []
    for obj in (t for t in targets if t is not None):
        entry = TargetReport(obj.name, "failed", n_vertices=len(obj.data.vertices) if obj.type == "MESH" else 0)
        report.targets.append(entry)
        record = read_run_record(obj) if obj.type == "MESH" and maps is None else None
        write_kind = "vgroup" if kind == "vgroup" else "attr"
        link = None
        if obj.type != "MESH":
            entry.reason = "not a mesh"
        elif obj == reference:
            entry.reason = "it is the reference"
        elif maps is not None and (link := maps.links.get(obj.name)) is None:
            entry.reason = f"the loaded maps ({maps.path}) have no map for it"
        elif maps is not None and len(link.match) != len(obj.data.vertices):
            entry.reason = f"the loaded map has {len(link.match)} entries, the mesh {len(obj.data.vertices)} vertices"
        elif maps is None and (
            record is None or record.get("role") != "target" or record.get("reference") != reference.name
        ):
            entry.reason = f"no roifmap run with reference {reference.name}; run Refine and transfer first"
        elif (reason := mesh_io.clash(obj, write_kind, output, overwrite=overwrite)) is not None:
            entry.reason = reason
        else:
            if maps is None:
                link, entry.reason, notes = _run_link(obj, reference, record, reference_mesh)
                entry.warnings += notes
            if link is not None:
                plan.append((obj, entry, link))
    for obj, entry, link in plan:
        if kind == "face":
            mesh_io.write_attribute(obj, output, data_type, _face_values(obj, source, link, reference_mesh), "FACE")
        elif kind == "vgroup":
            new = _point_values(kind, data_type, source, link, interpolate)
            old = mesh_io.read_vertex_group(obj, output) if mode != "REPLACE" else None
            weights = np.clip(results.combine(old, new, mode, factor), 0.0, 1.0)
            mesh_io.write_vertex_group(obj, output, weights, "REPLACE")
        else:
            new = _point_values(kind, data_type, source, link, interpolate)
            combines = data_type == "FLOAT" or (data_type in _INTERPOLABLE and mode in ("REPLACE", "MIX"))
            if mode != "REPLACE" and combines:
                old = mesh_io.read_point_attribute(obj, output)
                old = None if old is None or old[0] != data_type else old[1]
                new = results.combine(old, np.asarray(new, dtype=np.float64), mode, factor)
            mesh_io.write_point_attribute(obj, output, data_type, new)
        obj.data.update()
        entry.status, entry.outputs = "written", [output]
    return report
