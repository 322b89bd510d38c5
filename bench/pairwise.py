"""Bench: pairwise matching on FAUST (`faust_5k`), our pipeline against pyFM's with the same settings.

For the first test pairs within tr_reg_080..099 of `test_pairs.txt`, both libraries run in the same process
with the settings of the data README's figures: 100 WKS energies (every 5th kept), K = 35 fitted,
weights descr 1 / lap 0.1 / dcomm 1 / orient 1, then ZoomOut 35 -> 100. Ours also runs at the paper's
K = 60 (ZoomOut 60 -> 100). Both libraries are scored with `core.evaluate` (heat-method geodesics on B,
divided by sqrt(area(B))) against the `.vts` truth, on the map A -> B: `x_ab[q]` = vertex of B matched to
vertex q of A. A truth row is mirrored when the map sends it more than 0.1 sqrt(area) away, closer to the
left-right mirror of its true image (`A.sym.vts`) than to it; a refined map with over 2 % of mirrored rows
is called flipped (a whole or partial left-right swap, e.g. of the feet).

The K = 60 run is what `core.match_pair(a, b)` runs with the default `Settings()` (the bench checks they are equal).
Each of our runs is also refined by pyFM's dense ZoomOut from our fitted functional map, in our bases (issue 16).

Targets: our refined mean error <= pyFM's; our (initial map + ZoomOut) time <= 1/3 of pyFM's (fit + ZoomOut);
per pair, our refined error against pyFM's dense ZoomOut from our initial map: <= on the median pair and
within 1.1x on 90 % of pairs (bench/dense_zoomout.py).
Spectra are timed apart for both. Figures are printed, not asserted; the exit status is 0 either way.

    .venv/bin/python bench/pairwise.py [--data-dir ../shared/data] [--pairs 10] [--json out.json]
"""

import argparse
import importlib.metadata
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))

from bench.datasets import DEFAULT_DATA_DIR, faust_pairs, load_faust_shape, read_vts, skip_if_missing  # noqa: E402
from bench.dense_zoomout import print_refinement_targets, pyfm_dense_zoomout, refinement_targets  # noqa: E402
from core import Settings, match_pair  # noqa: E402
from core.evaluate import pointwise_geodesic_error  # noqa: E402
from core.mesh import p2p_to_user  # noqa: E402
from core.pairmaps import prepare_shape  # noqa: E402
from core.spectra import clear_cache  # noqa: E402

# The data README's settings, shared by both libraries.
FIT_K = 35
PAPER_FIT_K = 60
K_FINAL = 100
WKS_ENERGIES = 100
WKS_STEP = 5
WEIGHTS = {"w_descr": 1.0, "w_lap": 0.1, "w_dcomm": 1.0, "w_orient": 1.0}
TIME_RATIO_TARGET = 1.0 / 3.0
MIRROR_MIN_ERROR = 0.1  # a row this far off (in sqrt(area)) and nearer the mirror truth is mirrored
FLIP_FRACTION = 0.02  # a refined map with more mirrored rows than this is flipped


def run_pyfm(shape_a, shape_b, zoomout_step):
    """pyFM's usual pipeline on one pair; returns (initial_ab (N_a,), refined_ab (N_a,), timings dict).

    pyFM's FunctionalMapping(mesh1, mesh2) fits FM_12 (functions on mesh1 -> mesh2) and its p2p_21 maps
    mesh2 -> mesh1, so mesh1 = B and mesh2 = A give p2p_21 = x_ab.
    """
    from pyFM.functional import FunctionalMapping
    from pyFM.mesh import TriMesh

    (V_a, F_a), (V_b, F_b) = shape_a, shape_b
    timings = {}
    t = time.perf_counter()
    mesh_b = TriMesh(V_b, F_b, area_normalize=True).process(k=K_FINAL)
    mesh_a = TriMesh(V_a, F_a, area_normalize=True).process(k=K_FINAL)
    timings["spectra"] = time.perf_counter() - t

    t = time.perf_counter()
    fmap = FunctionalMapping(mesh_b, mesh_a)
    # k_descr = FIT_K: the WKS is built from the fitted eigenpairs, as ours (Settings.descriptor_k=None)
    fmap.preprocess(n_descr=WKS_ENERGIES, descr_type="WKS", subsample_step=WKS_STEP, k_process=K_FINAL, k_descr=FIT_K)
    timings["descriptors"] = time.perf_counter() - t

    t = time.perf_counter()
    fmap.fit(K=(FIT_K, FIT_K), **WEIGHTS)
    initial_ab = fmap.get_p2p()
    timings["initial"] = time.perf_counter() - t

    t = time.perf_counter()
    fm_zo = fmap.zoomout_refine(nit=(K_FINAL - FIT_K) // zoomout_step, step=zoomout_step)
    refined_ab = fmap.get_p2p(FM=fm_zo)
    timings["zoomout"] = time.perf_counter() - t
    if fm_zo.shape != (K_FINAL, K_FINAL) or initial_ab.shape != (len(V_a),) or refined_ab.shape != (len(V_a),):
        raise RuntimeError(f"pyFM returned unexpected shapes: FM {fm_zo.shape}, p2p {initial_ab.shape}")
    return initial_ab, refined_ab, timings


def ours_settings(fit_k, zoomout_step):
    return Settings(
        fit_k=fit_k,
        zoomout_k_final=K_FINAL,
        zoomout_step=zoomout_step,
        descriptor="wks",
        descriptor_energies=WKS_ENERGIES,
        descriptor_step=WKS_STEP,
        **WEIGHTS,
    )


def run_ours(shape_a, shape_b, fit_k, zoomout_step, names):
    """`core.match_pair` on one pair, then pyFM's dense ZoomOut from its fitted functional map (issue 16: the
    refinement compared apart from the initial map). Returns (initial_ab (N_a,), refined_ab (N_a,),
    dense_ab (N_a,) pyFM's refinement, timings, warnings)."""
    settings = ours_settings(fit_k, zoomout_step)
    res = match_pair(shape_a, shape_b, settings=settings, names=names)
    # the spectra match_pair just computed, from the content cache, with the clean meshes its fm_ab lives on
    clean_a, spec_a = prepare_shape(shape_a, names[0], settings)
    clean_b, spec_b = prepare_shape(shape_b, names[1], settings)
    t = time.perf_counter()
    dense_ab = p2p_to_user(pyfm_dense_zoomout(res.fm_ab, spec_a, spec_b, K_FINAL, zoomout_step), clean_a, clean_b)
    timings = {**res.timings, "pyfm_dense_zoomout": time.perf_counter() - t}
    return res.initial_ab, res.refined_ab, dense_ab, timings, list(res.warnings)


def score(shape_b, rows_a, sym_rows_a, truth_b, p2p_ab, method):
    """(mean error, fraction of mirrored rows) of the map p2p_ab (N_a,), errors in geodesic / sqrt(area(B)).

    Row k of A.sym.vts is the left-right mirror of row k of A.vts, so a map that swaps sides sends it near
    row k of B.vts. Both scores solve distances from the same sources on B (the truth side) and share the
    geodesic solver's cache.
    """
    V_b, F_b = shape_b
    direct = pointwise_geodesic_error(V_b, F_b, p2p_ab[rows_a], truth_b, method=method)
    mirrored = pointwise_geodesic_error(V_b, F_b, p2p_ab[sym_rows_a], truth_b, method=method)
    return float(direct.mean()), float(np.mean((direct > MIRROR_MIN_ERROR) & (mirrored < direct)))


def run_pair(faust_dir, name_a, name_b, zoomout_step, method):
    """All runs and scores of one pair; returns its JSON record."""
    V_a, F_a, rows_a = load_faust_shape(faust_dir, name_a)
    V_b, F_b, truth_b = load_faust_shape(faust_dir, name_b)
    sym_rows_a = read_vts(Path(faust_dir) / "corres" / f"{name_a}.sym.vts")
    shape_a, shape_b = (V_a, F_a), (V_b, F_b)

    runs = {}
    initial, refined, timings = run_pyfm(shape_a, shape_b, zoomout_step)
    runs["pyfm_k35"] = {"maps": (initial, refined), "timings": timings, "warnings": []}
    # our spectra are cached by content: start each pair cold so that its spectra time is real
    clear_cache()
    for key, fit_k in (("ours_k35", FIT_K), ("ours_k60", PAPER_FIT_K)):
        initial, refined, dense, timings, warnings = run_ours(shape_a, shape_b, fit_k, zoomout_step, (name_a, name_b))
        runs[key] = {"maps": (initial, refined, dense), "timings": timings, "warnings": warnings}
    # the K = 60 run reuses the spectra of the K = 35 run
    runs["ours_k60"]["timings"]["spectra"] = runs["ours_k35"]["timings"]["spectra"]

    t = time.perf_counter()
    record = {"a": name_a, "b": name_b}
    for key, run in runs.items():
        (e_init, m_init), (e_ref, m_ref), *dense = (
            score(shape_b, rows_a, sym_rows_a, truth_b, p2p, method) for p2p in run["maps"]
        )
        record[key] = {
            "dense_zoomout_from_ours": dense[0][0] if dense else None,
            "initial": e_init,
            "refined": e_ref,
            "initial_mirrored": m_init,
            "refined_mirrored": m_ref,
            "flipped": bool(m_ref > FLIP_FRACTION),
            "timings": run["timings"],
            "warnings": run["warnings"],
        }
    record["evaluate_seconds"] = time.perf_counter() - t
    return record


METHODS = (("pyfm_k35", "pyFM K=35"), ("ours_k35", "ours K=35"), ("ours_k60", "ours K=60"))


def summarize(records):
    """Means over pairs and the two targets."""
    summary = {}
    for key, _ in METHODS:
        rows = [r[key] for r in records]
        summary[key] = {
            "initial": float(np.mean([r["initial"] for r in rows])),
            "refined": float(np.mean([r["refined"] for r in rows])),
            "flipped_pairs": [f"{rec['a']}->{rec['b']}" for rec, r in zip(records, rows, strict=True) if r["flipped"]],
            "seconds_per_pair": {
                stage: float(np.mean([r["timings"][stage] for r in rows]))
                for stage in ("spectra", "descriptors", "initial", "zoomout")
            },
        }
        summary[key]["seconds_per_pair"]["initial+zoomout"] = (
            summary[key]["seconds_per_pair"]["initial"] + summary[key]["seconds_per_pair"]["zoomout"]
        )
    pyfm_time = summary["pyfm_k35"]["seconds_per_pair"]["initial+zoomout"]
    targets = {}
    for key in ("ours_k35", "ours_k60"):
        summary[key]["dense_zoomout_from_ours"] = float(np.mean([r[key]["dense_zoomout_from_ours"] for r in records]))
        summary[key]["seconds_per_pair"]["pyfm_dense_zoomout"] = float(
            np.mean([r[key]["timings"]["pyfm_dense_zoomout"] for r in records]))
        ratio = summary[key]["seconds_per_pair"]["initial+zoomout"] / pyfm_time
        targets[key] = {
            "refined_error": summary[key]["refined"],
            "pyfm_refined_error": summary["pyfm_k35"]["refined"],
            "error_pass": bool(summary[key]["refined"] <= summary["pyfm_k35"]["refined"]),
            "time_ratio": ratio,
            "time_ratio_target": TIME_RATIO_TARGET,
            "time_pass": bool(ratio <= TIME_RATIO_TARGET),
            "refinement": refinement_targets([r[key]["refined"] for r in records],
                                             [r[key]["dense_zoomout_from_ours"] for r in records]),
        }
    return summary, targets


def print_report(records, summary, targets):
    flag = {True: "*", False: " "}
    verdict = {True: "PASS", False: "FAIL"}
    print()
    print("Mean geodesic error / sqrt(area(B)) of the map A -> B, initial and refined")
    print(f"(* = flipped: over {FLIP_FRACTION:.0%} of the truth rows of the refined map mirrored left-right)")
    header = f"{'pair':<24}" + "".join(f"{label:>22}" for _, label in METHODS)
    print(header)
    print(f"{'':<24}" + "".join(f"{'initial':>11}{'refined':>11}" for _ in METHODS))
    for rec in records:
        line = f"{rec['a'] + '->' + rec['b'][-3:]:<24}"
        for key, _ in METHODS:
            r = rec[key]
            line += f"{r['initial']:>11.4f}{r['refined']:>10.4f}{flag[r['flipped']]}"
        print(line)
    print(
        f"{'mean':<24}"
        + "".join(f"{summary[key]['initial']:>11.4f}{summary[key]['refined']:>10.4f} " for key, _ in METHODS)
    )
    print()
    print("The refinement alone (issue 16): our refined map against pyFM's dense ZoomOut fed our fitted functional map")
    print(f"{'pair':<24}" + "".join(f"{label:>22}" for _, label in METHODS[1:]))
    print(f"{'':<24}" + "".join(f"{'ours':>11}{'pyFM dense':>11}" for _ in METHODS[1:]))
    for rec in records:
        print(f"{rec['a'] + '->' + rec['b'][-3:]:<24}" + "".join(
            f"{rec[key]['refined']:>11.4f}{rec[key]['dense_zoomout_from_ours']:>11.4f}" for key, _ in METHODS[1:]))
    print()
    print("Seconds per pair (mean). ours: both directions A->B and B->A; pyFM: the direction A->B only.")
    stages = ("spectra", "descriptors", "initial", "zoomout", "initial+zoomout")
    print(f"{'':<12}" + "".join(f"{s:>17}" for s in stages))
    for key, label in METHODS:
        sec = summary[key]["seconds_per_pair"]
        print(f"{label:<12}" + "".join(f"{sec[s]:>17.2f}" for s in stages))
    print("(pyFM 'initial' = fit + its vertex map; ours 'descriptors' = descriptors, the fit's operators and ZoomOut's "
          "vertex samples;\n the K=60 row reuses the K=35 run's spectra; pyFM's dense ZoomOut from our map: "
          + ", ".join(f"{label} {summary[key]['seconds_per_pair']['pyfm_dense_zoomout']:.2f} s"
                      for key, label in METHODS[1:]) + ")")
    print()
    for key, label in METHODS:
        flipped = [
            f"{rec['a']}->{rec['b'][-3:]} ({rec[key]['refined']:.4f}, {rec[key]['refined_mirrored']:.1%} mirrored)"
            for rec in records
            if rec[key]["flipped"]
        ]
        print(f"flipped pairs, {label}: {', '.join(flipped) or 'none'}")
    print()
    for key, label in (("ours_k35", "ours K=35 (same settings)"), ("ours_k60", "ours K=60 (paper, = Settings())")):
        t = targets[key]
        print_refinement_targets(label, t["refinement"])
        print(
            f"target error, {label}: refined {t['refined_error']:.4f} <= pyFM {t['pyfm_refined_error']:.4f}"
            f" : {verdict[t['error_pass']]}"
        )
        print(
            f"target time,  {label}: (initial + ZoomOut) / pyFM (fit + ZoomOut) = {t['time_ratio']:.3f}"
            f" <= {TIME_RATIO_TARGET:.3f} : {verdict[t['time_pass']]}"
        )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", type=Path, default=DEFAULT_DATA_DIR, help="the shared data folder")
    parser.add_argument("--pairs", type=int, default=10, help="number of test pairs within 080-099")
    parser.add_argument(
        "--zoomout-step",
        type=int,
        default=5,
        help="basis growth per ZoomOut iteration, for both libraries (must divide 65 and 40)",
    )
    parser.add_argument(
        "--geodesic",
        choices=("heat", "graph"),
        default="heat",
        help="geodesic solver of core.evaluate (the data README's figures used graph distances)",
    )
    parser.add_argument("--json", type=Path, help="also write every figure to this JSON file")
    args = parser.parse_args(argv)
    if (K_FINAL - FIT_K) % args.zoomout_step or (K_FINAL - PAPER_FIT_K) % args.zoomout_step:
        parser.error(f"--zoomout-step must divide {K_FINAL - FIT_K} and {K_FINAL - PAPER_FIT_K}")

    faust_dir = skip_if_missing(args.data_dir / "faust_5k", "the FAUST 5k collection")
    try:
        pyfm_version = importlib.metadata.version("pyfmaps")
    except importlib.metadata.PackageNotFoundError:
        print("skipped: pyFM (pip package pyfmaps) is not installed; it is the reference of this bench")
        return 0

    pairs = faust_pairs(faust_dir, first=args.pairs)
    defaults = ours_settings(PAPER_FIT_K, args.zoomout_step) == Settings()
    print(
        f"faust_5k: {len(pairs)} pairs; pyFM (pyfmaps) {pyfm_version}; "
        f"ZoomOut step {args.zoomout_step}; geodesics: {args.geodesic}; {os.cpu_count()} CPUs; "
        f"load average {os.getloadavg()[0]:.2f}; ours K=60 {'is' if defaults else 'is not'} the default Settings()"
    )
    load_start = os.getloadavg()
    t_start = time.perf_counter()
    records = []
    for name_a, name_b in pairs:
        rec = run_pair(faust_dir, name_a, name_b, args.zoomout_step, args.geodesic)
        records.append(rec)
        print(
            f"{name_a} -> {name_b}: "
            + "  ".join(f"{label} {rec[key]['initial']:.4f}/{rec[key]['refined']:.4f}" for key, label in METHODS),
            flush=True,
        )
    summary, targets = summarize(records)
    print_report(records, summary, targets)
    wall = time.perf_counter() - t_start
    print(f"\ntotal wall time {wall:.0f} s; load average at start {load_start[0]:.2f}, at end {os.getloadavg()[0]:.2f}")
    if args.json:
        out = {
            "settings": {
                "fit_k": FIT_K,
                "paper_fit_k": PAPER_FIT_K,
                "k_final": K_FINAL,
                "zoomout_step": args.zoomout_step,
                "wks_energies": WKS_ENERGIES,
                "wks_step": WKS_STEP,
                **WEIGHTS,
                "geodesic": args.geodesic,
                "error": "geodesic on B / sqrt(area(B)), rows of A.vts -> B.vts",
            },
            "environment": {"pyfmaps": pyfm_version, "numpy": np.__version__, "cpu_count": os.cpu_count()},
            "pairs": records,
            "summary": summary,
            "targets": targets,
            "wall_seconds": wall,
            "k60_is_default_settings": defaults,
            "load_start": list(load_start),
            "load_end": list(os.getloadavg()),
        }
        args.json.write_text(json.dumps(out, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
