"""Built-in demo: match a generated pair of shapes with known truth and print the errors.

``python -m core.demo [--vertices 3000 4000] [--seed 0]``. The pair is an asymmetric creature and a
near-isometrically bent, independently remeshed, moved and rescaled copy of it (core.synthetic).
"""

from __future__ import annotations

import argparse
import json
import time

from .evaluate import mean_geodesic_error
from .pairwise import match_pair
from .settings import Settings
from .synthetic import make_pair


def run(n_a: int = 3000, n_b: int = 4000, seed: int = 0, deform: float = 0.6) -> dict:
    """Match make_pair(n_a, n_b) and return the mean geodesic errors (/ sqrt(area)) and timings."""
    a, b, truth_ab, truth_ba = make_pair(n_a, n_b, seed=seed, deform=deform)
    start = time.perf_counter()
    maps = match_pair((a.vertices, a.faces), (b.vertices, b.faces), settings=Settings())
    elapsed = time.perf_counter() - start
    errors = {
        "initial_ab": mean_geodesic_error(b.vertices, b.faces, maps.initial_ab, truth_ab),
        "refined_ab": mean_geodesic_error(b.vertices, b.faces, maps.refined_ab, truth_ab),
        "initial_ba": mean_geodesic_error(a.vertices, a.faces, maps.initial_ba, truth_ba),
        "refined_ba": mean_geodesic_error(a.vertices, a.faces, maps.refined_ba, truth_ba),
    }
    return {
        "vertices": [len(a.vertices), len(b.vertices)],
        "mean_geodesic_error_over_sqrt_area": errors,
        "seconds": {"total": elapsed, **maps.timings},
        "warnings": maps.warnings,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vertices", type=int, nargs=2, default=(3000, 4000), metavar=("N_A", "N_B"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--deform", type=float, default=0.6)
    args = parser.parse_args(argv)
    report = run(*args.vertices, seed=args.seed, deform=args.deform)
    print(f"matched a generated pair of {report['vertices'][0]} and {report['vertices'][1]} vertices")
    for name, value in report["mean_geodesic_error_over_sqrt_area"].items():
        print(f"  {name:<11} mean geodesic error / sqrt(area): {value:.4f}")
    print("  seconds: " + ", ".join(f"{k} {v:.2f}" for k, v in report["seconds"].items()))
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
