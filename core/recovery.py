"""Nearest-vertex search in an embedding at a cost linear in the vertex count (issue 12): the dense answer of every
stage on a large mesh.

A vertex map from an embedding asks, for each query row, the nearest of the N embedded vertices of a shape. The
exhaustive search costs N per query, so a dense map between two meshes of N vertices costs N^2 (10 maps between
200k-vertex scans: hours). Spectral and latent embeddings vary slowly over the surface (the 100th eigenfunction's
wavelength is ~0.2 sqrt(area), a 1500-sample cell ~0.03), so the search runs in two levels on a partition of the
shape into the Voronoi cells of its farthest-point samples: each query first finds its nearest samples, then the
nearest vertex among the cells of those samples and the cells next to them. The cost is s + (a few cells) per
query instead of N. On a mesh much denser than its samples (a 200k-vertex scan: 130 vertices a cell, 2500 in a
neighbourhood) a search descends through finer levels, down to one of grid cells of about QUERIES_PER_CELL
vertices: at each the nearest of its samples in the region the coarser cell would search (SearchIndex).
``search_index`` builds the partition once per shape; ``nearest_vertices`` searches it, and
falls back to the exhaustive search (core.nn) for a shape without one (at most Settings.search_budget vertices:
there both cost the same and the exact answer is kept).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .mesh import face_areas
from .nn import BLOCK_ELEMENTS, augmented_points, augmented_queries, nearest_neighbors
from .sampling import grid_samples

QUERIES_PER_CELL = 16  # a search starts where about this many queries share a cell (SearchIndex.top)
NEAR_RINGS = 2  # rings of cells around a query's nearest sample searched
LEVEL_RATIO = 4  # cells of consecutive levels
# a level of grid cells below the farthest-point ones where those hold more than this many times QUERIES_PER_CELL
# vertices (at 2: meshes of over 48k vertices at the default 1500 samples)
FINE_RATIO = 2
# a search's cost in gathered rows: GROUP_ROWS a group of queries sharing a cell (the loop's own cost), one a row
# gathered for it, PRODUCT_ROWS a product of a query and a row; on a dense mesh's index it descends to the next
# finer level where that costs under DESCEND_GAIN of finishing at this one
GROUP_ROWS, PRODUCT_ROWS, DESCEND_GAIN = 128, 1 / 64, 0.8
TOP_CELLS = 300  # the fewest cells a descending search starts from (SearchIndex.top)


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
    # (c_coarser, c) bool: for each cell of the next coarser level, the cells of this one whose sample lies within
    # its NEAR_RINGS rings (the region a search from it covers); None on the coarsest level
    refines: sp.csr_matrix | None = None
    grid: bool = False  # samples of a grid (search_index), not a farthest-point prefix


@dataclass(frozen=True)
class SearchIndex:
    """Cell partitions of one shape at a few sizes (finest first): the prefixes of one farthest-point sample, and
    on a dense mesh a finest level of grid cells.

    A search compares its queries with every sample of one farthest-point level (``top``): few queries (the
    samples of an iteration) start coarse, many (a dense map) at the finest farthest-point level, so that about
    QUERIES_PER_CELL share each cell and its neighbourhood is gathered once for them. While that pays (large
    neighbourhoods: a dense mesh) it descends: at each finer level the nearest of the samples in the region the
    coarser cell covers. The answer is the nearest vertex in the last cell's neighbourhood.
    """

    levels: tuple
    n: int

    def top(self, n_queries: int, sharp: bool = False) -> int:
        """Position of the coarsest farthest-point level with at least n_queries / QUERIES_PER_CELL cells, else of
        the finest; always of the finest for a ``sharp`` embedding (see nearest_vertices: the search starts there
        and may still descend to the grid cells). On a dense mesh's index (a grid level below) moved where the
        search descends from it: to the first of at least TOP_CELLS cells if it has fewer (a coarser level's
        nearest sample is no guide to the finer cells: on a 20k mesh, 75 cells put 0.1 % of a dense map's answers
        beyond a ring of the exhaustive ones), and from the finest to the next coarser (of at least TOP_CELLS)
        where the search would descend from there (through the finest at ~80 comparisons a query instead of 1500,
        whether or not it goes on to the grid)."""
        sampled = [a for a, level in enumerate(self.levels) if not level.grid]
        if sharp:
            return sampled[0]
        top = next((a for a in reversed(sampled) if len(self.levels[a].samples) * QUERIES_PER_CELL >= n_queries),
                   sampled[0])
        if not self.levels[0].grid:
            return top
        if top == sampled[0] and len(sampled) > 1:
            coarser = self.levels[sampled[1]]
            if len(coarser.samples) >= TOP_CELLS and _descends(coarser, self.levels[top], n_queries):
                top = sampled[1]
        while top != sampled[0] and len(self.levels[top].samples) < TOP_CELLS and _descends(
                self.levels[top], self.levels[top - 1], n_queries):
            top -= 1
        return top


def _descends(level: CellLevel, finer: CellLevel, m: int) -> bool:
    """Whether m queries at level are searched faster by going on to the finer level (the cost model above)."""
    c = len(level.samples)
    step = _cost(level, m, len(finer.refines.indices) / c)
    return step + _cost(finer, m, len(finer.near_indices) / len(finer.samples)) < (
        DESCEND_GAIN * _cost(level, m, len(level.near_indices) / c))


def _cost(level: CellLevel, m: int, rows: float) -> float:
    """The cost of comparing m queries at level with ``rows`` rows a cell: the cells the queries occupy (m spread
    over c), each a group, and every query's products."""
    c = len(level.samples)
    return c * -np.expm1(-m / c) * (GROUP_ROWS + rows) + PRODUCT_ROWS * m * rows


def search_index(vertices: np.ndarray, faces: np.ndarray, samples: np.ndarray) -> SearchIndex:
    """The SearchIndex of a mesh (vertices (N, 3), faces (F, 3)) from samples (s,) in farthest-point order (each
    prefix is a farthest-point sample too): levels of s, s / 4, s / 16, ... cells, the coarsest of >= 64, and
    where N / QUERIES_PER_CELL >= FINE_RATIO s, a finest level of about that many grid cells
    (core.sampling.grid_samples: O(N log N), where farthest points cost O(N) a sample)."""
    samples = np.asarray(samples, dtype=np.int64)
    ends = np.asarray(faces, dtype=np.int64)[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    levels, c = [], len(samples)
    while True:
        levels.append(_cell_level(vertices, ends, samples[:c]))
        c //= LEVEL_RATIO
        if c < 64:
            break
    levels = [dataclasses.replace(level, refines=_refines(level, coarser))
              for level, coarser in zip(levels, levels[1:] + [None], strict=True)]
    wanted = len(vertices) / QUERIES_PER_CELL
    if wanted >= FINE_RATIO * len(samples):
        fine, _ = grid_samples(vertices, float(face_areas(vertices, faces).sum()), wanted)
        level = _cell_level(vertices, ends, fine)
        levels.insert(0, dataclasses.replace(level, refines=_refines(level, levels[0]), grid=True))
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


def _refines(level: CellLevel, coarser: CellLevel | None) -> sp.csr_matrix | None:
    """CellLevel.refines of level against the next coarser level (None: level is the coarsest)."""
    if coarser is None:
        return None
    c = len(level.samples)
    owners = sp.csr_matrix((np.ones(c, dtype=np.int32), (coarser.cell[level.samples], np.arange(c))),
                           shape=(len(coarser.samples), c))
    refines = ((coarser.reach.astype(np.int32) @ owners) > 0).tocsr()
    refines.sort_indices()
    return refines


def nearest_vertices(points: np.ndarray, queries: np.ndarray, index: SearchIndex | None,
                     allowed: np.ndarray | None = None, *, sq_norms: np.ndarray | None = None,
                     sharp: bool = False) -> np.ndarray:
    """(m,) for each query row the vertex whose row of points is nearest.

    points : (N, d) the embedding of a shape's vertices; queries : (m, d); index : that shape's SearchIndex, or
    None for the exhaustive search; allowed : optional (N,) bool, the only vertices that may be answers; sq_norms :
    optional (N,) values taking the place of the rows' squared norms (core.nn.stacked_search); sharp : the
    embedding varies faster than a coarse cell somewhere, as the roi stage's does inside the ROI (its localized
    harmonics hold K' functions on a few percent of the area): the search then starts at the finest
    farthest-point cells whatever the number of queries. From 375 or 93 cells the nearest sample of a query in the
    ROI was a wrong region for 30 % of the truth rows of a subdivided TOSCA cat (80k vertices; ROI error 0.18
    against 0.009 exhaustive), from the 1500 none.
    With an index, each query is compared with the samples of a level's cells (SearchIndex.top), on a dense
    mesh's index descends to finer cells, then is compared with the vertices near its nearest sample (and near its
    second nearest where that lies apart). On the chain's embeddings (k >= 60) the answer is the exhaustive one
    for >= 99.97 % of the queries (tests/test_recovery.py; a generated pair of 20k vertices and one of 200k); at
    k = 30, for 99.2 % on 20k vertices and 97.6 % of a dense map on 200k: there the exhaustive answer jumps
    between two regions embedded alike.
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
    if not len(queries):
        return np.empty(0, dtype=np.int64)
    q = augmented_queries(queries)
    start = index.top(len(queries), sharp)
    top = index.levels[start]
    samples = top.samples if allowed is None else top.samples[allowed[top.samples]]
    if len(samples) < 2:
        return nearest_vertices(points, queries, None, allowed, sq_norms=sq_norms, sharp=sharp)

    def augmented(ids):
        # np.take: the same rows, gathered ~1.5 x faster than fancy indexing (most of a search is gathers)
        return augmented_points(np.take(points, ids, axis=0), None if sq_norms is None else sq_norms[ids])

    first, second = (top.cell[samples[h]] for h in _nearest_two(augmented(samples), q))
    # a query whose second nearest sample lies beyond the first one's neighbourhood sits between two regions
    # of the shape that embed alike (a near-symmetry): its answer may be in either, so both are searched
    far = np.flatnonzero(~np.asarray(top.reach[first, second]).ravel())
    second, q_far = second[far], q[far]
    level = top
    # only a dense mesh's index descends: a mesh of at most FINE_RATIO x QUERIES_PER_CELL vertices a sample is
    # searched at its top level, as before the grid levels
    for finer in reversed(index.levels[:start] if index.levels[0].grid else ()):
        if not _descends(level, finer, len(queries)):
            break
        kept = None if allowed is None else allowed[finer.samples]
        if kept is not None and not kept.any():
            break
        rows, refines = augmented(finer.samples), finer.refines
        first = _best_rows(rows, q, first, refines.indptr, refines.indices, kept)[0]
        second = _best_rows(rows, q_far, second, refines.indptr, refines.indices, kept)[0]
        level = finer
    rows = augmented(level.order)
    kept = None if allowed is None else allowed[level.order]
    found, score = _best_rows(rows, q, first, level.near_indptr, level.near_indices, kept)
    if len(far):
        other, other_score = _best_rows(rows, q_far, second, level.near_indptr, level.near_indices, kept)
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


def _best_rows(rows: np.ndarray, q: np.ndarray, cells: np.ndarray, indptr: np.ndarray, indices: np.ndarray,
               kept: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(row ids (m,), their scores (m,)): for each augmented query (m, d + 1) the best of the augmented rows (r, d + 1)
    among the candidates of its cell (m,), indices[indptr[c] : indptr[c + 1]] (CSR), one product per cell; kept :
    (r,) bool, the rows that may be answers (a cell without one searches all of them), or None."""
    found, best = np.empty(len(q), dtype=np.int64), np.empty(len(q), dtype=np.float32)
    if not len(q):
        return found, best
    by_cell = np.argsort(cells, kind="stable")
    bounds = np.flatnonzero(np.diff(cells[by_cell])) + 1
    for group in np.split(by_cell, bounds):
        c = cells[group[0]]
        near = indices[indptr[c] : indptr[c + 1]]
        if kept is not None:
            inside = near[kept[near]]
            near = inside if len(inside) else np.flatnonzero(kept)
        score = q[group] @ np.take(rows, near, axis=0).T
        top = np.argmax(score, axis=1)
        found[group], best[group] = near[top], score[np.arange(len(group)), top]
    return found, best


__all__ = ["CellLevel", "SearchIndex", "nearest_vertices", "search_index"]
