"""Precise point maps: each vertex of shape i maps to a point on a triangle of shape j, not to a vertex.

This is the extension the seed paper suggests in §6.4 (Ezuz & Ben-Chen 2017, "Deblurring and Denoising
of Maps between Shapes"): a vertex map rounds every image to a vertex of j, an error of about half an
edge even where the embeddings agree perfectly. Here each vertex q of i goes to the point of a triangle
of j whose barycentric combination of embedding rows is nearest to ``emb_i[q]``, a constrained least
squares on the 2-simplex solved exactly per triangle. A map i -> j has one entry per vertex of i
(README, "Direction convention"): ``face_ids[q]`` is a triangle of j and ``barycentric[q]`` the weights
of its three corners. :func:`interpolate_on_faces` turns such a map into 3-D points of j or carries a
per-vertex function of j back to i (the add-on's transfers).

Cost: one nearest-vertex search (core/nn.py) plus, per vertex of i, the ~6 triangles around its nearest
vertex (and a few more for the ~3-8 % whose best point lies on that ring's outer edge); no N_i x N_j
array. The paper's denoising step (each image also pulled towards the mean of its neighbours' images)
is left out: on generated pairs it changed the mean distance to the true point by -15 % to +3 %,
not enough to justify another weight to tune.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .nn import nearest_neighbors

# (candidate pairs x dimensions) per block; the projection keeps about eight such float64 arrays, ~32 MB
_BLOCK_ELEMENTS = 1 << 19


def project_on_triangles(queries: np.ndarray, corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact nearest point of each triangle to its query, in any dimension.

    queries : (P, d); corners : (P, 3, d), the triangle of each query.
    Returns (barycentric (P, 3) float64, non-negative, rows summing to 1; squared distance (P,)):
    the minimiser over the simplex of |queries[p] - sum_k b_k corners[p, k]|^2. The objective is a convex
    quadratic, so the unconstrained optimum is the answer when it lies inside; otherwise the answer is on
    the boundary, the best of the three edges' clamped 1-D optima (which include the corners). A point
    on an edge has exactly 0 on the opposite corner.
    """
    x = np.asarray(queries, dtype=np.float64)
    c = np.asarray(corners, dtype=np.float64)
    if x.ndim != 2 or c.shape != (len(x), 3, x.shape[1]):
        raise ValueError(f"queries {x.shape} and corners {c.shape} must be (P, d) and (P, 3, d)")
    r = x - c[:, 0]
    e1 = c[:, 1] - c[:, 0]
    e2 = c[:, 2] - c[:, 0]
    a = np.einsum("pd,pd->p", e1, e1)
    b = np.einsum("pd,pd->p", e1, e2)
    cc = np.einsum("pd,pd->p", e2, e2)
    d1 = np.einsum("pd,pd->p", e1, r)
    d2 = np.einsum("pd,pd->p", e2, r)
    rr = np.einsum("pd,pd->p", r, r)
    e12 = a - 2.0 * b + cc  # |c2 - c1|^2
    det = a * cc - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s_in = (cc * d1 - b * d2) / det
        t_in = (a * d2 - b * d1) / det
        # 1-D optima along the edges c0 -> c1, c0 -> c2 and c1 -> c2, clamped to the segments
        s_01 = np.clip(np.where(a > 0, d1 / a, 0.0), 0.0, 1.0)
        t_02 = np.clip(np.where(cc > 0, d2 / cc, 0.0), 0.0, 1.0)
        u_12 = np.clip(np.where(e12 > 0, (d2 - d1 + a - b) / e12, 0.0), 0.0, 1.0)
        # a (nearly) degenerate triangle has no reliable interior solution; its edges cover it
        inside = (det > 1e-12 * a * cc) & (s_in >= 0) & (t_in >= 0) & (s_in + t_in <= 1)
    s_in, t_in = np.where(inside, s_in, 0.0), np.where(inside, t_in, 0.0)
    zero = np.zeros_like(a)
    # (s, t) = weights of c1 and c2 for each of the four candidates
    s_all = np.stack([s_in, s_01, zero, 1.0 - u_12])
    t_all = np.stack([t_in, zero, t_02, u_12])
    # |r - s e1 - t e2|^2 expanded on the Gram matrix: no second pass over the d coordinates
    res = rr - 2.0 * (s_all * d1 + t_all * d2) + s_all * s_all * a + 2.0 * s_all * t_all * b + t_all * t_all * cc
    res = np.maximum(res, 0.0)
    res[0, ~inside] = np.inf
    best = np.argmin(res, axis=0)
    cols = np.arange(len(a))
    s, t = s_all[best, cols], t_all[best, cols]
    bary = np.stack([np.where(best == 3, 0.0, np.maximum(1.0 - s - t, 0.0)), s, t], axis=1)
    bary /= bary.sum(axis=1, keepdims=True)
    return bary, res[best, cols]


def vertex_faces(faces: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """(n_vertices, F) sparse incidence: row v lists the faces around vertex v (its one-ring).

    faces : (F, 3) int in [0, n_vertices).
    """
    faces = np.asarray(faces, dtype=np.int64)
    rows = faces.ravel()
    cols = np.repeat(np.arange(len(faces), dtype=np.int64), 3)
    inc = sp.csr_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(n_vertices, len(faces)))
    inc.sum_duplicates()
    inc.sort_indices()
    return inc


def _candidates(seeds: np.ndarray, incidence: sp.csr_matrix) -> tuple[np.ndarray, np.ndarray]:
    """Flattened (query, face) candidate pairs: the faces around each query's seed vertices.

    seeds : (m, s) int vertex ids of j per query. Returns (query (P,), face (P,)) int64, grouped by query
    in increasing order; a face reached from two seeds appears twice (harmless: the same answer twice).
    """
    m, n_seeds = seeds.shape
    flat = seeds.ravel()
    counts = np.diff(incidence.indptr)[flat]
    starts = incidence.indptr[flat]
    total = int(counts.sum())
    offsets = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    face = incidence.indices[np.repeat(starts, counts) + offsets].astype(np.int64)
    query = np.repeat(np.repeat(np.arange(m, dtype=np.int64), n_seeds), counts)
    return query, face


def _segment_argmin(values: np.ndarray, group: np.ndarray, n_groups: int) -> np.ndarray:
    """Index into ``values`` of the smallest entry of each group (groups sorted, none empty)."""
    order = np.lexsort((values, group))
    first = np.searchsorted(group[order], np.arange(n_groups))
    return order[first]


def point_map_from_embeddings(
    emb_i: np.ndarray,
    emb_j: np.ndarray,
    faces_j: np.ndarray,
    *,
    p2p_ij: np.ndarray | None = None,
    max_walks: int = 4,
) -> tuple[np.ndarray, np.ndarray]:
    """Precise point map i -> j: for each vertex of i, the nearest point of j's embedded triangles.

    emb_i : (N_i, d), emb_j : (N_j, d) embeddings compared row to row (as for the vertex map);
    faces_j : (F_j, 3) int triangles of j; p2p_ij : (N_i,) optional nearest-vertex map i -> j from the
    same embeddings (saves the search).
    Returns (face_ids (N_i,) int64 in [0, F_j), barycentric (N_i, 3) float64, non-negative, rows sum
    to 1): vertex q of i maps to sum_k barycentric[q, k] * (point of vertex faces_j[face_ids[q], k]).

    Candidates are the triangles around the nearest vertex. Where the best of them touches the ring's
    outer edge, the optimum may lie beyond it, so up to ``max_walks`` passes try the triangles around
    the current triangle's corners, for those vertices only, while that improves the fit.
    The nearest vertex is a corner of every first candidate and the fit only improves, so the answer is
    never farther than it, and an answer at a corner is that vertex (up to exact ties): the point map
    refines the vertex map.
    """
    emb_i = np.asarray(emb_i, dtype=np.float64)
    emb_j = np.asarray(emb_j, dtype=np.float64)
    faces_j = np.asarray(faces_j, dtype=np.int64)
    if emb_i.ndim != 2 or emb_j.ndim != 2 or emb_i.shape[1] != emb_j.shape[1]:
        raise ValueError(f"emb_i {emb_i.shape} and emb_j {emb_j.shape} must be 2-D with equal widths")
    if faces_j.ndim != 2 or faces_j.shape[1] != 3 or len(faces_j) == 0:
        raise ValueError(f"faces_j must be a non-empty (F, 3) array, got {faces_j.shape}")
    n_j = len(emb_j)
    if faces_j.min() < 0 or faces_j.max() >= n_j:
        raise ValueError(f"faces_j has vertex ids outside [0, {n_j})")
    incidence = vertex_faces(faces_j, n_j)
    if np.diff(incidence.indptr).min() == 0:
        raise ValueError("every vertex of j must lie on a face (a vertex on none has no triangle to map to)")
    if p2p_ij is None:
        p2p_ij = nearest_neighbors(emb_j, emb_i)
    p2p_ij = np.asarray(p2p_ij, dtype=np.int64)
    if p2p_ij.shape != (len(emb_i),) or (len(p2p_ij) and (p2p_ij.min() < 0 or p2p_ij.max() >= n_j)):
        raise ValueError(f"p2p_ij must be ({len(emb_i)},) vertex ids in [0, {n_j})")
    face_ids, bary, _ = _descend(emb_i, emb_j, faces_j, incidence, p2p_ij, max_walks)
    return face_ids, bary


def _descend(
    emb_i: np.ndarray,
    emb_j: np.ndarray,
    faces_j: np.ndarray,
    incidence: sp.csr_matrix,
    seed_ij: np.ndarray,
    max_walks: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Best point around each query's seed vertex, then walks while the fit improves.

    emb_i : (m, d); seed_ij : (m,) vertex ids of j. Returns (face (m,), barycentric (m, 3), squared
    embedding distance (m,)).
    """
    face_ids, bary, res = _best_on_rings(emb_i, emb_j, faces_j, incidence, seed_ij[:, None])
    at_seed = np.take_along_axis(bary, np.argmax(faces_j[face_ids] == seed_ij[:, None], axis=1)[:, None], axis=1)
    # an answer keeping weight on the seed lies inside the seed's ring, a neighbourhood of it on the
    # surface, so it is a local optimum; only answers on the ring's outer edges can improve by walking
    active = np.flatnonzero(at_seed[:, 0] == 0)
    for _ in range(max_walks):
        if len(active) == 0:
            break
        f, w, r = _best_on_rings(emb_i[active], emb_j, faces_j, incidence, faces_j[face_ids[active]])
        better = r < res[active]
        active = active[better]
        face_ids[active], bary[active], res[active] = f[better], w[better], r[better]
    return face_ids, bary, res


def _best_on_rings(
    emb_i: np.ndarray, emb_j: np.ndarray, faces_j: np.ndarray, incidence: sp.csr_matrix, seeds: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Best point of the triangles around each query's seed vertices.

    emb_i : (m, d) queries; seeds : (m, s) vertex ids of j. Returns (face (m,), barycentric (m, 3),
    squared embedding distance (m,)).
    """
    m = len(emb_i)
    face_ids = np.empty(m, dtype=np.int64)
    bary = np.empty((m, 3), dtype=np.float64)
    res = np.empty(m, dtype=np.float64)
    pairs_per_query = max(1, int(np.ceil(incidence.nnz / incidence.shape[0]))) * seeds.shape[1]
    block = max(1, _BLOCK_ELEMENTS // (pairs_per_query * max(1, emb_i.shape[1])))
    for start in range(0, m, block):
        stop = min(start + block, m)
        query, face = _candidates(seeds[start:stop], incidence)
        w, r = project_on_triangles(emb_i[start:stop][query], emb_j[faces_j[face]])
        best = _segment_argmin(r, query, stop - start)
        face_ids[start:stop], bary[start:stop], res[start:stop] = face[best], w[best], r[best]
    return face_ids, bary, res


def interpolate_on_faces(
    values_j: np.ndarray, faces_j: np.ndarray, face_ids: np.ndarray, barycentric: np.ndarray
) -> np.ndarray:
    """Per-vertex values of j evaluated at the points of a point map i -> j.

    values_j : (N_j,) or (N_j, p), e.g. the vertices of j (N_j, 3) for the 3-D image points, or a
    function to carry to i; faces_j : (F_j, 3); face_ids : (N_i,); barycentric : (N_i, 3).
    Returns (N_i,) or (N_i, p): the barycentric interpolation on each image triangle.
    """
    values_j = np.asarray(values_j)
    corners = values_j[np.asarray(faces_j)[np.asarray(face_ids)]]  # (N_i, 3) or (N_i, 3, p)
    w = np.asarray(barycentric, dtype=np.float64)
    if corners.ndim == 2:
        return np.einsum("nk,nk->n", w, corners)
    return np.einsum("nk,nk...->n...", w, corners)


def corner_points(p2p_ij: np.ndarray, faces_j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A vertex map as a point map: (face_ids (N_i,), barycentric (N_i, 3)) with weight 1 on the matched vertex
    p2p_ij[q] as a corner of one of its faces (faces_j (F_j, 3); every matched vertex must lie on a face)."""
    faces_j = np.asarray(faces_j, dtype=np.int64)
    p2p_ij = np.asarray(p2p_ij, dtype=np.int64)
    incidence = vertex_faces(faces_j, int(max(faces_j.max(), p2p_ij.max(initial=0))) + 1)
    if np.diff(incidence.indptr)[p2p_ij].min(initial=1) == 0:
        raise ValueError("corner_points: a matched vertex lies on no face")
    face_ids = incidence.indices[incidence.indptr[p2p_ij]].astype(np.int64)
    bary = (faces_j[face_ids] == p2p_ij[:, None]).astype(np.float64)
    return face_ids, bary


def vertex_map_from_point_map(face_ids: np.ndarray, barycentric: np.ndarray, faces_j: np.ndarray) -> np.ndarray:
    """Round a point map i -> j to a vertex map i -> j: the corner of largest weight.

    face_ids : (N_i,), barycentric : (N_i, 3), faces_j : (F_j, 3). Returns p2p_ij (N_i,) int64.
    """
    faces_j = np.asarray(faces_j, dtype=np.int64)
    return faces_j[np.asarray(face_ids), np.argmax(np.asarray(barycentric), axis=1)]
