"""Bench: Laplacian spectrum of a large mesh (default 50k vertices, K = 100): wall time, peak memory, accuracy.

The mesh is a posed creature from `core.synthetic.make_shape` (no real data needed). Each spectrum runs in a
child process that does nothing else (load the mesh, `core.compute_spectrum`, save the result), whose own peak
resident memory (`getrusage(RUSAGE_SELF).ru_maxrss` at its end: the spectrum plus the interpreter and its
imports) is the memory figure. The run uses `Settings().spectrum_budget` (`--budget` overrides it): above it the
mesh is solved on a coarse space refined on the full mesh (core.spectra). `--compare` also runs the exact solve
(budget 0: shift-invert Lanczos on the whole mesh) and reports the largest relative eigenvalue difference over
lambda_1..lambda_K and each solve's time. Also reported: max |Phi^T A Phi - I| and the relative residuals
||L phi - lam A phi||_{A^-1} / lam (max and median over lambda_1..lambda_K), and the load average at start and end.
Targets (issue 12): 200k vertices < 30 s and < 2 GiB; 500k vertices < 120 s and < 5 GiB; eigenvalues within 1 %
of the exact solve (compared at 50k). Figures are printed, not asserted.

    .venv/bin/python bench/spectra_large.py [--vertices 50000] [--k 100] [--seed 1] [--budget B] [--compare]
                                            [--json out.json]
"""

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))

from core import Settings, compute_spectrum  # noqa: E402
from core.synthetic import make_shape  # noqa: E402


def targets(n_vertices: int) -> tuple[float, int]:
    """(seconds, bytes) the issue sets for a spectrum of this size."""
    return (30.0, 2 * 2**30) if n_vertices <= 200_000 else (120.0, 5 * 2**30)


def _worker(mesh_path, k, budget, result_path):
    """Child process: the spectrum of the saved mesh; its time, own peak memory and residuals on stdout, the
    eigenpairs to result_path."""
    with np.load(mesh_path) as mesh:
        vertices, faces = mesh["vertices"], mesh["faces"]
    t = time.perf_counter()
    spec = compute_spectrum(vertices, faces, k, cache=False, name="large mesh", budget=budget)
    seconds = time.perf_counter() - t
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB
    residual = spec.stiffness @ spec.evecs - (spec.mass[:, None] * spec.evecs) * spec.evals
    relative = np.sqrt(np.einsum("nk,nk->k", residual, residual / spec.mass[:, None]))[1:] / spec.evals[1:]
    np.savez(result_path, evals=spec.evals, evecs=spec.evecs, mass=spec.mass)
    print(json.dumps({"seconds": seconds, "peak_rss_bytes": peak, "residual_max": float(relative.max()),
                      "residual_median": float(np.median(relative))}))


def _spectrum(mesh_path: Path, k: int, budget: int, result_path: Path) -> dict:
    t = time.perf_counter()
    child = subprocess.run([sys.executable, __file__, "--worker", str(mesh_path), str(k), str(budget),
                            str(result_path)], capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t
    if child.returncode != 0:
        raise RuntimeError(f"spectra child process failed ({child.returncode}):\n{child.stderr}")
    fig = json.loads(child.stdout.strip().splitlines()[-1])
    with np.load(result_path) as res:
        evals, evecs, mass = res["evals"], res["evecs"], res["mass"]
    gram = evecs.T @ (mass[:, None] * evecs)
    return {**fig, "budget": int(budget), "child_wall_seconds": wall, "evals": evals,
            "orthonormality_error": float(np.abs(gram - np.eye(k)).max())}


def run(n_vertices, k, seed, budget, compare):
    """Generate the mesh here, time its spectrum (and the exact one with `compare`) in child processes."""
    load_start = os.getloadavg()
    t = time.perf_counter()
    shape = make_shape(n_vertices, seed=seed, deform=0.5)
    generate_seconds = time.perf_counter() - t
    runs = {}
    with tempfile.TemporaryDirectory(prefix="roifmap-spectra-") as tmp:
        mesh_path = Path(tmp) / "mesh.npz"
        np.savez(mesh_path, vertices=shape.vertices, faces=shape.faces)
        runs["default"] = _spectrum(mesh_path, k, budget, Path(tmp) / "spectrum.npz")
        if compare:
            runs["exact"] = _spectrum(mesh_path, k, 0, Path(tmp) / "exact.npz")
    seconds, memory = targets(len(shape.vertices))
    fig = {"n_vertices": int(len(shape.vertices)), "n_faces": int(len(shape.faces)), "k": int(k), "seed": int(seed),
           "generate_seconds": generate_seconds, "load_average_start": load_start,
           "load_average_end": os.getloadavg(), "target_seconds": seconds, "target_bytes": memory}
    evals = runs["default"]["evals"]
    fig["lambda_1"], fig["lambda_k"] = float(evals[1]), float(evals[-1])
    if compare:
        exact = runs["exact"]["evals"]
        fig["max_relative_eigenvalue_difference"] = float(np.max(np.abs(evals[1:] - exact[1:]) / exact[1:]))
    for run_fig in runs.values():
        del run_fig["evals"]
    fig["runs"] = runs
    fig["pass_time"] = bool(runs["default"]["seconds"] < seconds)
    fig["pass_memory"] = bool(runs["default"]["peak_rss_bytes"] < memory)
    return fig


def main(argv=None):
    if argv is None:
        argv = sys.argv[1:]
    if argv[:1] == ["--worker"]:
        _worker(argv[1], int(argv[2]), int(argv[3]), argv[4])
        return 0
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vertices", type=int, default=50_000, help="vertices of the generated mesh")
    parser.add_argument("--k", type=int, default=100, help="eigenpairs")
    parser.add_argument("--seed", type=int, default=1, help="seed of the generated shape")
    parser.add_argument("--budget", type=int, default=Settings().spectrum_budget,
                        help="core.compute_spectrum's budget (0: the exact solve)")
    parser.add_argument("--compare", action="store_true", help="also run the exact solve and compare eigenvalues")
    parser.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    args = parser.parse_args(argv)

    fig = run(args.vertices, args.k, args.seed, args.budget, args.compare)
    verdict = {True: "PASS", False: "FAIL"}
    print(f"mesh: generated creature, {fig['n_vertices']} vertices, {fig['n_faces']} faces (generated in "
          f"{fig['generate_seconds']:.1f} s, not counted); load average {fig['load_average_start'][0]:.2f} at start, "
          f"{fig['load_average_end'][0]:.2f} at end")
    for name, r in fig["runs"].items():
        print(f"{name} (budget {r['budget']}): K = {fig['k']} in {r['seconds']:.2f} s, peak "
              f"{r['peak_rss_bytes'] / 2**20:.0f} MiB, max |Phi^T A Phi - I| = {r['orthonormality_error']:.1e}, "
              f"relative residual max {r['residual_max']:.2e} / median {r['residual_median']:.2e}")
    print(f"lambda_1 = {fig['lambda_1']:.3f}, lambda_K = {fig['lambda_k']:.1f} (unit area)")
    if "max_relative_eigenvalue_difference" in fig:
        print(f"eigenvalues against the exact solve: max relative difference "
              f"{fig['max_relative_eigenvalue_difference']:.2e} (target < 1e-2)")
    print(f"target time   < {fig['target_seconds']:.0f} s : {verdict[fig['pass_time']]}")
    print(f"target memory < {fig['target_bytes'] / 2**30:.0f} GiB: {verdict[fig['pass_memory']]}")
    if args.json:
        args.json.write_text(json.dumps(fig, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
