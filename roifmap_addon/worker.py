"""Runs ``core.refine_collection`` for the add-on, in Blender's process or in a worker process.

No bpy here. :func:`solve` takes the core module as an argument and returns plain arrays; the add-on calls it
in-process for blocking runs, and the modal operator runs this file as a script in a separate Python
(``python -I worker.py JOB_DIR``), the way Blender's extension manager drives its own worker.

A job folder holds
  job.json     : sys_path (the parent's, for numpy, scipy and the extension's bundled wheels), core_dir,
                 core_package (the package name core has in Blender), cache_dir (or null), partial (one bool per
                 shape), names, settings (see :func:`settings_to_dict`), point_stages (the stage of each shape's
                 point map, or null)
  input.npz    : vertices_<i> (N_i, 3) float64, triangles_<i> (T_i, 3) int64, roi_triangles (R,) int64, and
                 roi_triangles_<k> for the ROIs after the first, named in job.json's extra_rois (each shape's maps
                 follow its entry of extra_stages), landmarks_<i> (l, 2) int64 for the shapes with landmark pairs
The worker writes
  messages.jsonl : one JSON object per line: {"progress": f, "message": s} while it runs, then one
                   {"status": "done" | "cancelled" | "error", ...}
  result.npz     : the arrays of :func:`solve` (written before the "done" line)
and stops at the next progress call once a file named ``cancel`` appears in the folder.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import json
import os
import sys
import tempfile
import traceback

import numpy as np

STAGES = ("initial", "pairwise", "groupwise", "roi")
CANCEL_FILE = "cancel"
MESSAGES_FILE = "messages.jsonl"
RESULT_FILE = "result.npz"
INPUT_FILE = "input.npz"
JOB_FILE = "job.json"
MAPS_FROM = 0.9  # share of the progress bar for refine_collection; the vertex maps take the rest


def settings_to_dict(settings) -> dict:
    """A JSON-able dict of a core.Settings (nested dataclasses become dicts)."""
    return dataclasses.asdict(settings)


def settings_from_dict(core, values: dict):
    """core.Settings from :func:`settings_to_dict` output; nested dataclass fields are rebuilt from their default's
    type, so the worker needs no knowledge of Settings' layout."""
    defaults = core.Settings()
    kwargs = {}
    for name, value in values.items():
        default = getattr(defaults, name)
        kwargs[name] = type(default)(**value) if dataclasses.is_dataclass(default) else value
    return core.Settings(**kwargs)


def _json_default(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return str(value)


def solve(core, shapes, roi_triangles, *, partial, settings, names, progress=None, point_stages=None,
          cache_dir=None, extra_rois=(), extra_stages=None, landmarks=None) -> dict:
    """Run core.refine_collection and flatten its result into the arrays the add-on writes.

    shapes : list of (vertices (N_i, 3) float64, triangles (T_i, 3) int64), shapes[0] the reference
    roi_triangles : (R,) int64 triangle ids on the reference
    partial : one bool, or one per shape (refine_collection's `partial`: False for the reference)
    Returns {"map_i0_<stage>_<i>": (N_i,) ids on the reference, "map_0i_<stage>_<i>": (N_0,) ids on shape i,
    "roi_function_<i>": (N_i,) float, "roi_mask_<i>": (N_i,) bool, "covered_<i>": (N_0,) bool (partial only),
    "diagnostics": 0-d str (JSON; with "confidence": {name: core.partial.map_confidence of the written map, its
    "verdict" and "reason"} for the partial shapes)} for every shape i >= 1 and stage in STAGES; roi_* also for
    i = 0. A shape the core could not refine (in diagnostics["failed"] with the reason) has no arrays.
    With `point_stages` (one of STAGES per shape: the stage its outputs follow), also the precise point maps from
    every shape to the reference at its own stage (result.point_map(i, 0, point_stages[i]); identity corners for
    i = 0): "point_face_<i>" (N_i,) ids of the reference's triangles (shapes[0][1]), "point_bary_<i>" (N_i, 3)
    barycentric weights, and "point_stages" (one str per shape). The confidence of a partial shape is that of
    the map of its point stage (else of its pairwise map).
    progress(fraction, message) sees the core's run up to MAPS_FROM and then the vertex maps, which the
    core computes when they are asked for (a nearest-neighbour search each: minutes on 50k-vertex shapes).
    cache_dir : optional folder whose "pairwise" subfolder keeps the pairwise stage's edges by content, so that
    a run with another ROI reuses them (diagnostics["pairwise_edges"] says which were cached).
    extra_rois : (name, (R_k,) triangle ids) of more ROIs of the reference, each refined by its own
    core.refine_collection with the same pairwise cache (a temporary folder when `cache_dir` is None), so the
    pairwise stage is computed once for all: "roi<k>_map_i0_<i>" (the vertex maps of shape i's entry of
    `extra_stages`, default "roi"),
    "roi<k>_roi_function_<i>", "roi<k>_roi_mask_<i>" for k = 1, 2, ... and "roi<k>_diagnostics" (JSON).
    landmarks : optional {shape index i: (l, 2) int [reference vertex, vertex of shape i]}, passed to every
    refine_collection as its landmarks {(0, i): (reference ids, ids on i)} (the same for every ROI, so the pairwise
    edges are shared).
    """
    report = progress or (lambda fraction, message: None)
    landmarks = {(0, i): (np.asarray(p)[:, 0], np.asarray(p)[:, 1]) for i, p in (landmarks or {}).items()} or None
    extra_rois = list(extra_rois)
    share = 1.0 / (1.0 + EXTRA_SHARE * len(extra_rois))  # of the progress bar, for the first ROI
    with _pairwise_cache(cache_dir, bool(extra_rois)) as cache:
        out = _solve_first(core, shapes, roi_triangles, partial=partial, settings=settings, names=names,
                           progress=lambda fraction, message: report(share * fraction, message),
                           point_stages=point_stages, cache=cache, landmarks=landmarks)
        for k, (name, triangles) in enumerate(extra_rois, start=1):
            start = share * (1.0 + EXTRA_SHARE * (k - 1))

            def step(fraction, message, start=start, name=name):
                report(start + share * EXTRA_SHARE * fraction, f"ROI '{name}': {message}")

            out.update(_solve_extra(core, shapes, triangles, k, partial=partial, settings=settings, names=names,
                                    progress=step, stages=extra_stages or ["roi"] * len(shapes), cache=cache,
                                    landmarks=landmarks))
    report(1.0, "done")
    return out


EXTRA_SHARE = 0.5  # the progress bar's share of a ROI after the first, against the first's (no pairwise stage)


@contextlib.contextmanager
def _pairwise_cache(cache_dir, shared: bool):
    """The folder that keeps the pairwise edges: cache_dir's "pairwise", else a temporary one when several ROIs
    share them in this run, else None."""
    if cache_dir:
        yield os.path.join(cache_dir, "pairwise")
    elif shared:
        with tempfile.TemporaryDirectory(prefix="roifmap_pairwise_") as folder:
            yield folder
    else:
        yield None


def _solve_first(core, shapes, roi_triangles, *, partial, settings, names, progress, point_stages, cache,
                 landmarks=None) -> dict:
    """The arrays of :func:`solve` for the first ROI (every stage's vertex maps, the point maps)."""
    report = progress
    result = core.refine_collection(
        shapes, roi_triangles, partial=partial, settings=settings, names=names,
        progress=lambda fraction, message: report(MAPS_FROM * fraction, message),
        cache=cache, landmarks=landmarks,
    )
    out = {"roi_function_0": np.asarray(result.roi_function(0)), "roi_mask_0": np.asarray(result.roi_mask(0))}
    confidence = {}  # partial shapes: name -> core.partial.map_confidence of the written map, with its verdict
    for i in range(1, len(shapes)):
        if i in result.failed:  # not refined (the diagnostics say why): no arrays, the others are written
            continue
        report(MAPS_FROM + (1 - MAPS_FROM) * (i - 1) / (len(shapes) - 1), f"vertex maps of {result.names[i]}")
        for stage in STAGES:
            out[f"map_i0_{stage}_{i}"] = np.asarray(result.vertex_map(i, 0, stage), dtype=np.int64)
            out[f"map_0i_{stage}_{i}"] = np.asarray(result.vertex_map(0, i, stage), dtype=np.int64)
        if point_stages is not None:
            faces, bary = result.point_map(i, 0, point_stages[i])
            out[f"point_face_{i}"], out[f"point_bary_{i}"] = np.asarray(faces, np.int64), np.asarray(bary, np.float64)
        out[f"roi_function_{i}"] = np.asarray(result.roi_function(i), dtype=np.float64)
        out[f"roi_mask_{i}"] = np.asarray(result.roi_mask(i), dtype=bool)
        covered = result.covered(i)
        if covered is not None:
            out[f"covered_{i}"] = np.asarray(covered, dtype=bool)
        if _is_partial(partial, i):
            stage = point_stages[i] if point_stages is not None else "pairwise"
            confidence[result.names[i]] = _confidence(core, shapes, i, out[f"map_i0_{stage}_{i}"], settings,
                                                      result.names, _pairwise_confidence(result, i, stage))
    if point_stages is not None:
        faces, bary = result.point_map(0, 0, point_stages[0])
        out["point_face_0"], out["point_bary_0"] = np.asarray(faces, np.int64), np.asarray(bary, np.float64)
        out["point_stages"] = np.array([str(stage) for stage in point_stages])
    out["diagnostics"] = np.array(json.dumps({**result.diagnostics, "confidence": confidence}, default=_json_default))
    return out


def _is_partial(partial, i: int) -> bool:
    """Whether shape i is a partial scan (`partial`: one bool or one per shape)."""
    return bool(partial[i]) if isinstance(partial, (list, tuple)) else bool(partial)


def _pairwise_confidence(result, i: int, stage: str) -> dict | None:
    """The confidence the core's partial match computed for the pairwise map i -> reference (its edge's
    diagnostics), when that is the written map; else None."""
    if stage != "pairwise":
        return None
    edge = next((e for e in result.diagnostics.get("pairwise_edges", []) if e["shapes"] == [i, 0]), None)
    return None if edge is None else edge.get("diagnostics", {}).get("confidence_info")


def _confidence(core, shapes, i: int, p2p_i0, settings, names, known: dict | None = None) -> dict:
    """The core's data-free confidence of the written map of partial shape i to the reference
    (core.partial.user_map_confidence; `known`: the one its match already computed for that map) with its verdict
    ("ok", "suspect", "failed") and the reason."""
    try:
        info = known or core.partial.user_map_confidence(shapes[i], shapes[0], p2p_i0, settings=settings,
                                                         names=(names[i], names[0]))
    except (ValueError, RuntimeError) as exc:  # the maps are written as they are; the report says it is unchecked
        return {"confidence": None, "verdict": "suspect", "reason": f"{names[i]}: its match could not be checked "
                f"({exc})"}
    verdict, reason = core.partial.confidence_verdict(info, settings, names[i])
    return {**info, "verdict": verdict, "reason": reason}


def _solve_extra(core, shapes, roi_triangles, k: int, *, partial, settings, names, progress, stages, cache,
                 landmarks=None) -> dict:
    """The arrays of ROI k (k >= 1) of :func:`solve`: each shape's vertex maps to the reference at its stage
    (`stages`, one per shape) and its ROI transfer, from its own refine_collection run (whose pairwise edges come
    from `cache`)."""
    result = core.refine_collection(
        shapes, np.asarray(roi_triangles, dtype=np.int64), partial=partial, settings=settings, names=names,
        progress=lambda fraction, message: progress(MAPS_FROM * fraction, message), cache=cache, landmarks=landmarks,
    )
    out = {}
    for i in range(1, len(shapes)):
        if i in result.failed:
            continue
        progress(MAPS_FROM + (1 - MAPS_FROM) * (i - 1) / (len(shapes) - 1), f"vertex maps of {result.names[i]}")
        out[f"roi{k}_map_i0_{i}"] = np.asarray(result.vertex_map(i, 0, stages[i]), dtype=np.int64)
        out[f"roi{k}_roi_function_{i}"] = np.asarray(result.roi_function(i), dtype=np.float64)
        out[f"roi{k}_roi_mask_{i}"] = np.asarray(result.roi_mask(i), dtype=bool)
    out[f"roi{k}_diagnostics"] = np.array(json.dumps(result.diagnostics, default=_json_default))
    return out


def _load_core(job: dict):
    """Import core from its folder under the package name it has in Blender, so its relative imports resolve."""
    name = job["core_package"]
    spec = importlib.util.spec_from_file_location(
        name, os.path.join(job["core_dir"], "__init__.py"), submodule_search_locations=[job["core_dir"]]
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def main(job_dir: str) -> int:
    with open(os.path.join(job_dir, JOB_FILE), encoding="utf-8") as fh:
        job = json.load(fh)
    # -I ignores PYTHONPATH, so the parent's path (numpy, scipy, bundled wheels) comes through the job file.
    sys.path[:0] = [p for p in job["sys_path"] if p not in sys.path]
    with open(os.path.join(job_dir, MESSAGES_FILE), "a", encoding="utf-8") as out:

        def send(**message):
            out.write(json.dumps(message) + "\n")
            out.flush()

        cancelled: tuple = ()
        try:
            core = _load_core(job)
            cancelled = (core.Cancelled,)
            if job.get("cache_dir"):
                core.spectra.set_disk_cache(job["cache_dir"])
            cancel_path = os.path.join(job_dir, CANCEL_FILE)

            def progress(fraction, message):
                if os.path.exists(cancel_path):
                    raise core.Cancelled("cancelled by the user")
                send(progress=float(fraction), message=str(message))

            with np.load(os.path.join(job_dir, INPUT_FILE), allow_pickle=False) as data:
                shapes = [(data[f"vertices_{i}"], data[f"triangles_{i}"]) for i in range(len(job["names"]))]
                roi = data["roi_triangles"]
                extra = [(name, data[f"roi_triangles_{k}"]) for k, name in enumerate(job.get("extra_rois", []), 1)]
                landmarks = {i: data[f"landmarks_{i}"] for i in range(len(shapes)) if f"landmarks_{i}" in data.files}
            arrays = solve(
                core,
                shapes,
                roi,
                partial=job["partial"],
                settings=settings_from_dict(core, job["settings"]),
                names=job["names"],
                progress=progress,
                point_stages=job.get("point_stages"),
                cache_dir=job.get("cache_dir"),
                extra_rois=extra,
                extra_stages=job.get("extra_stages"),
                landmarks=landmarks,
            )
            tmp = os.path.join(job_dir, "result.tmp.npz")
            np.savez(tmp, **arrays)
            os.replace(tmp, os.path.join(job_dir, RESULT_FILE))
            send(status="done")
            return 0
        except Exception as exc:  # the parent reports it; the traceback goes to stderr
            if isinstance(exc, cancelled):
                send(status="cancelled")
                return 0
            traceback.print_exc()
            send(status="error", error=f"{type(exc).__name__}: {exc}")
            return 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
