"""Groupwise refinement of a collection with a region-of-interest focus: the seed paper's Algorithm 2.

``refine_collection`` reads as the chain, one stage module each: spectra (core.pairwise.prepare_shape) ->
pairwise maps on the network of paper Fig. 2 or on the user's initial maps (core.network) -> ROI transfer
and localized harmonics (core.roi) -> the groupwise and roi stages, a multiscale consistent refinement of
the network (core.groupwise; a partial collection's: the scans placed onto the reference together,
core.synchronize) -> a CollectionResult whose vertex maps come from the latent embeddings when
asked for (core.result). Every vertex map follows the API's rule: ``(i, j)`` is from shape i to shape j and
``vertex_map(i, j)[q]`` is the vertex of shape j matched to vertex q of shape i.
"""

from __future__ import annotations

import json
import time

import numpy as np

from .diskcache import DiskCache, content_key
from .executor import Failure, InProcess, Task
from .groupwise import consistent_stages
from .lmh import LocalHarmonics
from .mesh import MeshError, face_areas
from .network import (
    Member,
    check_initial_maps,
    compose,
    match_network,
    network_edges,
    reaching,
    reference_paths,
    refine_given,
    renumbered,
)
from .pairwise import prepare_shape, shape_sampling
from .result import STAGES, CollectionResult
from .roi import RoiError, band_size, faces_inside, reference_roi, shape_local_harmonics, transfer_roi
from .settings import Settings
from .spectra import SPECTRUM_VERSION
from .synchronize import placed_part, synchronized_stages

LAST_STAGES = ("pairwise", "groupwise", "roi")  # where refine_collection may stop


class Cancelled(Exception):
    """Raised by a progress callback to stop refine_collection; nothing is returned."""


def refine_collection(
    shapes,
    roi_faces,
    *,
    partial=False,
    initial_maps: dict | None = None,
    settings: Settings | None = None,
    progress=None,
    names=None,
    last_stage: str = "roi",
    runner=None,
    cache=None,
    landmarks: dict | None = None,
) -> CollectionResult:
    """Refine dense correspondences across a collection, most accurately on the reference's ROI.

    shapes : list of (vertices (N_i, 3), faces (F_i, 3)); shapes[0] is the reference (full). With
      ``partial=True`` the instances may be partial scans, in any length unit (each scan's scale against the
      reference is estimated, core.partial.estimate_part_scale); a list of one bool per shape (False for the
      reference) says which may be (the others are matched as full shapes).
    roi_faces : (f,) int face ids on shapes[0].
    initial_maps : optional {(i, j): (N_i,) int vertex ids on shape j}; replaces the automatic initial maps,
      and its keys define the network (a connected graph containing the reference).
    progress : optional callable(fraction in [0, 1], message); raising Cancelled inside it stops the run.
    names : optional list of shape names for messages (default "shape 0 (reference)", "shape 1", ...).
    last_stage : "roi" (everything), "groupwise" (stop after the groupwise stage, the global CCLB or in a partial
      collection the scans placed together: no ROI transfer, no localized harmonics) or "pairwise" (stop after the
      pairwise maps).
    runner : where the per-shape and per-edge tasks run (core.executor): this process by default, a Dask
      cluster with core.dask_runner.DaskRunner; the results are the same. Each item of ``shapes`` may then
      also be a handle of that runner (e.g. a future of a task that reads the mesh on a worker).
    cache : optional folder or core.diskcache.DiskCache keeping the automatic pairwise stage's edges by
      content (both meshes, the settings the stage reads): a rerun with another ROI or other groupwise
      settings reads them instead of matching again; diagnostics["pairwise_edges"] says, per matched pair,
      "cached", "computed" or "failed". Given initial_maps are always refined again.
    landmarks : optional {(0, i): (reference vertex ids (l,), their partners on shape i (l,))} (automatic initial
      maps): user-picked corresponding vertices. A full shape's fit uses them as descriptors and tries both
      orientations (a mirrored shape needs the orientation-reversing map; its pairs with other instances try both
      too); a partial scan is matched as it is or as its mirror image, whichever they agree with, by a RANSAC whose
      hypotheses hold them (core.partial.match_partial; its partial pairs with other instances take the orientation
      their pairs with the reference give). Every stage's maps between the two shapes send each landmark to its
      partner.
    Returns a CollectionResult.
    """
    settings = settings or Settings()
    if last_stage not in LAST_STAGES:
        raise ValueError(f"last_stage must be one of {LAST_STAGES}, got {last_stage!r}")
    report = _Progress(progress)
    if not isinstance(shapes, (list, tuple)) or len(shapes) < 2:
        raise ValueError("refine_collection needs a list of at least two (vertices, faces) shapes: a reference "
                         "and one instance")
    n = len(shapes)
    names = _shape_names(names, n)
    parts = _partial_flags(partial, names)
    partial = any(parts)
    timings: dict[str, float] = {}
    warnings: list[str] = []

    t = time.perf_counter()
    runner = runner or InProcess()
    disk = _disk_cache(cache)
    handles = [runner.share(shape, f"mesh-{i}") for i, shape in enumerate(shapes)]
    tasks = [Task(prepare_task, (handles[i], names[i], settings, _eigs(settings, parts[i])), f"shape-{i}",
                  f"spectrum of {names[i]}") for i in range(n)]
    prepared_handles = runner.run(tasks, lambda count, total, label: report(0.15 * count / total, label))
    prepared, failed = {}, {}
    for i, value in enumerate(runner.fetch(prepared_handles)):
        if isinstance(value, Failure):
            if i == 0:
                raise MeshError(value.reason)  # without the reference there is nothing to refine
            failed[i] = value.reason
            continue
        prepared[i] = value
        warnings.extend(value[0].notes)
    area_0 = prepared[0][1].scale ** 2
    members = {
        i: Member(names[i], c.vertices, c.faces, c.report, spec, (spec.scale**2 / area_0) if parts[i] else 1.0,
                  sampling)
        for i, (c, spec, sampling) in prepared.items()
    }
    cleans = {i: c for i, (c, _, _) in prepared.items()}
    prepared_handles = {i: prepared_handles[i] for i in prepared}
    roi_0 = reference_roi(roi_faces, members[0], cleans[0])
    pair_landmarks = _clean_landmarks(landmarks, cleans, names, initial_maps is not None)
    timings["spectra"] = time.perf_counter() - t

    t = time.perf_counter()
    if initial_maps is None:
        edges = [(i, j) for i, j in network_edges(n) if i in members and j in members]
        initial, refined, covered, edge_info = match_network(members, prepared_handles, edges, parts, settings,
                                                             runner, report, warnings, disk,
                                                             pair_landmarks)
    else:
        edge_info = {}
        initial = check_initial_maps(initial_maps, members, cleans, n, failed, warnings)
        refined, covered = refine_given(initial, members, prepared_handles, parts, settings, runner, report,
                                        warnings)
    timings["pairwise"] = time.perf_counter() - t
    for i in sorted(set(members) - reaching(list(refined), 0)):
        failed[i] = "no successful vertex map joins it to the reference (see the warnings)"
    if len(failed) == n - 1:
        raise ValueError("no instance could be refined: " + "; ".join(f"{names[i]}: {r}" for i, r in failed.items()))
    # from here on shapes are numbered by position among those refined
    order = [i for i in range(n) if i not in failed]
    position = {i: p for p, i in enumerate(order)}
    members = [members[i] for i in order]
    cleans = [cleans[i] for i in order]
    names_in = [names[i] for i in order]
    initial, refined = renumbered(initial, position), refined.renumbered(position)
    covered = {position[i]: c for i, c in covered.items() if i in position}
    edges = sorted(refined)
    paths = reference_paths(edges, len(order))
    n = len(order)

    roi_masks, roi_functions, local, shape_diag = [roi_0], [roi_0.astype(np.float64)], [], []
    if last_stage == "roi":
        t = time.perf_counter()
        report(0.75, "ROI transfer")
        roi_masks, roi_functions = transfer_roi(roi_0, members, refined, paths, settings, warnings, names_in)
        timings["roi_transfer"] = time.perf_counter() - t

        # a partial collection's roi stage weighs the ROI carried to each scan (core.synchronize); the localized
        # harmonics are the full shapes' roi stage's
        t = time.perf_counter()
        if partial:
            found = [(None, {"lmh": None})] * n
        else:
            tasks = [Task(lmh_task, (prepared_handles[order[i]], names_in[i], roi_masks[i], settings,
                                     band_size(member, members[0], settings.lmh_complement)), f"lmh-{order[i]}",
                          f"localized harmonics on {names_in[i]}") for i, member in enumerate(members)]
            lmh_handles = runner.run(tasks, lambda count, total, label: report(0.78 + 0.1 * count / total, label))
            found = runner.fetch(lmh_handles)
        for i, (harmonics, info) in enumerate(found):
            info = dict(info)
            warnings.extend(info.pop("warnings", []))
            local.append(harmonics)
            member = members[i]
            info["roi_area"] = float(face_areas(member.vertices, member.faces)[faces_inside(member.faces,
                                                                                              roi_masks[i])].sum())
            info["roi_vertices"] = int(roi_masks[i].sum())
            if covered.get(i) is not None:
                fraction = float((covered[i] & roi_0).sum() / roi_0.sum())
                info["roi_covered_fraction"] = fraction
                if fraction < 0.5:
                    warnings.append(f"{names_in[i]}: this scan covers only {100 * fraction:.0f} % of the ROI")
            shape_diag.append(info)
        if not partial:
            timings["lmh"] = time.perf_counter() - t

    embeddings, global_cclb, local_cclb, groupwise_status, roi_start = {}, None, None, None, None
    # a partial scan matched to the reference: placed onto it by its pairwise map (the pairwise point maps project
    # it there), and by the groupwise stages together with the other scans (core.synchronize)
    scales = {i: edge_info.get((order[i], 0), {}).get("diagnostics", {}).get("scale", 1.0) for i in range(1, n)}
    placed_scans = [i > 0 and parts[order[i]] and (i, 0) in refined and covered.get(i) is not None for i in range(n)]
    placed = [placed_part(members[i], members[0], refined[(i, 0)], scales[i]) if placed_scans[i] else None
              for i in range(n)]
    trusted: dict = {}
    synchronization = None
    if last_stage != "pairwise" and partial:
        t = time.perf_counter()
        report(0.9, "scans placed together")
        to_reference = {(i, 0): refined[(i, 0)] if (i, 0) in refined else compose(refined, paths[(i, 0)], members[i].n)
                        for i in range(1, n)}
        synced = synchronized_stages(members, to_reference, placed_scans, scales, settings, last_stage,
                                     roi_functions if last_stage == "roi" else None,
                                     lambda f, m: report(0.9 + 0.1 * f, m))
        embeddings, trusted = synced.embeddings, synced.trusted
        if sum(placed_scans) > 1 and not synced.overlaps:
            warnings.append("no two scans overlap: the groupwise stages place each scan onto the reference alone")
        synchronization = {"overlaps": [{"shapes": [order[a], order[b]], "vertices": count}
                                        for a, b, count in synced.overlaps],
                           "kept": {stage: {names_in[i]: float(keep.mean()) for i, keep in enumerate(kept)
                                            if keep is not None} for stage, kept in trusted.items()}}
        groupwise_status = "computed"
        timings["synchronization"] = time.perf_counter() - t
    elif last_stage != "pairwise":
        t = time.perf_counter()
        report(0.9, "consistent refinement")
        # given initial maps are not cached: neither is what follows from them
        cached = disk is not None and initial_maps is None
        key = _groupwise_key(members, names_in, [parts[i] for i in order], pair_landmarks, settings) if cached else None
        held = None if key is None else disk.load(key)
        mass_0 = members[0].spectrum.mass
        roi_share = float(mass_0[roi_0].sum() / mass_0.sum())
        stages = consistent_stages(members, refined, local, settings, last_stage, roi_share, warnings,
                                   lambda f, m: report(0.9 + 0.1 * f, m),
                                   None if held is None else [held[f"Y_{i}"] for i in range(n)])
        embeddings, local_cclb, roi_start = stages.embeddings, stages.local_cclb, stages.roi_start
        if held is None:
            global_cclb = _cclb_diagnostics(stages.cclb)
            if key is not None:
                disk.store(key, {"cclb": np.array(json.dumps(global_cclb)),
                                 **{f"Y_{i}": y for i, y in enumerate(stages.global_latent)}})
        else:
            global_cclb = json.loads(str(held["cclb"]))
        groupwise_status = "computed" if held is None else "cached"
        timings["cclb"] = time.perf_counter() - t
    report(1.0, "done")

    diagnostics = {
        "timings": timings,
        "warnings": warnings,
        "failed": {names[i]: reason for i, reason in failed.items()},
        "shapes": shape_diag,
        "global_cclb": global_cclb,
        "local_cclb": None if local_cclb is None else _cclb_diagnostics(local_cclb),
        "settings": settings.as_dict(),
        "last_stage": last_stage,
        "pairwise_edges": [{"shapes": [a, b], **e} for (a, b), e in sorted(edge_info.items())],
        "groupwise_stage": groupwise_status,
        "roi_start": roi_start,
        "synchronization": synchronization,
    }
    return CollectionResult(
        names=names,
        edges=[(order[i], order[j]) for i, j in edges],
        failed=failed,
        diagnostics=diagnostics,
        _order=order,
        _maps={"initial": dict(initial), "pairwise": refined, "groupwise": {}, "roi": {}},
        _roi_masks=roi_masks,
        _roi_functions=roi_functions,
        _covered=[None] + [covered.get(i) for i in range(1, n)],
        _trusted=trusted,
        _placed=placed,
        _landmarks={key: value for (i, _), (ids_i, ids_0) in pair_landmarks.items() if i in position
                    for key, value in (((position[i], 0), (ids_i, ids_0)), ((0, position[i]), (ids_0, ids_i)))},
        _embeddings=embeddings,
        _cleans=cleans,
        _paths=paths,
        _last_stage=last_stage,
        _searches=[None if m.sampling is None else m.sampling.search for m in members],
    )


def prepare_task(shape, name: str, settings: Settings, n_eigs: int):
    """(CleanMesh, Spectrum, core.pairwise.Sampling) of one input shape, or Failure when it is not a usable mesh
    (MeshError)."""
    try:
        clean, spec = prepare_shape(shape, name, settings, n_eigs)
    except MeshError as exc:
        return Failure(str(exc))
    return clean, spec, shape_sampling(clean.vertices, clean.faces, spec.mass, settings)


def lmh_task(prepared, name: str, roi: np.ndarray, settings: Settings, k_global: int) -> tuple[LocalHarmonics | None,
                                                                                                  dict]:
    """core.roi.shape_local_harmonics of one prepared shape (its ratio plays no part there)."""
    clean, spec, _ = prepared
    return shape_local_harmonics(Member(name, clean.vertices, clean.faces, clean.report, spec, 1.0), roi, settings,
                                 k_global)


def _partial_flags(partial, names) -> list[bool]:
    """One bool per shape from refine_collection's ``partial`` (a bool for every instance, or one per shape)."""
    if isinstance(partial, (bool, np.bool_)):
        return [False] + [bool(partial)] * (len(names) - 1)
    flags = list(partial)
    if len(flags) != len(names) or not all(isinstance(f, (bool, np.bool_)) for f in flags):
        raise ValueError(f"partial: expected True/False or a list of {len(names)} bools (one per shape), got "
                         f"{partial!r}")
    if flags[0]:
        raise ValueError(f"partial: {names[0]} is the reference, which must be a full shape")
    return [bool(f) for f in flags]


def _clean_landmarks(landmarks, cleans, names, given_maps: bool) -> dict:
    """{(i, 0): (ids on clean shape i, ids on the clean reference)} from the user's {(0, i): (ids on the
    reference, ids on shape i)}, checked (landmarks of a failed shape are left out with it)."""
    if not landmarks:
        return {}
    if given_maps:
        raise ValueError("landmarks steer the automatic initial maps: they cannot be combined with initial_maps")
    out = {}
    for key, value in landmarks.items():
        if not (isinstance(key, tuple) and len(key) == 2 and key[0] == 0 and isinstance(key[1], (int, np.integer))
                and 0 < key[1] < len(names)):
            raise ValueError(f"landmarks: keys must be (0, i) with i an instance index in [1, {len(names)}), got "
                             f"{key!r}")
        i = int(key[1])
        try:
            ids_0, ids_i = (np.asarray(v) for v in value)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"landmarks[{key}]: expected (reference vertex ids, vertex ids on {names[i]})") from exc
        if ids_0.shape != ids_i.shape or ids_0.ndim != 1 or not len(ids_0) or not (
                np.issubdtype(ids_0.dtype, np.integer) and np.issubdtype(ids_i.dtype, np.integer)):
            raise ValueError(f"landmarks[{key}]: expected two 1-D integer arrays of one length, got {ids_0.shape} and "
                             f"{ids_i.shape}")
        if i not in cleans:
            continue
        for ids, x in ((ids_0, 0), (ids_i, i)):
            if ids.min() < 0 or ids.max() >= len(cleans[x].from_user):
                raise ValueError(f"landmarks[{key}]: vertex ids of {names[x]} must lie in [0, "
                                 f"{len(cleans[x].from_user)})")
        out[(i, 0)] = (cleans[i].from_user[ids_i], cleans[0].from_user[ids_0])
    return out


# the settings a full collection's groupwise stage does not read (the roi stage's, a partial collection's): a rerun
# that changes them (or the ROI) reuses it
_ROI_SETTINGS = ("roi_", "lmh_", "latent_beta", "partial_trust_tol", "sync_")
_GROUPWISE_CACHE_VERSION = "groupwise-1"


def _groupwise_key(members, names, parts, landmarks, settings: Settings) -> str:
    """What the groupwise stage's latent bases depend on: the refined shapes, their kinds, the landmarks and every
    setting but the roi stage's (the pairwise maps follow from these)."""
    relevant = {k: v for k, v in settings.as_dict().items() if not k.startswith(_ROI_SETTINGS)}
    meshes = [x for m in members for x in (m.vertices, m.faces)]
    return content_key(_GROUPWISE_CACHE_VERSION, SPECTRUM_VERSION, *names, *meshes, parts, sorted(relevant.items()),
                       *(x for key in sorted(landmarks) for x in (key, *landmarks[key])))


def _disk_cache(cache) -> DiskCache | None:
    return cache if cache is None or isinstance(cache, DiskCache) else DiskCache(cache)


def _eigs(settings: Settings, part: bool) -> int:
    return max(settings.partial_part_eigs if part else settings.n_eigs, settings.n_eigs)


class _Progress:
    """Calls the user's progress callback; a Cancelled it raises propagates untouched."""

    def __init__(self, callback):
        if callback is not None and not callable(callback):
            raise TypeError(f"progress must be callable(fraction, message), got {type(callback).__name__}")
        self.callback = callback

    def __call__(self, fraction: float, message: str) -> None:
        if self.callback is not None:
            self.callback(float(min(max(fraction, 0.0), 1.0)), message)


def _shape_names(names, n: int) -> list[str]:
    if names is None:
        return ["shape 0 (reference)"] + [f"shape {i}" for i in range(1, n)]
    names = [str(x) for x in names]
    if len(names) != n:
        raise ValueError(f"names: expected {n} names, one per shape, got {len(names)}")
    return names


def _cclb_diagnostics(cclb) -> dict:
    norms = np.asarray(cclb.column_norms)
    return {
        "nu": np.asarray(cclb.nu).tolist(),
        "W_evals": np.asarray(cclb.W_evals).tolist(),
        "column_norm_min": norms.min(axis=0).tolist(),
        "column_norm_max": norms.max(axis=0).tolist(),
        "weights": {f"{i}->{j}": float(w) for (i, j), w in cclb.weights.items()},
        "cycle_costs": {"->".join(map(str, c)): float(v) for c, v in cclb.cycle_costs.items()},
    }


__all__ = ["Cancelled", "CollectionResult", "RoiError", "STAGES", "network_edges", "refine_collection"]
