"""Initial functional map between full shapes by energy minimisation (dossier §4).

Energy on the unknown ``fm_12`` (k2, k1), every term with a factor 1/2:
descriptor preservation, Laplacian commutativity, descriptor commutativity (multiplicative
operators) and orientation preservation (Ren et al. 2018), minimised by L-BFGS-B with the first
column frozen so that the constant maps to the constant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from scipy.optimize import fmin_l_bfgs_b


def face_gradient_operator(vertices: np.ndarray, faces: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray, np.ndarray]:
    """Per-face gradient of piecewise-linear functions.

    Returns G (3F, N) with rows [x of all faces; y of all faces; z of all faces], unit face normals (F, 3)
    and face areas (F,). ``(G @ f).reshape(3, F).T`` is the (F, 3) gradient of f (N,).
    """
    v0, v1, v2 = (vertices[faces[:, c]] for c in range(3))
    normals = np.cross(v1 - v0, v2 - v0)
    double_area = np.linalg.norm(normals, axis=1)
    safe = np.where(double_area > 0, double_area, 1.0)
    normals = normals / safe[:, None]
    n_faces = len(faces)
    rows, cols, vals = [], [], []
    # grad of the hat function of a corner = n x (opposite edge) / (2 area)
    for corner, (a, b) in enumerate(((v1, v2), (v2, v0), (v0, v1))):
        g = np.cross(normals, b - a) / safe[:, None]
        for axis in range(3):
            rows.append(axis * n_faces + np.arange(n_faces))
            cols.append(faces[:, corner])
            vals.append(g[:, axis])
    G = sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(3 * n_faces, len(vertices))
    )
    return G, normals, 0.5 * double_area


def _chunks(n: int, size: int = 4096):
    return (slice(s, s + size) for s in range(0, n, size))


def multiplicative_operators(descr: np.ndarray, evecs: np.ndarray, mass: np.ndarray) -> np.ndarray:
    """(p, k, k) stack of Phi^T A diag(f) Phi, one per descriptor column f of descr (N, p); evecs (N, k)."""
    weighted = mass[:, None] * evecs
    out = sum(
        np.tensordot(weighted[s], descr[s, :, None] * evecs[s, None, :], axes=(0, 0)) for s in _chunks(len(descr))
    )
    return np.ascontiguousarray(out.transpose(1, 0, 2))


def orientation_operators(vertices: np.ndarray, faces: np.ndarray, descr: np.ndarray, evecs: np.ndarray) -> np.ndarray:
    """(p, k, k) stack of Phi^T A O_f Phi (Ren et al. 2018), one per descriptor column f of descr (N, p).

    (O_f g)(v) = (1/a_v) sum_{t ∋ v} (|t|/3) <n_t x grad f_t, grad g_t>, so that
    Phi^T A O_f Phi = sum_t (|t|/3) (sum_{v in t} phi(v)) <n x grad f, grad phi>_t; vertices in any units
    (|t| <grad f, grad g> is scale-free).
    """
    G, normals, areas = face_gradient_operator(vertices, faces)
    n_faces = len(faces)
    grad_phi = (G @ evecs).reshape(3, n_faces, -1).transpose(1, 0, 2)  # (F, 3, k)
    grad_f = (G @ descr).reshape(3, n_faces, -1).transpose(1, 0, 2)  # (F, 3, p)
    rot = np.cross(normals[:, :, None], grad_f, axis=1)  # n x grad f, (F, 3, p)
    corner_sum = evecs[faces].sum(axis=1) * (areas / 3.0)[:, None]  # (F, k)
    out = sum(
        np.tensordot(corner_sum[s], np.matmul(rot[s].transpose(0, 2, 1), grad_phi[s]), axes=(0, 0))
        for s in _chunks(n_faces)
    )
    return np.ascontiguousarray(out.transpose(1, 0, 2))


@dataclass(frozen=True)
class ShapeOperators:
    """Everything the energy needs from one shape, in its reduced basis of size k.

    descr_coefs : (k, p) projections of the descriptors; evals : (k,);
    mult_ops : (p, k, k) Phi^T A diag(f) Phi; orient_ops : (p, k, k) Phi^T A O_f Phi (or None).
    """

    descr_coefs: np.ndarray
    evals: np.ndarray
    mult_ops: np.ndarray
    orient_ops: np.ndarray | None


def shape_operators(
    vertices: np.ndarray,
    faces: np.ndarray,
    evals: np.ndarray,
    evecs: np.ndarray,
    mass: np.ndarray,
    descr: np.ndarray,
    *,
    orientation: bool = True,
) -> ShapeOperators:
    """Reduced operators of one shape for :func:`fit_functional_map`.

    vertices (N, 3) in any units, faces (F, 3), evals (k,), evecs (N, k), mass (N,),
    descr (N, p) L2(A)-normalised descriptors.
    """
    coefs = (mass[:, None] * evecs).T @ descr
    mult = multiplicative_operators(descr, evecs, mass)
    orient = orientation_operators(vertices, faces, descr, evecs) if orientation else None
    return ShapeOperators(coefs, evals, mult, orient)


def _commutator(ops_1: np.ndarray, ops_2: np.ndarray):
    """Function fm -> (0.5 sum_f |C X1_f - X2_f C|^2, gradient) for C = fm (k2, k1), X1 (p, k1, k1), X2 (p, k2, k2).

    Expanded as a quadratic form, the gradient is C S1 + S2 C - sum_f X2_f C X1_f^T - sum_f X2_f^T C X1_f with
    S1 = sum X1 X1^T and S2 = sum X2^T X2, precomputed here; each remaining sum over f is one stacked GEMM,
    faster than p small products per evaluation. A homogeneous quadratic's energy is half <C, gradient>.
    """
    p, k1, _ = ops_1.shape
    k2 = ops_2.shape[1]
    x1_wide_t = np.ascontiguousarray(ops_1.transpose(0, 2, 1).reshape(p * k1, k1))  # [(f, l), j] = X1_f[j, l]
    x1_tall = np.ascontiguousarray(ops_1.reshape(p * k1, k1))  # [(f, l), j] = X1_f[l, j]
    x2_tall = np.ascontiguousarray(ops_2.reshape(p * k2, k2))  # [(f, i), m] = X2_f[i, m]
    x2t_tall = np.ascontiguousarray(ops_2.transpose(0, 2, 1).reshape(p * k2, k2))  # [(f, i), m] = X2_f[m, i]
    s1 = x1_wide_t.T @ x1_wide_t
    s2 = x2_tall.T @ x2_tall

    def energy(fm: np.ndarray) -> tuple[float, np.ndarray]:
        # (X2_f C)[i, l] laid out as [i, (f, l)], so the sum over f and l is one product
        cross = (x2_tall @ fm).reshape(p, k2, k1).transpose(1, 0, 2).reshape(k2, p * k1) @ x1_wide_t
        cross += (x2t_tall @ fm).reshape(p, k2, k1).transpose(1, 0, 2).reshape(k2, p * k1) @ x1_tall
        grad = fm @ s1 + s2 @ fm - cross
        return 0.5 * float(np.sum(fm * grad)), grad

    return energy


def _commutator_hessian(ops_1: np.ndarray, ops_2: np.ndarray) -> np.ndarray:
    """Hessian (k2 k1, k2 k1) of 0.5 sum_f |C X1_f - X2_f C|^2 in the row-major vectorisation of C.

    With vec(C X1) = (I kron X1^T) c and vec(X2 C) = (X2 kron I) c, each term contributes
    I kron X1 X1^T + X2^T X2 kron I - X2 kron X1 - (X2 kron X1)^T.
    """
    p, k1, _ = ops_1.shape
    k2 = ops_2.shape[1]
    cross = (ops_2.reshape(p, k2 * k2).T @ ops_1.reshape(p, k1 * k1)).reshape(k2, k2, k1, k1)
    cross = cross.transpose(0, 2, 1, 3).reshape(k2 * k1, k2 * k1)
    gram_1 = np.einsum("pij,pkj->ik", ops_1, ops_1)
    gram_2 = np.einsum("pji,pjk->ik", ops_2, ops_2)
    return np.kron(np.eye(k2), gram_1) + np.kron(gram_2, np.eye(k1)) - cross - cross.T


@dataclass(frozen=True)
class FitWeights:
    """Weights of the four energy terms (paper: 1, 0.1, 1, 1); ``orient`` is relative (see fit_functional_map)."""

    descr: float = 1.0
    lap: float = 0.1
    dcomm: float = 1.0
    orient: float = 1.0


def laplacian_mask(evals_1: np.ndarray, evals_2: np.ndarray, kind: str = "resolvent", gamma: float = 0.5) -> np.ndarray:
    """(k2, k1) weights of Laplacian commutativity on the entries of fm_12.

    "standard": (lam2_i - lam1_j)^2. "resolvent" (Ren et al. 2019): |R(lam2_i) - R(lam1_j)|^2 with
    R(x) = 1 / (x^gamma - i) on eigenvalues divided by the largest of both spectra; it is bounded, so high
    frequencies do not swamp the low ones. Either mask is normalised to sum 1.
    """
    if kind == "standard":
        mask = np.square(evals_2[:, None] - evals_1[None, :])
    elif kind == "resolvent":
        top = max(np.max(np.abs(evals_1)), np.max(np.abs(evals_2)))
        x1, x2 = (np.abs(evals_1) / top) ** gamma, (np.abs(evals_2) / top) ** gamma
        re1, im1 = x1 / (x1**2 + 1), 1 / (x1**2 + 1)
        re2, im2 = x2 / (x2**2 + 1), 1 / (x2**2 + 1)
        mask = np.square(re2[:, None] - re1[None, :]) + np.square(im2[:, None] - im1[None, :])
    else:
        raise ValueError(f"Laplacian mask must be 'standard' or 'resolvent', got {kind!r}")
    return mask / mask.sum()


def fm_energy(
    fm: np.ndarray, ops_1: ShapeOperators, ops_2: ShapeOperators, weights: FitWeights, lap_mask: np.ndarray
) -> tuple[float, np.ndarray]:
    """Energy of dossier §4 at fm (k2, k1) and its gradient (k2, k1), weights applied as given."""
    A, B = ops_1.descr_coefs, ops_2.descr_coefs
    res_d = fm @ A - B
    e = 0.5 * weights.descr * np.sum(res_d * res_d) + 0.5 * weights.lap * np.sum(fm * fm * lap_mask)
    g = weights.descr * res_d @ A.T + weights.lap * fm * lap_mask
    for w, op_1, op_2 in _commutator_terms(ops_1, ops_2, weights):
        ec, gc = _commutator(op_1, op_2)(fm)
        e, g = e + w * ec, g + w * gc
    return e, g


def _commutator_terms(ops_1: ShapeOperators, ops_2: ShapeOperators, weights: FitWeights) -> list:
    """(weight, ops_1, ops_2) of the active commutator terms: descriptor commutativity, orientation."""
    pairs = ((weights.dcomm, ops_1.mult_ops, ops_2.mult_ops), (weights.orient, ops_1.orient_ops, ops_2.orient_ops))
    return [(w, o1, o2) for w, o1, o2 in pairs if w and o1 is not None and o2 is not None]


def _commutator_hessian_trace(ops_1: np.ndarray, ops_2: np.ndarray) -> float:
    k1, k2 = ops_1.shape[1], ops_2.shape[1]
    traces = np.trace(ops_1, axis1=1, axis2=2) * np.trace(ops_2, axis1=1, axis2=2)
    return float(k2 * np.sum(ops_1 * ops_1) + k1 * np.sum(ops_2 * ops_2) - 2 * np.sum(traces))


def absolute_weights(ops_1: ShapeOperators, ops_2: ShapeOperators, weights: FitWeights) -> FitWeights:
    """Relative weights turned into the ones applied to the raw terms.

    Each term is divided by its mean curvature, the trace of its Hessian over the number of unknowns, so
    that a weight says how much that term counts whatever the number of descriptors, the basis sizes or
    the mask. Without this the raw Laplacian term (mask summing to 1) is negligible next to the others.
    """
    k1, k2 = len(ops_1.evals), len(ops_2.evals)
    n = k1 * k2
    A = ops_1.descr_coefs
    scale_descr = k2 * float(np.sum(A * A)) / n
    scale_lap = 1.0 / n  # the mask sums to 1
    out = [weights.descr / scale_descr if scale_descr > 0 else 0.0, weights.lap / scale_lap]
    for w, op_1, op_2 in (
        (weights.dcomm, ops_1.mult_ops, ops_2.mult_ops),
        (weights.orient, ops_1.orient_ops, ops_2.orient_ops),
    ):
        scale = _commutator_hessian_trace(op_1, op_2) / n if w and op_1 is not None and op_2 is not None else 0.0
        out.append(w / scale if scale > 0 else 0.0)
    return FitWeights(*out)


DIRECT_MAX_UNKNOWNS = 1600  # k1 * k2 (k = 40): beyond it L-BFGS is faster than the dense k^4 Hessian


def fit_functional_map(
    ops_1: ShapeOperators,
    ops_2: ShapeOperators,
    weights: FitWeights,
    *,
    first_coefficient: float = 1.0,
    lap_mask: str = "resolvent",
    solver: str = "auto",
    start: np.ndarray | None = None,
) -> np.ndarray:
    """Optimal functional map 1 -> 2, ``fm_12`` (k2, k1), for the energy of dossier §4.

    ``first_coefficient`` is C[0, 0]: the coefficient of the constant of shape 2 in the image of the
    constant of shape 1 (1 for unit-area shapes with positive constant eigenvectors). The first column is
    frozen at (first_coefficient, 0, ..., 0). ``lap_mask`` is the kind of :func:`laplacian_mask`.
    The energy is quadratic, so ``solver="direct"`` solves its normal equations exactly (Cholesky);
    ``"lbfgs"`` minimises it iteratively as pyFM does; ``"auto"`` picks direct up to
    DIRECT_MAX_UNKNOWNS unknowns. ``start`` (k2, k1) is where L-BFGS starts (the energy is a convex quadratic,
    so a start near the optimum only saves iterations); its first column is replaced by the frozen one.
    """
    k1, k2 = len(ops_1.evals), len(ops_2.evals)
    w = absolute_weights(ops_1, ops_2, weights)
    mask = laplacian_mask(ops_1.evals, ops_2.evals, lap_mask)
    fixed = np.zeros((k2, k1))
    fixed[0, 0] = first_coefficient
    if solver == "auto":
        solver = "direct" if k1 * k2 <= DIRECT_MAX_UNKNOWNS else "lbfgs"
    if solver == "lbfgs":
        A, B = ops_1.descr_coefs, ops_2.descr_coefs
        # all commutator terms as one: w |C X1 - X2 C|^2 = |C (sqrt(w) X1) - (sqrt(w) X2) C|^2, so each
        # evaluation is a few large products instead of many small ones
        terms = _commutator_terms(ops_1, ops_2, w)
        commutator = (
            _commutator(
                np.concatenate([np.sqrt(wt) * o1 for wt, o1, _ in terms]),
                np.concatenate([np.sqrt(wt) * o2 for wt, _, o2 in terms]),
            )
            if terms
            else None
        )

        def energy(x):
            fm = x.reshape(k2, k1)
            res_d = fm @ A - B
            e = 0.5 * w.descr * np.sum(res_d * res_d) + 0.5 * w.lap * np.sum(fm * fm * mask)
            g = w.descr * res_d @ A.T + w.lap * fm * mask
            if commutator is not None:
                ec, gc = commutator(fm)
                e, g = e + ec, g + gc
            g[:, 0] = 0.0
            return e, g.ravel()

        x0 = fixed.copy()
        if start is not None:
            if start.shape != (k2, k1):
                raise ValueError(f"start must have the functional map's shape {(k2, k1)}, got {start.shape}")
            x0[:, 1:] = start[:, 1:]
        x, _, _ = fmin_l_bfgs_b(energy, x0.ravel(), maxiter=15000)
        return x.reshape(k2, k1)
    if solver != "direct":
        raise ValueError(f"solver must be 'auto', 'direct' or 'lbfgs', got {solver!r}")
    A, B = ops_1.descr_coefs, ops_2.descr_coefs
    hess = np.kron(np.eye(k2), w.descr * (A @ A.T))
    hess[np.diag_indices_from(hess)] += w.lap * mask.ravel()
    for wt, op_1, op_2 in _commutator_terms(ops_1, ops_2, w):
        hess += wt * _commutator_hessian(op_1, op_2)
    rhs = (w.descr * (B @ A.T)).ravel() - hess @ fixed.ravel()
    free = np.flatnonzero((np.arange(k2 * k1) % k1) != 0)
    h_ff = hess[np.ix_(free, free)]
    try:
        # numpy's Cholesky, then two triangular solves: scipy.linalg.solve(assume_a="pos") also estimates the
        # condition number and was ~10x slower here
        factor = np.linalg.cholesky(h_ff)
        x_free = scipy.linalg.cho_solve((factor, True), rhs[free], check_finite=False)
    except np.linalg.LinAlgError:
        x_free = np.linalg.lstsq(h_ff, rhs[free], rcond=None)[0]
    out = fixed.ravel().copy()
    out[free] = x_free
    return out.reshape(k2, k1)
