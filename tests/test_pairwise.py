"""match_pair end to end on a generated pair with ground truth (a deformed, independently remeshed,
rotated, moved and scaled copy), its invariance to the input's placement and units, its direction
conventions, its input checks, and the validation in Settings.

Error threshold: the mean geodesic error, in units of sqrt(area), must stay below 0.02. The mean edge
length of these meshes is 0.026 (N_b = 1700) to 0.032 (N_a = 1200) in the same units, so 0.02 means
"on average within one edge of the truth"; a swapped limb or a mirrored map scores above 0.1. The
chain measured 0.004-0.005 here.
"""

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core import MeshError, PairMaps, Settings, compute_spectrum, match_pair
from core.evaluate import mean_geodesic_error
from core.maps import fm_from_p2p, p2p_from_fm
from core.synthetic import make_pair

SETTINGS = Settings(fit_k=30, zoomout_k_final=60, zoomout_samples=1000)
THRESHOLD = 0.02


@pytest.fixture(scope="module")
def pair():
    a, b, truth_ab, truth_ba = make_pair(1200, 1700, seed=3, deform=0.7)
    return {
        "a": (a.vertices, a.faces),
        "b": (b.vertices, b.faces),
        "truth_ab": truth_ab,
        "truth_ba": truth_ba,
        "tips": (a.landmarks, b.landmarks),
    }


@pytest.fixture(scope="module")
def result(pair):
    return match_pair(pair["a"], pair["b"], settings=SETTINGS)


def errors(pair, maps_ab, maps_ba):
    """Mean geodesic errors of a map a -> b (measured on b) and of a map b -> a (measured on a)."""
    return (
        mean_geodesic_error(*pair["b"], maps_ab, pair["truth_ab"]),
        mean_geodesic_error(*pair["a"], maps_ba, pair["truth_ba"]),
    )


def assert_directions(maps: PairMaps, n_a, n_b):
    for name, n_from, n_to in (
        ("initial_ab", n_a, n_b),
        ("refined_ab", n_a, n_b),
        ("initial_ba", n_b, n_a),
        ("refined_ba", n_b, n_a),
    ):
        arr = getattr(maps, name)
        assert arr.shape == (n_from,), name
        assert arr.dtype.kind == "i", name
        assert arr.min() >= 0 and arr.max() < n_to, name


# ---------------------------------------------------------------- end to end


def test_maps_have_the_documented_lengths_and_ranges(pair, result):
    n_a, n_b = len(pair["a"][0]), len(pair["b"][0])
    assert_directions(result, n_a, n_b)
    assert result.fm_ab.shape == (SETTINGS.fit_k, SETTINGS.fit_k)
    assert [r.name for r in result.reports] == ["a", "b"]
    assert [r.n_vertices for r in result.reports] == [n_a, n_b]
    assert result.warnings == []
    assert {"spectra", "descriptors", "initial", "zoomout"} <= set(result.timings)


def test_refined_maps_are_accurate_and_better_than_the_initial_ones(pair, result):
    initial = errors(pair, result.initial_ab, result.initial_ba)
    refined = errors(pair, result.refined_ab, result.refined_ba)
    assert max(initial) < 2.5 * THRESHOLD, initial  # the fitted map already lands on the right parts
    assert max(refined) < THRESHOLD, refined
    assert refined[0] <= initial[0] and refined[1] <= initial[1], (initial, refined)


def test_fitted_functional_map_points_from_a_to_b(pair, result):
    """fm_ab (k_b, k_a) is square here, so only its content can tell a -> b from b -> a."""
    k = SETTINGS.fit_k
    spec_a = compute_spectrum(*pair["a"], SETTINGS.n_eigs)
    spec_b = compute_spectrum(*pair["b"], SETTINGS.n_eigs)
    true_ab = fm_from_p2p(pair["truth_ba"], spec_a.evecs[:, :k], spec_b.evecs[:, :k], spec_b.mass)
    assert np.linalg.norm(result.fm_ab - true_ab) < 0.6 * np.linalg.norm(result.fm_ab.T - true_ab)
    # initial_ab comes from the inverse of fm_ab (its transpose): better than reading fm_ab as b -> a
    misread_ab = p2p_from_fm(result.fm_ab, spec_b.evecs, spec_a.evecs)
    err_initial = mean_geodesic_error(*pair["b"], result.initial_ab, pair["truth_ab"])
    assert err_initial < mean_geodesic_error(*pair["b"], misread_ab, pair["truth_ab"])


def test_swapping_the_shapes_swaps_the_directions(pair, result):
    swapped = match_pair(pair["b"], pair["a"], settings=SETTINGS)
    assert_directions(swapped, len(pair["b"][0]), len(pair["a"][0]))
    err_ba, err_ab = errors(pair, swapped.refined_ba, swapped.refined_ab)
    assert max(err_ab, err_ba) < THRESHOLD
    # the fit is not symmetric, but the two runs agree almost everywhere
    assert np.mean(swapped.refined_ab == result.refined_ba) > 0.9


def test_results_do_not_depend_on_placement_or_units(pair, result):
    (Va, Fa), (Vb, Fb) = pair["a"], pair["b"]
    Ra = Rotation.from_rotvec([0.4, 1.0, -2.0]).as_matrix()
    Rb = Rotation.from_rotvec([-1.4, 0.2, 0.9]).as_matrix()
    moved = match_pair((7.3 * Va @ Ra.T + [3.0, 1, -2], Fa), (0.05 * Vb @ Rb.T + [-10.0, 4, 4], Fb), settings=SETTINGS)
    for name in ("initial_ab", "initial_ba", "refined_ab", "refined_ba"):
        assert np.mean(getattr(moved, name) == getattr(result, name)) >= 0.99, name
    assert moved.reports[0].scale == pytest.approx(7.3 * result.reports[0].scale, rel=1e-10)


def test_bijective_refinement_is_accurate(pair, result):
    maps = match_pair(pair["a"], pair["b"], settings=dataclasses.replace(SETTINGS, refine="bijective"))
    assert_directions(maps, len(pair["a"][0]), len(pair["b"][0]))
    initial = errors(pair, maps.initial_ab, maps.initial_ba)
    refined = errors(pair, maps.refined_ab, maps.refined_ba)
    assert max(refined) < THRESHOLD, refined
    assert refined[0] <= initial[0] and refined[1] <= initial[1], (initial, refined)


def test_landmarks_keep_the_maps_accurate(pair):
    tips_a, tips_b = pair["tips"]
    landmarks = np.array([[tips_a[name], tips_b[name]] for name in tips_a])
    maps = match_pair(pair["a"], pair["b"], settings=SETTINGS, landmarks=landmarks)
    assert max(errors(pair, maps.refined_ab, maps.refined_ba)) < THRESHOLD
    # the landmark pairs themselves end up matched to within a small distance
    err = mean_geodesic_error(*pair["b"], maps.refined_ab[landmarks[:, 0]], landmarks[:, 1])
    assert err < 2 * THRESHOLD


# ---------------------------------------------------------------- input checks


@pytest.mark.parametrize(
    "landmarks, message",
    [
        (np.array([1, 2]), r"\(l, 2\) integer array"),
        (np.array([[1.0, 2.0]]), r"\(l, 2\) integer array"),
        (np.array([[1, 1700]]), "outside shape a"),
        (np.array([[1200, 5]]), "outside shape a"),
        (np.array([[-1, 5]]), "outside shape a"),
    ],
)
def test_bad_landmarks_are_rejected(pair, landmarks, message):
    with pytest.raises(ValueError, match=message):
        match_pair(pair["a"], pair["b"], settings=SETTINGS, landmarks=landmarks)


def test_bad_shapes_are_rejected_naming_them(pair):
    Va, Fa = pair["a"]
    with pytest.raises(MeshError, match=r"left: expected a \(vertices, faces\) pair"):
        match_pair(Va, pair["b"], settings=SETTINGS, names=("left", "right"))
    bad = Va.copy()
    bad[3] = np.inf
    with pytest.raises(MeshError, match="right: 1 vertices have NaN or infinite"):
        match_pair(pair["a"], (bad, Fa), settings=SETTINGS, names=("left", "right"))


def test_a_loose_vertex_is_cleaned_and_takes_the_map_of_its_nearest_vertex(pair):
    Va, Fa = pair["a"]
    loose = match_pair(pair["a"], (np.vstack([Va, [[0.0, 0, 0]]]), Fa), settings=SETTINGS, names=("left", "right"))
    assert "right: dropped 1 vertices that belong to no face" in loose.warnings
    assert loose.refined_ab.shape == (len(Va),) and loose.refined_ba.shape == (len(Va) + 1,)
    assert np.mean(loose.refined_ab == np.arange(len(Va))) > 0.99  # a matched to an exact copy of itself
    nearest = np.argmin(np.linalg.norm(Va, axis=1))
    assert loose.refined_ba[len(Va)] == loose.refined_ba[nearest]


def test_too_few_vertices_for_the_basis_is_rejected(pair):
    tetra_v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    tetra_f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    with pytest.raises(MeshError, match="tiny: 4 vertices is too few for 60 eigenpairs"):
        match_pair((tetra_v, tetra_f), pair["b"], settings=SETTINGS, names=("tiny", "b"))


# ---------------------------------------------------------------- Settings


@pytest.mark.parametrize(
    "field, value",
    [
        ("laplacian", "cotan"),
        ("descriptor", "shot"),
        ("refine", "icp"),
        ("lap_mask", "plain"),
        ("fit_k", 0),
        ("zoomout_k_final", 0),
        ("zoomout_step", 0),
        ("descriptor_energies", 0),
        ("descriptor_step", -1),
        ("zoomout_samples", -5),
    ],
)
def test_invalid_settings_raise_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"Settings.{field} must"):
        Settings(**{field: value})


def test_final_size_below_fitted_size_is_rejected():
    with pytest.raises(ValueError, match=r"Settings.zoomout_k_final \(20\) must be >= fit_k \(30\)"):
        Settings(fit_k=30, zoomout_k_final=20)


def test_defaults_are_valid_and_eigenpair_count_covers_every_stage():
    assert Settings().n_eigs == max(Settings().fit_k, Settings().zoomout_k_final)
    assert Settings(fit_k=30, zoomout_k_final=40, descriptor_k=80).n_eigs == 80
    assert set(Settings().as_dict()) == set(Settings.names())
    with pytest.raises(dataclasses.FrozenInstanceError):
        Settings().fit_k = 3


def test_fewer_samples_than_the_final_basis_is_rejected():
    with pytest.raises(ValueError, match="Settings.zoomout_samples"):
        Settings(fit_k=30, zoomout_k_final=60, zoomout_samples=20)


@pytest.mark.parametrize("field, value", [("w_descr", -1.0), ("w_lap", -0.1), ("w_dcomm", float("nan"))])
def test_negative_or_nan_weights_are_rejected(field, value):
    with pytest.raises(ValueError, match=f"Settings.{field}"):
        Settings(**{field: value})
