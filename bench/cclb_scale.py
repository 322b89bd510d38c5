"""Bench: the global CCLB step at scale (core.cclb.consistent_latent_basis on 500 shapes): wall time, peak
memory and a check against the truth.

Synthetic network of paper Fig. 2 (`core.network.network_edges`: reference <-> every instance and consecutive
instances, both directions) with known latent maps: each shape i has an orthogonal R_i (K, K) made of
rotations within clusters of 1-3 consecutive eigenfunctions and random signs (how near-isometric shapes mix
their harmonics), the map is fm_ij = R_j R_i^T plus Gaussian noise of `--noise` (default 5 %) of its
Frobenius norm, and the eigenvalues are one ascending Weyl-like sequence with a 2 % jitter per shape. Each
configuration (K, weights) runs in a child process that generates the network and runs the step, so the
child's peak resident memory (`ru_maxrss`, interpreter, imports and the input maps included) is the memory
figure; the time is measured inside the child around `consistent_latent_basis`, split into its parts (edge
weights, W assembly, the eigensolve, the canonical rotation) by timing the module functions it calls.
Check: on 20 edges, |(Y_j Y_i^T - R_j R_i^T) Y_i|_F / |Y_i|_F, the latent map against the true map on the
latent subspace, beside the same error of the noisy input maps (a correct CCLB denoises: it is lower).
Targets (issue 14): <= 2 min and <= 4 GB per configuration. Figures are printed, not asserted.

    .venv/bin/python bench/cclb_scale.py [--shapes 500] [--k 40 100] [--weights adjacency] [--json out.json]
"""

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))

from core import cclb  # noqa: E402
from core.network import network_edges  # noqa: E402

TARGET_SECONDS = 120.0
TARGET_BYTES = 4 * 2**30
CHECKED_EDGES = 20


def cluster_rotation(rng, k: int) -> np.ndarray:
    """(k, k) orthogonal: random rotations within clusters of 1-3 consecutive indices, random signs."""
    R = np.zeros((k, k))
    start = 0
    while start < k:
        size = min(int(rng.integers(1, 4)), k - start)
        q, r = np.linalg.qr(rng.normal(size=(size, size)))
        R[start : start + size, start : start + size] = q * np.sign(np.diag(r))
        start += size
    return R * rng.choice([-1.0, 1.0], size=k)


def synthetic_network(n: int, k: int, noise: float, seed: int):
    """(truth R_i, maps {(i, j): fm_ij}, eigenvalues) of the star + chain network."""
    rng = np.random.default_rng(seed)
    R = [cluster_rotation(rng, k) for _ in range(n)]
    fms = {}
    for i, j in network_edges(n):
        fm = R[j] @ R[i].T
        # entries of std noise |fm|_F / k: a noise matrix of about noise |fm|_F
        fms[(i, j)] = fm + noise * np.linalg.norm(fm) / k * rng.normal(size=(k, k))
    base = np.arange(k) * 4 * np.pi  # Weyl's law on a unit-area surface
    evals = [np.concatenate([[0.0], np.sort(base[1:] * (1 + 0.02 * rng.normal(size=k - 1)))]) for _ in range(n)]
    return R, fms, evals


def _worker(n, k, weights, noise, seed):
    """Child process: generate the network, run the CCLB step, print its figures as JSON."""
    R, fms, evals = synthetic_network(n, k, noise, seed)
    parts = {}

    def timed(name, fn):
        def wrapper(*args, **kwargs):
            t = time.perf_counter()
            out = fn(*args, **kwargs)
            parts[name] = parts.get(name, 0.0) + time.perf_counter() - t
            return out
        return wrapper

    for name in ("icsm_weights", "clb_quad_form", "_smallest_eigenpairs", "canonical_basis"):
        setattr(cclb, name, timed(name, getattr(cclb, name)))
    m = int(0.9 * k)
    t = time.perf_counter()
    res = cclb.consistent_latent_basis(fms, evals, m, weights=weights)
    seconds = time.perf_counter() - t
    rng = np.random.default_rng(seed + 1)
    edges = list(fms)
    checked = [edges[a] for a in rng.choice(len(edges), size=min(CHECKED_EDGES, len(edges)), replace=False)]

    def latent_error(fm, i, j):
        y = res.Y[i]
        return float(np.linalg.norm((fm - R[j] @ R[i].T) @ y) / np.linalg.norm(y))

    print(json.dumps({
        "n_shapes": n, "k": k, "m": m, "weights": weights, "noise": noise, "seed": seed,
        "n_edges": len(fms), "size": n * k,
        "seconds": seconds, "part_seconds": parts,
        "peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        "latent_error": float(np.mean([latent_error(res.functional_map(i, j), i, j) for i, j in checked])),
        "input_error": float(np.mean([latent_error(fms[(i, j)], i, j) for i, j in checked])),
        "W_evals": res.W_evals.tolist(),
        "max_unit_norm_deviation": float(np.abs(res.column_norms - 1).max()),
    }))


def run(n, k, weights, noise, seed, timeout):
    t = time.perf_counter()
    try:
        child = subprocess.run(
            [sys.executable, __file__, "--worker", str(n), str(k), weights, str(noise), str(seed)],
            capture_output=True, text=True, check=False, timeout=timeout,
        )
    except subprocess.TimeoutExpired:
        return {"n_shapes": n, "k": k, "weights": weights, "error": [f"stopped after the {timeout:.0f} s timeout"],
                "child_wall_seconds": time.perf_counter() - t}
    wall = time.perf_counter() - t
    if child.returncode != 0:
        return {"n_shapes": n, "k": k, "weights": weights, "error": child.stderr.strip().splitlines()[-1:],
                "child_wall_seconds": wall}
    fig = json.loads(child.stdout.strip().splitlines()[-1])
    fig["child_wall_seconds"] = wall
    fig["pass_time"] = bool(fig["seconds"] <= TARGET_SECONDS)
    fig["pass_memory"] = bool(fig["peak_rss_bytes"] <= TARGET_BYTES)
    # a fast wrong answer: the latent maps must be closer to the truth than the noisy input
    fig["pass_accuracy"] = bool(fig["latent_error"] < fig["input_error"])
    return fig


def main(argv=None):
    if argv is None:
        argv = sys.argv[1:]
    if argv[:1] == ["--worker"]:
        _worker(int(argv[1]), int(argv[2]), argv[3], float(argv[4]), int(argv[5]))
        return 0
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", type=int, default=500)
    parser.add_argument("--k", type=int, nargs="+", default=[40, 100], help="basis sizes K (latent size int(0.9 K))")
    parser.add_argument("--weights", nargs="+", default=["adjacency"], choices=["adjacency", "icsm"])
    parser.add_argument("--noise", type=float, default=0.05, help="map noise, relative Frobenius norm")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--timeout", type=float, default=900.0, help="seconds after which a child is stopped")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)

    verdict = {True: "PASS", False: "FAIL"}
    out = {"load_average_start": os.getloadavg(), "runs": []}
    print(f"load average at start: {' '.join(f'{x:.2f}' for x in out['load_average_start'])}")
    for weights in args.weights:
        for k in args.k:
            fig = run(args.shapes, k, weights, args.noise, args.seed, args.timeout)
            out["runs"].append(fig)
            head = f"{args.shapes} shapes, K = {k}, {weights}"
            if "error" in fig:
                print(f"{head}: child failed after {fig['child_wall_seconds']:.0f} s: {fig['error']}")
                continue
            parts = ", ".join(f"{name.strip('_')} {s:.1f}" for name, s in fig["part_seconds"].items())
            print(f"{head} (m = {fig['m']}, nK = {fig['size']}, {fig['n_edges']} edges): {fig['seconds']:.1f} s "
                  f"({parts}), peak {fig['peak_rss_bytes'] / 2**20:.0f} MiB")
            w_evals, m = fig["W_evals"], fig["m"]
            past_k = f"; K-th, (K+1)-th {w_evals[k - 1]:.3g}, {w_evals[k]:.3g}" if len(w_evals) > k else ""
            print(f"  latent map error {fig['latent_error']:.4f} (input maps {fig['input_error']:.4f}); {len(w_evals)} "
                  f"eigenvalues of W, m-th, (m+1)-th {w_evals[m - 1]:.3g}, {w_evals[m]:.3g}{past_k}")
            print(f"  time <= {TARGET_SECONDS:.0f} s: {verdict[fig['pass_time']]}; memory <= "
                  f"{TARGET_BYTES / 2**30:.0f} GiB: {verdict[fig['pass_memory']]}; "
                  f"accuracy (below the input's): {verdict[fig['pass_accuracy']]}")
    out["load_average_end"] = os.getloadavg()
    print(f"load average at end: {' '.join(f'{x:.2f}' for x in out['load_average_end'])}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
