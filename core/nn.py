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
_BLOCK_ELEMENTS = 1 << 23  # distance-block budget (elements), ~32 MB in float32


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


def _brute_force(points: np.ndarray, queries: np.ndarray) -> np.ndarray:
    p = np.ascontiguousarray(points, dtype=np.float32)
    q = np.ascontiguousarray(queries, dtype=np.float32)
    half_sq = 0.5 * np.einsum("nd,nd->n", p, p)
    out = np.empty(len(q), dtype=np.int64)
    block = max(1, _BLOCK_ELEMENTS // max(1, len(p)))
    for start in range(0, len(q), block):
        # argmin |x - y|^2 = argmin (|y|^2 / 2 - x.y); |x|^2 is constant per query
        scores = q[start : start + block] @ p.T
        np.subtract(half_sq[None, :], scores, out=scores)
        out[start : start + block] = np.argmin(scores, axis=1)
    return out
