"""Conversions between vertex maps and functional maps, and vertex-map inversion (dossier §0, §7).

Direction is law (dossier §0.1): a functional map 1 -> 2, ``fm_12`` (k2, k1), is the pull-back by the
vertex map 2 -> 1, ``p2p_21`` (n2,) with values on shape 1. Every function here names both.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .recovery import SearchIndex, nearest_vertices


def fm_from_p2p(p2p_21: np.ndarray, evecs_1: np.ndarray, evecs_2: np.ndarray, mass_2: np.ndarray | None) -> np.ndarray:
    """Functional map 1 -> 2 pulled back by the vertex map 2 -> 1.

    p2p_21 : (n2,) int, values in [0, n1); evecs_1 : (n1, k1); evecs_2 : (n2, k2); mass_2 : (n2,) or None.
    Returns fm_12 (k2, k1) = evecs_2^T A_2 evecs_1[p2p_21] (the A-orthonormal pseudo-inverse). With
    ``mass_2=None`` (rows are a subsample, no valid mass) it is the Euclidean least-squares solution.
    """
    if len(p2p_21) != len(evecs_2):
        raise ValueError(f"p2p_21 has {len(p2p_21)} entries but shape 2 has {len(evecs_2)} rows")
    if mass_2 is None:
        return fm_from_p2p_weighted(p2p_21, evecs_1, evecs_2, None)
    return evecs_2.T @ (mass_2[:, None] * evecs_1[p2p_21])


def fm_from_p2p_weighted(
    p2p_21: np.ndarray, evecs_1: np.ndarray, evecs_2: np.ndarray, weights_2: np.ndarray | None, *,
    gram_2: np.ndarray | None = None,
) -> np.ndarray:
    """Functional map 1 -> 2 fitted by weighted least squares on rows of shape 2 that are a vertex sample.

    p2p_21 : (s2,) int, values in [0, n1); evecs_1 : (n1, k1); evecs_2 : (s2, k2), the sampled rows;
    weights_2 : (s2,) positive, e.g. the mass of each sample's cell (core.sampling.sample_mass), or None for
    equal weights. Returns fm_12 (k2, k1) minimising sum_q w_q |fm_12^T evecs_2[q] - evecs_1[p2p_21[q]]|^2: on
    all vertices with w = mass it is fm_from_p2p's projection, since evecs_2 is mass-orthonormal.
    gram_2 : optional (>= k2, >= k2) weighted_gram of the same rows with the same weights in a basis whose first k2
    columns are evecs_2, for a caller fitting one sample at many sizes (ZoomOut): its leading block is this size's
    normal matrix, otherwise about half of the fit's cost.
    """
    if len(p2p_21) != len(evecs_2):
        raise ValueError(f"p2p_21 has {len(p2p_21)} entries but shape 2 has {len(evecs_2)} rows")
    k2 = evecs_2.shape[1]
    if len(evecs_2) <= k2:
        raise ValueError(f"least squares on {len(evecs_2)} rows cannot determine {k2} coefficients")
    if gram_2 is not None and len(gram_2) < k2:
        raise ValueError(f"gram_2 of size {len(gram_2)} cannot serve a basis of {k2} functions")
    weighted = _weighted_rows(evecs_2, weights_2)
    normal = weighted.T @ evecs_2 if gram_2 is None else gram_2[:k2, :k2]
    return np.linalg.solve(normal, weighted.T @ evecs_1[p2p_21])


def weighted_gram(evecs_2: np.ndarray, weights_2: np.ndarray | None) -> np.ndarray:
    """(k2, k2) evecs_2^T W evecs_2 of sampled rows evecs_2 (s2, k2) with weights_2 (s2,) (None: W = I), the normal
    matrix of fm_from_p2p_weighted at every size up to k2 (gram_2)."""
    return _weighted_rows(evecs_2, weights_2).T @ evecs_2


def _weighted_rows(evecs_2: np.ndarray, weights_2: np.ndarray | None) -> np.ndarray:
    return evecs_2 if weights_2 is None else weights_2[:, None] * evecs_2


def p2p_from_fm(fm_12: np.ndarray, evecs_1: np.ndarray, evecs_2: np.ndarray, *, adjoint: bool = False,
                search_1: SearchIndex | None = None) -> np.ndarray:
    """Vertex map 2 -> 1 recovered from the functional map 1 -> 2 (seed Eq. 3).

    fm_12 : (k2, k1); evecs_1 : (n1, >=k1); evecs_2 : (n2, >=k2). Returns p2p_21 (n2,) with values in [0, n1):
    for every row of evecs_2 the nearest row of evecs_1 fm_12^T (rows are unweighted, dossier §0.2).
    ``adjoint=True`` compares evecs_2 fm_12 against evecs_1 instead. search_1 : shape 1's search index
    (core.recovery; None: the exhaustive search).
    """
    k2, k1 = fm_12.shape
    if adjoint:
        return nearest_vertices(evecs_1[:, :k1], evecs_2[:, :k2] @ fm_12, search_1)
    return nearest_vertices(evecs_1[:, :k1] @ fm_12.T, evecs_2[:, :k2], search_1)


def invert_p2p(
    p2p_ji: np.ndarray,
    n_i: int,
    *,
    fill: str = "random",
    vertices_i: np.ndarray | None = None,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Invert a vertex map j -> i into a vertex map i -> j (seed §3.1, dossier §7.3).

    p2p_ji : (n_j,) int with values in [0, n_i). Returns ``p2p_ij`` (n_i,) with values in [0, n_j) and
    ``hit`` (n_i,) bool, the vertices of i that p2p_ji reaches. A hit vertex q gets the smallest p with
    p2p_ji[p] = q (deterministic). Unhit vertices get a seeded random vertex of j (``fill="random"``,
    the paper's rule) or the value of the spatially nearest hit vertex (``fill="nearest"``, needs
    ``vertices_i`` (n_i, 3)).
    """
    p2p_ji = np.asarray(p2p_ji)
    if p2p_ji.ndim != 1 or (len(p2p_ji) and (p2p_ji.min() < 0 or p2p_ji.max() >= n_i)):
        raise ValueError(f"p2p_ji must be a 1-D array of vertex ids in [0, {n_i})")
    targets, first = np.unique(p2p_ji, return_index=True)
    p2p_ij = np.empty(n_i, dtype=np.int64)
    hit = np.zeros(n_i, dtype=bool)
    hit[targets] = True
    p2p_ij[targets] = first
    missing = np.flatnonzero(~hit)
    if len(missing):
        if fill == "random":
            p2p_ij[missing] = np.random.default_rng(seed).integers(0, len(p2p_ji), size=len(missing))
        elif fill == "nearest":
            if vertices_i is None or len(vertices_i) != n_i:
                raise ValueError("fill='nearest' needs vertices_i with one row per vertex of shape i")
            nearest_hit = cKDTree(vertices_i[targets]).query(vertices_i[missing], workers=-1)[1]
            p2p_ij[missing] = first[nearest_hit]
        else:
            raise ValueError(f"fill must be 'random' or 'nearest', got {fill!r}")
    return p2p_ij, hit
