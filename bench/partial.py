"""Bench: partial-to-full matching on PFARM (`pfarm_partial`), ours against pyFM and a spatial baseline.

Every partial scan a = `cut-k--SUBJECT` (two subjects, five cuts each) is matched to the full SMPL shape
b = `smpl-base-neutro` (6890 vertices). The map part -> full (`x_ab[q]` = vertex of b matched to vertex
q of a) is scored against the `.map` truth by `core.evaluate.mean_geodesic_error`: mean over all part
vertices of the geodesic distance on b, divided by sqrt(area(b)). Methods:

- ours, `match_pair(a, b, partial=True)` with the default `Settings()` (SHOT nearest neighbours, then the
  extrinsic refinement: RANSAC rigid alignment, ICP, spectral deformation, nearest vertices); the paper's
  chain `Settings(partial_init="fspm", partial_refine="spectral")` (FSPM initial map, then Bidirectional
  Partial ZoomOut); and `Settings(partial_init="descriptor_nn", partial_refine="spectral")` (SHOT nearest
  neighbours + partial ZoomOut, then Alg. 1); both initial and refined maps. Each run starts with a cold
  spectrum cache, so its time is end to end.
- pyFM's full-shape pipeline (bench.pairwise.run_pyfm: WKS 100 / step 5, K = 35 fit, weights
  1 / 0.1 / 1 / 1, ZoomOut 35 -> 100), the peer baseline; it knows nothing of partiality.
- spatial: both shapes centred on their area-weighted centroid, then the nearest vertex of b to each
  vertex of a (what Blender's Data Transfer modifier gives, "nearest vertex" after aligning origins).

Targets, on each subject: our refined mean error (default settings) <= 0.15 (aim 0.10) and below the
mean of our initial map, of FSPM's initial map (or the descriptor_nn fallback where FSPM fails its sanity
check), of pyFM's (refined) map and of the spatial map; and one pair of about 5k / 7k vertices (the cut closest to
5000 vertices against the full shape) end to end in < 20 s. A cut on which our pipeline raises is
reported with its error and fails its subject's targets. Figures are printed,
not asserted; the exit status is 0 either way.

    .venv/bin/python bench/partial.py [--data-dir ../shared/data] [--cuts cut-1--13-2 ...] [--json out.json]
"""

import argparse
import importlib.metadata
import json
import os
import sys
import time
import traceback
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))

from bench.datasets import DEFAULT_DATA_DIR, PFARM_FULL, load_pfarm_cut, pfarm_cuts, read_off, skip_if_missing  # noqa: E402
from bench.pairwise import run_pyfm  # noqa: E402
from core import Settings, match_pair  # noqa: E402
from core.evaluate import mean_geodesic_error, normalization_scale  # noqa: E402
from core.mesh import face_areas  # noqa: E402
from core.spectra import clear_cache  # noqa: E402

ERROR_TARGET = 0.15
ERROR_AIM = 0.10
TIME_TARGET = 20.0
TIMED_PAIR_VERTICES = 5000
PYFM_ZOOMOUT_STEP = 5

OURS = (
    ("ours", "ours (default)", {}),
    ("ours_fspm", "ours (FSPM+Alg.1)", {"partial_init": "fspm", "partial_refine": "spectral"}),
    ("ours_dnn", "ours (dNN+Alg.1)", {"partial_init": "descriptor_nn", "partial_refine": "spectral"}),
)
# (key, label, whether the method has an initial and a refined map)
METHODS = (
    ("ours", "ours default", True),
    ("ours_fspm", "ours FSPM", True),
    ("ours_dnn", "ours descr-NN", True),
    ("pyfm", "pyFM", True),
    ("spatial", "spatial NN", False),
)


def cut_name(cut, subject):
    return f"cut-{cut}--{subject}"


def area_centroid(vertices, faces):
    """(3,) the surface's area-weighted centroid (face centroids weighted by face area)."""
    areas = face_areas(vertices, faces)
    return (areas[:, None] * vertices[faces].mean(axis=1)).sum(axis=0) / areas.sum()


def spatial_map(shape_a, shape_b):
    """(N_a,) int: the nearest vertex of b to each vertex of a, both shapes centred on their centroid."""
    (V_a, F_a), (V_b, F_b) = shape_a, shape_b
    _, x_ab = cKDTree(V_b - area_centroid(V_b, F_b)).query(V_a - area_centroid(V_a, F_a))
    return x_ab.astype(np.int64)


def _jsonable(value):
    """Diagnostics hold numpy scalars and tuples; JSON wants plain values."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def run_ours(shape_a, shape_b, overrides, names):
    """One cold `match_pair(..., partial=True)`; returns (maps (initial, refined), record) or (None, record)."""
    clear_cache()
    t = time.perf_counter()
    try:
        res = match_pair(shape_a, shape_b, partial=True, settings=Settings(**overrides), names=names)
    except Exception as err:  # the bench goes on with the next method and cut, reporting the failure
        return None, {"error": f"{type(err).__name__}: {err}", "traceback": traceback.format_exc()}
    wall = time.perf_counter() - t
    record = {
        "seconds": wall,
        "timings": dict(res.timings),
        "warnings": list(res.warnings),
        "diagnostics": _jsonable(res.diagnostics),
        "covered_b_fraction": float(np.mean(res.covered_b)) if res.covered_b is not None else None,
    }
    return (res.initial_ab, res.refined_ab), record


def run_cut(pfarm_dir, cut, subject, shape_b, method):
    """All runs and scores of one cut against the full shape; returns its JSON record."""
    V_b, F_b = shape_b
    name = cut_name(cut, subject)
    V_a, F_a, truth_ab = load_pfarm_cut(pfarm_dir, cut, subject, len(V_b))
    shape_a = (V_a, F_a)
    record = {
        "cut": cut,
        "subject": subject,
        "name": name,
        "n_vertices": len(V_a),
        "area_ratio": float(face_areas(V_a, F_a).sum() / face_areas(V_b, F_b).sum()),
    }

    maps = {}
    for key, _, overrides in OURS:
        maps[key], record[key] = run_ours(shape_a, shape_b, overrides, (name, PFARM_FULL))
    t = time.perf_counter()
    try:
        initial, refined, timings = run_pyfm(shape_a, shape_b, PYFM_ZOOMOUT_STEP)
        maps["pyfm"] = (initial, refined)
        record["pyfm"] = {"seconds": time.perf_counter() - t, "timings": timings}
    except Exception as err:  # pyFM is a baseline: its failure is reported, not fatal
        maps["pyfm"] = None
        record["pyfm"] = {"error": f"{type(err).__name__}: {err}", "traceback": traceback.format_exc()}
    t = time.perf_counter()
    maps["spatial"] = (spatial_map(shape_a, shape_b),)
    record["spatial"] = {"seconds": time.perf_counter() - t}

    t = time.perf_counter()
    for key, _, two_maps in METHODS:
        if maps[key] is None:
            continue
        errors = [mean_geodesic_error(V_b, F_b, p2p, truth_ab, method=method) for p2p in maps[key]]
        if two_maps:
            record[key]["initial"], record[key]["refined"] = errors
        else:
            record[key]["refined"] = errors[0]
    record["evaluate_seconds"] = time.perf_counter() - t
    return record


def summarize(records, subjects):
    """Per-subject means of every method's errors and the targets."""
    summary, targets = {}, {}
    for subject in subjects:
        recs = [r for r in records if r["subject"] == subject]
        means = {}
        for key, _, two_maps in METHODS:
            ok = [r[key] for r in recs if "error" not in r[key]]
            means[key] = {
                "cuts": len(ok),
                "failed_cuts": [r["name"] for r in recs if "error" in r[key]],
                "refined": float(np.mean([o["refined"] for o in ok])) if ok else None,
                "seconds_per_pair": float(np.mean([o["seconds"] for o in ok])) if ok else None,
            }
            if two_maps:
                means[key]["initial"] = float(np.mean([o["initial"] for o in ok])) if ok else None
        summary[subject] = means
        ours = means["ours"]
        fspm_cuts = [
            r["name"]
            for r in recs
            if "error" not in r["ours_fspm"] and r["ours_fspm"]["diagnostics"].get("initialiser") == "fspm"
        ]
        complete = not ours["failed_cuts"] and ours["cuts"] > 0
        refined = ours["refined"]
        rivals = {
            "initial": ours["initial"],
            "fspm_initial": means["ours_fspm"]["initial"],
            "pyfm": means["pyfm"]["refined"],
            "spatial": means["spatial"]["refined"],
        }
        checks = {"error_target": complete and refined <= ERROR_TARGET}
        for rival, value in rivals.items():
            checks[f"below_{rival}"] = complete and value is not None and refined < value
        targets[subject] = {
            "refined": refined,
            "target": ERROR_TARGET,
            "aim": ERROR_AIM,
            "aim_reached": bool(complete and refined <= ERROR_AIM),
            "rivals": rivals,
            "checks": {k: bool(v) for k, v in checks.items()},
            "pass": bool(all(checks.values())),
            "fspm_initialiser_cuts": fspm_cuts,
        }
    return summary, targets


def _fmt(value, width=9, digits=4):
    return f"{value:>{width}.{digits}f}" if value is not None else f"{'-':>{width}}"


def print_report(records, summary, targets, bbox_factor, timed):
    verdict = {True: "PASS", False: "FAIL"}
    print()
    print("Mean geodesic error part -> full, geodesic on the full shape / sqrt(area(full)); init / refined")
    print("(ours FSPM: '+' = FSPM failed its sanity check, the initial map is descriptor_nn's fallback)")
    header = f"{'cut':<20}{'N':>6}{'area':>6}" + "".join(
        f"{label:>20}" if two else f"{label:>11}" for _, label, two in METHODS
    )
    print(header)
    for subject in summary:
        for rec in (r for r in records if r["subject"] == subject):
            line = f"{rec['name']:<20}{rec['n_vertices']:>6}{rec['area_ratio']:>6.2f}"
            for key, _, two in METHODS:
                r = rec[key]
                if "error" in r:
                    line += f"{'raised':>20}" if two else f"{'raised':>11}"
                    continue
                mark = " "
                if key == "ours_fspm" and r["diagnostics"].get("initialiser") != "fspm":
                    mark = "+"
                line += f"{r['initial']:>10.4f}{r['refined']:>9.4f}{mark}" if two else f"{r['refined']:>11.4f}"
            print(line)
        means = summary[subject]
        line = f"{'mean ' + subject:<32}"
        for key, _, two in METHODS:
            m = means[key]
            line += (_fmt(m["initial"], 10) + _fmt(m["refined"]) + " ") if two else _fmt(m["refined"], 11)
        print(line)
        line = f"{'  in % bbox diag.':<32}"
        for key, _, two in METHODS:
            m = means[key]
            pct = [
                None if v is None else v * bbox_factor
                for v in ((m["initial"], m["refined"]) if two else (m["refined"],))
            ]
            line += (_fmt(pct[0], 10) + _fmt(pct[1]) + " ") if two else _fmt(pct[0], 11)
        print(line)
        print()

    print("Errors raised:")
    errors = [(rec["name"], key, rec[key]["error"]) for rec in records for key, _, _ in METHODS if "error" in rec[key]]
    for name, key, err in errors:
        print(f"  {name} {key}: {err}")
    if not errors:
        print("  none")
    print()
    print("Diagnostics of ours (default / FSPM + Alg. 1 / descriptor_nn + Alg. 1):")
    for rec in records:
        for key, label, _ in OURS:
            r = rec[key]
            if "error" in r:
                continue
            d = r["diagnostics"]
            fspm = ""
            if "fspm_ok" in d:
                fspm = f" FSPM ok={d['fspm_ok']} ({d.get('fspm_reason', '')}), FSPM rank {d.get('fspm_rank')};"
            print(
                f"  {rec['name']:<18} {label:<17} init={d.get('initialiser')};{fspm} rank {d.get('rank')}, "
                f"slope {d.get('slope', float('nan')):.2f}, area ratio {d.get('area_ratio', float('nan')):.2f}, "
                f"covered {r['covered_b_fraction']:.2f}"
            )
            for w in r["warnings"]:
                print(f"  {'':<18} {'':<17} warning: {w}")
    print()
    print("Seconds per pair (ours: cold end to end, both directions; pyFM: spectra + WKS + fit + ZoomOut)")
    stages = ("spectra", "descriptors", "initial", "zoomout")
    print(
        f"{'cut':<20}"
        + "".join(f"{label:>18}" for _, label, _ in OURS)
        + f"{'pyFM':>10}"
        + "   ours default stages "
        + "/".join(stages)
    )
    for rec in records:
        line = f"{rec['name']:<20}"
        for key, _, _ in OURS:
            line += _fmt(rec[key].get("seconds"), 18, 1)
        line += _fmt(rec["pyfm"].get("seconds"), 10, 1)
        if "timings" in rec["ours"]:
            line += "   " + " / ".join(f"{rec['ours']['timings'].get(s, float('nan')):.1f}" for s in stages)
        print(line)
    for subject, means in summary.items():
        print(
            f"{'mean ' + subject:<20}"
            + "".join(_fmt(means[k]["seconds_per_pair"], 18, 1) for k, _, _ in OURS)
            + _fmt(means["pyfm"]["seconds_per_pair"], 10, 1)
        )
    print()
    for subject, t in targets.items():
        c, rv = t["checks"], t["rivals"]
        print(
            f"subject {subject}: refined error {_fmt(t['refined'], 0)} <= {ERROR_TARGET} : "
            f"{verdict[c['error_target']]} (aim {ERROR_AIM}: {'reached' if t['aim_reached'] else 'not reached'})"
        )
        for rival, label in (
            ("initial", "our initial map"),
            ("fspm_initial", "FSPM's initial map (or its fallback)"),
            ("pyfm", "pyFM (ZoomOut)"),
            ("spatial", "spatial NN"),
        ):
            print(f"  refined {_fmt(t['refined'], 0)} < {label} {_fmt(rv[rival], 0)} : {verdict[c['below_' + rival]]}")
        n_fspm = len(t["fspm_initialiser_cuts"])
        print(
            f"  (in the FSPM chain, FSPM was the initialiser on {n_fspm} cuts; the others fell back to descriptor_nn)"
        )
        print(f"  subject {subject}: {verdict[t['pass']]}")
    if timed:
        shown = f"{timed['seconds']:.1f} s" if timed.get("seconds") is not None else f"raised ({timed.get('error')})"
        print(
            f"time, {timed['name']} ({timed['n_vertices']} vertices) -> {PFARM_FULL} ({timed['n_full']}) "
            f"end to end: {shown} < {TIME_TARGET:.0f} s : {verdict[timed['pass']]}"
        )
        if timed.get("timings"):
            print("  stages: " + ", ".join(f"{k} {v:.1f} s" for k, v in timed["timings"].items()))


def time_pair(pfarm_dir, cuts, shape_b):
    """End-to-end time of `match_pair(partial=True)` (cold caches) on the cut closest to 5000 vertices."""
    sizes = {c: len(load_pfarm_cut(pfarm_dir, *c, len(shape_b[0]))[0]) for c in cuts}
    cut, subject = min(cuts, key=lambda c: abs(sizes[c] - TIMED_PAIR_VERTICES))
    name = cut_name(cut, subject)
    V_a, F_a, _ = load_pfarm_cut(pfarm_dir, cut, subject, len(shape_b[0]))
    _, rec = run_ours((V_a, F_a), shape_b, {}, (name, PFARM_FULL))
    passed = "seconds" in rec and rec["seconds"] < TIME_TARGET
    return {"name": name, "n_vertices": len(V_a), "n_full": len(shape_b[0]), "pass": passed, **rec}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", type=Path, default=DEFAULT_DATA_DIR, help="the shared data folder")
    parser.add_argument("--cuts", nargs="+", metavar="NAME", help="only these partial shapes, e.g. cut-1--13-2")
    parser.add_argument(
        "--geodesic", choices=("heat", "graph"), default="heat", help="geodesic solver of core.evaluate"
    )
    parser.add_argument("--no-timing", action="store_true", help="skip the separate end-to-end timing run")
    parser.add_argument("--json", type=Path, help="also write every figure to this JSON file")
    args = parser.parse_args(argv)

    pfarm_dir = skip_if_missing(args.data_dir / "pfarm_partial", "the PFARM partial collection")
    try:
        pyfm_version = importlib.metadata.version("pyfmaps")
    except importlib.metadata.PackageNotFoundError:
        print("skipped: pyFM (pip package pyfmaps) is not installed; it is the peer baseline of this bench")
        return 0
    cuts = pfarm_cuts(pfarm_dir)
    if args.cuts:
        unknown = set(args.cuts) - {cut_name(*c) for c in cuts}
        if unknown:
            parser.error(f"unknown cuts {sorted(unknown)}; available: {[cut_name(*c) for c in cuts]}")
        cuts = [c for c in cuts if cut_name(*c) in args.cuts]
    V_b, F_b = read_off(pfarm_dir / "shapes" / f"{PFARM_FULL}.off")
    shape_b = (V_b, F_b)
    subjects = sorted({s for _, s in cuts})
    # the two normalisations differ by a constant on the one full shape
    bbox_factor = normalization_scale(V_b, F_b, "sqrt_area") / normalization_scale(V_b, F_b, "bbox_percent")
    print(
        f"pfarm_partial: {len(cuts)} cuts of {subjects} -> {PFARM_FULL} ({len(V_b)} vertices); "
        f"pyFM (pyfmaps) {pyfm_version}; geodesics: {args.geodesic}; {os.cpu_count()} CPUs"
    )

    t_start = time.perf_counter()
    records = []
    for cut, subject in cuts:
        rec = run_cut(pfarm_dir, cut, subject, shape_b, args.geodesic)
        records.append(rec)
        print(
            f"{rec['name']} ({rec['n_vertices']} v): "
            + "  ".join(
                f"{label} "
                + (
                    "raised"
                    if "error" in rec[key]
                    else (f"{rec[key]['initial']:.4f}/" if two else "") + f"{rec[key]['refined']:.4f}"
                )
                for key, label, two in METHODS
            ),
            flush=True,
        )
    timed = None if args.no_timing else time_pair(pfarm_dir, cuts, shape_b)
    summary, targets = summarize(records, subjects)
    print_report(records, summary, targets, bbox_factor, timed)
    wall = time.perf_counter() - t_start
    print(f"\ntotal wall time {wall:.0f} s")
    if args.json:
        out = {
            "settings": {
                "ours": {key: Settings(**overrides).as_dict() for key, _, overrides in OURS},
                "pyfm": "bench.pairwise.run_pyfm: WKS 100/5, K=35, weights 1/0.1/1/1, ZoomOut 35->100 step 5",
                "spatial": "area-weighted centroids subtracted, cKDTree nearest vertex",
                "error": "mean over part vertices, geodesic on the full shape / sqrt(area(full))",
                "geodesic": args.geodesic,
                "bbox_percent_per_sqrt_area": bbox_factor,
            },
            "environment": {"pyfmaps": pyfm_version, "numpy": np.__version__, "cpu_count": os.cpu_count()},
            "cuts": records,
            "summary": summary,
            "targets": targets,
            "timed_pair": timed,
            "wall_seconds": wall,
        }
        args.json.write_text(json.dumps(_jsonable(out), indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
