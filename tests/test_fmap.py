"""Functional-map energy and solvers (dossier §4): each term and its gradient against direct formulas and
finite differences, the three solvers against each other and against optimality, CG's building blocks
(Kronecker factors, matrix-free Hessian, preconditioner) against dense formulas, the frozen first
column, the identity optimum on one shape, and the reduced operators' exact properties.

Shapes 1 and 2 differ in vertex count and basis size (k1 = 8, k2 = 11), so a transposed term fails.
"""

import numpy as np
import pytest
from scipy.optimize import fmin_l_bfgs_b

import core.fmap as fmap_module
from core.descriptors import normalize_l2, wks
from core.fmap import (
    DIRECT_MAX_UNKNOWNS,
    FitWeights,
    _commutator_hessian,
    _cross_factors,
    _fd_preconditioner,
    _hessian_operator,
    _stacked_commutators,
    absolute_weights,
    face_gradient_operator,
    fit_functional_map,
    fm_energy,
    laplacian_mask,
    multiplicative_operators,
    orientation_operators,
    shape_operators,
)
from core.spectra import compute_spectrum
from core.synthetic import make_pair

K1, K2, P = 8, 11, 6
TERMS = ("descr", "lap", "dcomm", "orient")


def only(term, value=1.0):
    """FitWeights with one term switched on."""
    return FitWeights(**{t: (value if t == term else 0.0) for t in TERMS})


def descriptors(spec, p=P):
    return normalize_l2(wks(spec.evals, spec.evecs, 60)[:, :: 60 // p][:, :p], spec.mass)


@pytest.fixture(scope="module")
def shapes():
    a, b, _, _ = make_pair(600, 750, seed=4, deform=0.5)
    out = []
    for s, k in ((a, K1), (b, K2)):
        spec = compute_spectrum(s.vertices, s.faces, 30)
        out.append({"V": s.vertices, "F": s.faces, "spec": spec, "descr": descriptors(spec), "k": k})
    return out


@pytest.fixture(scope="module")
def ops(shapes):
    return tuple(
        shape_operators(
            s["V"], s["F"], s["spec"].evals[: s["k"]], s["spec"].evecs[:, : s["k"]], s["spec"].mass, s["descr"]
        )
        for s in shapes
    )


@pytest.fixture(scope="module")
def self_ops(shapes):
    """Operators of shape 1 with itself (same mesh, same descriptors), at size K2."""
    s = shapes[0]
    op = shape_operators(s["V"], s["F"], s["spec"].evals[:K2], s["spec"].evecs[:, :K2], s["spec"].mass, s["descr"])
    return op, op


def random_fm(seed):
    return np.random.default_rng(seed).standard_normal((K2, K1))


# ---------------------------------------------------------------- energy terms


def test_reduced_operators_have_the_documented_shapes(ops):
    o1, o2 = ops
    assert o1.descr_coefs.shape == (K1, P) and o2.descr_coefs.shape == (K2, P)
    assert o1.mult_ops.shape == (P, K1, K1) and o2.mult_ops.shape == (P, K2, K2)
    assert o1.orient_ops.shape == (P, K1, K1) and o2.orient_ops.shape == (P, K2, K2)
    assert laplacian_mask(o1.evals, o2.evals).shape == (K2, K1)


def test_each_term_equals_its_formula(ops):
    o1, o2 = ops
    fm = random_fm(0)
    mask = laplacian_mask(o1.evals, o2.evals, "standard")
    expected = {
        "descr": 0.5 * np.linalg.norm(fm @ o1.descr_coefs - o2.descr_coefs) ** 2,
        "lap": 0.5 * np.sum(fm**2 * mask),
        "dcomm": 0.5
        * sum(np.linalg.norm(fm @ x1 - x2 @ fm) ** 2 for x1, x2 in zip(o1.mult_ops, o2.mult_ops, strict=True)),
        "orient": 0.5
        * sum(np.linalg.norm(fm @ x1 - x2 @ fm) ** 2 for x1, x2 in zip(o1.orient_ops, o2.orient_ops, strict=True)),
    }
    for term, value in expected.items():
        e, _ = fm_energy(fm, o1, o2, only(term, 2.0), mask)
        assert e == pytest.approx(2.0 * value, rel=1e-12), term
    e_all, _ = fm_energy(fm, o1, o2, FitWeights(1, 1, 1, 1), mask)
    assert e_all == pytest.approx(sum(expected.values()), rel=1e-12)


@pytest.mark.parametrize("term", TERMS)
@pytest.mark.parametrize("mask_kind", ["standard", "resolvent"])
def test_gradient_matches_finite_differences(ops, term, mask_kind):
    o1, o2 = ops
    mask = laplacian_mask(o1.evals, o2.evals, mask_kind)
    fm = random_fm(1)
    _, grad = fm_energy(fm, o1, o2, only(term), mask)
    assert grad.shape == (K2, K1)
    rng = np.random.default_rng(2)
    h = 1e-4
    for _ in range(3):
        d = rng.standard_normal((K2, K1))
        plus, _ = fm_energy(fm + h * d, o1, o2, only(term), mask)
        minus, _ = fm_energy(fm - h * d, o1, o2, only(term), mask)
        # the energy is quadratic: the central difference is exact up to rounding
        assert (plus - minus) / (2 * h) == pytest.approx(np.sum(grad * d), rel=1e-6, abs=1e-10), term
    # and entry by entry on a few coefficients, so a transposed gradient shows
    for i, j in ((0, 3), (7, 1), (10, 7)):
        d = np.zeros((K2, K1))
        d[i, j] = 1.0
        plus, _ = fm_energy(fm + h * d, o1, o2, only(term), mask)
        minus, _ = fm_energy(fm - h * d, o1, o2, only(term), mask)
        assert (plus - minus) / (2 * h) == pytest.approx(grad[i, j], rel=1e-6, abs=1e-10), (term, i, j)


def test_laplacian_masks(ops):
    o1, o2 = ops
    standard = laplacian_mask(o1.evals, o2.evals, "standard")
    raw = (o2.evals[:, None] - o1.evals[None, :]) ** 2
    np.testing.assert_allclose(standard, raw / raw.sum(), rtol=1e-12)
    resolvent = laplacian_mask(o1.evals, o2.evals, "resolvent")
    assert resolvent.sum() == pytest.approx(1.0) and np.all(resolvent >= 0)
    # equal eigenvalues commute for free in either mask
    assert np.all(np.diag(laplacian_mask(o1.evals, o1.evals, "resolvent")) == 0)
    with pytest.raises(ValueError, match="Laplacian mask must be"):
        laplacian_mask(o1.evals, o2.evals, "cotan")


# ---------------------------------------------------------------- solvers


def fitted_energy(fm, o1, o2, weights, mask_kind="resolvent"):
    w = absolute_weights(o1, o2, weights)
    return fm_energy(fm, o1, o2, w, laplacian_mask(o1.evals, o2.evals, mask_kind))


@pytest.fixture(scope="module")
def solved(ops):
    o1, o2 = ops
    weights = FitWeights()
    solvers = ("direct", "lbfgs", "cg")
    return {s: fit_functional_map(o1, o2, weights, first_coefficient=0.7, solver=s) for s in solvers}


def test_solvers_reach_the_same_minimum(ops, solved):
    o1, o2 = ops
    e_direct, _ = fitted_energy(solved["direct"], o1, o2, FitWeights())
    e_lbfgs, _ = fitted_energy(solved["lbfgs"], o1, o2, FitWeights())
    assert e_direct == pytest.approx(e_lbfgs, rel=1e-6)
    assert e_direct <= e_lbfgs * (1 + 1e-9)  # the exact solve is never worse
    np.testing.assert_allclose(solved["direct"], solved["lbfgs"], atol=1e-2)


def test_direct_solution_is_stationary_in_the_free_entries(ops, solved):
    o1, o2 = ops
    _, grad = fitted_energy(solved["direct"], o1, o2, FitWeights())
    _, grad_start = fitted_energy(np.zeros((K2, K1)), o1, o2, FitWeights())
    assert np.abs(grad[:, 1:]).max() < 1e-8 * max(1.0, np.abs(grad_start).max())


def test_cg_equals_the_direct_solve(ops, solved):
    o1, o2 = ops
    np.testing.assert_allclose(solved["cg"], solved["direct"], atol=1e-8)
    e_direct, _ = fitted_energy(solved["direct"], o1, o2, FitWeights())
    e_cg, _ = fitted_energy(solved["cg"], o1, o2, FitWeights())
    assert e_cg == pytest.approx(e_direct, rel=1e-12)


def test_cg_solution_is_stationary_in_the_free_entries(ops, solved):
    o1, o2 = ops
    _, grad = fitted_energy(solved["cg"], o1, o2, FitWeights())
    _, grad_start = fitted_energy(np.zeros((K2, K1)), o1, o2, FitWeights())
    assert np.abs(grad[:, 1:]).max() < 1e-8 * max(1.0, np.abs(grad_start).max())


@pytest.mark.parametrize("solver", ["direct", "lbfgs", "cg"])
def test_first_column_stays_frozen(solved, solver):
    first = solved[solver][:, 0]
    np.testing.assert_array_equal(first, np.r_[0.7, np.zeros(K2 - 1)])


@pytest.mark.parametrize("solver", ["direct", "lbfgs", "cg", "auto"])
@pytest.mark.parametrize(
    "weights",
    [FitWeights(descr=1.0, lap=0.1, dcomm=0.0, orient=0.0), FitWeights()],
    ids=["descr+lap", "all terms"],
)
def test_same_shape_same_descriptors_gives_the_identity(self_ops, solver, weights):
    o1, o2 = self_ops
    fm = fit_functional_map(o1, o2, weights, solver=solver)
    assert fm.shape == (K2, K2)
    if solver != "lbfgs":
        np.testing.assert_allclose(fm, np.eye(K2), atol=1e-6)
        return
    # L-BFGS stops on a relative energy decrease; weakly curved directions stay slightly off
    start = np.zeros((K2, K2))
    start[0, 0] = 1.0
    assert fitted_energy(fm, o1, o2, weights)[0] < 1e-6 * fitted_energy(start, o1, o2, weights)[0]
    np.testing.assert_allclose(fm, np.eye(K2), atol=1e-2)


@pytest.mark.parametrize("solver", ["direct", "cg"])
def test_laplacian_term_alone_gives_a_diagonal_map(self_ops, solver):
    o1, o2 = self_ops
    fm = fit_functional_map(o1, o2, only("lap"), solver=solver)
    assert np.abs(fm - np.diag(np.diag(fm))).max() < 1e-8
    assert fm[0, 0] == 1.0


def test_unknown_solver_is_rejected(ops):
    with pytest.raises(ValueError, match="solver must be"):
        fit_functional_map(*ops, FitWeights(), solver="newton")


def test_auto_solves_small_maps_directly_and_larger_ones_by_cg(ops, ops_60):
    assert K1 * K2 <= DIRECT_MAX_UNKNOWNS < 60 * 60
    np.testing.assert_array_equal(
        fit_functional_map(*ops, FitWeights(), solver="auto"), fit_functional_map(*ops, FitWeights(), solver="direct")
    )
    np.testing.assert_array_equal(
        fit_functional_map(*ops_60, FitWeights(), solver="auto"), fit_functional_map(*ops_60, FitWeights(), solver="cg")
    )


# ---------------------------------------------------------------- CG's building blocks


def stacked(ops):
    o1, o2 = ops
    return _stacked_commutators(o1, o2, absolute_weights(o1, o2, FitWeights()))


def test_cross_factors_reproduce_the_commutator_cross_terms(ops):
    x1, x2 = stacked(ops)
    factors_2, factors_1 = _cross_factors(x1, x2)
    assert factors_2.shape[1:] == (K2, K2) and factors_1.shape[1:] == (K1, K1)
    assert len(factors_2) == len(factors_1) <= 2 * len(x1)
    fm = random_fm(3)
    expected = sum(b @ fm @ a.T + b.T @ fm @ a for a, b in zip(x1, x2, strict=True))
    got = sum(u @ fm @ v.T for u, v in zip(factors_2, factors_1, strict=True))
    np.testing.assert_allclose(got, expected, atol=1e-11 * np.abs(expected).max())


def test_matrix_free_hessian_equals_the_dense_one(ops):
    o1, o2 = ops
    w = absolute_weights(o1, o2, FitWeights())
    mask = laplacian_mask(o1.evals, o2.evals)
    x1, x2 = stacked(ops)
    right = w.descr * o1.descr_coefs @ o1.descr_coefs.T + sum(a @ a.T for a in x1)
    left = sum(b.T @ b for b in x2)
    hess = _hessian_operator(right, left, w.lap * mask, *_cross_factors(x1, x2))
    fm = random_fm(4)
    # the energy is quadratic: H C = grad(C) - grad(0)
    g_fm, g_zero = fm_energy(fm, o1, o2, w, mask)[1], fm_energy(np.zeros_like(fm), o1, o2, w, mask)[1]
    np.testing.assert_allclose(hess(fm), g_fm - g_zero, atol=1e-11 * np.abs(g_fm).max())
    # and against the dense Hessian of the commutator terms (row-major vec)
    dense = np.kron(np.eye(K2), w.descr * o1.descr_coefs @ o1.descr_coefs.T) + np.diag(w.lap * mask.ravel())
    dense += _commutator_hessian(x1, x2)
    np.testing.assert_allclose(hess(fm).ravel(), dense @ fm.ravel(), atol=1e-11 * np.abs(g_fm).max())


def test_preconditioner_is_symmetric_positive_on_the_free_columns(ops):
    o1, o2 = ops
    w = absolute_weights(o1, o2, FitWeights())
    x1, x2 = stacked(ops)
    right = w.descr * o1.descr_coefs @ o1.descr_coefs.T + sum(a @ a.T for a in x1)
    left = sum(b.T @ b for b in x2)
    precondition = _fd_preconditioner(right, left, w.lap * laplacian_mask(o1.evals, o2.evals), x1, x2)
    r1, r2 = random_fm(5), random_fm(6)
    z1, z2 = precondition(r1), precondition(r2)
    assert np.all(z1[:, 0] == 0)
    assert np.vdot(z1, r2) == pytest.approx(np.vdot(r1, z2), rel=1e-10)
    r1[:, 0] = 0.0
    assert np.vdot(r1, precondition(r1)) > 0


def test_cg_from_a_start_reaches_the_same_optimum(ops, solved):
    o1, o2 = ops
    rng = np.random.default_rng(7)
    for start in (solved["direct"] + 1e-3 * rng.standard_normal((K2, K1)), 1e3 * rng.standard_normal((K2, K1))):
        fm = fit_functional_map(o1, o2, FitWeights(), first_coefficient=0.7, solver="cg", start=start)
        np.testing.assert_allclose(fm, solved["direct"], atol=1e-8)


def test_cg_that_stops_early_is_finished_by_lbfgs(ops, solved, monkeypatch):
    monkeypatch.setattr(fmap_module, "CG_MAX_ITER", 2)
    fm = fit_functional_map(*ops, FitWeights(), first_coefficient=0.7, solver="cg")
    np.testing.assert_array_equal(fm[:, 0], np.r_[0.7, np.zeros(K2 - 1)])
    e_fm, _ = fitted_energy(fm, *ops, FitWeights())
    e_direct, _ = fitted_energy(solved["direct"], *ops, FitWeights())
    assert e_fm == pytest.approx(e_direct, rel=1e-6)


@pytest.fixture(scope="module")
def ops_60():
    """Operators of a generated pair at the default fitted size k = 60, P WKS descriptors each."""
    a, b, _, _ = make_pair(900, 1000, seed=7, deform=0.5)
    out = []
    for s in (a, b):
        spec = compute_spectrum(s.vertices, s.faces, 60)
        descr = descriptors(spec)
        out.append(shape_operators(s.vertices, s.faces, spec.evals, spec.evecs, spec.mass, descr))
    return tuple(out)


def test_cg_equals_a_tight_lbfgs_at_k60(ops_60, monkeypatch):
    o1, o2 = ops_60
    k = 60
    w = absolute_weights(o1, o2, FitWeights())
    mask = laplacian_mask(o1.evals, o2.evals)

    def energy(fm):
        e, g = fm_energy(fm, o1, o2, w, mask)
        return e, g[:, 1:]

    def tight_lbfgs(func, x0, maxiter):  # far tighter than pyFM's defaults, which the "lbfgs" solver uses
        return fmin_l_bfgs_b(func, x0, m=20, factr=1.0, pgtol=1e-13, maxiter=20000, maxfun=40000)

    fm = fit_functional_map(o1, o2, FitWeights(), solver="cg")
    monkeypatch.setattr(fmap_module, "fmin_l_bfgs_b", tight_lbfgs)
    tight = fit_functional_map(o1, o2, FitWeights(), solver="lbfgs")
    (e_fm, g_fm), (e_tight, g_tight) = energy(fm), energy(tight)
    start = np.zeros((k, k))
    start[0, 0] = 1.0
    g_start = np.abs(energy(start)[1]).max()
    assert np.abs(g_tight).max() < 1e-6 * g_start  # the reference did converge
    assert e_fm <= e_tight * (1 + 1e-12)
    assert e_fm == pytest.approx(e_tight, rel=1e-10)
    np.testing.assert_allclose(fm, tight, atol=1e-5)
    # and CG is stationary far below L-BFGS's own stopping point
    assert np.abs(g_fm).max() < 1e-9 * g_start


# ---------------------------------------------------------------- operators


def test_multiplicative_operator_of_one_is_the_identity(shapes):
    spec = shapes[0]["spec"]
    ops = multiplicative_operators(np.ones((spec.n_vertices, 1)), spec.evecs, spec.mass)
    assert ops.shape == (1, 30, 30)
    np.testing.assert_allclose(ops[0], np.eye(30), atol=1e-8)


def test_multiplicative_operators_equal_the_dense_formula(shapes):
    s = shapes[1]
    spec, descr = s["spec"], s["descr"]
    ops = multiplicative_operators(descr, spec.evecs[:, :K2], spec.mass)
    for f in range(P):
        dense = spec.evecs[:, :K2].T @ np.diag(spec.mass * descr[:, f]) @ spec.evecs[:, :K2]
        np.testing.assert_allclose(ops[f], dense, atol=1e-12)
        np.testing.assert_allclose(ops[f], ops[f].T, atol=1e-12)


def test_face_gradient_of_a_linear_function_is_its_tangential_part(shapes):
    V, F = shapes[0]["V"], shapes[0]["F"]
    G, normals, areas = face_gradient_operator(V, F)
    direction = np.array([0.3, -1.2, 0.7])
    grad = (G @ (V @ direction)).reshape(3, len(F)).T
    tangential = direction - (normals @ direction)[:, None] * normals
    np.testing.assert_allclose(grad, tangential, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-12)
    assert np.all(areas > 0)


def test_orientation_operators_are_antisymmetric_and_flip_with_the_orientation(shapes):
    s = shapes[0]
    evecs = s["spec"].evecs[:, :K2]
    ops = orientation_operators(s["V"], s["F"], s["descr"], evecs)
    assert ops.shape == (P, K2, K2)
    size = np.abs(ops).max()
    assert size > 1e-3  # not trivially zero
    np.testing.assert_allclose(ops, -ops.transpose(0, 2, 1), atol=1e-10 * size)
    flipped = orientation_operators(s["V"], s["F"][:, ::-1], s["descr"], evecs)
    np.testing.assert_allclose(flipped, -ops, atol=1e-12 * size)
    # scale-free in the units of the vertices
    np.testing.assert_allclose(orientation_operators(9.0 * s["V"], s["F"], s["descr"], evecs), ops, atol=1e-10 * size)


def test_orientation_operator_of_a_constant_is_zero(shapes):
    s = shapes[0]
    ops = orientation_operators(s["V"], s["F"], np.ones((len(s["V"]), 1)), s["spec"].evecs[:, :K2])
    assert np.abs(ops).max() < 1e-10
