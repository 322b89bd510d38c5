"""Localized manifold harmonics (dossier §12, §21 item 9): A-orthonormality, the exact limits (no locality ->
the next global harmonics; u = 0 -> shifted global spectrum), monotone ROI mass in mu, the 1/eta residual
law, invariance under vertex re-ordering and eigenvector signs, the automatic mu search and its warnings,
the absolute (user units) and relative weight forms, bad inputs.

Ground truth is the global spectrum from core.spectra, an independent eigensolve of L alone.
"""

import numpy as np
import pytest
import scipy.sparse as sp

from core.lmh import LMHError, auto_localized_harmonics, dirichlet_matrix, lmh_weights, localized_harmonics
from core.spectra import compute_spectrum
from core.synthetic import make_shape

K, KP = 30, 12


@pytest.fixture(scope="module")
def shape():
    return make_shape(1800, seed=5)


@pytest.fixture(scope="module")
def spec(shape):
    return compute_spectrum(shape.vertices, shape.faces, K + KP + 1)


@pytest.fixture(scope="module")
def phi(spec):
    return spec.evecs[:, :K]


@pytest.fixture(scope="module")
def lam_k(spec):
    return spec.evals[K - 1]


def ball(shape, landmark, radius):
    """(N,) 0/1 indicator of the Euclidean ball around a limb tip."""
    d = np.linalg.norm(shape.vertices - shape.vertices[shape.landmarks[landmark]], axis=1)
    return (d < radius).astype(np.float64)


@pytest.fixture(scope="module")
def roi(shape, spec):
    u = ball(shape, "head", 0.8)
    assert 0.05 < spec.mass @ u < 0.15  # the 5-15 % of the area the auto mode is specified for
    return u


def solve(spec, phi, u, mu, eta, k=KP):
    return localized_harmonics(spec.stiffness, spec.mass, phi, u, k, mu, eta)


def overlaps(spec, basis, psi):
    """Cosines of the principal angles between span(basis) and span(psi), both A-orthonormal."""
    return np.linalg.svd(basis.T @ (spec.mass[:, None] * psi), compute_uv=False)


def test_harmonics_are_mass_orthonormal_and_report_their_roi_mass(spec, phi, roi, lam_k):
    res = solve(spec, phi, roi, 30 * lam_k, 1e4 * lam_k)
    assert res.evecs.shape == (len(spec.mass), KP) and res.evals.shape == (KP,) and res.k == KP
    np.testing.assert_allclose(res.evecs.T @ (spec.mass[:, None] * res.evecs), np.eye(KP), atol=1e-8)
    assert np.all(np.diff(res.evals) >= 0)
    inside = roi > 0
    mass_in = np.array([spec.mass[inside] @ res.evecs[inside, k] ** 2 for k in range(KP)])
    np.testing.assert_allclose(res.roi_mass, mass_in, atol=1e-12)
    assert res.ortho_residual == pytest.approx(np.abs(phi.T @ (spec.mass[:, None] * res.evecs)).max())


def test_without_locality_the_harmonics_are_the_next_global_ones(spec, phi):
    # any u: with mu = 0 it plays no part
    u = np.random.default_rng(1).uniform(size=len(spec.mass))
    assert spec.evals[K + KP] > 1.01 * spec.evals[K + KP - 1]  # a gap, so the span is well defined
    res = solve(spec, phi, u, 0.0, 1e8)
    np.testing.assert_allclose(res.evals, spec.evals[K : K + KP], rtol=1e-7)
    assert overlaps(spec, spec.evecs[:, K : K + KP], res.evecs).min() > 1 - 1e-7
    assert res.ortho_residual < 1e-8
    # their Dirichlet energies are the same eigenvalues
    np.testing.assert_allclose(dirichlet_matrix(spec.stiffness, res.evecs), np.diag(spec.evals[K : K + KP]), atol=1e-5)


def test_roi_covering_the_shape_behaves_as_no_locality(spec, phi, lam_k):
    res = solve(spec, phi, np.ones(len(spec.mass)), 100 * lam_k, 1e8)
    np.testing.assert_allclose(res.evals, spec.evals[K : K + KP], rtol=1e-7)
    assert overlaps(spec, spec.evecs[:, K : K + KP], res.evecs).min() > 1 - 1e-7
    np.testing.assert_allclose(res.roi_mass, 1.0, atol=1e-12)


@pytest.mark.parametrize("k_global", [K, 0])
def test_empty_roi_without_orthogonality_shifts_the_global_spectrum(spec, phi, k_global):
    mu = 57.0
    res = solve(spec, phi[:, :k_global], np.zeros(len(spec.mass)), mu, 0.0)
    np.testing.assert_allclose(res.evals, spec.evals[:KP] + mu, rtol=1e-8, atol=1e-8)
    assert overlaps(spec, spec.evecs[:, :KP], res.evecs).min() > 1 - 1e-7
    assert np.all(res.roi_mass == 0)


def test_roi_mass_grows_with_mu_towards_one(spec, phi, roi, lam_k):
    masses = [solve(spec, phi, roi, m * lam_k, 1e6 * lam_k).mean_roi_mass for m in (0, 1, 5, 30, 1e4)]
    assert np.all(np.diff(masses) >= -1e-9), masses
    assert masses[0] < 0.2 and masses[-1] > 0.98


def test_orthogonality_residual_falls_like_one_over_eta(spec, phi, roi, lam_k):
    residuals = np.array([solve(spec, phi, roi, 30 * lam_k, e * lam_k).ortho_residual for e in (1e3, 1e5, 1e7)])
    ratios = residuals[:-1] / residuals[1:]
    assert np.all((ratios > 30) & (ratios < 300)), residuals


def test_invariant_under_vertex_order_and_global_eigenvector_signs(spec, phi, roi, lam_k):
    rng = np.random.default_rng(2)
    perm = rng.permutation(len(spec.mass))
    flipped = phi * rng.choice([-1.0, 1.0], size=K)
    L = sp.csr_matrix(spec.stiffness)[perm][:, perm]
    mu, eta = 30 * lam_k, 1e4 * lam_k
    ref = solve(spec, phi, roi, mu, eta)
    res = localized_harmonics(L, spec.mass[perm], flipped[perm], roi[perm], KP, mu, eta)
    np.testing.assert_allclose(res.evals, ref.evals, rtol=1e-8)
    np.testing.assert_allclose(res.roi_mass, ref.roi_mass, atol=1e-8)
    unpermuted = np.empty_like(res.evecs)
    unpermuted[perm] = res.evecs
    cosines = np.abs(np.einsum("nk,n,nk->k", ref.evecs, spec.mass, unpermuted))
    np.testing.assert_allclose(cosines, 1.0, atol=1e-7)


def test_auto_meets_the_mass_target_with_the_smallest_mu_tried(spec, roi):
    k_global = 40
    res = auto_localized_harmonics(
        spec.stiffness, spec.mass, spec.evecs[:, :k_global], spec.evals[:k_global], roi, 20, mass_target=0.95,
        search_down=True,
    )
    assert res.k == 20 and res.warnings == []
    assert res.mean_roi_mass >= 0.95 and res.ortho_residual <= 1e-3
    np.testing.assert_allclose(res.evecs.T @ (spec.mass[:, None] * res.evecs), np.eye(20), atol=1e-8)
    assert 1 <= len(res.search) <= 8
    assert (res.mu, res.eta, res.mean_roi_mass, res.ortho_residual) in res.search
    # every smaller mu it tried missed the target, and one of them lies within a factor 1.5
    smaller = [s for s in res.search if s[0] < res.mu]
    assert smaller and all(s[2] < 0.95 for s in smaller)
    assert max(s[0] for s in smaller) >= res.mu / 1.5 * (1 - 1e-12)


def test_auto_by_default_stops_at_the_first_mu_of_its_ladder_that_meets_the_target(spec, roi):
    k_global = 40
    res = auto_localized_harmonics(spec.stiffness, spec.mass, spec.evecs[:, :k_global], spec.evals[:k_global], roi, 20)
    assert res.mean_roi_mass >= 0.95 and res.ortho_residual <= 1e-3
    mus = [s[0] for s in res.search]
    assert mus == sorted(mus) and res.mu == mus[-1]
    assert all(s[2] < 0.95 for s in res.search[:-1])  # every rung below the chosen one missed
    np.testing.assert_allclose(np.diff(np.log(np.unique(mus))), np.log(1.5))


def test_auto_reduces_k_for_a_tiny_roi_and_says_so(shape, spec, phi):
    u = ball(shape, "arm_l", 0.2)
    n_roi = int(u.sum())
    assert 4 <= n_roi < 4 * KP
    res = auto_localized_harmonics(spec.stiffness, spec.mass, phi, spec.evals[:K], u, KP)
    assert res.k == n_roi // 4 < KP
    assert any("K' = " in w and f"{n_roi} vertices" in w for w in res.warnings)


def test_auto_warns_when_the_target_is_out_of_reach(shape, spec, phi):
    # a soft ROI at 0.5 can hold at most half of any function's mass
    u = 0.5 * ball(shape, "head", 0.8)
    res = auto_localized_harmonics(spec.stiffness, spec.mass, phi, spec.evals[:K], u, KP, max_solves=4)
    assert len(res.search) <= 4 and res.k == KP
    assert res.mean_roi_mass < 0.5 + 1e-9
    assert res.mean_roi_mass == pytest.approx(max(s[2] for s in res.search))
    assert any("mean ROI mass" in w and "target" in w for w in res.warnings)


def test_auto_rejects_an_empty_roi(spec, phi):
    with pytest.raises(LMHError, match="empty"):
        auto_localized_harmonics(spec.stiffness, spec.mass, phi, spec.evals[:K], np.zeros(len(spec.mass)), KP)


def test_absolute_weights_solve_the_problem_posed_in_user_units(shape, roi):
    scale = 2.7
    user = compute_spectrum(scale * shape.vertices, shape.faces, K)
    area = user.scale**2
    mass_user = user.mass * area  # the user's lumped areas; A-normalised functions shrink by sqrt(area)
    mu_abs, eta_abs = 30 * user.evals[-1] / area, 1e4 * user.evals[-1] / area
    direct = localized_harmonics(
        user.stiffness, mass_user, user.evecs / np.sqrt(area), roi, KP, mu_abs, eta_abs, sigma=-1e-3 / area
    )
    mu, eta = lmh_weights("absolute", mu_abs, eta_abs, area=area)
    unit = localized_harmonics(user.stiffness, user.mass, user.evecs, roi, KP, mu, eta)
    np.testing.assert_allclose(unit.evals, direct.evals * area, rtol=1e-7)
    cosines = np.abs(np.einsum("nk,n,nk->k", unit.evecs, user.mass, direct.evecs * np.sqrt(area)))
    np.testing.assert_allclose(cosines, 1.0, atol=1e-7)


def test_weight_forms_obey_the_unit_law_and_relative_is_scale_free(shape, spec, roi):
    s = 3.0
    big = compute_spectrum(s * shape.vertices, shape.faces, K)
    small = spec.truncated(K)

    def harmonics(sp_, mode, mu, eta, area):
        mu_u, eta_u = lmh_weights(mode, mu, eta, evals_global=sp_.evals, area=area)
        return localized_harmonics(sp_.stiffness, sp_.mass, sp_.evecs, roi, KP, mu_u, eta_u)

    a = small.scale**2
    pairs = [
        (harmonics(small, "absolute", 1e4, 1e7, a), harmonics(big, "absolute", 1e4 / s**2, 1e7 / s**2, s**2 * a)),
        (harmonics(small, "relative", 30, 1e4, None), harmonics(big, "relative", 30, 1e4, None)),
    ]
    for ref, scaled in pairs:
        np.testing.assert_allclose(scaled.evals, ref.evals, rtol=1e-6)
        np.testing.assert_allclose(np.abs(np.einsum("nk,n,nk->k", ref.evecs, small.mass, scaled.evecs)), 1, atol=1e-6)
    assert pairs[0][0].mean_roi_mass > 0.5  # the absolute weights chosen do localize


def test_lmh_weights_values_and_bad_forms():
    assert lmh_weights("relative", 30, 1e4, evals_global=np.array([0.0, 2.0, 5.0])) == (150.0, 5e4)
    assert lmh_weights("absolute", 1e-2, 1e1, area=200.0) == pytest.approx((2.0, 2e3))
    with pytest.raises(LMHError, match="mode"):
        lmh_weights("paper", 1, 1, area=1.0)
    with pytest.raises(LMHError, match="area"):
        lmh_weights("absolute", 1, 1)
    with pytest.raises(LMHError, match="lam_K"):
        lmh_weights("relative", 1, 1, evals_global=np.zeros(3))
    with pytest.raises(LMHError, match="mu"):
        lmh_weights("relative", -1, 1, evals_global=np.ones(3))


def test_bad_inputs_are_rejected_by_name(spec, phi, roi):
    L, m, n = spec.stiffness, spec.mass, len(spec.mass)

    def call(**kw):
        args = dict(stiffness=L, mass=m, evecs_global=phi, roi=roi, k_local=KP, mu=1.0, eta=1.0)
        args.update(kw)
        localized_harmonics(**args, name="torso")

    cases = [
        (dict(roi=roi * 1.5), "roi values must lie in"),
        (dict(roi=roi - 0.5), "roi values must lie in"),
        (dict(roi=roi[:-1]), "one value per vertex"),
        (dict(k_local=0), "k_local"),
        (dict(k_local=n - K), "K' \\+ K < N"),
        (dict(mu=-1.0), "mu"),
        (dict(eta=np.nan), "eta"),
        (dict(stiffness=np.zeros((2, 2))), "sparse"),
        (dict(mass=-m), "mass"),
        (dict(evecs_global=phi[:-1]), "evecs_global"),
    ]
    for kw, message in cases:
        with pytest.raises(ValueError, match="torso: .*" + message):
            call(**kw)
    with pytest.raises(LMHError, match="sigma"):
        localized_harmonics(L, m, phi, roi, KP, 1.0, 1.0, sigma=0.0)
    with pytest.raises(LMHError, match="evals_global"):
        auto_localized_harmonics(L, m, phi, spec.evals[: K - 1], roi, KP)
    with pytest.raises(LMHError, match="mass_target"):
        auto_localized_harmonics(L, m, phi, spec.evals[:K], roi, KP, mass_target=1.0)
