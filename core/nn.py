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


def nearest_neighbors(points: np.ndarray, queries: np.ndarray, *, method: str = "auto",
                      sq_norms: np.ndarray | None = None) -> np.ndarray:
    """Index of the nearest row of ``points`` for every row of ``queries``.

    points : (n, d), queries : (m, d) -> (m,) int64 in [0, n).
    method : "auto" (KD-tree when d <= KDTREE_MAX_DIM, else brute force), "kdtree" or "brute".
    sq_norms : optional (n,) values taking the place of the points' squared norms (stacked_search; brute force).
    """
    if points.ndim != 2 or queries.ndim != 2 or points.shape[1] != queries.shape[1]:
        raise ValueError(f"points {points.shape} and queries {queries.shape} must be 2-D with equal widths")
    if method == "auto":
        method = "kdtree" if points.shape[1] <= KDTREE_MAX_DIM and sq_norms is None else "brute"
    if method == "kdtree":
        if sq_norms is not None:
            raise ValueError("sq_norms needs method 'brute' (a KD-tree compares the points' own norms)")
        return cKDTree(points).query(queries, k=1, workers=-1)[1].astype(np.int64)
    if method == "brute":
        return _brute_force(points, queries, sq_norms)
    raise ValueError(f"method must be 'auto', 'kdtree' or 'brute', got {method!r}")


def augmented_points(points: np.ndarray, sq_norms: np.ndarray | None = None) -> np.ndarray:
    """(n, d + 1) float32 rows [x, -|x|^2 / 2] of points (n, d): the nearest row to q maximises its product with
    augmented_queries' [q, 1]. sq_norms : optional (n,) values taking the place of |x|^2 (see stacked_search)."""
    n, d = points.shape
    p = np.empty((n, d + 1), dtype=np.float32)
    p[:, :d] = points
    p[:, d] = -0.5 * (np.einsum("nd,nd->n", p[:, :d], p[:, :d]) if sq_norms is None else sq_norms)
    return p


def stacked_search(blocks: list, weights: list) -> tuple[np.ndarray, np.ndarray]:
    """The search that compares points [a_1, ..., a_b] (blocks of (n, d) each) with queries [q, ..., q] (one query
    (m, d) repeated), block t weighted by weights[t] >= 0, in d dimensions instead of b d.

    Returns (points (n, d), sq_norms (n,)) for nearest_neighbors or core.recovery.nearest_vertices: since
    sum_t w_t |a_t - q|^2 = sum_t w_t |a_t|^2 - 2 q . sum_t w_t a_t + |q|^2 sum_t w_t, and the last term is the
    same for every point, the nearest point is the one minimising sq_norms - 2 q . points.
    """
    if len(blocks) != len(weights) or not blocks:
        raise ValueError(f"stacked_search: {len(blocks)} blocks and {len(weights)} weights (one each, at least one)")
    # accumulated in place: a sum() of the weighted blocks allocated four (n, d) arrays, on a 200k-vertex pair 0.2 s
    # of every dense bijective recovery
    points = weights[0] * blocks[0]
    sq_norms = weights[0] * np.einsum("nd,nd->n", blocks[0], blocks[0])
    scratch = np.empty_like(points)
    for w, a in zip(weights[1:], blocks[1:], strict=True):
        points += np.multiply(a, w, out=scratch)
        sq_norms += w * np.einsum("nd,nd->n", a, a)
    return points, sq_norms


def augmented_queries(queries: np.ndarray) -> np.ndarray:
    """(m, d + 1) float32 rows [q, 1] of queries (m, d)."""
    q = np.ones((len(queries), queries.shape[1] + 1), dtype=np.float32)
    q[:, :-1] = queries
    return q


def _brute_force(points: np.ndarray, queries: np.ndarray, sq_norms: np.ndarray | None = None) -> np.ndarray:
    # argmin |x - y|^2 = argmax (x.y - |y|^2 / 2), |x|^2 being constant per query: with the half squared norms as
    # one more coordinate of the points (and 1 of the queries) each block is one GEMM and one argmax, without a
    # pass to subtract them (15-40 % of the search on FAUST-sized blocks)
    n = len(points)
    p, q = augmented_points(points, sq_norms), augmented_queries(queries)
    out = np.empty(len(q), dtype=np.int64)
    block = max(1, BLOCK_ELEMENTS // max(1, n))
    for start in range(0, len(q), block):
        out[start : start + block] = np.argmax(q[start : start + block] @ p.T, axis=1)
    return out
