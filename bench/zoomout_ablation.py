"""Bench: where sampled ZoomOut loses accuracy against a dense ZoomOut from the same start (issue 16 ablation).

Per pair, our fitted functional map (core.pairwise.match_prepared, the pairwise stage's fit) is refined K -> 100
(step 5) in both directions by variants of the iteration, all in our bases, and each refined map a -> b is
scored against the truth (geodesic on b / sqrt(area(b)), heat method). Per direction:

- `pyfm_dense`: pyFM's `zoomout_refine` on every vertex (bench/dense_zoomout.py), the reference;
- `dense`: ours on every vertex (`zoomout_samples=0`), which must equal it;
- `both_s1500`: the former default, both shapes sampled (1500 farthest points): queries and images on samples,
  unweighted least squares;
- `q1500`: queries on 1500 samples of a, images free among all vertices of b, unweighted least squares;
- `q1500w`: as q1500 with each sample weighted by its cell mass (core.sampling.sample_mass);
- `q1500w+polish`: q1500w, then one more dense iteration at size 100;
- `q1500w+tail2`, `q1500w+head1`, `q1500w+head2`: q1500w with its last two, first one or first two sizes on
  every vertex;
- `q1000w+head1`: q1500w+head1 on 1000 samples.
Per pair (core.pairwise.refine_pair, both directions' final functional maps recovering the vertex maps together
with the bijectivity weight w, Settings.zoomout_bijective_final):
- `default`: the default Settings (q1500w+head1, w = 0.5);
- `head0+bij`, `head2+bij`: no dense size, two dense sizes; `head1+bij0.25`: w = 0.25.

Per variant: mean error, ratio (ours + 1e-4) / (pyfm_dense + 1e-4) on the median edge and the share of edges
within 1.1x (issue 16's targets), seconds per direction (per pair / 2 for the pair variants). Collections: the
FAUST pairs of bench/pairwise.py (`faust`, fit K = 35 or 60, fitted A -> B), the TOSCA cats and cactus (`cats`,
`cactus`: the network pairs of core.network.network_edges, fitted j -> i for i < j as the pairwise stage does,
fit K = 60).

    .venv/bin/python bench/zoomout_ablation.py --collection faust --fit-k 35 [--json out/ablation_faust35.json]
"""

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))

from bench.datasets import (  # noqa: E402
    DEFAULT_DATA_DIR,
    faust_pairs,
    load_faust_shape,
    numbered_shapes,
    read_ply,
    skip_if_missing,
)
from bench.dense_zoomout import edge_ratios, pyfm_dense_zoomout  # noqa: E402
from core import Settings  # noqa: E402
from core.evaluate import pointwise_geodesic_error  # noqa: E402
from core.maps import fm_from_p2p, fm_from_p2p_weighted, p2p_from_fm  # noqa: E402
from core.mesh import p2p_to_user  # noqa: E402
from core.network import network_edges  # noqa: E402
from core.pairmaps import prepare_shape  # noqa: E402
from core.pairwise import match_prepared, prepare_full_shape, refine_pair  # noqa: E402
from core.sampling import sample_mass  # noqa: E402
from core.zoomout import zoomout  # noqa: E402

K_FINAL = 100
STEP = 5


def load(collection, data_dir):
    """(names, shapes [(V, F)], truth rows [(m,)], directed edges [(a, b)])."""
    if collection == "faust":
        folder = skip_if_missing(data_dir / "faust_5k", "the FAUST 5k collection")
        pairs = faust_pairs(folder, 10)
        names = sorted({x for p in pairs for x in p})
        loaded = [load_faust_shape(folder, n) for n in names]
        return names, [(V, F) for V, F, _ in loaded], [r for *_, r in loaded], [
            (names.index(a), names.index(b)) for a, b in pairs]
    if collection == "cats":
        folder = skip_if_missing(data_dir / "tosca_5k", "the TOSCA 5k collection")
        names = numbered_shapes(folder, "cat", ".off")
        loaded = [load_faust_shape(folder, n) for n in names]
        return names, [(V, F) for V, F, _ in loaded], [r for *_, r in loaded], network_edges(len(names))
    folder = skip_if_missing(data_dir / "cactus", "the cactus collection")
    names = numbered_shapes(folder, "cactus", ".ply")[:10]
    shapes = [read_ply(folder / f"{n}.ply") for n in names]
    return names, shapes, [np.arange(len(V)) for V, _ in shapes], network_edges(len(names))


def sampled_zoomout(fm_ba, evecs_b, evecs_a, mass_a, samples_a, weights_a, *, images_on=None, polish=0, tail=0,
                    head=0):
    """p2p_ab (n_a,) from fm_ba by ZoomOut queried at samples_a; images_on (s_b,) restricts the images to samples
    of b (the former both-sampled iteration); head, tail: the first, last sizes on every vertex; polish: extra
    dense iterations at the final size."""
    e_b = evecs_b if images_on is None else evecs_b[images_on]
    e_a = evecs_a[samples_a]
    fm = fm_ba
    sizes = list(range(fm.shape[0] + STEP, K_FINAL + 1, STEP))
    for step, k in enumerate(sizes):
        if step < head or step >= len(sizes) - tail:
            fm = fm_from_p2p(p2p_from_fm(fm, evecs_b, evecs_a), evecs_b[:, :k], evecs_a[:, :k], mass_a)
            continue
        p2p = p2p_from_fm(fm, e_b, e_a)
        fm = fm_from_p2p_weighted(p2p, e_b[:, :k], e_a[:, :k], weights_a)
    p2p = p2p_from_fm(fm, evecs_b, evecs_a)
    for _ in range(polish):
        p2p = p2p_from_fm(fm_from_p2p(p2p, evecs_b[:, :K_FINAL], evecs_a[:, :K_FINAL], mass_a), evecs_b, evecs_a)
    return p2p


def direction_variants(fm_ba, a, b):
    """{name: (p2p_ab (n_a,) clean ids, seconds)} for one direction a -> b from fm_ba (k, k)."""
    sa, sb = a.spectrum, b.spectrum
    out = {}

    def timed(name, fn):
        t = time.perf_counter()
        out[name] = (fn(), time.perf_counter() - t)

    timed("pyfm_dense", lambda: pyfm_dense_zoomout(fm_ba.T, sa, sb, K_FINAL, STEP))
    timed("dense", lambda: zoomout(fm_ba, sb.evecs, sa.evecs, sa.mass, k_final=K_FINAL, step=STEP)[1])
    order_a = a.samples  # the default samples (Settings.zoomout_samples), their cell masses
    order_b = b.samples
    w1000 = sample_mass(a.vertices, sa.mass, order_a[:1000])  # an FPS prefix is the smaller FPS
    args = (fm_ba, sb.evecs, sa.evecs, sa.mass)
    timed("both_s1500", lambda: sampled_zoomout(*args, order_a, None, images_on=order_b))
    timed("q1500", lambda: sampled_zoomout(*args, order_a, None))
    timed("q1500w", lambda: sampled_zoomout(*args, order_a, a.sample_weights))
    timed("q1500w+polish", lambda: sampled_zoomout(*args, order_a, a.sample_weights, polish=1))
    timed("q1500w+tail2", lambda: sampled_zoomout(*args, order_a, a.sample_weights, tail=2))
    timed("q1500w+head1", lambda: sampled_zoomout(*args, order_a, a.sample_weights, head=1))
    timed("q1500w+head2", lambda: sampled_zoomout(*args, order_a, a.sample_weights, head=2))
    timed("q1000w+head1", lambda: sampled_zoomout(*args, order_a[:1000], w1000, head=1))
    return out


PAIR_VARIANTS = {
    "default": {},
    "head0+bij": {"zoomout_dense_sizes": 0},
    "head2+bij": {"zoomout_dense_sizes": 2},
    "head1+bij0.25": {"zoomout_bijective_final": 0.25},
}


def pair_variants(pm, a, b, settings):
    """{name: ((p2p_ab (n_a,), p2p_ba (n_b,)) clean ids, seconds per direction)} by refine_pair."""
    out = {}
    for name, change in PAIR_VARIANTS.items():
        t = time.perf_counter()
        maps = refine_pair(pm.initial_ab, pm.initial_ba, pm.fm_ab, a, b, dataclasses.replace(settings, **change))
        out[name] = (maps, (time.perf_counter() - t) / 2)
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--collection", choices=("faust", "cats", "cactus"), default="faust")
    parser.add_argument("--fit-k", type=int, default=60)
    parser.add_argument("--data-dir", type=Path, default=DEFAULT_DATA_DIR)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    load_start = os.getloadavg()
    names, shapes, rows, edges = load(args.collection, args.data_dir)
    settings = Settings(fit_k=args.fit_k)
    prepared, cleans = {}, {}

    def prepare(i):
        if i not in prepared:
            cleans[i], spec = prepare_shape(shapes[i], names[i], settings)
            prepared[i] = prepare_full_shape(cleans[i].vertices, cleans[i].faces, cleans[i].report, spec, settings)
        return prepared[i]

    records = []
    pairs = sorted({(a, b) if args.collection == "faust" else (max(a, b), min(a, b)) for a, b in edges})
    for i, j in pairs:
        # the network fits each unordered pair once, j -> i for i < j; FAUST pairs are fitted as listed
        pm = match_prepared(prepare(i), prepare(j), settings)
        by_pair = pair_variants(pm, prepare(i), prepare(j), settings)
        for a, b, fm_ba, side in ((i, j, pm.fm_ab.T, 0), (j, i, pm.fm_ab, 1)):
            V_b, F_b = shapes[b]
            found = {**direction_variants(fm_ba, prepare(a), prepare(b)),
                     **{name: (maps[side], sec) for name, (maps, sec) in by_pair.items()}}
            rec = {"edge": [a, b]}
            for name, (p2p, seconds) in found.items():
                user = p2p_to_user(p2p, cleans[a], cleans[b])
                rec[name] = {"error": float(pointwise_geodesic_error(V_b, F_b, user[rows[a]], rows[b]).mean()),
                             "seconds": seconds}
            records.append(rec)
            print(f"{names[a]} -> {names[b]}: " + " ".join(
                f"{k} {v['error']:.4f}" for k, v in rec.items() if k != "edge"), flush=True)
    summary = {}
    ref = [r["pyfm_dense"]["error"] for r in records]
    print(f"\n{args.collection}, fit K = {args.fit_k}, {len(records)} edges, ZoomOut -> {K_FINAL} step {STEP}")
    print(f"{'variant':<16}{'mean error':>12}{'median ratio':>14}{'within 1.1x':>13}{'s / direction':>15}")
    for name in records[0]:
        if name == "edge":
            continue
        err = [r[name]["error"] for r in records]
        ratios = edge_ratios(err, ref)
        summary[name] = {"mean_error": float(np.mean(err)), "median_ratio": float(np.median(ratios)),
                         "share_within_1.1": float(np.mean(ratios <= 1.1)),
                         "seconds": float(np.mean([r[name]["seconds"] for r in records]))}
        s = summary[name]
        print(f"{name:<16}{s['mean_error']:>12.4f}{s['median_ratio']:>14.3f}{s['share_within_1.1']:>13.0%}"
              f"{s['seconds']:>15.2f}")
    load_end = os.getloadavg()
    print(f"load average at start {load_start[0]:.2f}, at end {load_end[0]:.2f}")
    if args.json:
        args.json.write_text(json.dumps({"collection": args.collection, "fit_k": args.fit_k, "records": records,
                                         "summary": summary, "load_start": list(load_start),
                                         "load_end": list(load_end)}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
