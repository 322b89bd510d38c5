"""Vertex map <-> functional map conversions and vertex-map inversion (dossier §7), direction included.

The isometric copy is the same mesh with its vertices permuted, its faces shuffled, and moved rigidly
and scaled, with the signs of some of its eigenvectors flipped. The true vertex map copy -> original
is the permutation, and the true functional map is the diagonal of those signs; both are known
without running the code under test.
"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.maps import fm_from_p2p, fm_from_p2p_weighted, invert_p2p, p2p_from_fm, weighted_gram
from core.sampling import farthest_point_sampling, sample_mass
from core.spectra import compute_spectrum
from core.synthetic import make_shape

K = 30


def permuted_copy(vertices, faces, seed):
    """The mesh with permuted vertices and shuffled faces, rotated, scaled by 2.5 and moved.

    Returns (vertices (N, 3), faces (F, 3), perm (N,)): vertex q of the copy is vertex perm[q] of the
    original, so perm is the true vertex map copy -> original.
    """
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(vertices))
    new_id = np.argsort(perm)
    rotation = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    moved = 2.5 * vertices[perm] @ rotation.T + rng.normal(size=3)
    return moved, new_id[faces][rng.permutation(len(faces))], perm


def assert_same_up_to_near_ties(p2p, truth, faces, max_fraction=0.005):
    """p2p equals truth except on at most max_fraction of the vertices, each off by one mesh edge.

    The nearest-neighbour search in spectral embeddings computes in float32 (core/nn.py), so two
    adjacent vertices whose embeddings lie within its rounding can swap; faces are the target shape's.
    """
    off = np.flatnonzero(p2p != truth)
    assert len(off) <= max_fraction * len(truth), f"{len(off)} of {len(truth)} vertices differ"
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    edge_set = set(map(tuple, edges.tolist()))
    for q in off:
        assert tuple(sorted((int(p2p[q]), int(truth[q])))) in edge_set, f"vertex {q}: {p2p[q]} vs {truth[q]}"


def sign_flips(k, seed):
    """(k,) random +-1 with both signs present."""
    signs = np.where(np.random.default_rng(seed).random(k) < 0.5, -1.0, 1.0)
    signs[:2] = [1.0, -1.0]
    return signs


@pytest.fixture(scope="module")
def iso():
    """Original (1) and its isometric copy (2): evecs_1, evecs_2 (flipped), mass_1, mass_2, perm, signs."""
    shape = make_shape(800, seed=7, deform=0.3)
    V2, F2, perm = permuted_copy(shape.vertices, shape.faces, seed=1)
    s1 = compute_spectrum(shape.vertices, shape.faces, K)
    s2 = compute_spectrum(V2, F2, K)
    signs = sign_flips(K, seed=2)
    return {
        "evecs_1": s1.evecs,
        "evecs_2": s2.evecs * signs,
        "mass_1": s1.mass,
        "mass_2": s2.mass,
        "perm": perm,
        "signs": signs,
    }


@pytest.fixture(scope="module")
def unequal():
    """Two unrelated shapes with N_1 = 700 != N_2 = 900 and bases of different sizes k1 = 12, k2 = 17."""
    s1 = compute_spectrum(*_mesh(700, 3), 12)
    s2 = compute_spectrum(*_mesh(900, 4), 17)
    return s1, s2


def _mesh(n, seed):
    s = make_shape(n, seed=seed)
    return s.vertices, s.faces


# ---------------------------------------------------------------- p2p -> fm, fm -> p2p on one shape


@pytest.mark.parametrize("use_mass", [True, False])
def test_identity_vertex_map_gives_identity_functional_map(iso, use_mass):
    e, m = iso["evecs_1"], iso["mass_1"] if use_mass else None
    n = len(e)
    np.testing.assert_allclose(fm_from_p2p(np.arange(n), e, e, m), np.eye(K), atol=1e-10)
    # rectangular blocks of the same basis: the identity block
    np.testing.assert_allclose(fm_from_p2p(np.arange(n), e[:, :11], e[:, :19], m), np.eye(19, 11), atol=1e-10)


def test_identity_on_a_subsample_with_euclidean_least_squares(iso):
    samples = np.random.default_rng(0).choice(len(iso["evecs_1"]), 200, replace=False)
    e = iso["evecs_1"][samples]  # rows not orthonormal in any sense: only the least-squares solve gives I
    np.testing.assert_allclose(fm_from_p2p(np.arange(200), e, e, None), np.eye(K), atol=1e-9)


def test_weighted_least_squares_on_all_vertices_with_the_mass_is_the_projection(iso):
    # evecs are mass-orthonormal, so the normal equations' matrix is the identity
    p2p = np.random.default_rng(1).integers(0, len(iso["evecs_1"]), len(iso["evecs_2"]))
    np.testing.assert_allclose(fm_from_p2p_weighted(p2p, iso["evecs_1"], iso["evecs_2"], iso["mass_2"]),
                               fm_from_p2p(p2p, iso["evecs_1"], iso["evecs_2"], iso["mass_2"]), atol=1e-9)


def test_weighted_least_squares_recovers_the_true_map_from_a_sample(iso):
    samples = np.random.default_rng(0).choice(len(iso["evecs_2"]), 200, replace=False)
    weights = np.random.default_rng(1).uniform(0.5, 2.0, 200)  # any positive weights: the fit is exact
    fm = fm_from_p2p_weighted(iso["perm"][samples], iso["evecs_1"], iso["evecs_2"][samples], weights)
    np.testing.assert_allclose(fm, np.diag(iso["signs"]), atol=1e-8)


def test_one_gram_of_the_largest_basis_serves_every_smaller_fit(iso):
    # ZoomOut fits one sample at growing sizes from the leading block of one normal matrix
    samples = np.random.default_rng(2).choice(len(iso["evecs_2"]), 200, replace=False)
    weights = np.random.default_rng(3).uniform(0.5, 2.0, 200)
    p2p = np.random.default_rng(4).integers(0, len(iso["evecs_1"]), 200)  # a wrong map: the fit is not exact
    rows = iso["evecs_2"][samples]
    gram = weighted_gram(rows, weights)
    for k1, k2 in [(10, 10), (20, 15), (K, K)]:
        direct = fm_from_p2p_weighted(p2p, iso["evecs_1"][:, :k1], rows[:, :k2], weights)
        assert direct.shape == (k2, k1)
        np.testing.assert_allclose(fm_from_p2p_weighted(p2p, iso["evecs_1"][:, :k1], rows[:, :k2], weights,
                                                        gram_2=gram), direct, atol=1e-10)


def test_sample_cells_partition_the_mass():
    shape = make_shape(900, seed=2)
    mass = compute_spectrum(shape.vertices, shape.faces, 4).mass
    samples = farthest_point_sampling(shape.vertices, 120)
    cells = sample_mass(shape.vertices, mass, samples)
    assert cells.shape == (120,) and (cells > 0).all()  # a sample lies in its own cell
    np.testing.assert_allclose(cells.sum(), mass.sum())
    # a sample's cell is about the area around it: no cell holds more than a few times the mean
    assert cells.max() < 4 * cells.mean()


@pytest.mark.parametrize("adjoint", [False, True])
def test_identity_functional_map_gives_identity_vertex_map(iso, adjoint):
    e = iso["evecs_1"]
    np.testing.assert_array_equal(p2p_from_fm(np.eye(K), e, e, adjoint=adjoint), np.arange(len(e)))


# ---------------------------------------------------------------- isometric copy


@pytest.mark.parametrize("use_mass", [True, False])
def test_true_vertex_map_gives_the_signed_identity(iso, use_mass):
    m = iso["mass_2"] if use_mass else None
    fm_12 = fm_from_p2p(iso["perm"], iso["evecs_1"], iso["evecs_2"], m)
    np.testing.assert_allclose(fm_12, np.diag(iso["signs"]), atol=1e-8)


def test_inverse_vertex_map_gives_the_transposed_functional_map(iso):
    p2p_12 = np.argsort(iso["perm"])
    fm_21 = fm_from_p2p(p2p_12, iso["evecs_2"], iso["evecs_1"], iso["mass_1"])
    np.testing.assert_allclose(fm_21, np.diag(iso["signs"]), atol=1e-8)


@pytest.mark.parametrize("adjoint", [False, True])
def test_true_functional_map_recovers_the_permutation(iso, adjoint):
    fm_12 = np.diag(iso["signs"])
    p2p_21 = p2p_from_fm(fm_12, iso["evecs_1"], iso["evecs_2"], adjoint=adjoint)
    np.testing.assert_array_equal(p2p_21, iso["perm"])
    p2p_12 = p2p_from_fm(fm_12.T, iso["evecs_2"], iso["evecs_1"], adjoint=adjoint)
    np.testing.assert_array_equal(p2p_12, np.argsort(iso["perm"]))


def test_round_trip_stays_close_and_denoises(iso):
    fm_true = np.diag(iso["signs"])
    noisy = fm_true + 0.02 * np.random.default_rng(5).standard_normal((K, K))
    p2p_21 = p2p_from_fm(noisy, iso["evecs_1"], iso["evecs_2"])
    assert np.mean(p2p_21 == iso["perm"]) > 0.9
    back = fm_from_p2p(p2p_21, iso["evecs_1"], iso["evecs_2"], iso["mass_2"])
    # a proper functional map (one from a vertex map) lies closer to the truth than the noisy input
    assert np.linalg.norm(back - fm_true) < 0.25 * np.linalg.norm(noisy - fm_true)


# ---------------------------------------------------------------- directions on a non-square pair


def test_documented_shapes_on_a_non_square_pair(unequal):
    s1, s2 = unequal
    n1, n2 = s1.n_vertices, s2.n_vertices
    p2p_21 = np.random.default_rng(0).integers(0, n1, n2)
    fm_12 = fm_from_p2p(p2p_21, s1.evecs, s2.evecs, s2.mass)
    assert fm_12.shape == (17, 12)
    assert fm_from_p2p(p2p_21, s1.evecs, s2.evecs, None).shape == (17, 12)
    for adjoint in (False, True):
        back = p2p_from_fm(fm_12, s1.evecs, s2.evecs, adjoint=adjoint)
        assert back.shape == (n2,) and back.dtype.kind == "i"
        assert back.min() >= 0 and back.max() < n1


def test_functional_map_is_the_pull_back(unequal):
    """fm_12 @ (coefficients of f on 1) = coefficients on 2 of f o T_21, for band-limited f."""
    s1, s2 = unequal
    p2p_21 = np.random.default_rng(1).integers(0, s1.n_vertices, s2.n_vertices)
    coefs_1 = np.random.default_rng(2).standard_normal(12)
    f_on_2 = (s1.evecs @ coefs_1)[p2p_21]
    fm_12 = fm_from_p2p(p2p_21, s1.evecs, s2.evecs, s2.mass)
    np.testing.assert_allclose(fm_12 @ coefs_1, s2.project(f_on_2), atol=1e-10)


def test_swapped_arguments_fail_loudly(unequal):
    s1, s2 = unequal
    p2p_21 = np.random.default_rng(0).integers(0, s1.n_vertices, s2.n_vertices)
    with pytest.raises(ValueError, match="p2p_21 has 900 entries but shape 2 has 700 rows"):
        fm_from_p2p(p2p_21, s2.evecs, s1.evecs, s1.mass)
    with pytest.raises(ValueError):
        fm_from_p2p(p2p_21, s1.evecs, s2.evecs, s1.mass)  # mass of the wrong shape
    fm_12 = fm_from_p2p(p2p_21, s1.evecs, s2.evecs, s2.mass)
    for adjoint in (False, True):
        with pytest.raises(ValueError):
            p2p_from_fm(fm_12.T, s1.evecs, s2.evecs, adjoint=adjoint)
        with pytest.raises(ValueError):
            p2p_from_fm(fm_12, s2.evecs, s1.evecs, adjoint=adjoint)


# ---------------------------------------------------------------- inversion


@pytest.mark.parametrize("n", [1, 2, 500])
def test_inverse_of_a_permutation_is_exact(n):
    perm = np.random.default_rng(n).permutation(n)
    inv, hit = invert_p2p(perm, n)
    assert hit.all() and inv.dtype == np.int64
    np.testing.assert_array_equal(inv[perm], np.arange(n))
    np.testing.assert_array_equal(perm[inv], np.arange(n))
    back, hit_back = invert_p2p(inv, n)
    assert hit_back.all()
    np.testing.assert_array_equal(back, perm)


def many_to_one(n_j=700, n_i=500, seed=0):
    """(n_j,) vertex map j -> i reaching only some vertices of i, several times each."""
    rng = np.random.default_rng(seed)
    reached = rng.choice(n_i, 300, replace=False)
    return reached[rng.integers(0, len(reached), n_j)]


def test_hit_vertices_get_their_smallest_preimage():
    p2p_ji = many_to_one()
    n_i = 500
    p2p_ij, hit = invert_p2p(p2p_ji, n_i)
    assert p2p_ij.shape == (n_i,) and hit.shape == (n_i,)
    smallest = {}
    for p, q in enumerate(p2p_ji.tolist()):
        smallest.setdefault(q, p)
    np.testing.assert_array_equal(np.flatnonzero(hit), sorted(smallest))
    np.testing.assert_array_equal(p2p_ij[sorted(smallest)], [smallest[q] for q in sorted(smallest)])
    assert hit.mean() == len(smallest) / n_i  # coverage of p2p_ji


def test_random_fill_is_seeded_and_in_range():
    p2p_ji = many_to_one()
    n_j = len(p2p_ji)
    a, hit = invert_p2p(p2p_ji, 500, seed=3)
    b, _ = invert_p2p(p2p_ji, 500, seed=3)
    c, _ = invert_p2p(p2p_ji, 500, seed=4)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a[hit], c[hit])
    assert np.mean(a[~hit] != c[~hit]) > 0.9  # 200 unhit vertices, values drawn from 700
    assert a.min() >= 0 and a.max() < n_j


def test_nearest_fill_copies_the_spatially_nearest_hit_vertex():
    p2p_ji = many_to_one()
    points_i = np.random.default_rng(9).random((500, 3))
    p2p_ij, hit = invert_p2p(p2p_ji, 500, fill="nearest", vertices_i=points_i)
    hit_ids = np.flatnonzero(hit)
    for q in np.flatnonzero(~hit):
        nearest = hit_ids[np.argmin(np.linalg.norm(points_i[hit_ids] - points_i[q], axis=1))]
        assert p2p_ij[q] == p2p_ij[nearest]


@pytest.mark.parametrize(
    "p2p_ji, kwargs, message",
    [
        (np.array([0, 5, 2]), {}, r"vertex ids in \[0, 5\)"),
        (np.array([0, -1, 2]), {}, r"vertex ids in \[0, 5\)"),
        (np.zeros((3, 2), np.int64), {}, "1-D array"),
        (np.array([0, 1, 1]), {"fill": "nearest"}, "needs vertices_i"),
        (np.array([0, 1, 1]), {"fill": "nearest", "vertices_i": np.zeros((4, 3))}, "one row per vertex"),
        (np.array([0, 1, 1]), {"fill": "mean"}, "fill must be 'random' or 'nearest'"),
    ],
)
def test_bad_inversion_input_raises(p2p_ji, kwargs, message):
    with pytest.raises(ValueError, match=message):
        invert_p2p(p2p_ji, 5, **kwargs)
