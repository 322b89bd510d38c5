"""The cell search (core.recovery) against the exhaustive search, and the chain at the default sample budget against
the chain on every vertex (issue 12): a generated pair of ~20k vertices with its parameter truth."""

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given
from hypothesis import settings as hsettings
from hypothesis import strategies as st

from core import match_pair, recovery
from core.evaluate import mean_geodesic_error
from core.maps import fm_from_p2p
from core.nn import nearest_neighbors, stacked_search
from core.pairmaps import prepare_shape
from core.pairwise import shape_sampling
from core.recovery import NEAR_RINGS, QUERIES_PER_CELL, nearest_vertices, search_index
from core.sampling import farthest_point_sampling
from core.settings import Settings
from core.synthetic import make_pair


@pytest.fixture(scope="module")
def pair():
    a, b, truth_ab, truth_ba = make_pair(20000, 21000, seed=5, deform=0.6)
    settings = Settings()
    (clean_a, spec_a), (clean_b, spec_b) = (prepare_shape((s.vertices, s.faces), name, settings)
                                            for s, name in ((a, "a"), (b, "b")))
    assert len(clean_a.vertices) == len(a.vertices) and len(clean_b.vertices) == len(b.vertices)
    sampling_a = shape_sampling(clean_a.vertices, clean_a.faces, spec_a.mass, settings)
    return {"a": a, "b": b, "truth_ab": truth_ab, "truth_ba": truth_ba, "spec_a": spec_a, "spec_b": spec_b,
            "index_a": sampling_a.search}


def _ring(faces: np.ndarray, n: int) -> sp.csr_matrix:
    ends = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    graph = sp.csr_matrix((np.ones(len(ends)), (ends[:, 0], ends[:, 1])), shape=(n, n))
    return ((graph + graph.T + sp.identity(n)) > 0).tocsr()


def _embeddings(pair, k: int, noise: float, seed: int = 0):
    """(points on a (N_a, k), queries from b (N_b, k)): ZoomOut's embedding of the functional map a -> b pulled back
    by the true map b -> a, disturbed by ``noise`` times its norm (a map not yet refined)."""
    evecs_a, evecs_b = pair["spec_a"].evecs[:, :k], pair["spec_b"].evecs[:, :k]
    fm_ab = fm_from_p2p(pair["truth_ba"], evecs_a, evecs_b, pair["spec_b"].mass)
    rng = np.random.default_rng(seed)
    fm_ab = fm_ab + noise * np.linalg.norm(fm_ab) / k * rng.standard_normal(fm_ab.shape)
    return evecs_a @ fm_ab.T, evecs_b


# the chain's dense searches run at k >= 60 (the fit's size, ZoomOut's sizes, the latent embeddings); at k = 30 the
# exhaustive answer of 0.8 % of the vertices jumps between near-symmetric regions (embedding distances within
# 15 %), which the cell search finds for all but 0.76 % of them
@pytest.mark.parametrize("k, noise", [(60, 0.0), (100, 0.0), (100, 0.3), (60, 0.3)])
@pytest.mark.parametrize("queries", ["every vertex", "samples"])
def test_the_cell_search_is_the_exhaustive_search(pair, k, noise, queries):
    """>= 99 % of the answers are the exhaustive search's (core.nn), the others one ring from it, for a dense map
    (the finest cells) and for the 1500 samples of an iteration (the coarsest)."""
    points, queried = _embeddings(pair, k, noise)
    if queries == "samples":
        queried = queried[np.random.default_rng(1).choice(len(queried), 1500, replace=False)]
    index = pair["index_a"]
    assert index is not None and len(index.levels) >= 2
    exact = nearest_neighbors(points, queried)
    found = nearest_vertices(points, queried, index)
    same = found == exact
    assert same.mean() >= 0.99, f"{same.mean():.4f} of the answers are the exhaustive search's"
    ring = _ring(pair["a"].faces, len(points))
    off = np.flatnonzero(~same)
    assert all(ring[exact[q], found[q]] for q in off), "an answer lies beyond one ring of the exhaustive one"


@pytest.fixture(scope="module", params=[150, 300])
def dense_index(pair, request):
    """The fixture's shape a as a mesh far denser than its samples (150 farthest points, ~130 vertices a cell: a
    200k-vertex scan at the default 1500; or 300 and 75 of them), so with a level of grid cells below them."""
    a = pair["a"]
    index = search_index(a.vertices, a.faces, farthest_point_sampling(a.vertices, request.param, seed=0))
    grid, fps = index.levels[0], index.levels[1]
    assert grid.grid and not any(level.grid for level in index.levels[1:]) and len(fps.samples) == request.param
    assert abs(len(grid.samples) - len(a.vertices) / QUERIES_PER_CELL) < 0.15 * len(a.vertices) / QUERIES_PER_CELL
    return index


def _final_levels(monkeypatch, index):
    """Record, for each search, the level whose neighbourhoods its answers were read from (the last _best_rows call
    on near_indptr arrays)."""
    used = []
    original = recovery._best_rows

    def spy(rows, q, cells, indptr, indices, kept):
        for a, level in enumerate(index.levels):
            if indptr is level.near_indptr:
                used.append(a)
        return original(rows, q, cells, indptr, indices, kept)

    monkeypatch.setattr(recovery, "_best_rows", spy)
    return used


@pytest.mark.parametrize("k, noise", [(60, 0.0), (100, 0.3)])
@pytest.mark.parametrize("queries", ["every vertex", "samples"])
def test_the_descending_search_of_a_dense_mesh_is_the_exhaustive_search(pair, dense_index, k, noise, queries,
                                                                       monkeypatch):
    """>= 99 % of the answers are the exhaustive search's, the others one ring from it, on a dense mesh's index,
    for a dense map and for 1500 queries, and restricted to allowed vertices; with 150 samples the dense map is
    read from the grid cells (it descended), with 300 from their cells (75 are too few to start from)."""
    points, queried = _embeddings(pair, k, noise)
    if queries == "samples":
        queried = queried[np.random.default_rng(1).choice(len(queried), 1500, replace=False)]
    used = _final_levels(monkeypatch, dense_index)
    found = nearest_vertices(points, queried, dense_index)
    if queries == "every vertex":
        assert set(used) == ({0} if len(dense_index.levels[1].samples) == 150 else {1})
    exact = nearest_neighbors(points, queried)
    same = found == exact
    assert same.mean() >= 0.99, f"{same.mean():.4f} of the answers are the exhaustive search's"
    ring = _ring(pair["a"].faces, len(points))
    assert all(ring[exact[q], found[q]] for q in np.flatnonzero(~same)), "an answer beyond one ring"
    if queries == "every vertex":  # the queries whose true image lies in the allowed half
        allowed = pair["a"].vertices[:, 0] > np.median(pair["a"].vertices[:, 0])
        inside = queried[allowed[pair["truth_ba"]]]
        kept = nearest_vertices(points, inside, dense_index, allowed)
        ids = np.flatnonzero(allowed)
        assert allowed[kept].all()
        assert (kept == ids[nearest_neighbors(points[ids], inside)]).mean() >= 0.99


def test_a_sharp_embedding_is_searched_from_the_finest_cells(pair):
    """An embedding that varies faster in one region (as the roi stage's localized harmonics do in the ROI; here
    its 40 highest frequencies amplified up to 5x, falling to 1x at the rim of a ball of ~10 % of the area): from
    the finest farthest-point cells (sharp=True) the answers of ~1200 queries, over half of them in the ball, are
    the exhaustive ones (from the 93 cells their number would otherwise start at, 97.7 % of those in the ball
    were, when this test was written)."""
    points, queried = _embeddings(pair, 100, 0.0)
    a = pair["a"].vertices
    ball = np.clip(1.0 - np.linalg.norm(a - a[np.argmax(a[:, 1])], axis=1) / (0.3 * np.ptp(a, axis=0).max()), 0, None)
    ball_b = ball[pair["truth_ba"]]
    points = np.hstack([points[:, :60], (1 + 4 * ball[:, None]) * points[:, 60:]])
    queried = np.hstack([queried[:, :60], (1 + 4 * ball_b[:, None]) * queried[:, 60:]])
    rng = np.random.default_rng(0)
    rows = np.union1d(rng.choice(np.flatnonzero(ball_b > 0), 600, replace=False), rng.choice(len(queried), 600,
                                                                                           replace=False))
    index = pair["index_a"]
    assert index.top(len(rows), sharp=True) == 0 < index.top(len(rows))
    exact = nearest_neighbors(points, queried[rows])
    found = nearest_vertices(points, queried[rows], index, sharp=True)
    inside = ball_b[rows] > 0
    assert (found[inside] == exact[inside]).mean() >= 0.995 and (found == exact).mean() >= 0.995


@pytest.mark.parametrize("m", [0, 100, 1500, 20000])
def test_an_index_without_grid_cells_is_searched_at_its_top_level(pair, m, monkeypatch):
    """A mesh of at most FINE_RATIO x QUERIES_PER_CELL vertices a sample (here 20k at 1500) never descends: the
    answers come from the neighbourhoods of the level whose cells hold ~QUERIES_PER_CELL of the queries, the
    coarsest for few, the finest for a dense map."""
    index = pair["index_a"]
    points, queried = _embeddings(pair, 60, 0.0)
    used = _final_levels(monkeypatch, index)
    found = nearest_vertices(points, queried[:m], index)
    assert found.shape == (m,)
    expected = next((a for a in reversed(range(len(index.levels)))
                     if len(index.levels[a].samples) * QUERIES_PER_CELL >= m), 0)
    assert index.top(m) == expected
    assert set(used) <= {expected}


def test_a_finer_level_refines_each_coarser_cell_into_the_cells_whose_sample_it_reaches(dense_index):
    """CellLevel.refines: for each cell of the coarser level, exactly the finer cells whose sample lies in a cell
    within NEAR_RINGS rings of it (the region a search from that cell covers)."""
    for finer, coarser in zip(dense_index.levels, dense_index.levels[1:], strict=False):
        reach = coarser.reach.toarray()
        expected = reach[:, coarser.cell[finer.samples]]
        assert np.array_equal(finer.refines.toarray(), expected)
    assert dense_index.levels[-1].refines is None


def test_the_cell_search_keeps_to_the_allowed_vertices(pair):
    """Images restricted to a region of a (a part's coverage of the reference), for the queries from the
    vertices of b whose true image lies there."""
    points, queried = _embeddings(pair, 60, 0.0)
    allowed = pair["a"].vertices[:, 0] > np.median(pair["a"].vertices[:, 0])
    queried = queried[allowed[pair["truth_ba"]]]
    ids = np.flatnonzero(allowed)
    exact = ids[nearest_neighbors(points[ids], queried)]
    found = nearest_vertices(points, queried, pair["index_a"], allowed)
    assert allowed[found].all()
    assert (found == exact).mean() >= 0.99


def test_every_vertex_lies_in_one_cell_of_each_level_and_in_its_neighbourhood(pair):
    index = pair["index_a"]
    n = len(pair["a"].vertices)
    sizes = [len(level.samples) for level in index.levels]
    assert sizes == sorted(sizes, reverse=True) and sizes[0] == Settings().zoomout_samples
    assert not any(level.grid for level in index.levels)  # 20k vertices: 13 a cell at 1500 samples
    for level in index.levels:
        assert level.cell.shape == (n,) and level.cell.min() >= 0 and level.cell.max() < len(level.samples)
        assert (level.cell[level.samples] == np.arange(len(level.samples))).all()
        # a prefix of the finest level's farthest-point samples
        assert (level.samples == index.levels[0].samples[: len(level.samples)]).all()
        assert (np.sort(level.order) == np.arange(n)).all() and (np.diff(level.cell[level.order]) >= 0).all()
        owner = np.repeat(np.arange(len(level.samples)), np.diff(level.near_indptr))
        pairs = set(zip(owner.tolist(), level.order[level.near_indices].tolist(), strict=True))
        assert all((c, v) in pairs for v, c in enumerate(level.cell.tolist()))


def test_a_cells_neighbourhood_is_every_vertex_within_two_rings_of_cells_even_for_large_cells(pair):
    """Levels of 256 and 64 cells on 20k vertices (the coarser ~310 vertices, ~1900 edge ends per cell): each cell's
    neighbourhood is exactly the vertices of the cells within NEAR_RINGS steps of it, two cells adjacent when a mesh
    edge joins them, computed here with sets (the edge counts once overflowed int8 and emptied neighbourhoods)."""
    a = pair["a"]
    n = len(a.vertices)
    samples = farthest_point_sampling(a.vertices, 256, seed=0)
    index = search_index(a.vertices, a.faces, samples)
    assert [len(level.samples) for level in index.levels if not level.grid] == [256, 64]
    assert index.levels[0].grid  # and ~1250 grid cells below them
    ends = a.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    for level in index.levels:
        c = len(level.samples)
        neighbours = [{x} for x in range(c)]
        for u, v in zip(level.cell[ends[:, 0]].tolist(), level.cell[ends[:, 1]].tolist(), strict=True):
            neighbours[u].add(v)
            neighbours[v].add(u)
        within = [set(s) for s in neighbours]
        for _ in range(NEAR_RINGS - 1):
            within = [set().union(*(neighbours[y] for y in w)) for w in within]
        for x in range(c):
            expected = np.flatnonzero(np.isin(level.cell, list(within[x])))
            got = np.sort(level.order[level.near_indices[level.near_indptr[x] : level.near_indptr[x + 1]]])
            assert np.array_equal(got, expected), f"cell {x} of {c}"
        assert len(level.cell) == n


@given(st.integers(1, 3), st.lists(st.floats(0.0, 4.0), min_size=3, max_size=3), st.integers(0, 2**16))
@hsettings(max_examples=20, deadline=None)
def test_a_stacked_search_in_k_dimensions_finds_the_nearest_stacked_point(n_blocks, weights, seed):
    """core.nn.stacked_search: the answer's weighted stacked distance sum_t w_t |a_t - q|^2 is the least over all
    points (float64 reference, float32 search: within 1e-4 of the spread of distances)."""
    rng = np.random.default_rng(seed)
    blocks = [rng.standard_normal((300, 12)) for _ in range(n_blocks)]
    weights = weights[:n_blocks]
    queries = rng.standard_normal((50, 12))
    points, sq_norms = stacked_search(blocks, weights)
    found = nearest_neighbors(points, queries, sq_norms=sq_norms)
    stacked = sum(w * ((a[None, :, :] - queries[:, None, :]) ** 2).sum(axis=2)
                  for w, a in zip(weights, blocks, strict=True))
    best = stacked.min(axis=1)
    spread = stacked.max(axis=1) - best + 1e-12
    assert np.all(stacked[np.arange(len(queries)), found] - best <= 1e-4 * spread)


def test_the_cell_search_of_a_stacked_embedding_is_its_exhaustive_search(pair):
    """Bijective ZoomOut's final embedding [Phi_a C^T, sqrt(w) Phi_a C'] as k-dimensional points with norms: the
    cell search agrees with the exhaustive one as on a plain embedding (>= 99 %, the rest within one ring)."""
    points, queried = _embeddings(pair, 60, 0.0)
    second, _ = _embeddings(pair, 60, 0.3, seed=3)
    flat, sq_norms = stacked_search([points, second], [1.0, 0.5])
    exact = nearest_neighbors(np.hstack([points, np.sqrt(0.5) * second]), np.hstack([queried, np.sqrt(0.5) * queried]))
    found = nearest_vertices(flat, queried, pair["index_a"], sq_norms=sq_norms)
    same = found == exact
    assert same.mean() >= 0.99, f"{same.mean():.4f} of the answers are the exhaustive search's"
    ring = _ring(pair["a"].faces, len(points))
    assert all(ring[exact[q], found[q]] for q in np.flatnonzero(~same)), "an answer beyond one ring"


def test_a_small_shape_is_searched_exhaustively():
    a, _, _, _ = make_pair(1500, 1600, seed=2)
    settings = Settings()
    clean, spec = prepare_shape((a.vertices, a.faces), "a", settings)
    assert shape_sampling(clean.vertices, clean.faces, spec.mass, settings).search is None
    index = search_index(clean.vertices, clean.faces, np.arange(200))
    points = spec.evecs[:, :20]
    queries = points[::7] + 0.01
    assert (nearest_vertices(points, queries, None) == nearest_neighbors(points, queries)).all()
    assert (nearest_vertices(points, queries, index) == nearest_neighbors(points, queries)).mean() >= 0.99


def test_the_chain_at_the_default_budget_is_as_accurate_as_on_every_vertex(pair):
    """match_pair with the default samples and cell search against ZoomOut and every search on all vertices:
    mean errors against the truth no more than 5 % worse, in both directions (on 1000 random vertices each)."""
    a, b = pair["a"], pair["b"]
    shapes = ((a.vertices, a.faces), (b.vertices, b.faces))
    rng = np.random.default_rng(0)
    rows_a, rows_b = rng.choice(len(a.vertices), 1000, replace=False), rng.choice(len(b.vertices), 1000, replace=False)
    errors = {}
    for name, settings in (("budget", Settings()), ("every vertex", Settings(zoomout_samples=0, search_budget=0))):
        maps = match_pair(*shapes, settings=settings)
        errors[name] = (
            mean_geodesic_error(b.vertices, b.faces, maps.refined_ab, pair["truth_ab"][rows_a], rows_a=rows_a),
            mean_geodesic_error(a.vertices, a.faces, maps.refined_ba, pair["truth_ba"][rows_b], rows_a=rows_b))
    print("mean errors a -> b, b -> a:", errors)
    # the sampled chain may end ahead (a -> b: 0.00234 against 0.00249, both a third of the vertex spacing): the
    # budget must not cost accuracy
    for budget, dense in zip(errors["budget"], errors["every vertex"], strict=True):
        assert budget <= 1.05 * dense, errors
