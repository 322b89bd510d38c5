"""FSPM part-to-full (dossier §5, §21 item 8): rank, Stiefel machinery, MADMM, ICP, recovery, sanity check.

The part is a plane cut of the full mesh itself, so the ground truth is exact: part vertex m is full vertex
kept_ids[m]. Ground-truth descriptors are smooth functions of the full shape restricted to the part.
"""

from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import expm

from core.evaluate import mean_geodesic_error
from core.fspm import (
    FSPMError,
    FSPMSettings,
    descriptor_coefficients,
    estimate_rank,
    fspm,
    fspm_spectra,
    madmm_l21,
    off_diagonal_cost,
    prox_l21,
    retract_polar,
    retract_qr,
    riemannian_gradient,
    sanity_check,
    spectral_icp,
    spectrum_in_full_units,
    stiefel_minimize,
)
from core.maps import p2p_from_fm
from core.spectra import compute_spectrum
from core.synthetic import cut_by_plane, make_shape

CUT_NORMAL = np.array([1.0, 0.3, 0.2]) / np.linalg.norm([1.0, 0.3, 0.2])


def _cut(vertices, faces, quantile):
    return cut_by_plane(vertices, faces, CUT_NORMAL, np.quantile(vertices @ CUT_NORMAL, quantile))


def _bumps(vertices, centres, sigma):
    """(N, c) Gaussians of the Euclidean distance to each centre (c, 3): smooth descriptors."""
    d2 = ((vertices[:, None, :] - centres[None, :, :]) ** 2).sum(axis=-1)
    return np.exp(-d2 / (2 * sigma**2))


@pytest.fixture(scope="module")
def pair():
    shape = make_shape(2000, seed=1)
    V, F = shape.vertices, shape.faces
    Vp, Fp, kept = _cut(V, F, 0.65)
    spec_f = compute_spectrum(V, F, 40)
    spec_p = compute_spectrum(Vp, Fp, 40)
    rng = np.random.default_rng(0)
    descr_f = _bumps(V, V[rng.integers(0, len(V), 100)], 0.15 * spec_f.scale)
    return dict(V=V, F=F, Vp=Vp, Fp=Fp, kept=kept, spec_f=spec_f, spec_p=spec_p, descr_f=descr_f)


@pytest.fixture(scope="module")
def truth_run(pair):
    """FSPM with ground-truth descriptors (descr_part = descr_full[kept_ids]), paper settings."""
    return fspm_spectra(
        pair["spec_p"], pair["Vp"], pair["spec_f"], pair["V"], pair["descr_f"][pair["kept"]], pair["descr_f"]
    )


# ---------------------------------------------------------------------------------------------------------
# Units and rank


def test_rank_tracks_area_ratio(pair):
    """r / k within 20 % of the area ratio for two plane cuts (Neumann boundaries make r a bit high)."""
    spec_f = pair["spec_f"]
    for quantile in (0.65, 0.45):
        Vp, Fp, _ = _cut(pair["V"], pair["F"], quantile)
        spec_p = compute_spectrum(Vp, Fp, 40)
        evals_p, _, _ = spectrum_in_full_units(spec_p, spec_f)
        ratio = (spec_p.scale / spec_f.scale) ** 2
        r = estimate_rank(evals_p, spec_f.evals, 40)
        assert abs(r / 40 - ratio) <= 0.2 * ratio, (quantile, r, ratio)


def test_estimate_rank_counts_part_eigenvalues_below_the_full_maximum():
    evals_full = np.array([0.0, 0.5, 1.0, 1.5, 2.5, 9.0])
    assert estimate_rank(np.array([0.0, 1.0, 2.0, 3.0, 5.0]), evals_full, 5) == 3
    assert estimate_rank(np.array([0.0, 1.0, 2.0, 3.0, 5.0, 6.0]), evals_full, 6) == 6
    with pytest.raises(FSPMError):
        estimate_rank(np.zeros(3), evals_full, 5)


def test_part_spectrum_in_full_units_is_an_eigenbasis_there(pair):
    """The converted part spectrum satisfies Phi^T A Phi = I and Phi^T L Phi = diag(evals) with the part's
    mass in the full shape's units (the 2-D Laplacian L itself does not depend on the scale)."""
    spec_p, spec_f = pair["spec_p"], pair["spec_f"]
    evals, evecs, mass = spectrum_in_full_units(spec_p, spec_f)
    ratio = (spec_p.scale / spec_f.scale) ** 2
    assert mass.sum() == pytest.approx(ratio)
    np.testing.assert_allclose(evecs.T @ (mass[:, None] * evecs), np.eye(40), atol=1e-8)
    np.testing.assert_allclose(evecs.T @ (spec_p.stiffness @ evecs), np.diag(evals), atol=1e-6 * evals[-1])
    # a smaller part has larger eigenvalues than its unit-area copy
    assert np.all(evals[1:] > spec_p.evals[1:])


# ---------------------------------------------------------------------------------------------------------
# Stiefel machinery


def _random_stiefel(rng, k, r):
    return np.linalg.qr(rng.standard_normal((k, r)))[0]


def test_riemannian_gradient_is_tangent():
    rng = np.random.default_rng(1)
    Q = _random_stiefel(rng, 12, 5)
    xi = riemannian_gradient(Q, rng.standard_normal((12, 5)))
    np.testing.assert_allclose(Q.T @ xi + xi.T @ Q, 0.0, atol=1e-12)


@pytest.mark.parametrize("retract", [retract_qr, retract_polar])
def test_retractions_stay_on_the_manifold(retract):
    rng = np.random.default_rng(2)
    Q = _random_stiefel(rng, 12, 5)
    for scale in (1e-3, 1.0, 10.0):
        xi = riemannian_gradient(Q, scale * rng.standard_normal((12, 5)))
        Q_new = retract(Q, xi)
        np.testing.assert_allclose(Q_new.T @ Q_new, np.eye(5), atol=1e-12)
    # a zero step is the identity (the QR sign fix makes the factor unique)
    np.testing.assert_allclose(retract(Q, np.zeros_like(Q)), Q, atol=1e-12)


@pytest.mark.parametrize("retraction", ["qr", "polar"])
def test_stiefel_minimize_solves_brockett(retraction):
    """min tr(Q^T S Q N) with N = diag(r..1): the optimum pairs the smallest eigenvalues of S with the
    largest weights. Every iterate is orthonormal and the cost never increases."""
    rng = np.random.default_rng(3)
    k, r = 15, 4
    M = rng.standard_normal((k, k))
    S = M + M.T
    N = np.arange(r, 0, -1.0)

    def cost_grad(Q):
        SQ = S @ Q
        return float(np.sum(Q * SQ * N)), 2.0 * SQ * N

    iterates = []
    Q, trace = stiefel_minimize(
        cost_grad, _random_stiefel(rng, k, r), max_iter=3000, tol=1e-9, retraction=retraction, callback=iterates.append
    )
    optimum = float(np.sum(np.linalg.eigvalsh(S)[:r] * N))
    assert trace.costs[-1] == pytest.approx(optimum, abs=1e-6)
    assert np.all(np.diff(trace.costs) <= 1e-12)
    assert max(np.abs(P.T @ P - np.eye(r)).max() for P in iterates) < 1e-12


def test_off_diagonal_gradient_matches_finite_differences():
    rng = np.random.default_rng(4)
    Q = rng.standard_normal((10, 4))
    evals = np.sort(rng.uniform(0, 1, 10))
    _, grad = off_diagonal_cost(Q, evals)
    D = rng.standard_normal(Q.shape)
    h = 1e-6
    fd = (off_diagonal_cost(Q + h * D, evals)[0] - off_diagonal_cost(Q - h * D, evals)[0]) / (2 * h)
    assert np.vdot(grad, D) == pytest.approx(fd, rel=1e-6)
    # a diagonalising Q costs nothing
    assert off_diagonal_cost(np.eye(10, 4), evals)[0] == 0.0


def test_prox_l21_shrinks_columns():
    rng = np.random.default_rng(5)
    V = rng.standard_normal((6, 30))
    norms = np.linalg.norm(V, axis=0)
    c = float(np.median(norms))
    Z = prox_l21(V, c)
    z_norms = np.linalg.norm(Z, axis=0)
    small = norms <= c
    assert np.all(z_norms[small] == 0.0)
    np.testing.assert_allclose(z_norms[~small], norms[~small] - c, rtol=1e-12)
    # surviving columns keep their direction
    np.testing.assert_allclose(Z[:, ~small] / z_norms[~small], V[:, ~small] / norms[~small], rtol=1e-12)


# ---------------------------------------------------------------------------------------------------------
# MADMM and the full method


def test_q_steps_decrease_their_cost(truth_run):
    for run in truth_run.madmm:
        for trace in run.q_steps:
            assert np.all(np.diff(trace.costs) <= 1e-12 * max(1.0, abs(trace.costs[0])))


def test_madmm_primal_residual_and_objective_decrease(truth_run):
    for run in truth_run.madmm:
        assert run.primal_residuals[-1] < 0.3 * run.primal_residuals[0]
        assert run.costs[-1] < run.costs[0]
    Q = truth_run.Q
    np.testing.assert_allclose(Q.T @ Q, np.eye(truth_run.rank), atol=1e-10)


def test_madmm_zero_residual_for_an_exact_orthogonal_problem():
    """If A_r = Q*^T B exactly with Q* diagonalising Lam, MADMM drives the data residual to ~0."""
    rng = np.random.default_rng(6)
    k, r = 20, 12
    evals = np.linspace(0, 1, k) ** 2
    perm = rng.permutation(k)[:r]
    Q_true = np.eye(k)[:, perm] * rng.choice([-1.0, 1.0], r)  # a signed selection: off(Q^T Lam Q) = 0
    B = rng.standard_normal((k, 60))
    result = madmm_l21(np.eye(k, r), evals, Q_true.T @ B, B, mu=1.0, n_iter=30)
    rel = np.linalg.norm(Q_true.T @ B - result.Q.T @ B) / np.linalg.norm(Q_true.T @ B)
    assert rel < 1e-3


def test_ground_truth_descriptors_recover_the_map(pair, truth_run):
    error = mean_geodesic_error(pair["V"], pair["F"], truth_run.p2p_pf, pair["kept"])
    dense_error = mean_geodesic_error(pair["V"], pair["F"], truth_run.icp[0].p2p_pf, pair["kept"])
    print(f"FSPM ground-truth descriptors: mean geodesic error / sqrt(area) {error:.4f} (dense only {dense_error:.4f})")
    assert truth_run.p2p_pf.shape == (len(pair["Vp"]),)
    assert error < 0.01
    assert error <= dense_error  # the sparse delta-function re-solve refines
    assert truth_run.ok, truth_run.reason
    assert truth_run.fm_fp.shape == (truth_run.rank, 40)


def test_fm_fp_is_the_functional_map_of_p2p_pf(pair, truth_run):
    """The vertex map recovered from fm_fp (NN of part rows among Phi fm_fp^T rows) is p2p_pf."""
    _, evecs_p, _ = spectrum_in_full_units(pair["spec_p"], pair["spec_f"])
    p2p = p2p_from_fm(truth_run.fm_fp, pair["spec_f"].evecs, evecs_p)
    assert np.mean(p2p == truth_run.p2p_pf) > 0.99


@pytest.mark.parametrize("n_samples", [0, 60])
def test_spectral_icp_undoes_a_rotation(n_samples):
    """Part embedding = rotated rows of the full embedding: ICP from the identity finds the rotation back
    for a small rotation, and the map becomes exact, also when iterating on a subset of the rows."""
    rng = np.random.default_rng(7)
    emb_full = rng.standard_normal((500, 6))
    ids = rng.choice(500, 200, replace=False)
    A = rng.standard_normal((6, 6))
    rot = expm(0.1 * (A - A.T))  # a rotation by a few tenths of a radian
    samples = rng.choice(200, n_samples, replace=False) if n_samples else None
    result = spectral_icp(emb_full[ids] @ rot.T, emb_full, max_iter=25, samples=samples)
    assert result.p2p_pf.shape == (200,)
    assert np.mean(result.p2p_pf == ids) == 1.0
    np.testing.assert_allclose(result.R, rot, atol=1e-8)
    np.testing.assert_allclose(result.residuals, 0.0, atol=1e-8)
    assert np.all(np.diff(result.errors) <= 0)


# ---------------------------------------------------------------------------------------------------------
# Sanity check


@pytest.mark.parametrize("kind", ["white", "unrelated_bumps"])
def test_sanity_check_flags_random_descriptors(pair, kind):
    rng = np.random.default_rng(8)
    V, Vp = pair["V"], pair["Vp"]
    if kind == "white":
        descr_f, descr_p = rng.standard_normal((len(V), 64)), rng.standard_normal((len(Vp), 64))
    else:
        sigma = 0.15 * pair["spec_f"].scale
        descr_f = _bumps(V, V[rng.integers(0, len(V), 100)], sigma)
        descr_p = _bumps(Vp, Vp[rng.integers(0, len(Vp), 100)], sigma)
    result = fspm_spectra(pair["spec_p"], Vp, pair["spec_f"], V, descr_p, descr_f)
    error = mean_geodesic_error(V, pair["F"], result.p2p_pf, pair["kept"])
    print(f"{kind} descriptors: error {error:.3f}, flagged: {result.reason}")
    assert not result.ok
    assert result.reason


def test_sanity_check_flags_a_collapsed_map(pair, truth_run):
    _, evecs_p, mass_p = spectrum_in_full_units(pair["spec_p"], pair["spec_f"])
    descr_p, descr_f = pair["descr_f"][pair["kept"]], pair["descr_f"]
    A, B = descriptor_coefficients(descr_p, descr_f, evecs_p, mass_p, pair["spec_f"].evecs, pair["spec_f"].mass)
    r = truth_run.rank
    args = (truth_run.Q, truth_run.madmm[0], 1e9, A[:r], B)
    common = (truth_run.p2p_nn, descr_p, descr_f, float(mass_p.sum()), FSPMSettings())
    ok, reason, _ = sanity_check(*args, truth_run.p2p_pf, *common)
    assert ok, reason
    collapsed = np.full(len(pair["Vp"]), truth_run.p2p_pf[0])
    ok, reason, report = sanity_check(*args, collapsed, *common)
    assert not ok and "degenerate map" in reason
    assert report.coverage < 0.01


def test_sanity_check_flags_mismatched_units(pair):
    """A part modelled in other units (x10) than the full shape gives an area ratio far above 1."""
    Vp = pair["Vp"] * 10.0
    spec_p = compute_spectrum(Vp, pair["Fp"], 40)
    result = fspm_spectra(
        spec_p, Vp, pair["spec_f"], pair["V"], pair["descr_f"][pair["kept"]], pair["descr_f"],
        settings=FSPMSettings(sparse_rounds=0),
    )  # fmt: skip
    assert not result.ok and "units" in result.reason


# ---------------------------------------------------------------------------------------------------------
# Input validation


def test_bad_input_raises_value_errors(pair):
    spec_p, spec_f = pair["spec_p"], pair["spec_f"]
    evals_p, evecs_p, mass_p = spectrum_in_full_units(spec_p, spec_f)
    descr_f = pair["descr_f"]
    descr_p = descr_f[pair["kept"]]
    full = (spec_f.evals, spec_f.evecs, spec_f.mass, pair["V"])
    with pytest.raises(FSPMError, match="part: descriptors"):
        fspm(evals_p, evecs_p, mass_p, pair["Vp"], *full, descr_p[:-1], descr_f)
    with pytest.raises(FSPMError, match="differ in width"):
        fspm(evals_p, evecs_p, mass_p, pair["Vp"], *full, descr_p[:, :50], descr_f)
    with pytest.raises(FSPMError, match="part: need 60 eigenpairs"):
        fspm(evals_p, evecs_p, mass_p, pair["Vp"], *full, descr_p, descr_f, settings=FSPMSettings(k=60))
    bad = descr_p.copy()
    bad[0, 0] = np.nan
    with pytest.raises(FSPMError, match="NaN"):
        fspm(evals_p, evecs_p, mass_p, pair["Vp"], *full, bad, descr_f)
    with pytest.raises(ValueError, match="kept_fraction"):
        FSPMSettings(kept_fraction=0.0)
    with pytest.raises(ValueError, match="retraction"):
        FSPMSettings(retraction="cayley")


# ---------------------------------------------------------------------------------------------------------
# Real data (PFARM partial scans -> SMPL with SHOT), skipped without the data


@pytest.mark.data
@pytest.mark.slow
def test_pfarm_partial_scan_beats_a_random_map(data_dir: Path):
    from bench.datasets import read_map, read_off
    from core.shot import shot

    folder = data_dir / "pfarm_partial"
    if not folder.is_dir():
        pytest.skip(f"pfarm_partial not found in {data_dir}")
    V, F = read_off(folder / "shapes" / "smpl-base-neutro.off")
    Vp, Fp = read_off(folder / "shapes" / "cut-4--13-2.off")
    truth = read_map(folder / "maps" / "cut-4--13-2_smpl-base-neutro.map")
    spec_f, spec_p = compute_spectrum(V, F, 40), compute_spectrum(Vp, Fp, 40)
    radius = 0.08 * spec_f.scale
    descr_f, descr_p = shot(V, F, radius=radius), shot(Vp, Fp, radius=radius)
    result = fspm_spectra(spec_p, Vp, spec_f, V, descr_p, descr_f)
    error = mean_geodesic_error(V, F, result.p2p_pf, truth)
    nn_error = mean_geodesic_error(V, F, result.p2p_nn, truth)
    random_error = mean_geodesic_error(V, F, np.random.default_rng(0).integers(0, len(V), len(Vp)), truth)
    print(f"PFARM cut-4--13-2: FSPM {error:.3f}, SHOT NN {nn_error:.3f}, random {random_error:.3f}; {result.reason}")
    assert error < 0.6 * random_error
