"""Vertex samples of a mesh: farthest points (the iterative refinements run on them), cells of a cubic grid
(bounded SHOT supports, the finest search cells) and the mass of each sample's cell."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

BALL_POINTS = 16_384  # fewer points than this are updated whole: the KD-tree's ball queries cost more there


def farthest_point_sampling(points: np.ndarray, n_samples: int, *, seed: int = 0) -> np.ndarray:
    """Indices (min(n_samples, n),) of a Euclidean farthest-point sample of points (n, d), seeded start."""
    n = len(points)
    if n_samples >= n:
        return np.arange(n)
    # columns as separate arrays: the per-sample update is then plain element-wise arithmetic; as a (n, d) @ (d,)
    # product it went to a threaded BLAS gemv whose start-up cost dominates (25x slower on 2 busy cores)
    points = np.asarray(points, dtype=np.float64)
    cols = [np.ascontiguousarray(c) for c in points.T]
    tree = None
    ball = n >= BALL_POINTS and bool(np.isfinite(points).all())  # a KD-tree refuses non-finite points
    chosen = np.empty(n_samples, dtype=np.int64)
    chosen[0] = np.random.default_rng(seed).integers(n)
    dist = _squared_distance(cols, chosen[0])
    for i in range(1, n_samples):
        c = int(np.argmax(dist))
        chosen[i] = c
        if tree is None:
            nearer = _squared_distance(cols, c)
            if ball and np.count_nonzero(nearer < dist) < n // 16:
                tree = cKDTree(points)
            np.minimum(dist, nearer, out=dist)
            continue
        # only points nearer to c than dist[c], the largest distance left, can get nearer: on a surface evenly
        # sampled, ~n / i of them once the sample is past its first points, so the whole sample costs O(n log s)
        # instead of O(n s) (a generated 200k-vertex mesh, 1500 samples: 4.1-4.6 -> 0.34-0.42 s on a busy machine;
        # 50k: 0.7 -> 0.1 s). The ball is a little wider than that, so rounding loses none: the same samples.
        near = np.asarray(tree.query_ball_point(points[c], math.sqrt(dist[c]) * (1 + 1e-9), return_sorted=False),
                          dtype=np.int64)
        dist[near] = np.minimum(dist[near], _squared_distance(cols, c, near))
    return chosen


def _squared_distance(cols: list, c: int, rows: np.ndarray | None = None) -> np.ndarray:
    """Squared Euclidean distances from point c to every point ((n,)) or to the points rows ((r,)), the points given
    as d columns (n,)."""
    part = [col if rows is None else col[rows] for col in cols]
    out = np.square(part[0] - cols[0][c])
    for col, whole in zip(part[1:], cols[1:], strict=True):
        out += np.square(col - whole[c])
    return out


def grid_samples(vertices: np.ndarray, area: float, wanted: float) -> tuple[np.ndarray, np.ndarray]:
    """About ``wanted`` vertices of a surface of total ``area`` (vertices (N, 3)): the first vertex (lowest id) of
    each occupied cell of a cubic grid. Returns (ids (S,) ascending, owner (N,) each vertex's cell: the position of
    its cell's vertex in ids). O(N log N), where farthest points cost O(N) per sample. The grid is the world's
    axes, so a moved copy of the mesh gets other cells."""
    cell = math.sqrt(area / wanted)
    for _ in range(4):
        keys = np.floor(vertices / cell).astype(np.int64)
        _, first, owner = np.unique(keys, axis=0, return_index=True, return_inverse=True)
        # a surface crosses more cells than its area counts in cell areas (obliquely, curved): widen by the excess;
        # after the last pass the cells are kept whatever their number
        if len(first) <= 1.1 * wanted:
            break
        cell *= math.sqrt(len(first) / wanted)
    # np.unique orders the cells lexicographically: the ids ascending instead, owner renumbered to match
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return first[order], rank[owner.reshape(-1)]


def sample_mass(vertices: np.ndarray, mass: np.ndarray, samples: np.ndarray) -> np.ndarray:
    """(s,) the mass of each sample's cell: the summed vertex masses (N,) of the vertices (N, 3) nearest to it.

    Least squares on samples weighted by it integrates as the mass matrix does; a farthest-point sample is only
    roughly uniform in area, and equal weights cost 1-2 % of ZoomOut's accuracy on FAUST (bench/README.md).
    """
    owner = cKDTree(vertices[samples]).query(vertices, workers=-1)[1]
    return np.bincount(owner, weights=mass, minlength=len(samples))
