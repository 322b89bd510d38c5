"""Headless roifmap API: explicit objects in, Blender data out, synchronous. The operators call it too.

A run has three steps, which :func:`refine_and_transfer` chains for scripts:
  prepare(reference, targets, ...) -> Job    read and check everything; touches nothing
  solve(job, progress) -> arrays            core.refine_collection (in this process; the modal operator runs the
                                            same in a worker process through :class:`WorkerRun`)
  apply(job, arrays) -> RunReport           write the outputs of every target, restore the mode
Other entry points: set_roi_from_selection / set_roi_from_vertex_group / roi_faces / select_roi / clear_roi,
transfer_attribute (carry any vertex group or point attribute of the reference through the refined maps),
clear_results, show_colormap, contact_sheet, last_result.

Objects are named in every message. A Job holds names and session ids, never Blender objects, so it stays
valid across undo while a worker runs; outputs are written only to data roifmap created (mesh_io ownership)
unless ``overwrite`` is asked for.
"""

from __future__ import annotations

import datetime
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field

import bpy
import numpy as np

from .. import core
from . import mesh_io, results, worker

ROOT_PACKAGE = __package__.rpartition(".")[0]  # bl_ext.<repo>.roifmap: what prefs and user folders key on
CANCEL_GRACE_S = 5.0  # after Esc, how long the worker may take to reach its next progress call


class RoifmapError(ValueError):
    """Bad input or a failed run; the message names the object and the problem."""


OUTPUT_STAGES = ("auto", "roi", "groupwise", "pairwise")


@dataclass(frozen=True)
class OutputOptions:
    """Names of what a run writes on every shape, and how.

    roi_group   : vertex group, the pointwise ROI (reference ROI vertices pulled back through the refined map)
    roi_weight  : FLOAT point attribute, the functional ROI transfer in [0, 1]
    color       : FLOAT_COLOR point attribute, the reference's normalised coordinates as RGB (made active)
    roi_color   : FLOAT_COLOR point attribute, roi_weight as a grey-to-orange ramp (the contact sheet shows it)
    match       : INT point attribute, the matched reference vertex
    confidence  : FLOAT point attribute, round-trip agreement through the reference (results.round_trip_confidence)
    write_mode  : REPLACE, ADD or MAX: how roi_group and roi_weight combine with roifmap's previous values
    overwrite   : also write over same-named data that roifmap did not create; the user's original is put aside
                  first (hidden) and clear_results puts it back
    write_reference : write the same outputs on the reference (identity map), so all shapes compare side by side
    stage       : whose vertex maps the outputs follow: "auto" (default: "roi" for full shapes, "pairwise" for
                  partial scans), "roi" (the paper's method), "groupwise" or "pairwise". On partial scans the
                  groupwise stages keep the near-exact extrinsic pairwise maps but do not yet improve on them
                  (README, issue 11 notes), hence the automatic choice.
    """

    roi_group: str = "roifmap_roi"
    roi_weight: str = "roifmap_roi_weight"
    color: str = "roifmap_color"
    roi_color: str = "roifmap_roi_color"
    match: str = "roifmap_match"
    confidence: str = "roifmap_confidence"
    write_mode: str = "REPLACE"
    overwrite: bool = False
    write_reference: bool = True
    stage: str = "auto"

    def resolved_stage(self, partial: bool) -> str:
        """The stage the outputs follow for a run on full shapes or on partial scans."""
        if self.stage == "auto":
            return "pairwise" if partial else "roi"
        return self.stage

    def entries(self) -> list[tuple[str, str]]:
        """(kind, name) of every output: kind 'vgroup' or 'attr'."""
        attrs = (self.roi_weight, self.color, self.roi_color, self.match, self.confidence)
        return [("vgroup", self.roi_group)] + [("attr", name) for name in attrs]

    def check(self) -> None:
        names = [name for _, name in self.entries()]
        if any(not name.strip() for name in names):
            raise RoifmapError("every output needs a name")
        if len(set(names)) != len(names):
            raise RoifmapError(f"output names must differ from each other, got {names}")
        if self.write_mode not in results.WRITE_MODES:
            raise RoifmapError(f"write mode must be one of {results.WRITE_MODES}, got {self.write_mode!r}")
        if self.stage not in OUTPUT_STAGES:
            raise RoifmapError(f"the outputs' stage must be one of {OUTPUT_STAGES}, got {self.stage!r}")


@dataclass
class TargetReport:
    """What happened to one shape: status 'written' or 'failed' (with the reason)."""

    name: str
    status: str
    reason: str = ""
    outputs: list[str] = field(default_factory=list)
    n_vertices: int = 0
    roi_vertices: int = 0
    warnings: list[str] = field(default_factory=list)


@dataclass
class RunReport:
    """The outcome of a run: one TargetReport per target (and the reference), warnings, core diagnostics."""

    reference: str
    targets: list[TargetReport]
    warnings: list[str] = field(default_factory=list)
    diagnostics: dict = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return all(t.status == "written" for t in self.targets)

    @property
    def written(self) -> list[str]:
        return [t.name for t in self.targets if t.status == "written"]

    @property
    def failed(self) -> dict[str, str]:
        return {t.name: t.reason for t in self.targets if t.status == "failed"}

    def summary(self) -> str:
        parts = []
        if self.written:
            parts.append("written: " + ", ".join(self.written))
        if self.failed:
            parts.append("failed: " + "; ".join(f"{n} ({r})" for n, r in self.failed.items()))
        return f"roifmap ({self.reference}): " + " | ".join(parts or ["nothing to do"])

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class Job:
    """Everything a run needs, read from Blender once: no Blender references, so it survives undo.

    names, uids, n_vertices : per shape, shape 0 the reference; uids are Object.session_uid
    shapes : (vertices (N_i, 3) world space, triangles (T_i, 3)) per shape
    roi_triangles : (R,) triangle ids on the reference; roi_vertices : (N_0,) bool, vertices of the ROI faces
    reference_colors : (N_0, 4) float32, the colormap the targets receive
    failed : targets left out before the run, name -> reason (their data are untouched, unless they share the
             mesh of a shape that is refined)
    cleaned : shape name -> the core's notes on what it cleans on that mesh before matching (core.mesh.clean_mesh);
              shapes with nothing to clean are absent
    """

    names: list[str]
    uids: list[int]
    n_vertices: list[int]
    shapes: list[tuple[np.ndarray, np.ndarray]]
    roi_triangles: np.ndarray
    roi_vertices: np.ndarray
    reference_colors: np.ndarray
    settings: object
    partial: bool
    outputs: OutputOptions
    failed: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    cleaned: dict[str, list[str]] = field(default_factory=dict)


@dataclass
class RunResult:
    """The arrays of the last run (worker.solve's layout), for scripts that want every stage's maps."""

    names: list[str]
    arrays: dict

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


# ---------------------------------------------------------------------------------------------- ROI


def _require_mesh(obj, role: str) -> None:
    if obj is None:
        raise RoifmapError(f"no {role} object given")
    if obj.type != "MESH":
        raise RoifmapError(f"{obj.name} is a {obj.type.lower()} object, not a mesh; the {role} must be a mesh")


def set_roi_from_selection(obj) -> int:
    """Store the selected faces of mesh `obj` (Edit Mode: the live selection) as its ROI; returns their number.

    The ROI is an int face attribute (mesh_io.ROI_ATTRIBUTE), so it survives mode changes, undo and saving.
    Refused with RoifmapError, any ROI stored before being kept: nothing selected; in Object Mode, every face
    selected (what a new primitive or an imported mesh has: the selection was never made, so it is no ROI; in
    Edit Mode selecting everything is the user's choice and is stored).
    """
    _require_mesh(obj, "reference")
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
    _require_mesh(obj, "reference")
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
    _require_mesh(obj, "reference")
    flags = mesh_io.read_roi(obj)
    return np.zeros(0, dtype=np.int64) if flags is None else np.flatnonzero(flags)


def select_roi(obj) -> int:
    """Select exactly the stored ROI faces of `obj` (in its current mode); returns their number."""
    _require_mesh(obj, "reference")
    flags = mesh_io.read_roi(obj)
    if flags is None or not flags.any():
        raise RoifmapError(f"{obj.name} has no stored ROI; use Set ROI from selected faces first")
    mesh_io.select_faces(obj, flags)
    return int(flags.sum())


def clear_roi(obj) -> bool:
    """Remove the stored ROI of `obj`; True if it had one."""
    _require_mesh(obj, "reference")
    return mesh_io.remove_roi(obj)


# ---------------------------------------------------------------------------------------------- settings


def make_settings(settings=None):
    """core.Settings from None (paper defaults), a dict of field overrides, or a Settings."""
    if settings is None:
        return core.Settings()
    if isinstance(settings, dict):
        try:
            return core.Settings(**settings)
        except (TypeError, ValueError) as exc:
            raise RoifmapError(f"settings: {exc}") from exc
    return settings


def _use_disk_cache() -> bool:
    addon = bpy.context.preferences.addons.get(ROOT_PACKAGE)
    prefs = getattr(addon, "preferences", None)
    return getattr(prefs, "use_disk_cache", True)


def cache_dir() -> str | None:
    """The on-disk eigenpair cache folder under the extension's user folder, or None (turned off in the
    preferences, or not loaded as an extension)."""
    if not _use_disk_cache():
        return None
    try:
        return bpy.utils.extension_path_user(ROOT_PACKAGE, path="cache", create=True)
    except ValueError:
        return None


# ---------------------------------------------------------------------------------------------- a run


def _clashes(obj, outputs: OutputOptions) -> list[str]:
    """Why each output of `outputs` may not be written on `obj` (empty: all may)."""
    found = (mesh_io.clash(obj, kind, name, overwrite=outputs.overwrite) for kind, name in outputs.entries())
    return [reason for reason in found if reason]


def prepare(reference, targets, *, settings=None, partial: bool = False, outputs: OutputOptions | None = None) -> Job:
    """Check the input and read the geometry; changes nothing. RoifmapError on bad input.

    The geometry is each object's base mesh (Edit Mode changes included), never the modifier result: the outputs
    live on the base mesh's vertices; the report says when modifiers change the vertex count or move the vertices.
    Targets whose output names are taken by data roifmap did not create, targets sharing their mesh with the
    reference or an earlier target (linked duplicates: one mesh, refined once), and targets the core cannot use
    even cleaned (core.mesh.clean_mesh refuses them) are left out (Job.failed) so the rest can run; the run is
    refused when none is left. Cleanable defects (duplicate and loose vertices, degenerate faces, extra islands)
    are cleaned by the core on a copy, as in core.refine_collection, and reported once per object (Job.cleaned).
    """
    outputs = outputs or OutputOptions()
    outputs.check()
    _require_mesh(reference, "reference")
    targets = list(targets)
    if not targets:
        raise RoifmapError("no target meshes: add the meshes to refine against the reference")
    seen = set()
    for obj in targets:
        if obj is None:
            raise RoifmapError("a target slot is empty; remove it or pick a mesh")
        if obj.type != "MESH":
            raise RoifmapError(f"target {obj.name} is a {obj.type.lower()} object, not a mesh")
        if obj == reference:
            raise RoifmapError(f"{obj.name} is the reference; it cannot also be a target")
        if obj.name in seen:
            raise RoifmapError(f"{obj.name} is listed twice among the targets")
        seen.add(obj.name)
    for obj in [reference, *targets]:
        if obj.mode == "EDIT":  # Edit Mode changes reach the mesh only when flushed (notes §8.1)
            obj.update_from_editmode()
    if len(reference.data.polygons) == 0:  # a target without faces is left out below, with the core's reason
        raise RoifmapError(f"{reference.name} has no faces")
    roi_flags = mesh_io.read_roi(reference)
    if roi_flags is None or not roi_flags.any():
        raise RoifmapError(
            f"{reference.name} has no ROI: select faces in Edit Mode and press Set ROI from selected faces, "
            "or set it from a vertex group"
        )
    settings = make_settings(settings)

    warnings, failed = [], {}
    kept = []
    first_user = {reference.data.session_uid: f"the reference {reference.name}"}
    for obj in targets:
        if (user := first_user.get(obj.data.session_uid)) is not None:
            failed[obj.name] = (
                f"it shares the mesh '{obj.data.name}' with {user}, and outputs live on the mesh, so it is refined "
                "once (make it single-user to refine it on its own: Object > Relations > Make Single User)"
            )
        elif reasons := _clashes(obj, outputs):
            failed[obj.name] = "; ".join(reasons) + " (choose other output names, or allow overwriting)"
        else:
            first_user[obj.data.session_uid] = obj.name
            kept.append(obj)
    if outputs.write_reference:
        if reasons := _clashes(reference, outputs):
            raise RoifmapError(f"{reference.name}: " + "; ".join(reasons))
    if not kept:
        raise RoifmapError("no target can be written: " + "; ".join(f"{n}: {r}" for n, r in failed.items()))
    shapes, tri_polys, cleaned = [], [], {}
    for obj in [reference, *list(kept)]:
        vertices, triangles, tri_poly = mesh_io.mesh_arrays(obj)
        try:
            notes = _cleaning_notes(obj.name, vertices, triangles, settings, partial and obj != reference)
        except core.MeshError as exc:
            if obj == reference:
                raise RoifmapError(str(exc)) from exc
            failed[obj.name] = str(exc).removeprefix(f"{obj.name}: ")
            kept.remove(obj)
            continue
        if notes:
            cleaned[obj.name] = notes
        shapes.append((vertices, triangles))
        tri_polys.append(tri_poly)
    if not kept:
        raise RoifmapError("no target can be refined: " + "; ".join(f"{n}: {r}" for n, r in failed.items()))
    listed = {reference.name, *(obj.name for obj in targets)}
    for obj in [reference, *kept]:
        warnings += _mesh_warnings(obj, listed)

    roi_triangles = np.flatnonzero(roi_flags[tri_polys[0]]).astype(np.int64)
    roi_vertices = np.zeros(len(shapes[0][0]), dtype=bool)
    roi_vertices[shapes[0][1][roi_triangles].ravel()] = True
    objs = [reference, *kept]
    return Job(
        names=[o.name for o in objs],
        uids=[o.session_uid for o in objs],
        n_vertices=[len(o.data.vertices) for o in objs],
        shapes=shapes,
        roi_triangles=roi_triangles,
        roi_vertices=roi_vertices,
        reference_colors=results.coordinate_colors(mesh_io.local_vertices(reference)),
        settings=settings,
        partial=bool(partial),
        outputs=outputs,
        failed=failed,
        warnings=warnings,
        cleaned=cleaned,
    )


def _cleaning_notes(name: str, vertices: np.ndarray, triangles: np.ndarray, settings, part: bool) -> list[str]:
    """What the core will clean on this shape before matching (core.mesh.clean_mesh, with the eigenpair count
    core.refine_collection asks for): its notes, each starting with `name`; MeshError when the core cannot use
    the mesh at all. The mesh itself is never changed: the core matches a cleaned copy and every vertex of the
    mesh gets results (a dropped vertex those of its nearest kept vertex)."""
    n_eigs = max(settings.partial_part_eigs if part else settings.n_eigs, settings.n_eigs)
    return list(core.mesh.clean_mesh(vertices, triangles, name, n_eigs).notes)


def _cleaning_line(name: str, notes: list[str]) -> str:
    """One report line for the cleaning `notes` of shape `name` (the core's, each starting with the name)."""
    parts = [note.removeprefix(f"{name}: ") for note in notes]
    return (
        f"{name}: cleaned for matching (on a copy: the mesh is unchanged and every vertex gets outputs): "
        + "; ".join(parts)
    )


def _mesh_warnings(obj, listed: set[str]) -> list[str]:
    """What the report says about the mesh of `obj`: shared with objects outside the run (names in `listed` are
    reported by prepare), and modifiers, which the run ignores (it uses the base mesh, where outputs live)."""
    warnings = []
    others = [o.name for o in bpy.data.objects if o.data == obj.data and o.name not in listed]
    if others:
        warnings.append(f"{obj.name}: its mesh '{obj.data.name}' is also used by {', '.join(others)}, which change too")
    modifiers, count, moved = mesh_io.modifier_effect(obj)
    n = len(obj.data.vertices)
    if count != n:
        warnings.append(
            f"{obj.name}: its modifiers ({', '.join(modifiers)}) make {count} vertices of the mesh's {n}; the run "
            f"used the {n} vertices of the base mesh, without modifiers, and wrote the outputs there"
        )
    elif moved:
        warnings.append(
            f"{obj.name}: its modifiers ({', '.join(modifiers)}) move the vertices; the run used the undeformed "
            "base mesh and wrote the outputs there (the modifiers carry them along)"
        )
    return warnings


def solve(job: Job, progress=None) -> dict:
    """Run the core on `job` in this process (blocking). progress(fraction, message) may raise
    core.Cancelled, which propagates. Core errors come back as RoifmapError."""
    core.spectra.set_disk_cache(cache_dir())
    try:
        return worker.solve(
            core,
            job.shapes,
            job.roi_triangles,
            partial=job.partial,
            settings=job.settings,
            names=job.names,
            progress=progress,
        )
    except core.Cancelled:
        raise
    except ValueError as exc:
        raise RoifmapError(f"the core refused the collection: {exc}") from exc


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
        return {
            "roi_group": roi,
            "roi_weight": roi,
            "color": job.reference_colors,
            "roi_color": results.roi_colors(roi),
            "match": np.arange(len(vertices), dtype=np.int32),
            "confidence": np.ones(len(vertices), dtype=np.float32),
        }
    stage = job.outputs.resolved_stage(job.partial)
    m_i0 = arrays[f"map_i0_{stage}_{i}"]
    m_0i = arrays[f"map_0i_{stage}_{i}"]
    roi_function = arrays[f"roi_function_{i}"]
    area = results.triangle_area(vertices, job.shapes[i][1])
    return {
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
    mesh_io.set_active_color(obj, o.color)
    obj.data.update()
    return [name for _, name in o.entries()]


def _run_record(job: Job, i: int, diagnostics: dict) -> str:
    shapes = diagnostics.get("shapes") or []
    return json.dumps(
        {
            "role": "reference" if i == 0 else "target",
            "reference": job.names[0],
            "shapes": job.names,
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "core_version": core.__version__,
            "partial": job.partial,
            "roi_faces_triangles": int(len(job.roi_triangles)),
            "settings": worker.settings_to_dict(job.settings),
            "outputs": asdict(job.outputs),
            "stage_used": job.outputs.resolved_stage(job.partial),
            "core_timings": diagnostics.get("timings", {}),
            "shape_diagnostics": shapes[i] if i < len(shapes) else {},
        },
        default=str,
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
            entry = TargetReport(name, "failed", n_vertices=job.n_vertices[i])
            obj = _find_object(job.uids[i], name)
            if obj is None or obj.type != "MESH":
                entry.reason = "the object was removed during the run"
            elif len(obj.data.vertices) != job.n_vertices[i]:
                entry.reason = f"its mesh changed during the run ({job.n_vertices[i]} -> {len(obj.data.vertices)})"
            elif reasons := _clashes(obj, job.outputs):
                entry.reason = "; ".join(reasons)
            elif i > 0 and f"map_i0_roi_{i}" not in arrays:
                entry.reason = core_failed.get(name, "the core could not refine it (see the warnings)")
            else:
                values = _shape_outputs(job, arrays, i)
                entry.outputs = _write_shape(obj, values, job)
                obj[mesh_io.RUN_KEY] = _run_record(job, i, diagnostics)
                entry.status = "written"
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
    _LAST = RunResult(names=list(job.names), arrays=arrays)
    return report


def refine_and_transfer(
    reference, targets, *, settings=None, partial: bool = False, outputs: OutputOptions | None = None, progress=None
) -> RunReport:
    """Refine the correspondences of `reference` and `targets` (mesh objects) around the reference's stored ROI
    and write the outputs (OutputOptions) on every shape. Blocking. settings: None, a dict of core.Settings
    overrides, or a core.Settings. progress(fraction, message) may raise core.Cancelled to stop (nothing is
    written, the exception propagates)."""
    start = time.perf_counter()
    job = prepare(reference, targets, settings=settings, partial=partial, outputs=outputs)
    arrays = solve(job, progress)
    return apply(job, arrays, seconds=time.perf_counter() - start)


class WorkerRun:
    """One job solved by worker.py in another process; every method returns at once (for a modal operator).

    poll() -> None while running, else 'done', 'cancelled' or 'error' (then .error says why).
    .progress (0..1) and .message follow the core's progress callback.
    """

    def __init__(self, job: Job):
        self.job = job
        self.dir = tempfile.mkdtemp(prefix="roifmap_job_")
        self.progress, self.message = 0.0, "starting the worker"
        self.status: str | None = None
        self.error = ""
        self._cancel_time: float | None = None
        self._buffer = b""
        self.started = time.perf_counter()
        arrays = {"roi_triangles": job.roi_triangles}
        for i, (vertices, triangles) in enumerate(job.shapes):
            arrays[f"vertices_{i}"], arrays[f"triangles_{i}"] = vertices, triangles
        np.savez(os.path.join(self.dir, worker.INPUT_FILE), **arrays)
        spec = {
            "sys_path": [p for p in sys.path if isinstance(p, str) and p],
            "core_dir": os.path.dirname(core.__file__),
            "core_package": core.__name__,
            "cache_dir": cache_dir(),
            "partial": job.partial,
            "names": job.names,
            "settings": worker.settings_to_dict(job.settings),
        }
        with open(os.path.join(self.dir, worker.JOB_FILE), "w", encoding="utf-8") as fh:
            json.dump(spec, fh)
        messages = os.path.join(self.dir, worker.MESSAGES_FILE)
        open(messages, "wb").close()
        self._messages = open(messages, "rb")  # noqa: SIM115 - read incrementally until close()
        self._stderr = open(os.path.join(self.dir, "stderr.txt"), "wb")  # noqa: SIM115
        flags = subprocess.CREATE_NO_WINDOW if os.name == "nt" else 0
        try:
            self.process = subprocess.Popen(
                [sys.executable, *bpy.app.python_args, worker.__file__, self.dir],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=self._stderr,
                creationflags=flags,
            )
        except OSError:
            self._messages.close()
            self._stderr.close()
            shutil.rmtree(self.dir, ignore_errors=True)
            raise

    def poll(self) -> str | None:
        if self.status is not None:
            return self.status
        self._buffer += self._messages.read()
        *lines, self._buffer = self._buffer.split(b"\n")
        for line in lines:
            message = json.loads(line)
            if "progress" in message:
                self.progress, self.message = message["progress"], message["message"]
            elif message.get("status"):
                self.status = message["status"]
                self.error = message.get("error", "")
        if self._cancel_time is not None:
            if self.status is not None or self.process.poll() is not None:
                self.status = "cancelled"
            elif time.perf_counter() - self._cancel_time > CANCEL_GRACE_S:
                self.process.kill()
                self.status = "cancelled"
        elif self.status is None and self.process.poll() is not None:
            self.status = "error"
            self.error = f"the worker process stopped (exit code {self.process.returncode}): {self._stderr_tail()}"
        return self.status

    def _stderr_tail(self) -> str:
        self._stderr.flush()
        with open(os.path.join(self.dir, "stderr.txt"), "rb") as fh:
            text = fh.read().decode("utf-8", "replace").strip()
        return text.splitlines()[-1] if text else "no output"

    def cancel(self) -> None:
        """Ask the worker to stop at its next progress call (killed after CANCEL_GRACE_S)."""
        if self._cancel_time is None:
            open(os.path.join(self.dir, worker.CANCEL_FILE), "wb").close()
            self._cancel_time = time.perf_counter()
            self.message = "cancelling"

    def result(self) -> dict:
        with np.load(os.path.join(self.dir, worker.RESULT_FILE), allow_pickle=False) as data:
            return {key: data[key] for key in data.files}

    def close(self) -> None:
        """Stop the process if it still runs and delete the job folder."""
        if self.process.poll() is None:
            try:
                self.process.wait(timeout=1.0)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self._messages.close()
        self._stderr.close()
        shutil.rmtree(self.dir, ignore_errors=True)


# ---------------------------------------------------------------------------------------------- more outputs


def _record(obj) -> dict | None:
    raw = obj.get(mesh_io.RUN_KEY)
    return json.loads(raw) if isinstance(raw, str) else None


def transfer_attribute(
    reference, targets, name: str, *, output: str | None = None, mode: str = "REPLACE", overwrite: bool = False
) -> RunReport:
    """Carry vertex group or point attribute `name` of `reference` to every target through the refined maps
    (the target's match attribute of its latest run with this reference): value on target vertex q = value on
    reference vertex match[q]. Output: same kind and type, called `output` (default 'roifmap_<name>').
    Vertex groups and FLOAT attributes combine by `mode`; other types are replaced."""
    _require_mesh(reference, "reference")
    output = output or f"roifmap_{name}"
    weights = mesh_io.read_vertex_group(reference, name)
    kind = "vgroup" if weights is not None else "attr"
    source = None
    if weights is None:
        try:
            source = mesh_io.read_point_attribute(reference, name)
        except ValueError as exc:
            raise RoifmapError(str(exc)) from exc
        if source is None:
            raise RoifmapError(f"{reference.name} has no vertex group or point attribute '{name}'")
    report = RunReport(reference=reference.name, targets=[])
    plan = []
    for obj in (t for t in targets if t is not None):
        entry = TargetReport(obj.name, "failed", n_vertices=len(obj.data.vertices) if obj.type == "MESH" else 0)
        report.targets.append(entry)
        record = _record(obj) if obj.type == "MESH" else None
        if obj.type != "MESH":
            entry.reason = "not a mesh"
        elif obj == reference:
            entry.reason = "it is the reference"
        elif record is None or record.get("role") != "target" or record.get("reference") != reference.name:
            entry.reason = f"no roifmap run with reference {reference.name}; run Refine and transfer first"
        elif (reason := mesh_io.clash(obj, kind, output, overwrite=overwrite)) is not None:
            entry.reason = reason
        else:
            match = mesh_io.read_point_attribute(obj, record["outputs"]["match"])
            if match is None or match[1].max(initial=-1) >= len(reference.data.vertices) or match[1].min() < 0:
                entry.reason = "its match attribute is missing or does not fit the reference's vertices"
            else:
                plan.append((obj, entry, match[1][:, 0]))
    with mesh_io.object_mode():
        for obj, entry, match in plan:
            if kind == "vgroup":
                mesh_io.write_vertex_group(obj, output, weights[match], mode)
            else:
                data_type, values = source
                new = values[match]
                if data_type == "FLOAT" and mode != "REPLACE":
                    old = mesh_io.read_point_attribute(obj, output)
                    new = results.combine(None if old is None else old[1], new, mode)
                mesh_io.write_point_attribute(obj, output, data_type, new)
            obj.data.update()
            entry.status, entry.outputs = "written", [output]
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


def _view3d_spaces():
    for wm in bpy.data.window_managers:
        for window in wm.windows:
            for area in window.screen.areas:
                if area.type == "VIEW_3D":
                    yield area, area.spaces.active


def show_colormap(objects, attribute: str | None = None) -> int:
    """Make `attribute` (default: each object's recorded colour output) the active colour attribute of `objects`
    and switch every 3D view to Solid shading coloured by attribute. Returns the number of views switched."""
    for obj in objects:
        if obj is None or obj.type != "MESH":
            continue
        record = _record(obj)
        name = attribute or (record["outputs"]["color"] if record else OutputOptions.color)
        mesh_io.set_active_color(obj, name)
        obj.data.update()
    count = 0
    for area, space in _view3d_spaces():
        space.shading.type = "SOLID"
        space.shading.color_type = "VERTEX"  # the UI's "Attribute": shows the active colour attribute
        area.tag_redraw()
        count += 1
    return count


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
            record = _record(obj)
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
