"""Initial functional map between full shapes by energy minimisation (dossier §4).

Energy on the unknown ``fm_12`` (k2, k1), every term with a factor 1/2:
descriptor preservation, Laplacian commutativity, descriptor commutativity (multiplicative
operators) and orientation preservation (Ren et al. 2018), with the first column frozen so that the
constant maps to the constant. The energy is quadratic: its minimiser solves one linear system, by
preconditioned conjugate gradients on Kronecker-structured products (default), a dense Cholesky solve
or, as pyFM does, L-BFGS-B (see fit_functional_map).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from scipy.optimize import fmin_l_bfgs_b

from .executor import tick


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
    # (F, k) (|t|/3) sum_{v in t} phi(v) as one sparse product: evecs[faces] built an (F, 3, k) array first, 1.4 s of
    # 5.2 at 200k vertices
    corners = sp.csr_matrix((np.repeat(areas / 3.0, 3), np.asarray(faces).ravel(), np.arange(0, 3 * n_faces + 1, 3)),
                            shape=(n_faces, len(vertices)))
    corner_sum = corners @ evecs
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
    tick("multiplicative operators")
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


DIRECT_MAX_UNKNOWNS = 400  # k1 * k2 (k = 20): "auto" solves exactly up to here, where it is as fast as CG
CG_TOL = 1e-10  # relative residual |H x - b| / |b| where conjugate gradients stop
CG_MAX_ITER = 2000  # FAUST pairs need ~60-95; past this, L-BFGS finishes from the CG iterate
CROSS_RANK_TOL = 1e-13  # singular values of the commutator cross terms kept, relative to the largest


def _stacked_commutators(ops_1: ShapeOperators, ops_2: ShapeOperators, w: FitWeights) -> tuple[np.ndarray, np.ndarray]:
    """(X1 (q, k1, k1), X2 (q, k2, k2)): every active commutator term in one stack, its weight folded in.

    w |C X1 - X2 C|^2 = |C (sqrt(w) X1) - (sqrt(w) X2) C|^2, so all terms act as one; q = 0 when none is active.
    """
    k1, k2 = len(ops_1.evals), len(ops_2.evals)
    terms = _commutator_terms(ops_1, ops_2, w)
    if not terms:
        return np.zeros((0, k1, k1)), np.zeros((0, k2, k2))
    x1 = np.concatenate([np.sqrt(wt) * o1 for wt, o1, _ in terms])
    x2 = np.concatenate([np.sqrt(wt) * o2 for wt, _, o2 in terms])
    return x1, x2


def _cross_factors(x1: np.ndarray, x2: np.ndarray, rank_tol: float = CROSS_RANK_TOL) -> tuple[np.ndarray, np.ndarray]:
    """(U (r, k2, k2), V (r, k1, k1)) with sum_f (X2_f C X1_f^T + X2_f^T C X1_f) = sum_t U_t C V_t^T for all C.

    x1 (q, k1, k1), x2 (q, k2, k2). The map C -> P C Q^T depends only on vec(P) vec(Q)^T (Van Loan's
    rearrangement), so the 2q products on the left are one k2^2 x k1^2 matrix of rank <= 2q; its truncated SVD
    (through QR of the two factors, never formed) gives the fewest products. WKS descriptors of nearby
    energies are nearly collinear and the orientation operators nearly antisymmetric, so on FAUST (q = 40)
    r = 34-39 instead of 80; dropped singular values below rank_tol change the Hessian by rounding only.
    """
    q, k1, _ = x1.shape
    k2 = x2.shape[1]
    if q == 0:
        return np.zeros((0, k2, k2)), np.zeros((0, k1, k1))
    left = np.concatenate([x2, x2.transpose(0, 2, 1)]).reshape(2 * q, k2 * k2).T
    right = np.concatenate([x1, x1.transpose(0, 2, 1)]).reshape(2 * q, k1 * k1).T
    q_left, r_left = np.linalg.qr(left)
    q_right, r_right = np.linalg.qr(right)
    u, s, vt = np.linalg.svd(r_left @ r_right.T, full_matrices=False)
    keep = s > rank_tol * s[0]
    root = np.sqrt(s[keep])
    factors_2 = (q_left @ (u[:, keep] * root)).T.reshape(-1, k2, k2)
    factors_1 = (q_right @ (vt[keep].T * root)).T.reshape(-1, k1, k1)
    return factors_2, factors_1


def _hessian_operator(
    right: np.ndarray, left: np.ndarray, lap: np.ndarray, factors_2: np.ndarray, factors_1: np.ndarray
):
    """Function C (k2, k1) -> H C, the energy's Hessian applied matrix-free, O(r k^3) per product.

    H C = C right + left C + lap * C - sum_t U_t C V_t^T with right (k1, k1) = w_d A A^T + sum X1 X1^T,
    left (k2, k2) = sum X2^T X2, lap (k2, k1) the weighted mask and (U, V) from _cross_factors. The sum over t
    is two GEMMs on the stacked factors, not r small products.
    """
    r, k2 = len(factors_2), left.shape[0]
    k1 = right.shape[0]
    v_wide = np.ascontiguousarray(factors_1.transpose(2, 0, 1).reshape(k1, r * k1))  # [j, (t, l)] = V_t[l, j]
    u_wide = np.ascontiguousarray(factors_2.transpose(1, 0, 2).reshape(k2, r * k2))  # [i, (t, a)] = U_t[i, a]

    def apply(fm: np.ndarray) -> np.ndarray:
        stacked = (fm @ v_wide).reshape(k2, r, k1).transpose(1, 0, 2).reshape(r * k2, k1)  # rows (t, a): C V_t^T
        return fm @ right + left @ fm + lap * fm - u_wide @ stacked

    return apply


def _fd_preconditioner(right: np.ndarray, left: np.ndarray, lap: np.ndarray, x1: np.ndarray, x2: np.ndarray):
    """Function R (k2, k1) -> Z (k2, k1), column 0 zero: an approximate inverse of the Hessian on the free columns.

    Fast diagonalisation: in the basis C = Q2 D Q1^T of eigenvectors of the Hessian's Kronecker-sum part (C right,
    left C and the trace part of the cross terms; column 0 left out, as it is frozen) keep the exact diagonal
    of the whole Hessian, which costs O(q k^3) once and four k^3 products per use. On FAUST it brings the
    condition number from 190 (Jacobi; 150 with per-row blocks) to 60, and CG's iterations from ~150 to ~90.
    """
    k1, k2 = right.shape[0], left.shape[0]
    sym_1, sym_2 = x1 + x1.transpose(0, 2, 1), x2 + x2.transpose(0, 2, 1)
    # the identity part of X2_f turns sum X2_f (x) X1_f into I (x) (trace/k2) X1_f, a Kronecker-sum term
    right_sum = right - np.tensordot(np.trace(x2, axis1=1, axis2=2) / k2, sym_1, axes=1)
    left_sum = left - np.tensordot(np.trace(x1, axis1=1, axis2=2) / k1, sym_2, axes=1)
    q1 = np.linalg.eigh(right_sum[1:, 1:])[1]
    q2 = np.linalg.eigh(left_sum)[1]
    x1_free = x1[:, 1:, 1:]
    # d[i, j] = <q2_i q1_j^T, H (q2_i q1_j^T)>, term by term; <q, X q> = <q, X^T q> gives the factor 2
    quad_1 = np.sum(q1 * (x1_free @ q1), axis=1).T  # (k1 - 1, q)
    quad_2 = np.sum(q2 * (x2 @ q2), axis=1).T  # (k2, q)
    diag = (
        np.sum(q2 * (left @ q2), axis=0)[:, None]
        + np.sum(q1 * (right[1:, 1:] @ q1), axis=0)[None, :]
        + np.square(q2).T @ lap[:, 1:] @ np.square(q1)
        - 2.0 * quad_2 @ quad_1.T
    )
    top = diag.max(initial=0.0)
    # H is PSD: a zero diagonal entry in an orthonormal basis means a null direction, which CG must not enter
    inverse = np.divide(1.0, diag, out=np.zeros_like(diag), where=diag > 1e-14 * top) if top > 0 else diag * 0.0

    def apply(res: np.ndarray) -> np.ndarray:
        out = np.zeros_like(res)
        out[:, 1:] = q2 @ (((q2.T @ res[:, 1:]) @ q1) * inverse) @ q1.T
        return out

    return apply


def _pcg(hess, precondition, rhs: np.ndarray, x: np.ndarray, tol: float, max_iter: int) -> tuple[np.ndarray, bool]:
    """Preconditioned conjugate gradients for hess(x) = rhs on (k2, k1) arrays; returns (x, converged).

    hess and precondition keep column 0 at zero, so x stays in the free columns. A start x farther from the
    solution than zero (larger residual) is dropped. Converged means the true residual, not only the
    recurrence's, is below tol |rhs|.
    """
    target = tol * np.linalg.norm(rhs)
    res = rhs - hess(x)
    if np.linalg.norm(res) > np.linalg.norm(rhs):
        x, res = np.zeros_like(rhs), rhs.copy()
    z = precondition(res)
    direction = z.copy()
    rz = float(np.vdot(res, z))
    for _ in range(max_iter):
        if np.linalg.norm(res) <= target:
            break
        h_dir = hess(direction)
        curvature = float(np.vdot(direction, h_dir))
        if not curvature > 0:  # the direction vanished: nothing left to reduce in the Krylov space
            break
        step = rz / curvature
        x = x + step * direction
        res = res - step * h_dir
        z = precondition(res)
        rz, rz_old = float(np.vdot(res, z)), rz
        direction = z + (rz / rz_old) * direction
    return x, bool(np.linalg.norm(rhs - hess(x)) <= target)


def _fit_cg(
    ops_1: ShapeOperators, ops_2: ShapeOperators, w: FitWeights, mask: np.ndarray, fixed: np.ndarray, start
) -> tuple[np.ndarray, bool]:
    """(fm (k2, k1) with column 0 = fixed's, converged): the free columns' optimum by preconditioned CG."""
    A, B = ops_1.descr_coefs, ops_2.descr_coefs
    x1, x2 = _stacked_commutators(ops_1, ops_2, w)
    q, k1, k2 = len(x1), len(ops_1.evals), len(ops_2.evals)
    x1_rows = x1.transpose(0, 2, 1).reshape(q * k1, k1)  # [(f, l), j] = X1_f[j, l]
    x2_rows = x2.reshape(q * k2, k2)  # [(f, i), m] = X2_f[i, m]
    right = w.descr * (A @ A.T) + x1_rows.T @ x1_rows  # w_d A A^T + sum_f X1_f X1_f^T
    left = x2_rows.T @ x2_rows  # sum_f X2_f^T X2_f
    lap = w.lap * mask
    factors_2, factors_1 = _cross_factors(x1, x2)
    full = _hessian_operator(right, left, lap, factors_2, factors_1)

    def hess(fm):
        out = full(fm)
        out[:, 0] = 0.0
        return out

    # minus the gradient at the frozen part alone: the free columns solve H_ff x = rhs
    rhs = w.descr * (B @ A.T) - full(fixed)
    rhs[:, 0] = 0.0
    x0 = np.zeros((k2, k1)) if start is None else start.copy()
    x0[:, 0] = 0.0
    if not np.any(rhs):  # x = 0 is optimal; CG could not reach a zero residual from another start
        return fixed.copy(), True
    x, converged = _pcg(hess, _fd_preconditioner(right, left, lap, x1, x2), rhs, x0, CG_TOL, CG_MAX_ITER)
    return fixed + x, converged


def _fit_lbfgs(
    ops_1: ShapeOperators, ops_2: ShapeOperators, w: FitWeights, mask: np.ndarray, fixed: np.ndarray, start
) -> np.ndarray:
    """fm (k2, k1) minimised by L-BFGS-B as pyFM does (default tolerances), column 0 frozen at fixed's."""
    k2, k1 = fixed.shape
    A, B = ops_1.descr_coefs, ops_2.descr_coefs
    # all commutator terms as one, so each evaluation is a few large products instead of many small ones
    x1, x2 = _stacked_commutators(ops_1, ops_2, w)
    commutator = _commutator(x1, x2) if len(x1) else None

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
        x0[:, 1:] = start[:, 1:]
    x, _, _ = fmin_l_bfgs_b(energy, x0.ravel(), maxiter=15000)
    return x.reshape(k2, k1)


def _fit_direct(
    ops_1: ShapeOperators, ops_2: ShapeOperators, w: FitWeights, mask: np.ndarray, fixed: np.ndarray
) -> np.ndarray:
    """fm (k2, k1): the free columns' normal equations solved exactly on the dense (k1 k2)^2 Hessian."""
    k2, k1 = fixed.shape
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


SOLVERS = ("auto", "cg", "direct", "lbfgs")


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
    ``start`` (k2, k1) is where CG or L-BFGS starts (its first column is replaced by the frozen one); the
    energy is a convex quadratic, so a start only changes the number of iterations, not the optimum.

    Solvers: every term is quadratic in C, so the optimum solves one linear system H c = b in the free
    columns. ``"cg"``: conjugate gradients with H applied matrix-free (O(r k^3) per product, never the
    (k1 k2)^2 matrix) and a fast-diagonalisation preconditioner, stopped at relative residual CG_TOL; should it
    not converge in CG_MAX_ITER iterations, L-BFGS finishes from its iterate. ``"direct"``: Cholesky of the
    dense H, exact but O((k1 k2)^3) time and O((k1 k2)^2) memory (100 MB at k = 60). ``"lbfgs"``: L-BFGS-B at
    pyFM's default tolerances, the earlier default. ``"auto"``: direct up to DIRECT_MAX_UNKNOWNS (k = 20),
    where it is exact and as fast, CG above. Measured on 3 FAUST pairs (same process, one BLAS thread,
    2 shared cores): k = 35: CG 0.05 s, direct 0.2 s; k = 60: CG 0.24-0.32 s, L-BFGS 0.7-1.1 s, direct
    2.9-4.1 s; k = 100: CG 1.05-1.35 s, L-BFGS 2.9-3.5 s. With two BLAS threads fighting for the cores, L-BFGS's
    many small products suffer most (k = 60: 7-9 s, CG 0.3-0.6 s). CG takes 60-95 products and lands within
    1e-9 of the direct solution (energy equal to 1e-14); default L-BFGS stops 1e-4 to 7e-4 away (energy 2e-8
    to 3e-7 above the optimum) and a tight one (factr 1, pgtol 1e-14) 1e-7 away.
    """
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    k1, k2 = len(ops_1.evals), len(ops_2.evals)
    if start is not None and start.shape != (k2, k1):
        raise ValueError(f"start must have the functional map's shape {(k2, k1)}, got {start.shape}")
    w = absolute_weights(ops_1, ops_2, weights)
    mask = laplacian_mask(ops_1.evals, ops_2.evals, lap_mask)
    fixed = np.zeros((k2, k1))
    fixed[0, 0] = first_coefficient
    if solver == "auto":
        solver = "direct" if k1 * k2 <= DIRECT_MAX_UNKNOWNS else "cg"
    if solver == "direct":
        return _fit_direct(ops_1, ops_2, w, mask, fixed)
    if solver == "cg":
        fm, converged = _fit_cg(ops_1, ops_2, w, mask, fixed, start)
        if converged:
            return fm
        start = fm
    return _fit_lbfgs(ops_1, ops_2, w, mask, fixed, start)
