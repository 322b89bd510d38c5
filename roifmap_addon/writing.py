"""Writing a solved Job: apply() puts the outputs (OutputOptions) and the run record on every shape and keeps the
arrays for last_result(); clear_results() removes what roifmap wrote and puts back the user's data it replaced.
"""

from __future__ import annotations

import datetime
import json
import zlib
from dataclasses import asdict, dataclass

import bpy
import numpy as np

from .. import core
from . import mesh_io, results, worker
from .job import Job, clashes
from .report import RoifmapError, RunReport, TargetReport


@dataclass
class RunResult:
    """The arrays of the last run (worker.solve's layout), for scripts that want every stage's maps."""

    names: list[str]
    arrays: dict
    reference_triangles: np.ndarray | None = None  # (T, 3): the triangles the point maps index
    reference_triangle_face: np.ndarray | None = None  # (T,): the reference polygon of each

    def vertex_map(self, i: int, j: int, stage: str = "roi") -> np.ndarray:
        """(N_i,) vertex ids on shape j; one of i, j must be 0 (the reference)."""
        if j == 0 and i > 0:
            return self.arrays[f"map_i0_{stage}_{i}"]
        if i == 0 and j > 0:
            return self.arrays[f"map_0i_{stage}_{j}"]
        raise RoifmapError(f"vertex maps are kept between the reference and a target, not ({i}, {j})")


_LAST: RunResult | None = None


def last_result() -> RunResult | None:
    """The RunResult of the latest run applied in this session (None before any)."""
    return _LAST


def read_run_record(obj) -> dict | None:
    """The record of the latest run that wrote on `obj` (its obj[mesh_io.RUN_KEY], written by apply), or None."""
    raw = obj.get(mesh_io.RUN_KEY)
    return json.loads(raw) if isinstance(raw, str) else None


def is_stale(obj) -> bool:
    """Whether the mesh of `obj` changed since the run whose record it holds (vertices moved, added or removed,
    faces changed: mesh_io.mesh_fingerprint), so its outputs no longer describe it. Moving the object is no change.
    False without a record, or with one from before records kept the mesh."""
    record = read_run_record(obj)
    if record is None or "mesh" not in record:
        return False
    return record["mesh"] != mesh_io.mesh_fingerprint(obj)


def triangles_fingerprint(triangles: np.ndarray) -> dict:
    """What identifies the reference's triangulation the point maps index: the triangle count and a checksum."""
    tris = np.ascontiguousarray(triangles, dtype=np.int64)
    return {"triangles": int(len(tris)), "crc32": int(zlib.crc32(tris.tobytes()))}


def _point_map(arrays: dict, i: int, match: np.ndarray, reference_triangles: np.ndarray):
    """(faces (N_i,) int32, bary (N_i, 3) float32): the run's point map of shape i to the reference, or the
    matched vertices as corner points when the arrays hold none."""
    if f"point_face_{i}" in arrays:
        faces, bary = arrays[f"point_face_{i}"], arrays[f"point_bary_{i}"]
    else:
        faces, bary = core.pointmap.corner_points(match, reference_triangles)
    return np.asarray(faces, dtype=np.int32), np.asarray(bary, dtype=np.float32)


def _find_object(uid: int, name: str):
    obj = bpy.data.objects.get(name)
    if obj is not None and obj.session_uid == uid:
        return obj
    return next((o for o in bpy.data.objects if o.session_uid == uid), None)


def _shape_outputs(job: Job, arrays: dict, i: int) -> dict:
    """The per-vertex outputs of shape i (0: the reference, identity map)."""
    vertices = job.shapes[i][0]
    if i == 0:
        roi = job.roi_vertices.astype(np.float64)
        match = np.arange(len(vertices), dtype=np.int32)
        faces, bary = _point_map(arrays, 0, match, job.shapes[0][1])
        return {
            "point_face": faces,
            "point_bary": bary,
            "roi_group": roi,
            "roi_weight": roi,
            "color": job.reference_colors,
            "roi_color": results.roi_colors(roi),
            "match": np.arange(len(vertices), dtype=np.int32),
            "confidence": np.ones(len(vertices), dtype=np.float32),
        }
    stage = job.stage(i)
    m_i0 = arrays[f"map_i0_{stage}_{i}"]
    m_0i = arrays[f"map_0i_{stage}_{i}"]
    roi_function = arrays[f"roi_function_{i}"]
    area = results.triangle_area(vertices, job.shapes[i][1])
    faces, bary = _point_map(arrays, i, m_i0, job.shapes[0][1])
    return {
        "point_face": faces,
        "point_bary": bary,
        "roi_group": job.roi_vertices[m_i0].astype(np.float64),
        "roi_weight": np.clip(roi_function, 0.0, 1.0),
        "color": job.reference_colors[m_i0],
        "roi_color": results.roi_colors(roi_function),
        "match": m_i0.astype(np.int32),
        "confidence": results.round_trip_confidence(vertices, area, m_i0, m_0i, arrays.get(f"covered_{i}")),
    }


def _write_shape(obj, values: dict, job: Job) -> list[str]:
    o = job.outputs
    mode = o.write_mode
    mesh_io.write_vertex_group(obj, o.roi_group, values["roi_group"], mode)
    old_weight = mesh_io.read_point_attribute(obj, o.roi_weight) if mode != "REPLACE" else None
    weight = results.combine(None if old_weight is None else old_weight[1][:, 0], values["roi_weight"], mode)
    mesh_io.write_point_attribute(obj, o.roi_weight, "FLOAT", weight)
    mesh_io.write_point_attribute(obj, o.color, "FLOAT_COLOR", values["color"])
    mesh_io.write_point_attribute(obj, o.roi_color, "FLOAT_COLOR", values["roi_color"])
    mesh_io.write_point_attribute(obj, o.match, "INT", values["match"])
    mesh_io.write_point_attribute(obj, o.confidence, "FLOAT", values["confidence"])
    mesh_io.write_point_attribute(obj, o.point_face, "INT", values["point_face"])
    mesh_io.write_point_attribute(obj, o.point_bary, "FLOAT_VECTOR", values["point_bary"])
    mesh_io.set_active_color(obj, o.color)
    obj.data.update()
    return [name for _, name in o.entries()]


def _run_record(obj, job: Job, i: int, diagnostics: dict, arrays: dict, check: dict | None = None) -> str:
    shapes = diagnostics.get("shapes") or []
    check = check or {}
    point_stages = arrays.get("point_stages")
    return json.dumps(
        {
            "role": "reference" if i == 0 else "target",
            # "written" or "suspect" (check: the core's confidence of a partial scan's map, its verdict and reason)
            "status": "suspect" if check.get("verdict") == "suspect" else "written",
            "confidence": check.get("confidence"),
            "status_reason": _own_reason(job.names[i], check.get("reason", "")),
            "reference": job.names[0],
            "shapes": job.names,
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "core_version": core.__version__,
            # this shape's kind: matched as a partial scan or as a full shape, "set" or "detected" (and the figures
            # the detection gave, for a target whose kind was set too)
            "partial": bool(job.partial[i]),
            "partial_source": job.partial_source[i],
            "partial_detection": job.partial_detection.get(job.names[i]),
            "roi_faces_triangles": int(len(job.roi_triangles)),
            "settings": worker.settings_to_dict(job.settings),
            "outputs": asdict(job.outputs),
            "stage_used": job.stage(i),
            "point_stage": str(point_stages[i]) if point_stages is not None else None,
            # the mesh the outputs describe: a later change makes them stale (is_stale)
            "mesh": mesh_io.mesh_fingerprint(obj),
            "reference_faces": triangles_fingerprint(job.shapes[0][1]),
            "core_timings": diagnostics.get("timings", {}),
            # the pairwise stage's edges of this shape: read from the cache of an earlier run or computed
            "pairwise_edges": [{"with": job.names[b if a == i else a], "status": e["status"]}
                               for e in diagnostics.get("pairwise_edges", []) for a, b in [e["shapes"]] if i in (a, b)],
            # the groupwise stage of the collection: "cached" (an earlier run's, same shapes and settings) or
            # "computed"
            "groupwise_stage": diagnostics.get("groupwise_stage"),
            "shape_diagnostics": shapes[i] if i < len(shapes) else {},
            "rois": _roi_records(job, i, arrays),
            # the landmark pairs that steered this target's match: [reference vertex, target vertex] each
            "landmarks": job.landmarks.get(job.names[i], []),
        },
        default=str,
    )


def _write_extra_rois(obj, job: Job, arrays: dict, i: int) -> list[str]:
    """Write the outputs of the reference's ROIs after the first on shape i (0: the reference, identity map), as a
    single-ROI run with that ROI writes its own: the vertex group '<roi group>.<name>' (the ROI's reference
    vertices pulled back through that ROI's maps) and the attribute '<roi weight>.<name>' (its functional
    transfer, clipped to [0, 1]), combined by the write mode. Returns warnings (a ROI the core could not refine
    on this shape is not written there)."""
    warnings, mode = [], job.outputs.write_mode
    for k, extra in enumerate(job.extra_rois, start=1):
        if i == 0:
            group = weight = extra.vertices.astype(np.float64)
        elif f"roi{k}_map_i0_{i}" in arrays:
            group = extra.vertices[arrays[f"roi{k}_map_i0_{i}"]].astype(np.float64)
            weight = np.clip(arrays[f"roi{k}_roi_function_{i}"], 0.0, 1.0)
        else:
            warnings.append(f"{job.names[i]}: ROI '{extra.name}' could not be refined there; its outputs were not "
                            "written")
            continue
        group_name, weight_name = job.outputs.roi_outputs(extra.name)
        mesh_io.write_vertex_group(obj, group_name, group, mode)
        old = mesh_io.read_point_attribute(obj, weight_name) if mode != "REPLACE" else None
        combined = results.combine(None if old is None else old[1][:, 0], weight, mode)
        mesh_io.write_point_attribute(obj, weight_name, "FLOAT", combined)
        if i > 0 and not group.any():
            warnings.append(f"{job.names[i]}: no vertex maps into ROI '{extra.name}' (cut away on this scan?)")
    return warnings


def _roi_records(job: Job, i: int, arrays: dict) -> list[dict]:
    """Per ROI of the run, for the run record of shape i: its name, outputs and reference triangles, and for the
    ROIs after the first the pairwise edges of shape i in that ROI's refinement ("cached": shared with the first)."""
    o = job.outputs
    records = [{"name": job.roi_name, "group": o.roi_group, "weight": o.roi_weight,
                "triangles": int(len(job.roi_triangles))}]
    for k, extra in enumerate(job.extra_rois, start=1):
        raw = arrays.get(f"roi{k}_diagnostics")
        edges = json.loads(str(raw)).get("pairwise_edges", []) if raw is not None else []
        group, weight = o.roi_outputs(extra.name)
        records.append({
            "name": extra.name, "group": group, "weight": weight, "triangles": int(len(extra.triangles)),
            "pairwise_edges": [{"with": job.names[b if a == i else a], "status": e["status"]}
                               for e in edges for a, b in [e["shapes"]] if i in (a, b)],
        })
    return records


def _match_failure(name: str, reference: str, diagnostics: dict) -> str:
    """Why the core could not match shape `name` to the reference, from its warning "matching <name> <-> <reference>
    failed: <why>" (a partial scan that cannot be matched: core.partial.PartialMatchError), or ""."""
    for pair in (f"{name} <-> {reference}", f"{reference} <-> {name}"):
        prefix = f"matching {pair} failed: "
        for warning in diagnostics.get("warnings", []):
            if str(warning).startswith(prefix):
                return _own_reason(name, str(warning).removeprefix(prefix))
    return ""


def _own_reason(name: str, reason: str) -> str:
    """A core message about shape `name` as a reason in that shape's report line (without the leading name)."""
    return reason.removeprefix(f"{name}: ")


def _cleaning_line(name: str, notes: list[str]) -> str:
    """One report line for the cleaning `notes` of shape `name` (the core's, each starting with the name)."""
    parts = [note.removeprefix(f"{name}: ") for note in notes]
    return (
        f"{name}: cleaned for matching (on a copy: the mesh is unchanged and every vertex gets outputs): "
        + "; ".join(parts)
    )


def apply(job: Job, arrays: dict, *, seconds: float = 0.0) -> RunReport:
    """Write the outputs of a solved job on every shape still present and unchanged; one report line each.

    Objects are found again by session id (they may have been renamed, or the scene undone, while a worker ran);
    the mode and active object are restored afterwards.
    """
    global _LAST
    diagnostics = json.loads(str(arrays["diagnostics"])) if "diagnostics" in arrays else {}
    reported = {note for notes in job.cleaned.values() for note in notes}  # once, in the line of their object
    core_failed = diagnostics.get("failed", {})
    checks = diagnostics.get("confidence", {})  # partial scans: the core's confidence of each map, with a verdict
    reported |= {c.get("reason") for c in checks.values()}  # in the target's own line
    report = RunReport(
        reference=job.names[0],
        targets=[TargetReport(name, "failed", reason) for name, reason in job.failed.items()],
        warnings=list(job.warnings) + [str(w) for w in diagnostics.get("warnings", []) if str(w) not in reported],
        diagnostics=diagnostics,
        seconds=seconds,
    )
    indices = range(len(job.names)) if job.outputs.write_reference else range(1, len(job.names))
    with mesh_io.object_mode():
        for i in indices:
            name = job.names[i]
            entry = TargetReport(name, "failed", n_vertices=job.n_vertices[i], partial=bool(job.partial[i]),
                                 partial_source=job.partial_source[i])
            obj = _find_object(job.uids[i], name)
            if obj is None or obj.type != "MESH":
                entry.reason = "the object was removed during the run"
            elif len(obj.data.vertices) != job.n_vertices[i]:
                entry.reason = f"its mesh changed during the run ({job.n_vertices[i]} -> {len(obj.data.vertices)})"
            elif reasons := clashes(obj, job.outputs):
                entry.reason = "; ".join(reasons)
            elif i > 0 and f"map_i0_roi_{i}" not in arrays:
                entry.reason = _match_failure(name, job.names[0], diagnostics) or core_failed.get(
                    name, "the core could not refine it (see the warnings)")
            elif i > 0 and checks.get(name, {}).get("verdict") == "failed":
                entry.reason = _own_reason(name, checks[name]["reason"])
                entry.confidence = checks[name].get("confidence")
            else:
                values = _shape_outputs(job, arrays, i)
                entry.outputs = _write_shape(obj, values, job)
                entry.warnings += _write_extra_rois(obj, job, arrays, i)
                check = checks.get(name, {}) if i > 0 else {}
                obj[mesh_io.RUN_KEY] = _run_record(obj, job, i, diagnostics, arrays, check)
                entry.status = "written"
                entry.confidence = check.get("confidence")
                if check.get("verdict") == "suspect":
                    entry.status, entry.reason = "suspect", _own_reason(name, check["reason"])
                if name in job.cleaned:
                    entry.warnings.append(_cleaning_line(name, job.cleaned[name]))
                entry.roi_vertices = int((values["roi_group"] > 0).sum())
                if i > 0 and entry.roi_vertices == 0:
                    entry.warnings.append(f"{name}: no vertex maps into the ROI (cut away on this scan?)")
            if i == 0:
                report.reference = obj.name if obj is not None else name
            report.targets.append(entry)
    if not job.outputs.write_reference and job.names[0] in job.cleaned:
        report.warnings.append(_cleaning_line(job.names[0], job.cleaned[job.names[0]]))
    _LAST = RunResult(
        names=list(job.names),
        arrays=arrays,
        reference_triangles=job.shapes[0][1],
        reference_triangle_face=job.reference_triangle_face,
    )
    return report


def clear_results(objects) -> dict[str, dict[str, list[str]]]:
    """Remove what roifmap created on `objects` (its vertex groups, attributes and run record; not the stored
    ROI) and put back the user's same-named data that a run with ``overwrite`` replaced, as it was before that
    run (mesh_io.remove_owned). Returns object name -> {"removed": names, "restored": names}."""
    out = {}
    with mesh_io.object_mode():
        for obj in objects:
            if obj is not None and obj.type == "MESH":
                removed, restored = mesh_io.remove_owned(obj)
                out[obj.name] = {"removed": removed, "restored": restored}
    return out
