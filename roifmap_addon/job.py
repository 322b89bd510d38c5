"""Preparing a run: prepare(reference, targets, ...) checks the input and reads every mesh into a Job (names,
session ids and arrays, no Blender references, so it stays valid across undo while a worker runs). Touches nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import bpy
import numpy as np

from .. import core
from . import landmarks, mesh_io, results, roi
from .options import OutputOptions, make_settings
from .report import RoifmapError, require_mesh


@dataclass
class ExtraRoi:
    """A ROI of the reference after the first: refined on its own (sharing the pairwise stage) and written as
    OutputOptions.roi_outputs(name). triangles (R,) ids on the reference's triangles; vertices (N_0,) bool."""

    name: str
    triangles: np.ndarray
    vertices: np.ndarray


@dataclass
class Job:
    """Everything a run needs, read from Blender once: no Blender references, so it survives undo.

    names, uids, n_vertices : per shape, shape 0 the reference; uids are Object.session_uid
    shapes : (vertices (N_i, 3) world space, triangles (T_i, 3)) per shape
    roi_triangles : (R,) triangle ids on the reference; roi_vertices : (N_0,) bool, vertices of the ROI faces
    reference_colors : (N_0, 4) float32, the colormap the targets receive
    partial : per shape, whether it is matched as a partial scan (False for the reference); partial_source per shape:
              "reference", "set" (by the caller or the target list) or "detected" (core.partial.detect_partial);
              partial_detection : target name -> detect_partial's figures and reason (PartialDetection.as_dict),
              for every target, also those whose kind was set
    failed : targets left out before the run, name -> reason (their data are untouched, unless they share the
             mesh of a shape that is refined)
    cleaned : shape name -> the core's notes on what it cleans on that mesh before matching (core.mesh.clean_mesh);
              shapes with nothing to clean are absent
    reference_triangle_face : (T_0,) the reference polygon each of its triangles (shapes[0][1]) comes from
    landmarks : target name -> its landmark pairs the run uses, [reference vertex, target vertex] each (landmarks.py;
                pairs it cannot use are skipped, with a warning)
    """

    names: list[str]
    uids: list[int]
    n_vertices: list[int]
    shapes: list[tuple[np.ndarray, np.ndarray]]
    roi_triangles: np.ndarray
    roi_vertices: np.ndarray
    reference_colors: np.ndarray
    settings: object
    partial: list[bool]
    outputs: OutputOptions
    partial_source: list[str] = field(default_factory=list)
    partial_detection: dict[str, dict] = field(default_factory=dict)
    failed: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    cleaned: dict[str, list[str]] = field(default_factory=dict)
    reference_triangle_face: np.ndarray | None = None  # (T_0,) the polygon of each reference triangle
    roi_name: str = roi.DEFAULT_ROI
    extra_rois: list[ExtraRoi] = field(default_factory=list)
    landmarks: dict[str, list[list[int]]] = field(default_factory=dict)

    def shape_landmarks(self) -> dict[int, np.ndarray]:
        """{shape index i: (l, 2) int64 [reference vertex, vertex of shape i]} of the shapes with landmarks."""
        return {i: np.asarray(self.landmarks[name], dtype=np.int64).reshape(-1, 2)
                for i, name in enumerate(self.names) if name in self.landmarks}

    def stage(self, i: int) -> str:
        """The stage whose maps the outputs of shape i follow (the same for every shape: OutputOptions)."""
        return self.outputs.resolved_stage()

    @property
    def stages(self) -> list[str]:
        return [self.stage(i) for i in range(len(self.names))]


def clashes(obj, outputs: OutputOptions) -> list[str]:
    """Why each output of `outputs` may not be written on `obj` (empty: all may)."""
    found = (mesh_io.clash(obj, kind, name, overwrite=outputs.overwrite) for kind, name in outputs.entries())
    return [reason for reason in found if reason]


def prepare(reference, targets, *, settings=None, partial=None, outputs: OutputOptions | None = None) -> Job:
    """Check the input and read the geometry; changes nothing. RoifmapError on bad input.

    partial: which targets are partial scans: None (detect each: core.partial.detect_partial, from the meshes), one
    bool for all, one value per target, or {target name: value} (the others detected); a value is True, False, or
    None / "detect". A target set to full that looks partial is warned about, with the fix.

    The geometry is each object's base mesh (Edit Mode changes included), never the modifier result: the outputs
    live on the base mesh's vertices; the report says when modifiers change the vertex count or move the vertices.
    Targets whose output names are taken by data roifmap did not create, targets sharing their mesh with the
    reference or an earlier target (linked duplicates: one mesh, refined once), and targets the core cannot use
    even cleaned (core.mesh.clean_mesh refuses them) are left out (Job.failed) so the rest can run; the run is
    refused when none is left. Cleanable defects (duplicate and loose vertices, degenerate faces, extra islands)
    are cleaned by the core on a copy, as in core.refine_collection, and reported once per object (Job.cleaned).
    Each target's landmark pairs (landmarks.py) steer its match; a pair it cannot use is reported and skipped.
    """
    outputs = outputs or OutputOptions()
    outputs.check()
    require_mesh(reference, "reference")
    outputs = _with_roi_names(reference, outputs)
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
    choice = _partial_choices(targets, partial)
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
        elif reasons := clashes(obj, outputs):
            failed[obj.name] = "; ".join(reasons) + " (choose other output names, or allow overwriting)"
        else:
            first_user[obj.data.session_uid] = obj.name
            kept.append(obj)
    if outputs.write_reference:
        if reasons := clashes(reference, outputs):
            raise RoifmapError(f"{reference.name}: " + "; ".join(reasons))
    if not kept:
        raise RoifmapError("no target can be written: " + "; ".join(f"{n}: {r}" for n, r in failed.items()))
    shapes, tri_polys, cleaned = [], [], {}
    kinds, sources, detections = [], [], {}
    reference_figures = None
    for obj in [reference, *list(kept)]:
        vertices, triangles, tri_poly = mesh_io.mesh_arrays(obj)
        try:
            clean = core.mesh.clean_mesh(vertices, triangles, obj.name)
            figures = core.partial.boundary_figures(clean.vertices, clean.faces, clean=False)
            if obj == reference:
                reference_figures, part, source = figures, False, "reference"
            else:
                detection = core.partial.detect_partial(figures, reference_figures,
                                                        scale=settings.partial_scale or None, name=obj.name)
                part, source, warning = _kind(detection, choice[obj.name])
            _check_eigenpairs(clean, vertices, triangles, settings, part)
        except core.MeshError as exc:
            if obj == reference:
                raise RoifmapError(str(exc)) from exc
            failed[obj.name] = str(exc).removeprefix(f"{obj.name}: ")
            kept.remove(obj)
            continue
        if obj != reference:
            detections[obj.name] = detection.as_dict()
            warnings += [warning] if warning else []
        if clean.notes:
            cleaned[obj.name] = list(clean.notes)
        shapes.append((vertices, triangles))
        tri_polys.append(tri_poly)
        kinds.append(part)
        sources.append(source)
    if not kept:
        raise RoifmapError("no target can be refined: " + "; ".join(f"{n}: {r}" for n, r in failed.items()))
    listed = {reference.name, *(obj.name for obj in targets)}
    for obj in [reference, *kept]:
        warnings += _mesh_warnings(obj, listed)

    pairs, landmark_warnings = landmarks.run_landmarks(reference, kept)
    warnings += landmark_warnings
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
        partial=kinds,
        partial_source=sources,
        partial_detection=detections,
        outputs=outputs,
        failed=failed,
        warnings=warnings,
        cleaned=cleaned,
        reference_triangle_face=tri_polys[0],
        roi_name=(roi.roi_names(reference) or [roi.DEFAULT_ROI])[0],
        extra_rois=_extra_rois(reference, tri_polys[0], shapes[0][1], len(shapes[0][0])),
        landmarks={name: [list(p) for p in found] for name, found in pairs.items()},
    )


def _with_roi_names(reference, outputs: OutputOptions) -> OutputOptions:
    """`outputs` with the names of the reference's ROIs after the first (their outputs are checked and written
    with the others); RoifmapError for a ROI name that would make an output name too long."""
    names = roi.roi_names(reference)
    for name in names[1:]:
        roi.check_roi_name(name, outputs)
    outputs = replace(outputs, extra_rois=tuple(names[1:]))
    outputs.check()
    return outputs


def _extra_rois(reference, tri_poly: np.ndarray, triangles: np.ndarray, n_vertices: int) -> list[ExtraRoi]:
    """The reference's ROIs after the first, on its triangles; RoifmapError naming one that has no faces."""
    out = []
    for name, flags in roi.run_rois(reference)[1:]:
        if flags is None or not flags.any():
            raise RoifmapError(
                f"{reference.name}: ROI '{name}' has no faces; set it from selected faces or a vertex group, or "
                "remove it from the list"
            )
        tris = np.flatnonzero(flags[tri_poly]).astype(np.int64)
        vertices = np.zeros(n_vertices, dtype=bool)
        vertices[triangles[tris].ravel()] = True
        out.append(ExtraRoi(name, tris, vertices))
    return out


def _partial_choices(targets: list, partial) -> dict[str, bool | None]:
    """Target name -> True (partial), False (full) or None (detect), from prepare's `partial` argument."""
    names = [obj.name for obj in targets]
    if partial is None or isinstance(partial, bool):
        values = dict.fromkeys(names, partial)
    elif isinstance(partial, dict):
        if unknown := [name for name in partial if name not in names]:
            raise RoifmapError(f"partial names {', '.join(map(str, unknown))}, which is not a target")
        values = {name: partial.get(name) for name in names}
    else:
        partial = list(partial)
        if len(partial) != len(names):
            raise RoifmapError(f"partial takes one value per target ({len(names)}), got {len(partial)}")
        values = dict(zip(names, partial, strict=True))
    out = {}
    for name, value in values.items():
        if isinstance(value, str) and value.lower() == "detect":
            value = None
        if value is not None and not isinstance(value, bool):
            raise RoifmapError(f"partial for {name} must be True, False or 'detect', got {value!r}")
        out[name] = value
    return out


def _kind(detection, choice: bool | None) -> tuple[bool, str, str]:
    """(partial, "set" or "detected", warning or "") of a target from its choice (None: detect) and its
    `detection` (core.partial.PartialDetection): a target set to full that looks partial is warned about, with
    the fix."""
    if choice is None:
        return detection.partial, "detected", ""
    if detection.partial and not choice:
        return choice, "set", (f"{detection.reason}, but it is set to Full: set it to Partial or Detect, or its "
                               "full-shape match may carry the ROI to the wrong places")
    return choice, "set", ""


def _check_eigenpairs(clean, vertices: np.ndarray, triangles: np.ndarray, settings, part: bool) -> None:
    """MeshError, with the core's message, when the clean shape has too few vertices for the eigenpairs
    core.refine_collection computes on a shape of its kind. The mesh itself is never changed: the core matches a
    cleaned copy (`clean`, core.mesh.clean_mesh) and every vertex of the mesh gets results (a dropped vertex those
    of its nearest kept vertex)."""
    n_eigs = max(settings.partial_part_eigs if part else settings.n_eigs, settings.n_eigs)
    if n_eigs >= len(clean.vertices):  # the kind is known only after cleaning: ask again for the core's refusal
        core.mesh.clean_mesh(vertices, triangles, clean.name, n_eigs)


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
