"""Bench (issue 12): accuracy and time at scan resolutions, against the same collection unsubdivided.

The TOSCA cats of `tosca_5k` and each shared PFARM subject, their meshes midpoint-subdivided (each edge split at
its midpoint, each triangle into four) until every subdivided mesh has at least 25k vertices: the cats all of
them (5k -> 80k), a PFARM subject its cuts (933-9969 -> 25k-100k; the SMPL reference keeps its 6890 vertices).
The original vertices come first and keep their positions, so the `.vts` and `.map` truth still indexes them.
Each collection is refined twice in one run with default Settings(), unsubdivided and subdivided, the ROI the
one bench/collection.py uses (a ball of the same share of the reference's area around the same vertex).

Scores, on the truth rows only (every `--every`-th), geodesic on one reference mesh for both runs (the subdivided
one where the reference is subdivided: the unsubdivided run's images are its original vertices), / sqrt(area):
all-vertex and ROI errors (truth rows whose reference vertex lies in the unsubdivided ROI) of the pairwise,
groupwise and roi stages, mean over instances. Where the reference itself is subdivided (the cats) also the
subdivided run's errors with each image moved to the nearest original reference vertex: the unsubdivided run's
images can only be original vertices, so a truth row scores 0 there for any image within about half an original
edge, which the subdivided run's images (16 times denser) do not get; and the truth's own rounding floor
(`rounding_floor`: what a map exact at every true point scores against the vertex truth there).
Targets: the subdivided run's errors <= 1.05 x the unsubdivided run's (each stage, all and ROI); a subdivided
PFARM subject refined (spectra and the roi stage's maps included) in < 2 min. Printed, not asserted.

    .venv/bin/python bench/subdivided.py [--only cats|pfarm-13-2|pfarm-SPRING0028] [--every 4] [--json out.json]
"""

import argparse
import copy
import json
import os
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))

from bench.collection import load_cats, load_pfarm, run_ours  # noqa: E402
from core.evaluate import normalization_scale, pointwise_geodesic_error  # noqa: E402
from core.mesh import face_areas  # noqa: E402
from core.synthetic import ball_roi_faces, midpoint_subdivide  # noqa: E402

MIN_VERTICES = 25_000
ERROR_RATIO_TARGET = 1.05
PFARM_SECONDS_TARGET = 120.0
STAGES = ("pairwise", "groupwise", "roi")
COLLECTIONS = ("cats", "pfarm-13-2", "pfarm-SPRING0028")


def subdivided(shape):
    """shape subdivided until it has at least MIN_VERTICES vertices (unchanged if it has); (shape, times)."""
    (vertices, faces), times = shape, 0
    while len(vertices) < MIN_VERTICES:
        vertices, faces = midpoint_subdivide(vertices, faces)
        times += 1
    return (vertices, faces), times


def score(col, result, scoring_reference, roi_rows, every, method, snap=None):
    """{stage: {"all", "roi", "roi_exact"}}: mean over instances of the geodesic error on scoring_reference (V, F) /
    sqrt(area) of vertex_map(i, 0, stage) at the truth rows, and the share of ROI rows mapped onto their true vertex
    (error 0); roi_rows (N_0,) bool: the reference vertices whose rows count as ROI rows. Returned as
    {"plain": errors}, with snap (optional n) also "snapped": each image moved to the nearest of the reference's first
    n vertices (its original ones). Every (truth, image) pair of every stage, snapped ones included, goes to the
    geodesic solver at once, so that each truth vertex is solved once (its row cache holds 400 rows of an 80k-vertex
    mesh)."""
    V0, F0 = scoring_reference
    sqrt_area = normalization_scale(V0, F0, "sqrt_area")
    instances = [i for i in range(1, len(col.shapes)) if i not in result.failed]
    variants = ("plain",) if snap is None else ("plain", "snapped")
    originals = None if snap is None else cKDTree(V0[:snap])
    keys, truths, images = [], [], []
    for stage in STAGES:
        for i in instances:
            rows_i, truth_0 = (r[::every] for r in col.truth(i))
            image = result.vertex_map(i, 0, stage=stage)[rows_i]
            for variant in variants:
                keys.append((variant, stage, len(truth_0)))
                truths.append(truth_0)
                images.append(image if variant == "plain" else originals.query(V0[image])[1])
    dist = pointwise_geodesic_error(V0, F0, np.concatenate(images), np.concatenate(truths), normalize=None,
                                    method=method) / sqrt_area
    out = {variant: {stage: {"all": [], "roi": [], "roi_exact": []} for stage in STAGES} for variant in variants}
    start = 0
    for (variant, stage, m), truth_0 in zip(keys, truths, strict=True):
        d, inside = dist[start : start + m], roi_rows[truth_0]
        start += m
        out[variant][stage]["all"].append(float(d.mean()))
        if inside.any():
            out[variant][stage]["roi"].append(float(d[inside].mean()))
            out[variant][stage]["roi_exact"].append(float(np.mean(d[inside] == 0)))
    return {variant: {stage: {c: float(np.mean(v)) if v else None for c, v in columns.items()}
                      for stage, columns in out[variant].items()} for variant in variants}


def rounding_floor(vertices, faces, roi_faces, samples=200_000, seed=0):
    """{"all", "roi"}: the mean distance / sqrt(area) from area-uniform random points of the mesh (vertices (N, 3),
    faces (F, 3); of its faces roi_faces for "roi") to their nearest vertex. The `.vts` truth rounds each true image
    to a vertex of the unsubdivided reference, so a map that hits every true point on a much denser reference still
    scores about this against it, where the unsubdivided run scores 0 whenever it rounds the same way."""
    rng = np.random.default_rng(seed)
    tree, sqrt_area = cKDTree(vertices), normalization_scale(vertices, faces, "sqrt_area")
    out = {}
    for key, chosen in (("all", faces), ("roi", faces[roi_faces])):
        areas = face_areas(vertices, chosen)
        picked = vertices[chosen[rng.choice(len(chosen), samples, p=areas / areas.sum())]]
        u, v = rng.random((2, samples))
        flip = u + v > 1
        u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
        points = picked[:, 0] + u[:, None] * (picked[:, 1] - picked[:, 0]) + v[:, None] * (picked[:, 2] - picked[:, 0])
        out[key] = float(tree.query(points)[0].mean() / sqrt_area)
    return out


def run(col, every, method):
    """Both runs of one collection; its JSON record."""
    load_start = os.getloadavg()
    V0, F0 = col.shapes[0]
    roi_faces = ball_roi_faces(V0, F0, col.roi_center, col.roi_area)
    roi_rows = np.zeros(len(V0), dtype=bool)
    roi_rows[F0[roi_faces].ravel()] = True
    fine, times = zip(*(subdivided(s) if (i > 0 or not col.partial) else (s, 0) for i, s in enumerate(col.shapes)),
                      strict=True)
    scoring_reference = fine[0]
    print(f"\n== {col.key}: {len(col.shapes)} shapes; subdivided {', '.join(f'{len(s[0])}' for s in fine)} vertices "
          f"(from {', '.join(str(len(s[0])) for s in col.shapes)}); scored on the reference of "
          f"{len(scoring_reference[0])} vertices, every {every}-th truth row", flush=True)
    record = {"shapes": col.names, "subdivisions": list(times), "load_start": load_start,
              "vertices": {"unsubdivided": [len(s[0]) for s in col.shapes], "subdivided": [len(s[0]) for s in fine]}}
    for name, shapes in (("unsubdivided", col.shapes), ("subdivided", list(fine))):
        # the same collection (names, truth, ROI rule, settings) on these meshes
        variant = copy.copy(col)
        variant.shapes = shapes
        V, F = shapes[0]
        result, wall = run_ours(variant, ball_roi_faces(V, F, col.roi_center, col.roi_area), col.settings)
        # the unsubdivided run can only hit original vertices, where a truth row scores 0 for any image within half
        # an original edge; the same rounding of the subdivided run's images tells that apart from accuracy
        snap = len(V0) if name == "subdivided" and len(scoring_reference[0]) > len(V0) else None
        errors = score(variant, result, scoring_reference, roi_rows, every, method, snap)
        timings = {k: float(v) for k, v in result.diagnostics["timings"].items()}
        failed = {col.names[i]: reason for i, reason in result.failed.items()}
        record[name] = {"wall": wall, "timings": timings, "errors": errors["plain"], "failed": failed}
        if "snapped" in errors:
            record[name]["errors_snapped"] = errors["snapped"]
        print(f"{name}: {wall:.1f} s (" + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()) + ")", flush=True)
        for shape, reason in failed.items():
            print(f"  not refined: {shape}: {reason}", flush=True)
    record["load_end"] = os.getloadavg()
    targets = {}
    for stage in STAGES:
        for column in ("all", "roi"):
            coarse, fine_error = (record[run_name]["errors"][stage][column] for run_name in
                                  ("unsubdivided", "subdivided"))
            if coarse is None or fine_error is None:
                continue
            targets[f"{stage}_{column}"] = {"ratio": fine_error / coarse,
                                            "pass": bool(fine_error <= ERROR_RATIO_TARGET * coarse)}
    if col.partial:
        wall = record["subdivided"]["wall"]
        targets["time"] = {"seconds": wall, "pass": bool(wall < PFARM_SECONDS_TARGET)}
    record["targets"] = targets
    verdict = {True: "PASS", False: "FAIL"}
    print(f"{col.key}: errors / sqrt(area), unsubdivided -> subdivided (ratio)")
    for stage in STAGES:
        cells = []
        for column in ("all", "roi"):
            coarse, fine_error = (record[r]["errors"][stage][column] for r in ("unsubdivided", "subdivided"))
            cells.append(f"{column} {coarse:.4f} -> {fine_error:.4f}" if coarse is not None and fine_error is not None
                         else f"{column} -")
        print(f"  {stage:<10}" + "   ".join(cells))
    exact = [f"{r} " + " ".join(f"{stage} {record[r]['errors'][stage]['roi_exact']:.2f}" for stage in STAGES)
             for r in ("unsubdivided", "subdivided") if record[r]["errors"][STAGES[0]]["roi_exact"] is not None]
    if exact:
        print(f"{col.key}: share of ROI truth rows mapped exactly onto their true vertex: " + "; ".join(exact))
    snapped = record["subdivided"].get("errors_snapped")
    if snapped is not None:
        record["rounding_floor"] = floor = rounding_floor(V0, F0, roi_faces)
        print(f"{col.key}: the truth's own rounding (a surface point's mean distance to its nearest original reference "
              f"vertex / sqrt(area)): all {floor['all']:.5f}, ROI {floor['roi']:.5f}; what a map exact at every true "
              f"point scores against the vertex truth on the subdivided reference, not a target")
        print(f"{col.key}: the subdivided run's images snapped to the reference's original vertices (the unsubdivided "
              f"run's image set), not a target")
        for stage in STAGES:
            cells = []
            for column in ("all", "roi"):
                value, coarse = snapped[stage][column], record["unsubdivided"]["errors"][stage][column]
                if value is not None:
                    cells.append(f"{column} {value:.4f}" + (f" ({value / coarse:.3f} x)" if coarse else ""))
            print(f"  {stage:<10}" + "   ".join(cells))
    for key, t in targets.items():
        if key == "time":
            print(f"target {col.key}: subdivided run {t['seconds']:.0f} s < {PFARM_SECONDS_TARGET:.0f} s : "
                  f"{verdict[t['pass']]}")
        else:
            print(f"target {col.key}: {key} subdivided / unsubdivided = {t['ratio']:.3f} <= {ERROR_RATIO_TARGET} : "
                  f"{verdict[t['pass']]}")
    load = record["load_end"]
    print(f"load average at start / end: {' '.join(f'{x:.2f}' for x in load_start)} / "
          f"{' '.join(f'{x:.2f}' for x in load)}", flush=True)
    return record


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=REPO_ROOT.parent / "shared" / "data")
    parser.add_argument("--only", choices=COLLECTIONS, action="append")
    parser.add_argument("--every", type=int, default=4, help="score every n-th truth row")
    parser.add_argument("--geodesic", choices=("graph", "heat"), default="graph")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    loaders = {"cats": lambda: load_cats(args.data, 11), "pfarm-13-2": lambda: load_pfarm(args.data, "13-2"),
               "pfarm-SPRING0028": lambda: load_pfarm(args.data, "SPRING0028")}
    records = {}
    for key in args.only or COLLECTIONS:
        col = loaders[key]()
        if col is None:
            print(f"skipped: {key} not found in {args.data} (pass --data to point at the shared data)")
            continue
        records[key] = run(col, args.every, args.geodesic)
        if args.json:  # after each collection: a subdivided partial run can take long enough to be stopped
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(records, indent=1))
            print(f"wrote {args.json}", flush=True)


if __name__ == "__main__":
    main()
