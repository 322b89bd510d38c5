"""Headless roifmap API: explicit objects in, Blender data out, synchronous. The operators call it too.

A run has three steps, which :func:`refine_and_transfer` chains for scripts:
  prepare(reference, targets, ...) -> Job    read and check everything; touches nothing            (job.py)
  solve(job, progress) -> arrays            core.refine_collection (in this process; the modal operator runs the
                                            same in a worker process through :class:`WorkerRun`)  (solver.py)
  apply(job, arrays) -> RunReport           write the outputs of every target, restore the mode   (writing.py)
Other entry points: set_roi_from_selection / set_roi_from_vertex_group / roi_faces / select_roi / clear_roi, and
the reference's named ROIs: roi_names / add_roi / rename_roi / remove_roi / active_roi / check_roi_name (roi.py:
every ROI is transferred in one run sharing the pairwise stage; the first writes the usual outputs, the others
'<output>.<name>'), transfer_attribute (transfer.py: carry any vertex group, point attribute or face data of the
reference through the refined maps, interpolated through the point maps, Replace / Add / Max / Mix), export_maps,
load_maps and loaded_maps (maps_io.py: the command line's maps.npz, out and in, to drive transfer_attribute),
clear_results, last_result and is_stale (writing.py: whether a target's mesh changed since its run),
show_colormap (with view_state, restore_view and showing, which put back what it changed) and contact_sheet
(qa.py); the outputs' names and the core's settings in options.py, RoifmapError and the reports in report.py;
landmark pairs picked by hand, stored on each target's mesh and passed to the run: add_landmark_pair (or
add_landmark_pair_from_selection in Edit Mode), landmark_pairs, landmark_reference, select_landmark,
remove_landmark_pair, clear_landmarks (landmarks.py).
Each target is matched as a full shape or a partial scan: prepare's `partial` sets it, or detects it from the mesh.

This module only gathers those names, so that ``from roifmap_addon import api`` is the one import scripts need.
Objects are named in every message. A Job holds names and session ids, never Blender objects, so it stays
valid across undo while a worker runs; outputs are written only to data roifmap created (mesh_io ownership)
unless ``overwrite`` is asked for.
"""

from __future__ import annotations

import time

from .. import core
from . import worker
from .job import Job, prepare
from .landmarks import (
    add_landmark_pair,
    add_landmark_pair_from_selection,
    clear_landmarks,
    landmark_pairs,
    landmark_reference,
    remove_landmark_pair,
    select_landmark,
)
from .maps_io import LoadedMaps, MapLink, export_maps, forget_loaded_maps, load_maps, loaded_maps
from .options import OUTPUT_STAGES, OutputOptions, make_settings
from .qa import contact_sheet, restore_view, show_colormap, showing, view_state
from .report import RoifmapError, RunReport, TargetReport
from .roi import (
    DEFAULT_ROI,
    active_roi,
    add_roi,
    check_roi_name,
    clear_roi,
    remove_roi,
    rename_roi,
    roi_faces,
    roi_names,
    select_roi,
    set_roi_from_selection,
    set_roi_from_vertex_group,
)
from .solver import CANCEL_GRACE_S, ROOT_PACKAGE, WorkerRun, cache_dir, solve
from .transfer import transfer_attribute
from .writing import RunResult, apply, clear_results, is_stale, last_result

__all__ = [
    "CANCEL_GRACE_S",
    "DEFAULT_ROI",
    "OUTPUT_STAGES",
    "ROOT_PACKAGE",
    "Job",
    "LoadedMaps",
    "MapLink",
    "OutputOptions",
    "RoifmapError",
    "RunReport",
    "RunResult",
    "TargetReport",
    "WorkerRun",
    "active_roi",
    "add_landmark_pair",
    "add_landmark_pair_from_selection",
    "add_roi",
    "apply",
    "cache_dir",
    "check_roi_name",
    "clear_landmarks",
    "clear_results",
    "clear_roi",
    "contact_sheet",
    "export_maps",
    "forget_loaded_maps",
    "is_stale",
    "landmark_pairs",
    "landmark_reference",
    "load_maps",
    "loaded_maps",
    "core",  # the core package (core.Cancelled, core.Settings) for scripts that have only api
    "last_result",
    "make_settings",
    "prepare",
    "refine_and_transfer",
    "remove_landmark_pair",
    "remove_roi",
    "rename_roi",
    "restore_view",
    "roi_faces",
    "roi_names",
    "select_landmark",
    "select_roi",
    "set_roi_from_selection",
    "set_roi_from_vertex_group",
    "show_colormap",
    "showing",
    "solve",
    "transfer_attribute",
    "view_state",
    "worker",  # the worker process's module (its file names), for tests
]


def refine_and_transfer(
    reference, targets, *, settings=None, partial=None, outputs: OutputOptions | None = None, progress=None
) -> RunReport:
    """Refine the correspondences of `reference` and `targets` (mesh objects) around each of the reference's stored
    ROIs (roi_names; they share the pairwise stage) and write the outputs (OutputOptions) on every shape. Blocking.
    settings: None, a dict of core.Settings overrides, or a core.Settings.
    partial: which targets are partial scans (holes, cut-offs, in any length unit): None (default) detects each from
    its mesh against the reference's (core.partial.detect_partial: the boundary a cut adds); True or False for
    every target; one value per target, in order; or {target name: value}, the others detected. A value is True,
    False, or None / "detect". The report and each run record say each target's kind and whether it was detected;
    a target set to False that looks partial gets a warning. With OutputOptions.stage "auto" every target's outputs
    follow the ROI stage.
    Each target's landmark pairs (landmark_pairs) steer its match, full or partial, and its run record lists those
    used; a pair whose vertex no longer exists is skipped with a warning naming the object.
    progress(fraction, message) may raise core.Cancelled to stop (nothing is written, the exception propagates)."""
    start = time.perf_counter()
    job = prepare(reference, targets, settings=settings, partial=partial, outputs=outputs)
    arrays = solve(job, progress)
    return apply(job, arrays, seconds=time.perf_counter() - start)
