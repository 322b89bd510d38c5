"""Nearest-neighbour search between point embeddings, fast in both low and high dimension.

A KD-tree wins for 3-D positions. Spectral embeddings are another matter: the queries come from
another shape and lie off the tree's points, and from ~10 dimensions on a blocked BLAS brute force
(``argmin |y|^2 - 2 x.y`` per block of queries) is 2-20x faster than cKDTree (measured on FAUST,
5k points, 10-100 dimensions; the dossier's §7.2 crossover of ~50 was for self-queries).
Spectral embeddings are O(1) in unit area, so float32 products keep the nearest neighbour except
for near-ties, which do not matter for a correspondence.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

KDTREE_MAX_DIM = 8
BLOCK_ELEMENTS = 1 << 21  # distance-block budget (elements), ~8 MB in float32


def nearest_neighbors(points: np.ndarray, queries: np.ndarray, *, method: str = "auto") -> np.ndarray:
    """Index of the nearest row of ``points`` for every row of ``queries``.

    points : (n, d), queries : (m, d) -> (m,) int64 in [0, n).
    method : "auto" (KD-tree when d <= KDTREE_MAX_DIM, else brute force), "kdtree" or "brute".
    """
    if points.ndim != 2 or queries.ndim != 2 or points.shape[1] != queries.shape[1]:
        raise ValueError(f"points {points.shape} and queries {queries.shape} must be 2-D with equal widths")
    if method == "auto":
        method = "kdtree" if points.shape[1] <= KDTREE_MAX_DIM else "brute"
    if method == "kdtree":
        return cKDTree(points).query(queries, k=1, workers=-1)[1].astype(np.int64)
    if method == "brute":
        return _brute_force(points, queries)
    raise ValueError(f"method must be 'auto', 'kdtree' or 'brute', got {method!r}")


def augmented_points(points: np.ndarray) -> np.ndarray:
    """(n, d + 1) float32 rows [x, -|x|^2 / 2] of points (n, d): the nearest row to q maximises its product with
    augmented_queries' [q, 1]."""
    n, d = points.shape
    p = np.empty((n, d + 1), dtype=np.float32)
    p[:, :d] = points
    p[:, d] = -0.5 * np.einsum("nd,nd->n", p[:, :d], p[:, :d])
    return p


def augmented_queries(queries: np.ndarray) -> np.ndarray:
    """(m, d + 1) float32 rows [q, 1] of queries (m, d)."""
    q = np.ones((len(queries), queries.shape[1] + 1), dtype=np.float32)
    q[:, :-1] = queries
    return q


def _brute_force(points: np.ndarray, queries: np.ndarray) -> np.ndarray:
    # argmin |x - y|^2 = argmax (x.y - |y|^2 / 2), |x|^2 being constant per query: with the half squared norms as
    # one more coordinate of the points (and 1 of the queries) each block is one GEMM and one argmax, without a
    # pass to subtract them (15-40 % of the search on FAUST-sized blocks)
    n = len(points)
    p, q = augmented_points(points), augmented_queries(queries)
    out = np.empty(len(q), dtype=np.int64)
    block = max(1, BLOCK_ELEMENTS // max(1, n))
    for start in range(0, len(q), block):
        out[start : start + block] = np.argmax(q[start : start + block] @ p.T, axis=1)
    return out
