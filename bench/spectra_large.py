"""Bench: Laplacian spectrum of a large mesh (default 50k vertices, K = 100): wall time and peak memory.

The mesh is a posed creature from `core.synthetic.make_shape` (no real data needed). The spectrum runs in
a child process that does nothing else (load the mesh, `core.compute_spectrum`, save the result), so the
peak resident memory of that child, `getrusage(RUSAGE_CHILDREN).ru_maxrss`, is the cost of the spectra
plus the interpreter and its imports. Targets: < 30 s and < 2 GB. Figures are printed, not asserted.

    .venv/bin/python bench/spectra_large.py [--vertices 50000] [--k 100] [--seed 1] [--json out.json]
"""

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))

from core import compute_spectrum  # noqa: E402
from core.synthetic import make_shape  # noqa: E402

TARGET_SECONDS = 30.0
TARGET_BYTES = 2 * 2**30


def _worker(mesh_path, k, result_path):
    """Child process: the spectrum of the saved mesh, its time on stdout, the eigenpairs to result_path."""
    with np.load(mesh_path) as mesh:
        vertices, faces = mesh["vertices"], mesh["faces"]
    t = time.perf_counter()
    spec = compute_spectrum(vertices, faces, k, cache=False, name="large mesh")
    seconds = time.perf_counter() - t
    np.savez(result_path, evals=spec.evals, evecs=spec.evecs, mass=spec.mass)
    print(json.dumps({"seconds": seconds}))


def run(n_vertices, k, seed):
    """Generate the mesh here, time its spectrum in a child process; returns a dict of figures."""
    t = time.perf_counter()
    shape = make_shape(n_vertices, seed=seed, deform=0.5)
    generate_seconds = time.perf_counter() - t
    with tempfile.TemporaryDirectory(prefix="roifmap-spectra-") as tmp:
        mesh_path, result_path = Path(tmp) / "mesh.npz", Path(tmp) / "spectrum.npz"
        np.savez(mesh_path, vertices=shape.vertices, faces=shape.faces)
        t = time.perf_counter()
        child = subprocess.run(
            [sys.executable, __file__, "--worker", str(mesh_path), str(k), str(result_path)],
            capture_output=True,
            text=True,
            check=False,
        )
        child_seconds = time.perf_counter() - t
        if child.returncode != 0:
            raise RuntimeError(f"spectra child process failed ({child.returncode}):\n{child.stderr}")
        # Linux reports ru_maxrss in KiB; this process has no other children, so it is the child's peak
        peak_bytes = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024
        seconds = json.loads(child.stdout.strip().splitlines()[-1])["seconds"]
        with np.load(result_path) as res:
            evals, evecs, mass = res["evals"], res["evecs"], res["mass"]
    gram = evecs.T @ (mass[:, None] * evecs)
    return {
        "n_vertices": int(len(shape.vertices)),
        "n_faces": int(len(shape.faces)),
        "k": int(k),
        "seed": int(seed),
        "generate_seconds": generate_seconds,
        "spectrum_seconds": seconds,
        "child_wall_seconds": child_seconds,
        "peak_rss_bytes": int(peak_bytes),
        "orthonormality_error": float(np.abs(gram - np.eye(k)).max()),
        "lambda_1": float(evals[1]),
        "lambda_k": float(evals[-1]),
        "target_seconds": TARGET_SECONDS,
        "target_bytes": TARGET_BYTES,
        "pass_time": bool(seconds < TARGET_SECONDS),
        "pass_memory": bool(peak_bytes < TARGET_BYTES),
    }


def main(argv=None):
    if argv is None:
        argv = sys.argv[1:]
    if argv[:1] == ["--worker"]:
        _worker(argv[1], int(argv[2]), argv[3])
        return 0
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vertices", type=int, default=50_000, help="vertices of the generated mesh")
    parser.add_argument("--k", type=int, default=100, help="eigenpairs")
    parser.add_argument("--seed", type=int, default=1, help="seed of the generated shape")
    parser.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    args = parser.parse_args(argv)

    fig = run(args.vertices, args.k, args.seed)
    verdict = {True: "PASS", False: "FAIL"}
    print(
        f"mesh: generated creature, {fig['n_vertices']} vertices, {fig['n_faces']} faces "
        f"(generated in {fig['generate_seconds']:.1f} s, not counted)"
    )
    print(
        f"spectrum K = {fig['k']}: {fig['spectrum_seconds']:.2f} s in the child "
        f"({fig['child_wall_seconds']:.2f} s child wall time incl. interpreter start and I/O)"
    )
    print(f"peak memory of the child (ru_maxrss): {fig['peak_rss_bytes'] / 2**20:.0f} MiB")
    print(
        f"check: max |Phi^T A Phi - I| = {fig['orthonormality_error']:.1e}, "
        f"lambda_1 = {fig['lambda_1']:.3f}, lambda_K = {fig['lambda_k']:.1f} (unit area)"
    )
    print(f"target time   < {TARGET_SECONDS:.0f} s : {verdict[fig['pass_time']]}")
    print(f"target memory < {TARGET_BYTES / 2**30:.0f} GiB: {verdict[fig['pass_memory']]}")
    if args.json:
        args.json.write_text(json.dumps(fig, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
