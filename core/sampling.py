"""Farthest-point sampling of vertices, used to run iterative refinements on a subsample."""

from __future__ import annotations

import numpy as np


def farthest_point_sampling(points: np.ndarray, n_samples: int, *, seed: int = 0) -> np.ndarray:
    """Indices (min(n_samples, n),) of a Euclidean farthest-point sample of points (n, d), seeded start."""
    n = len(points)
    if n_samples >= n:
        return np.arange(n)
    pts = np.ascontiguousarray(points - points.mean(axis=0))
    half_sq = 0.5 * np.einsum("nd,nd->n", pts, pts)
    chosen = np.empty(n_samples, dtype=np.int64)
    chosen[0] = np.random.default_rng(seed).integers(n)
    # |x - c|^2 / 2 = |x|^2 / 2 + |c|^2 / 2 - x.c : one matrix-vector product per sample
    dist = half_sq + half_sq[chosen[0]] - pts @ pts[chosen[0]]
    step = np.empty(n)
    for i in range(1, n_samples):
        c = int(np.argmax(dist))
        chosen[i] = c
        np.dot(pts, pts[c], out=step)
        np.subtract(half_sq + half_sq[c], step, out=step)
        np.minimum(dist, step, out=dist)
    return chosen
