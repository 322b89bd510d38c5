"""Nearest-vertex search in an embedding at a cost linear in the vertex count (issue 12): the dense answer of every
stage on a large mesh.

A vertex map from an embedding asks, for each query row, the nearest of the N embedded vertices of a shape. The
exhaustive search costs N per query, so a dense map between two meshes of N vertices costs N^2 (10 maps between
200k-vertex scans: hours). Spectral and latent embeddings vary slowly over the surface (the 100th eigenfunction's
wavelength is ~0.2 sqrt(area), a 1500-sample cell ~0.03), so the search runs in two levels on a partition of the
shape into the Voronoi cells of its farthest-point samples: each query first finds its nearest samples, then the
nearest vertex among the cells of those samples and the cells next to them. The cost is s + (a few cells) per
query instead of N. ``search_index`` builds the partition once per shape; ``nearest_vertices`` searches it, and
falls back to the exhaustive search (core.nn) for a shape without one (at most Settings.search_budget vertices:
there both cost the same and the exact answer is kept).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .nn import BLOCK_ELEMENTS, augmented_points, augmented_queries, nearest_neighbors

QUERIES_PER_CELL = 16  # a search's level has about this many queries per cell (SearchIndex.level)
NEAR_RINGS = 2  # rings of cells around a query's nearest sample searched
LEVEL_RATIO = 4  # cells of consecutive levels


@dataclass(frozen=True)
class CellLevel:
    """A shape partitioned into the Voronoi cells of c vertex samples.

    samples : (c,) vertex ids; cell : (N,) the cell of each vertex (its nearest sample in space); order : (N,) the
    vertices sorted by cell; near_indptr (c + 1,), near_indices : for each cell the vertices of it and of the cells
    within NEAR_RINGS rings of it (cells are adjacent when a mesh edge joins them), as positions in ``order``:
    order[near_indices[near_indptr[c]:near_indptr[c + 1]]] (CSR layout). A search gathers the embedding in that
    order once, so the rows of one cell's neighbourhood lie in a few contiguous runs.
    """

    samples: np.ndarray
    cell: np.ndarray
    order: np.ndarray
    near_indptr: np.ndarray
    near_indices: np.ndarray
    reach: sp.csr_matrix  # (c, c) bool: the cells within NEAR_RINGS rings of each cell


@dataclass(frozen=True)
class SearchIndex:
    """Cell partitions of one shape at a few sizes (finest first), from the prefixes of one farthest-point sample.

    A search picks the level whose cells hold about QUERIES_PER_CELL of its queries: every candidate vertex is
    gathered once per group of queries sharing a cell, so a few queries (the samples of an iteration) are searched
    fastest in large cells and many (a dense map) in small ones.
    """

    levels: tuple
    n: int

    def level(self, n_queries: int) -> CellLevel:
        """The coarsest level with at least n_queries / QUERIES_PER_CELL cells, else the finest."""
        for level in reversed(self.levels):
            if len(level.samples) * QUERIES_PER_CELL >= n_queries:
                return level
        return self.levels[0]


def search_index(vertices: np.ndarray, faces: np.ndarray, samples: np.ndarray) -> SearchIndex:
    """The SearchIndex of a mesh (vertices (N, 3), faces (F, 3)) from samples (s,) in farthest-point order (each
    prefix is a farthest-point sample too): levels of s, s / 4, s / 16, ... cells, the coarsest of >= 64."""
    samples = np.asarray(samples, dtype=np.int64)
    ends = np.asarray(faces, dtype=np.int64)[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    levels, c = [], len(samples)
    while True:
        levels.append(_cell_level(vertices, ends, samples[:c]))
        c //= LEVEL_RATIO
        if c < 64:
            break
    return SearchIndex(tuple(levels), len(vertices))


def _cell_level(vertices: np.ndarray, ends: np.ndarray, samples: np.ndarray) -> CellLevel:
    """The cells of samples (c,) and their neighbourhoods; ends (E, 2) the mesh's edges."""
    n, c = len(vertices), len(samples)
    cell = cKDTree(vertices[samples]).query(vertices, workers=-1)[1].astype(np.int64)
    cell[samples] = np.arange(c)  # a sample owns its own cell even where two samples coincide
    order = np.argsort(cell, kind="stable")
    members = sp.csr_matrix((np.ones(n, dtype=np.int8), (cell[order], np.arange(n))), shape=(c, n))
    # cells are adjacent when a mesh edge joins them; each cell neighbours itself. The entries count the edges
    # (duplicates are summed): int32, since a cell of a few hundred vertices holds over 256 edges (in int8 the count
    # wrapped to zero or below and the coarse levels lost neighbours, even a cell's own vertices)
    a, b = cell[ends[:, 0]], cell[ends[:, 1]]
    adjacency = sp.csr_matrix((np.ones(len(a) + c, dtype=np.int32), (np.r_[a, np.arange(c)], np.r_[b, np.arange(c)])),
                              shape=(c, c))
    adjacency = ((adjacency + adjacency.T) > 0).astype(np.int32)
    reach = adjacency
    for _ in range(NEAR_RINGS - 1):
        reach = ((reach @ adjacency) > 0).astype(np.int32)
    near = ((reach @ members) > 0).tocsr()
    near.sort_indices()
    # int32 positions: each vertex is in the neighbourhoods of ~19 cells per level (0.9 GB for 10 meshes of 200k in
    # int64)
    return CellLevel(samples, cell, order, near.indptr.astype(np.int64), near.indices.astype(np.int32),
                     (reach > 0).tocsr())


def nearest_vertices(points: np.ndarray, queries: np.ndarray, index: SearchIndex | None,
                     allowed: np.ndarray | None = None, *, sq_norms: np.ndarray | None = None) -> np.ndarray:
    """(m,) for each query row the vertex whose row of points is nearest.

    points : (N, d) the embedding of a shape's vertices; queries : (m, d); index : that shape's SearchIndex, or
    None for the exhaustive search; allowed : optional (N,) bool, the only vertices that may be answers; sq_norms :
    optional (N,) values taking the place of the rows' squared norms (core.nn.stacked_search).
    With an index, each query is compared with the samples of a level's cells, then with the vertices near its
    nearest sample (and near its second nearest where that lies apart). On the chain's embeddings (k >= 60) the
    answer is the exhaustive one for >= 99.99 % of the queries (tests/test_recovery.py); at k = 30, for 99.2 %:
    there the exhaustive answer of 0.8 % of the vertices jumps between two regions embedded alike.
    """
    if allowed is not None and not allowed.any():
        allowed = None
    if index is None:
        if allowed is None:
            return nearest_neighbors(points, queries, sq_norms=sq_norms)
        ids = np.flatnonzero(allowed)
        return ids[nearest_neighbors(points[ids], queries, sq_norms=None if sq_norms is None else sq_norms[ids])]
    if points.ndim != 2 or queries.ndim != 2 or points.shape[1] != queries.shape[1] or len(points) != index.n:
        raise ValueError(f"points {points.shape} (an index of {index.n} vertices) and queries {queries.shape} must be "
                         f"2-D with equal widths")
    q = augmented_queries(queries)
    level = index.level(len(queries))
    samples = level.samples if allowed is None else level.samples[allowed[level.samples]]
    if len(samples) < 2:
        return nearest_vertices(points, queries, None, allowed, sq_norms=sq_norms)
    sample_norms, row_norms = (None, None) if sq_norms is None else (sq_norms[samples], sq_norms[level.order])
    first, second = (level.cell[samples[h]] for h in _nearest_two(augmented_points(points[samples], sample_norms), q))
    rows = augmented_points(points[level.order], row_norms)
    kept = None if allowed is None else allowed[level.order]
    found, score = _fine(rows, q, first, level, kept)
    # a query whose second nearest sample lies beyond the first one's neighbourhood sits between two regions
    # of the shape that embed alike (a near-symmetry): its answer may be in either, so both are searched
    far = np.flatnonzero(~np.asarray(level.reach[first, second]).ravel())
    if len(far):
        other, other_score = _fine(rows, q[far], second[far], level, kept)
        better = other_score > score[far]
        found[far[better]] = other[better]
    return level.order[found]


def _nearest_two(p_rows: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((m,), (m,)) the nearest and second nearest of the augmented rows p_rows (r >= 2, d + 1) to each augmented
    query (m, d + 1)."""
    first, second = np.empty(len(q), dtype=np.int64), np.empty(len(q), dtype=np.int64)
    block = max(1, BLOCK_ELEMENTS // max(1, len(p_rows)))
    for start in range(0, len(q), block):
        score = q[start : start + block] @ p_rows.T
        first[start : start + block] = best = np.argmax(score, axis=1)
        score[np.arange(len(score)), best] = -np.inf
        second[start : start + block] = np.argmax(score, axis=1)
    return first, second


def _fine(rows: np.ndarray, q: np.ndarray, cells: np.ndarray, level: CellLevel, kept: np.ndarray | None
          ) -> tuple[np.ndarray, np.ndarray]:
    """(positions in level.order (m,), their scores (m,)): the best row (rows (N, d + 1), the augmented embedding
    in level.order) for each query among the neighbourhood of its cell (m,), one product per cell; kept : (N,)
    bool in that order, the rows that may be answers, or None."""
    found, best = np.empty(len(q), dtype=np.int64), np.empty(len(q), dtype=np.float32)
    by_cell = np.argsort(cells, kind="stable")
    bounds = np.flatnonzero(np.diff(cells[by_cell])) + 1
    indptr, indices = level.near_indptr, level.near_indices
    for group in np.split(by_cell, bounds):
        c = cells[group[0]]
        near = indices[indptr[c] : indptr[c + 1]]
        if kept is not None:
            inside = near[kept[near]]
            near = inside if len(inside) else np.flatnonzero(kept)
        score = q[group] @ rows[near].T
        top = np.argmax(score, axis=1)
        found[group], best[group] = near[top], score[np.arange(len(group)), top]
    return found, best


__all__ = ["CellLevel", "SearchIndex", "nearest_vertices", "search_index"]
