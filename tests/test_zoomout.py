"""ZoomOut (dossier §8) and Bijective ZoomOut (§9): fixed points, recovery of a known permutation from a
small or noisy start, output sizes, improvement and growing bijectivity on a deformed pair, and
invariance of every output vertex map to the signs of the eigenvectors (§21 item 13).
"""

import numpy as np
import pytest
from test_maps import assert_same_up_to_near_ties, permuted_copy, sign_flips

from core.evaluate import mean_geodesic_error
from core.maps import fm_from_p2p, fm_from_p2p_weighted, p2p_from_fm
from core.sampling import farthest_point_sampling, sample_mass
from core.spectra import compute_spectrum
from core.synthetic import make_pair, make_shape
from core.zoomout import bijective_step, bijective_vertex_maps, bijective_zoomout, zoomout

K = 40


@pytest.fixture(scope="module")
def iso():
    """A shape (1) and its permuted, moved, scaled copy (2) with flipped eigenvector signs.

    perm (N,) is the true vertex map 2 -> 1, inv = argsort(perm) the true map 1 -> 2, and the true
    functional map 1 -> 2 (or 2 -> 1) is diag(signs).
    """
    shape = make_shape(900, seed=7, deform=0.3)
    V2, F2, perm = permuted_copy(shape.vertices, shape.faces, seed=1)
    s1 = compute_spectrum(shape.vertices, shape.faces, K)
    s2 = compute_spectrum(V2, F2, K)
    signs = sign_flips(K, seed=2)
    return {
        "V1": shape.vertices,
        "F1": shape.faces,
        "V2": V2,
        "F2": F2,
        "evecs_1": s1.evecs,
        "evecs_2": s2.evecs * signs,
        "mass_1": s1.mass,
        "mass_2": s2.mass,
        "perm": perm,
        "inv": np.argsort(perm),
        "signs": signs,
    }


def noisy_start(iso, k0, eps, seed=0):
    """The true k0 x k0 functional map 1 -> 2 plus Gaussian noise of size eps."""
    return np.diag(iso["signs"][:k0]) + eps * np.random.default_rng(seed).standard_normal((k0, k0))


@pytest.fixture(scope="module")
def pair():
    """A deformed, remeshed, moved and scaled pair (N_a = 900, N_b = 1100) with ground truth, and vertex maps
    from the true 6 x 6 functional map (coarse: errors of about an edge length)."""
    a, b, truth_ab, truth_ba = make_pair(900, 1100, seed=3, deform=0.7)
    sa = compute_spectrum(a.vertices, a.faces, K)
    sb = compute_spectrum(b.vertices, b.faces, K)
    fm_ab = fm_from_p2p(truth_ba, sa.evecs[:, :6], sb.evecs[:, :6], sb.mass)
    return {
        "a": a,
        "b": b,
        "sa": sa,
        "sb": sb,
        "truth_ab": truth_ab,
        "truth_ba": truth_ba,
        "fm_ab": fm_ab,
        "p2p_ba": p2p_from_fm(fm_ab, sa.evecs, sb.evecs),
        "p2p_ab": p2p_from_fm(fm_ab.T, sb.evecs, sa.evecs),
    }


def error_on(shape, p2p, truth):
    return mean_geodesic_error(shape.vertices, shape.faces, p2p, truth)


def coverage(p2p, n_target):
    return len(np.unique(p2p)) / n_target


# ---------------------------------------------------------------- ZoomOut


@pytest.mark.parametrize("k0, step", [(4, 1), (4, 5), (5, 4), (10, 7), (30, 3)])
@pytest.mark.parametrize("subsample", [False, True])
def test_identity_is_a_fixed_point_of_the_documented_size(iso, k0, step, subsample):
    e, m = iso["evecs_1"], iso["mass_1"]
    samples = farthest_point_sampling(iso["V1"], 300) if subsample else None
    weights = None if samples is None else sample_mass(iso["V1"], m, samples)
    fm, p2p = zoomout(np.eye(k0), e, e, m, k_final=30, step=step, samples_2=samples, weights_2=weights)
    assert fm.shape == (30, 30)
    np.testing.assert_allclose(fm, np.eye(30), atol=1e-9)
    assert_same_up_to_near_ties(p2p, np.arange(len(e)), iso["F1"])


@pytest.mark.parametrize("k0, eps", [(4, 0.0), (6, 0.2), (8, 0.3)])
def test_permutation_is_recovered_from_a_small_start(iso, k0, eps):
    start = noisy_start(iso, k0, eps)
    if eps:  # the start alone is far off: ZoomOut does the work
        assert np.mean(p2p_from_fm(start, iso["evecs_1"], iso["evecs_2"]) == iso["perm"]) < 0.2
    fm_12, p2p_21 = zoomout(start, iso["evecs_1"], iso["evecs_2"], iso["mass_2"], k_final=K, step=2)
    assert_same_up_to_near_ties(p2p_21, iso["perm"], iso["F1"])
    np.testing.assert_allclose(fm_12, np.diag(iso["signs"]), atol=1e-8)
    fm_21, p2p_12 = zoomout(start.T, iso["evecs_2"], iso["evecs_1"], iso["mass_1"], k_final=K, step=2)
    assert_same_up_to_near_ties(p2p_12, iso["inv"], iso["F2"])
    np.testing.assert_allclose(fm_21, np.diag(iso["signs"]), atol=1e-8)


@pytest.mark.parametrize("weighted", [False, True])
def test_subsampled_iterations_recover_the_permutation(iso, weighted):
    # the images stay free among all vertices of shape 1, so a sample of shape 2 alone loses nothing here
    samples_2 = farthest_point_sampling(iso["V2"], 300)
    weights_2 = sample_mass(iso["V2"], iso["mass_2"], samples_2) if weighted else None
    _, p2p_21 = zoomout(noisy_start(iso, 6, 0.2), iso["evecs_1"], iso["evecs_2"], iso["mass_2"], k_final=K, step=2,
                        samples_2=samples_2, weights_2=weights_2)
    assert_same_up_to_near_ties(p2p_21, iso["perm"], iso["F1"])


def test_subsampled_iterations_match_dense_zoomout_on_a_deformed_pair(pair):
    # a 300-vertex sample of the 1100 rows: the mass-weighted fit lands within a few percent of dense ZoomOut
    a, b, sa, sb = pair["a"], pair["b"], pair["sa"], pair["sb"]
    dense = error_on(a, zoomout(pair["fm_ab"], sa.evecs, sb.evecs, sb.mass, k_final=K, step=3)[1], pair["truth_ba"])
    samples = farthest_point_sampling(b.vertices, 300)
    fm, sub_ba = zoomout(pair["fm_ab"], sa.evecs, sb.evecs, sb.mass, k_final=K, step=3, samples_2=samples,
                         weights_2=sample_mass(b.vertices, sb.mass, samples))
    assert error_on(a, sub_ba, pair["truth_ba"]) < 1.1 * dense + 1e-3, dense


def test_dense_sizes_run_as_dense_zoomout(pair):
    # every size dense: exactly the dense iteration, whatever the samples; none: the sampled one differs
    b, sa, sb = pair["b"], pair["sa"], pair["sb"]
    samples = farthest_point_sampling(b.vertices, 300)
    weights = sample_mass(b.vertices, sb.mass, samples)
    fm_dense, p2p_dense = zoomout(pair["fm_ab"], sa.evecs, sb.evecs, sb.mass, k_final=K, step=3)
    n_sizes = len(range(6, K, 3))
    fm_all, p2p_all = zoomout(pair["fm_ab"], sa.evecs, sb.evecs, sb.mass, k_final=K, step=3, samples_2=samples,
                              weights_2=weights, dense_sizes=n_sizes)
    np.testing.assert_allclose(fm_all, fm_dense, atol=1e-12)
    np.testing.assert_array_equal(p2p_all, p2p_dense)
    fm_none, _ = zoomout(pair["fm_ab"], sa.evecs, sb.evecs, sb.mass, k_final=K, step=3, samples_2=samples,
                         weights_2=weights)
    assert not np.allclose(fm_none, fm_dense)


@pytest.mark.parametrize("weighted", [True, False])
def test_sampled_iterations_are_the_plain_loop_of_sampled_fits(pair, weighted):
    # the schedule fits every size from one normal matrix of the samples: the same maps as a fit built at each size
    b, sa, sb = pair["b"], pair["sa"], pair["sb"]
    samples = farthest_point_sampling(b.vertices, 300)
    weights = sample_mass(b.vertices, sb.mass, samples) if weighted else None
    fm, _ = zoomout(pair["fm_ab"], sa.evecs, sb.evecs, sb.mass, k_final=K, step=3, samples_2=samples,
                    weights_2=weights, dense=None)
    rows_b, plain = sb.evecs[samples], pair["fm_ab"]
    for k in list(range(9, K, 3)) + [K]:
        p2p_ba = p2p_from_fm(plain, sa.evecs, rows_b)
        plain = fm_from_p2p_weighted(p2p_ba, sa.evecs[:, :k], rows_b[:, :k], weights)
    np.testing.assert_allclose(fm, plain, atol=1e-10)


def test_zoomout_improves_a_coarse_map_on_a_deformed_pair(pair):
    a, b = pair["a"], pair["b"]
    before = error_on(a, pair["p2p_ba"], pair["truth_ba"])
    fm_ab, p2p_ba = zoomout(pair["fm_ab"], pair["sa"].evecs, pair["sb"].evecs, pair["sb"].mass, k_final=K, step=3)
    assert fm_ab.shape == (K, K)
    assert p2p_ba.shape == (b.vertices.shape[0],) and p2p_ba.max() < len(a.vertices)
    after = error_on(a, p2p_ba, pair["truth_ba"])
    assert after < 0.6 * before and after < 0.01, (before, after)


def test_zoomout_direction_on_a_non_square_pair(pair):
    sa, sb = pair["sa"], pair["sb"]
    n_a, n_b = sa.n_vertices, sb.n_vertices
    _, p2p_ba = zoomout(pair["fm_ab"], sa.evecs, sb.evecs, sb.mass, k_final=12, step=5)
    assert p2p_ba.shape == (n_b,) and 0 <= p2p_ba.min() and p2p_ba.max() < n_a
    # the mass of the wrong shape or the bases swapped cannot go through silently
    with pytest.raises(ValueError):
        zoomout(pair["fm_ab"], sa.evecs, sb.evecs, sa.mass, k_final=12, step=5)
    try:
        _, swapped = zoomout(pair["fm_ab"], sb.evecs, sa.evecs, sb.mass, k_final=12, step=5)
    except ValueError:
        return
    assert swapped.shape != (n_b,)


def test_zoomout_rejects_bad_arguments(iso):
    e, m = iso["evecs_1"], iso["mass_1"]
    with pytest.raises(ValueError, match="square"):
        zoomout(np.eye(6, 5), e, e, m, k_final=20)
    with pytest.raises(ValueError, match=r"needs .*eigenvectors"):
        zoomout(np.eye(6), e, e, m, k_final=K + 1)
    with pytest.raises(ValueError, match="step must be >= 1"):
        zoomout(np.eye(6), e, e, m, k_final=20, step=0)


# ---------------------------------------------------------------- Bijective ZoomOut


@pytest.mark.parametrize("subsample", [False, True])
def test_true_bijection_is_a_fixed_point(iso, subsample):
    samples_1 = farthest_point_sampling(iso["V1"], 300) if subsample else None
    samples_2 = iso["inv"][samples_1] if subsample else None
    p2p_12, p2p_21 = bijective_zoomout(
        iso["inv"],
        iso["perm"],
        iso["evecs_1"],
        iso["evecs_2"],
        iso["mass_1"],
        iso["mass_2"],
        k_init=6,
        k_final=30,
        step=5,
        samples_1=samples_1,
        samples_2=samples_2,
    )
    assert_same_up_to_near_ties(p2p_12, iso["inv"], iso["F2"])
    assert_same_up_to_near_ties(p2p_21, iso["perm"], iso["F1"])


def test_identity_on_one_shape_is_a_fixed_point(iso):
    e, m = iso["evecs_1"], iso["mass_1"]
    ids = np.arange(len(e))
    for p2p in bijective_zoomout(ids, ids, e, e, m, m, k_init=4, k_final=20, step=3):
        assert_same_up_to_near_ties(p2p, ids, iso["F1"])


def test_bijective_step_on_the_truth(iso):
    p2p_12, p2p_21, fm_12, fm_21 = bijective_step(
        iso["inv"], iso["perm"], iso["evecs_1"][:, :20], iso["evecs_2"][:, :20], iso["mass_1"], iso["mass_2"]
    )
    np.testing.assert_allclose(fm_12, np.diag(iso["signs"][:20]), atol=1e-8)
    np.testing.assert_allclose(fm_21, np.diag(iso["signs"][:20]), atol=1e-8)
    assert_same_up_to_near_ties(p2p_12, iso["inv"], iso["F2"])
    assert_same_up_to_near_ties(p2p_21, iso["perm"], iso["F1"])


def test_permutation_and_inverse_are_recovered_from_a_noisy_small_start(iso):
    start = noisy_start(iso, 6, 0.2)
    p2p_21 = p2p_from_fm(start, iso["evecs_1"], iso["evecs_2"])
    p2p_12 = p2p_from_fm(start.T, iso["evecs_2"], iso["evecs_1"])
    assert np.mean(p2p_21 == iso["perm"]) < 0.2 and np.mean(p2p_12 == iso["inv"]) < 0.2
    out_12, out_21 = bijective_zoomout(
        p2p_12, p2p_21, iso["evecs_1"], iso["evecs_2"], iso["mass_1"], iso["mass_2"], k_init=6, k_final=K, step=2
    )
    assert_same_up_to_near_ties(out_21, iso["perm"], iso["F1"])
    assert_same_up_to_near_ties(out_12, iso["inv"], iso["F2"])


def test_bijectivity_grows_over_the_iterations_on_a_deformed_pair(pair):
    sa, sb = pair["sa"], pair["sb"]
    n_b = sb.n_vertices
    p2p_ab, p2p_ba = pair["p2p_ab"], pair["p2p_ba"]
    history = [coverage(p2p_ab[p2p_ba], n_b)]  # b -> a -> b
    for k in range(6, K + 1, 4):
        p2p_ab, p2p_ba, fm_ab, fm_ba = bijective_step(
            p2p_ab, p2p_ba, sa.evecs[:, :k], sb.evecs[:, :k], sa.mass, sb.mass
        )
        assert fm_ab.shape == (k, k) and fm_ba.shape == (k, k)
        history.append(coverage(p2p_ab[p2p_ba], n_b))
    history = np.array(history)
    assert history[-1] > history[0] + 0.05, history
    assert np.all(np.diff(history) > -0.01), history  # nearest-neighbour ties aside, it never drops
    # as bijective as the ground truth itself (N_a < N_b bounds this coverage by N_a / N_b)
    assert history[-1] > 0.95 * coverage(pair["truth_ab"][pair["truth_ba"]], n_b)
    assert error_on(pair["b"], p2p_ab, pair["truth_ab"]) < 0.6 * error_on(pair["b"], pair["p2p_ab"], pair["truth_ab"])
    assert error_on(pair["a"], p2p_ba, pair["truth_ba"]) < 0.6 * error_on(pair["a"], pair["p2p_ba"], pair["truth_ba"])


def test_bijective_maps_have_the_documented_lengths(pair):
    sa, sb = pair["sa"], pair["sb"]
    n_a, n_b = sa.n_vertices, sb.n_vertices
    samples_a = farthest_point_sampling(pair["a"].vertices, 400)
    samples_b = farthest_point_sampling(pair["b"].vertices, 400)
    for samples in ((None, None), (samples_a, samples_b)):
        p2p_ab, p2p_ba = bijective_zoomout(
            pair["p2p_ab"], pair["p2p_ba"], sa.evecs, sb.evecs, sa.mass, sb.mass, k_init=6, k_final=16, step=5,
            samples_1=samples[0], samples_2=samples[1],
        )  # fmt: skip
        assert p2p_ab.shape == (n_a,) and 0 <= p2p_ab.min() and p2p_ab.max() < n_b
        assert p2p_ba.shape == (n_b,) and 0 <= p2p_ba.min() and p2p_ba.max() < n_a
    with pytest.raises(ValueError):  # the two maps swapped
        bijective_zoomout(pair["p2p_ba"], pair["p2p_ab"], sa.evecs, sb.evecs, sa.mass, sb.mass, k_init=6, k_final=16)


def test_without_the_bijectivity_term_the_vertex_maps_are_plain_conversions(pair):
    sa, sb = pair["sa"], pair["sb"]
    fm_ab = fm_from_p2p(pair["p2p_ba"], sa.evecs[:, :12], sb.evecs[:, :12], sb.mass)
    fm_ba = fm_from_p2p(pair["p2p_ab"], sb.evecs[:, :12], sa.evecs[:, :12], sa.mass)
    p2p_ab, p2p_ba = bijective_vertex_maps(fm_ab, fm_ba, sa.evecs[:, :12], sb.evecs[:, :12], w_bij=0.0)
    np.testing.assert_array_equal(p2p_ba, p2p_from_fm(fm_ab, sa.evecs, sb.evecs))
    np.testing.assert_array_equal(p2p_ab, p2p_from_fm(fm_ba, sb.evecs, sa.evecs))
    # with it, the maps change: the term does something
    bij_ab, _ = bijective_vertex_maps(fm_ab, fm_ba, sa.evecs[:, :12], sb.evecs[:, :12], w_bij=1.0)
    assert np.mean(bij_ab != p2p_ab) > 0.01


# ---------------------------------------------------------------- sign invariance (§21 item 13)


@pytest.fixture(scope="module")
def flipped(pair):
    """The pair's bases with random columns negated on both shapes."""
    return pair["sa"].evecs * sign_flips(K, seed=10), pair["sb"].evecs * sign_flips(K, seed=11)


def samples_of(pair, subsample):
    if not subsample:
        return None, None
    return farthest_point_sampling(pair["a"].vertices, 400), farthest_point_sampling(pair["b"].vertices, 400)


@pytest.mark.parametrize("subsample", [False, True])
def test_zoomout_from_vertex_maps_ignores_eigenvector_signs(pair, flipped, subsample):
    samples_a, samples_b = samples_of(pair, subsample)

    def chain(evecs_a, evecs_b):
        fm_ab = fm_from_p2p(pair["p2p_ba"], evecs_a[:, :8], evecs_b[:, :8], pair["sb"].mass)
        weights_b = None if samples_b is None else sample_mass(pair["b"].vertices, pair["sb"].mass, samples_b)
        _, p2p_ba = zoomout(
            fm_ab, evecs_a, evecs_b, pair["sb"].mass, k_final=K, step=4, samples_2=samples_b, weights_2=weights_b
        )
        return p2p_ba

    reference = chain(pair["sa"].evecs, pair["sb"].evecs)
    assert not np.array_equal(reference, pair["p2p_ba"])  # the chain moved the map
    np.testing.assert_array_equal(chain(*flipped), reference)


@pytest.mark.parametrize("subsample", [False, True])
def test_bijective_zoomout_ignores_eigenvector_signs(pair, flipped, subsample):
    samples_a, samples_b = samples_of(pair, subsample)

    def chain(evecs_a, evecs_b):
        return bijective_zoomout(
            pair["p2p_ab"], pair["p2p_ba"], evecs_a, evecs_b, pair["sa"].mass, pair["sb"].mass,
            k_init=6, k_final=K, step=4, samples_1=samples_a, samples_2=samples_b,
        )  # fmt: skip

    ref_ab, ref_ba = chain(pair["sa"].evecs, pair["sb"].evecs)
    out_ab, out_ba = chain(*flipped)
    np.testing.assert_array_equal(out_ab, ref_ab)
    np.testing.assert_array_equal(out_ba, ref_ba)


def test_sampled_zoomout_without_the_dense_pass_gives_the_same_functional_map(pair):
    """dense=False stops before the dense search: same final functional map, its vertex map on the samples
    (the dense map's values there, any vertex of a), and the dense map recovered from it equals dense=True's."""
    from core.maps import p2p_from_fm

    b, sa, sb = pair["b"], pair["sa"], pair["sb"]
    fm_ab = pair["fm_ab"]
    s_b = farthest_point_sampling(b.vertices, 300, seed=0)
    args = dict(k_final=20, step=5, samples_2=s_b, weights_2=sample_mass(b.vertices, sb.mass, s_b))
    fm_dense, p2p_dense = zoomout(fm_ab, sa.evecs, sb.evecs, sb.mass, **args)
    fm_sparse, p2p_samples = zoomout(fm_ab, sa.evecs, sb.evecs, sb.mass, dense=False, **args)
    np.testing.assert_array_equal(fm_dense, fm_sparse)
    np.testing.assert_array_equal(p2p_samples, p2p_dense[s_b])
    np.testing.assert_array_equal(p2p_from_fm(fm_sparse, sa.evecs, sb.evecs), p2p_dense)
