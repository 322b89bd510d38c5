"""FSPM, fully spectral partial matching (Litany, Rodolà, Bronstein, Bronstein 2017; dossier §5): the
initial vertex map from a part to a full shape, and a sanity check that tells the pipeline to fall back.

FSPM looks for a new basis ``Phi_full Q`` (Q on the Stiefel manifold St(k, r)) of the full shape that is
the part's basis seen through the functional map full -> part ``Q^T``:

    min_Q  off(Q^T Lam Q) + mu ||A_r - Q^T B||_{2,1}                     (seed Eq. 5)

A, B are descriptor coefficients on the part and on the full shape, A_r the first r rows of A, r the rank
of the partial functional map (:func:`estimate_rank`). The non-smooth L2,1 term is handled by manifold ADMM
(:func:`madmm_l21`), whose smooth Q-step runs a Riemannian gradient descent on St(k, r) (:func:`stiefel_minimize`).
A spectral ICP (:func:`spectral_icp`) turns Q into a vertex map; then the problem is solved again with
sparse, well-spread "delta" descriptors built from the best matches (:func:`sparse_descriptors`).

Units. Part and full shape must share one length scale: a part cut from a shape has a smaller area, and its
eigenvalues are the full shape's up to that area ratio (this is what makes ``r`` meaningful). Spectra from
:func:`core.spectra.compute_spectrum` are normalised per shape, so they must be brought to a common unit
first: :func:`spectrum_in_full_units` does it, :func:`fspm_spectra` wraps the whole call. Internally
everything is rescaled to the full shape of unit area, so the parameters are unit-free.

Direction (dossier §0.1): a = part, b = full. ``p2p_pf`` (N_part,) holds, for every part vertex, a vertex of the
full shape (the API's ``x_ab``); ``fm_fp`` (r, k) is the functional map full -> part, the pull-back by p2p_pf.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .maps import fm_from_p2p
from .nn import nearest_neighbors
from .sampling import farthest_point_sampling
from .spectra import Spectrum

RETRACTIONS = ("qr", "polar")


class FSPMError(ValueError):
    """Invalid FSPM input; the message names the shape and the problem."""


@dataclass(frozen=True)
class FSPMSettings:
    """Parameters of FSPM part-to-full (dossier §5, §18, §20.4). All quantities refer to the full shape
    rescaled to unit area.

    k: basis size on both shapes (paper: 40).
    madmm_iters: MADMM outer iterations per solve (paper: "10 iterations of FSPM", read as MADMM iterations,
      dossier §20.4; the reference code runs 100).
    mu_dense, mu_sparse: weight mu of the L2,1 data term for the SHOT solve and for the delta-function
      re-solve (paper: 0.5 and 30). The ADMM penalty rho equals mu, as in the reference code, so the
      shrinkage threshold is 1. The paper's values are in its own units; here they apply to the normalised
      problem: Lam divided by its largest value, every descriptor column of unit L2 norm on the full shape
      (the part's column scaled by the same factor), see :func:`descriptor_coefficients`.
    stiefel_iters, stiefel_tol: iteration cap (reference: 100) and Riemannian-gradient-norm tolerance of
      each Q-step.
    retraction: "qr" (sign-fixed QR) or "polar".
    icp_iters: spectral ICP iterations (paper: 25); icp_tol: stop when the mean embedding distance improves
      by less than this fraction of itself (the reference's absolute 5e-6 depends on its units).
    icp_samples: part vertices (farthest-point samples) the ICP iterations run on, 0 = all; the final
      vertex map is always dense. Not in the paper: it only makes large scans faster.
    sparse_rounds: re-solves with delta functions after the dense solve (the reference's num_reiterate: 1).
    n_deltas: delta functions per re-solve (paper: 400; reference: 1000).
    delta_radius_rel: radius of each delta ball, in units of sqrt(area of the full shape). The paper's
      "radius 7" has no stated unit (the torso scans are in mm, so about 0.02 sqrt(area)); the reference
      default is sqrt(area / n_deltas), 0.05 for 400 deltas, adopted here.
    kept_fraction: fraction of part vertices, ranked by embedding residual after ICP, among which the delta
      centres are sampled. The paper says the best 10 %, the reference code keeps 90 %. 50 % was as good as
      or better than both on synthetic parts with noisy descriptors (the best 10 % cluster where the dense
      map is already right, so the deltas stop being well spread; 90 % lets in wrong matches), and all
      three agree within 0.01 of mean geodesic error on the PFARM partial scans with SHOT.
    min_coverage, max_data_residual, min_descriptor_gain, rank_ratio_range: thresholds of the sanity
      check, see :func:`sanity_check`.
    seed: seeds the farthest-point samplings (ICP rows, delta centres).
    """

    k: int = 40
    madmm_iters: int = 10
    mu_dense: float = 0.5
    mu_sparse: float = 30.0
    stiefel_iters: int = 100
    stiefel_tol: float = 1e-6
    retraction: str = "qr"
    icp_iters: int = 25
    icp_tol: float = 1e-4
    icp_samples: int = 2000
    sparse_rounds: int = 1
    n_deltas: int = 400
    delta_radius_rel: float = 0.05
    kept_fraction: float = 0.5
    min_coverage: float = 0.15
    max_data_residual: float = 0.6
    min_descriptor_gain: float = 0.25
    rank_ratio_range: tuple[float, float] = (0.5, 2.0)
    seed: int = 0

    def __post_init__(self):
        if self.retraction not in RETRACTIONS:
            raise ValueError(f"FSPMSettings.retraction must be one of {RETRACTIONS}, got {self.retraction!r}")
        if self.k < 2:
            raise ValueError(f"FSPMSettings.k must be >= 2, got {self.k}")
        for name in ("madmm_iters", "stiefel_iters", "n_deltas"):
            if getattr(self, name) < 1:
                raise ValueError(f"FSPMSettings.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("icp_iters", "icp_samples", "sparse_rounds"):
            if getattr(self, name) < 0:
                raise ValueError(f"FSPMSettings.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("mu_dense", "mu_sparse", "delta_radius_rel", "stiefel_tol", "icp_tol"):
            if not getattr(self, name) > 0:
                raise ValueError(f"FSPMSettings.{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.kept_fraction <= 1:
            raise ValueError(f"FSPMSettings.kept_fraction must lie in (0, 1], got {self.kept_fraction}")
        lo, hi = self.rank_ratio_range
        if not 0 < lo <= 1 <= hi:
            raise ValueError(f"FSPMSettings.rank_ratio_range must satisfy 0 < lo <= 1 <= hi, got {(lo, hi)}")


# ---------------------------------------------------------------------------------------------------------
# Units and rank


def spectrum_in_full_units(spec_part: Spectrum, spec_full: Spectrum) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The part's unit-area spectrum expressed in the units of the full shape of unit area.

    Both spectra come from :func:`core.spectra.compute_spectrum` on meshes in the same length unit. With
    ratio = area_part / area_full: evals / ratio (the part is smaller than its unit-area copy, so its
    eigenvalues are larger), evecs / sqrt(ratio), mass x ratio.
    Returns (evals (k,), evecs (N_part, k), mass (N_part,) summing to ratio).
    """
    ratio = (spec_part.scale / spec_full.scale) ** 2
    return spec_part.evals / ratio, spec_part.evecs / np.sqrt(ratio), spec_part.mass * ratio


def estimate_rank(evals_part: np.ndarray, evals_full: np.ndarray, k: int) -> int:
    """Rank r of the partial functional map (dossier §5 step 1, count form of FSPM's est_rank):
    r = #{i < k : evals_part[i] < max(evals_full[:k])}, both (>= k,) ascending in a common unit."""
    if len(evals_part) < k or len(evals_full) < k:
        raise FSPMError(f"estimate_rank: need {k} eigenvalues, got {len(evals_part)} (part), {len(evals_full)} (full)")
    return int(np.count_nonzero(np.asarray(evals_part[:k]) < np.max(evals_full[:k])))


# ---------------------------------------------------------------------------------------------------------
# Stiefel manifold St(k, r) = {Q (k, r) : Q^T Q = I}, embedded metric


def riemannian_gradient(Q: np.ndarray, egrad: np.ndarray) -> np.ndarray:
    """Projection (k, r) of a Euclidean gradient egrad (k, r) onto the tangent space at Q: G - Q sym(Q^T G)."""
    QtG = Q.T @ egrad
    return egrad - Q @ (0.5 * (QtG + QtG.T))


def retract_qr(Q: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """QR retraction (k, r): the Q factor of Q + xi with the signs fixed so that R has a positive diagonal."""
    q, rr = np.linalg.qr(Q + xi)
    signs = np.where(np.diag(rr) < 0, -1.0, 1.0)
    return q * signs[None, :]


def retract_polar(Q: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """Polar retraction (k, r): the orthonormal factor U V^T of Q + xi = U S V^T."""
    u, _, vt = np.linalg.svd(Q + xi, full_matrices=False)
    return u @ vt


@dataclass
class StiefelTrace:
    """History of one :func:`stiefel_minimize` run: cost (n+1,) and Riemannian gradient norm (n+1,) per iterate."""

    costs: np.ndarray
    grad_norms: np.ndarray


def stiefel_minimize(
    cost_grad: Callable[[np.ndarray], tuple[float, np.ndarray]],
    Q0: np.ndarray,
    *,
    max_iter: int = 100,
    tol: float = 1e-6,
    retraction: str = "qr",
    callback: Callable[[np.ndarray], None] | None = None,
) -> tuple[np.ndarray, StiefelTrace]:
    """Minimise a smooth function on St(k, r) by Riemannian gradient descent.

    cost_grad(Q) -> (cost, Euclidean gradient (k, r)); Q0 (k, r) with orthonormal columns.
    The trial step is Barzilai-Borwein (from the previous step and the change of gradient, both projected
    onto the current tangent space); Armijo backtracking accepts it, so the cost never increases.
    Stops after max_iter steps, when the Riemannian gradient norm falls below tol, or when no step of the
    line search decreases the cost. callback(Q) sees every accepted iterate.
    Returns (Q (k, r), StiefelTrace).
    """
    retract = retract_qr if retraction == "qr" else retract_polar
    Q = Q0
    f, egrad = cost_grad(Q)
    g = riemannian_gradient(Q, egrad)
    gnorm2 = float(np.vdot(g, g))
    costs, norms = [f], [np.sqrt(gnorm2)]
    step = 0.1 / max(np.sqrt(gnorm2), 1e-12)  # a first move of length 0.1 (columns have unit length)
    for _ in range(max_iter):
        if np.sqrt(gnorm2) <= tol:
            break
        t = step
        for _ in range(40):
            Q_new = retract(Q, -t * g)
            f_new, egrad_new = cost_grad(Q_new)
            if f_new <= f - 1e-4 * t * gnorm2:
                break
            t *= 0.5
        else:
            break
        g_new = riemannian_gradient(Q_new, egrad_new)
        # BB1 step from s = transported step and y = change of gradient, both in the tangent space at Q_new
        s = riemannian_gradient(Q_new, -t * g)
        y = g_new - riemannian_gradient(Q_new, g)
        sy = float(np.vdot(s, y))
        step = float(np.vdot(s, s)) / sy if sy > 0 else 2.0 * t
        Q, f, g = Q_new, f_new, g_new
        gnorm2 = float(np.vdot(g, g))
        costs.append(f)
        norms.append(np.sqrt(gnorm2))
        if callback is not None:
            callback(Q)
    return Q, StiefelTrace(np.asarray(costs), np.asarray(norms))


# ---------------------------------------------------------------------------------------------------------
# The FSPM problem


def off_diagonal_cost(Q: np.ndarray, evals: np.ndarray) -> tuple[float, np.ndarray]:
    """off(Q^T Lam Q) = sum of squared off-diagonal entries, and its Euclidean gradient 4 Lam Q (X - Diag X).

    Q : (k, r); evals : (k,) the diagonal of Lam. Returns (cost, gradient (k, r)).
    """
    LQ = evals[:, None] * Q
    X = Q.T @ LQ
    X_off = X - np.diag(np.diag(X))
    return float(np.vdot(X_off, X_off)), 4.0 * LQ @ X_off


def l21_norm(R: np.ndarray) -> float:
    """||R||_{2,1}: the sum of the Euclidean norms of the columns of R (r, q)."""
    return float(np.linalg.norm(R, axis=0).sum())


def prox_l21(V: np.ndarray, threshold: float) -> np.ndarray:
    """Column shrinkage (r, q): each column v of V scaled by max(0, 1 - threshold / ||v||)."""
    norms = np.linalg.norm(V, axis=0)
    return V * np.maximum(0.0, 1.0 - threshold / np.maximum(norms, 1e-300))[None, :]


def fspm_cost(Q: np.ndarray, evals: np.ndarray, A_r: np.ndarray, B: np.ndarray, mu: float) -> float:
    """The objective of seed Eq. 5: off(Q^T Lam Q) + mu ||A_r - Q^T B||_{2,1}.

    Q : (k, r); evals : (k,); A_r : (r, q); B : (k, q).
    """
    return off_diagonal_cost(Q, evals)[0] + mu * l21_norm(A_r - Q.T @ B)


@dataclass
class MADMMResult:
    """Output of :func:`madmm_l21`.

    Q : (k, r) final iterate; costs : (n+1,) seed Eq. 5 objective at Q0 and after each outer iteration;
    primal_residuals : (n,) ||A_r - Q^T B - Z||_F after each outer iteration; q_steps : the Q-step traces.
    """

    Q: np.ndarray
    costs: np.ndarray
    primal_residuals: np.ndarray
    q_steps: list[StiefelTrace]


def madmm_l21(
    Q0: np.ndarray,
    evals: np.ndarray,
    A_r: np.ndarray,
    B: np.ndarray,
    mu: float,
    *,
    n_iter: int = 10,
    rho: float | None = None,
    inner_iters: int = 100,
    inner_tol: float = 1e-6,
    retraction: str = "qr",
) -> MADMMResult:
    """Manifold ADMM for min_Q off(Q^T Lam Q) + mu ||A_r - Q^T B||_{2,1} on St(k, r) (dossier §5 step 3).

    Splitting Z = A_r - Q^T B (r, q) with scaled dual U and penalty rho (default mu, as in the reference
    code). Each outer iteration:
      Q-step  min_Q off(Q^T Lam Q) + (rho / 2) ||Q^T B - (A_r + U - Z)||_F^2, warm-started;
      Z-step  Z = prox_l21(A_r - Q^T B + U, mu / rho);
      U-step  U = U + (A_r - Q^T B) - Z.
    Q0 : (k, r) orthonormal; evals : (k,); A_r : (r, q); B : (k, q).
    """
    rho = mu if rho is None else rho
    BBt = B @ B.T

    def residual(Q):
        return A_r - Q.T @ B

    Q = Q0
    Z = residual(Q)
    U = np.zeros_like(Z)
    costs = [fspm_cost(Q, evals, A_r, B, mu)]
    primal, traces = [], []
    for _ in range(n_iter):
        target = A_r + U - Z
        Bt = B @ target.T  # (k, r)
        half_tt = 0.5 * float(np.vdot(target, target))

        def cost_grad(Q, Bt=Bt, half_tt=half_tt):
            f_off, g_off = off_diagonal_cost(Q, evals)
            BBtQ = BBt @ Q
            quad = 0.5 * float(np.vdot(Q, BBtQ)) - float(np.vdot(Q, Bt)) + half_tt
            return f_off + rho * quad, g_off + rho * (BBtQ - Bt)

        Q, trace = stiefel_minimize(cost_grad, Q, max_iter=inner_iters, tol=inner_tol, retraction=retraction)
        traces.append(trace)
        res = residual(Q)
        Z = prox_l21(res + U, mu / rho)
        U = U + res - Z
        primal.append(float(np.linalg.norm(res - Z)))
        costs.append(fspm_cost(Q, evals, A_r, B, mu))
    return MADMMResult(Q, np.asarray(costs), np.asarray(primal), traces)


def descriptor_coefficients(
    descr_part: np.ndarray,
    descr_full: np.ndarray,
    evecs_part: np.ndarray,
    mass_part: np.ndarray,
    evecs_full: np.ndarray,
    mass_full: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Spectral coefficients A = Psi^T A_p F_part (k, q) and B = Phi^T A_f F_full (k, q) (dossier §5 step 2).

    descr_part (N_part, q), descr_full (N_full, q) dense or sparse, the same q functions on both shapes;
    evecs (N, k) and mass (N,) in one common unit. Every column c is divided by the L2 norm of
    descr_full[:, c] on the full shape, on both shapes alike, so that the part keeps its smaller norm and
    mu has one meaning for any descriptor; columns vanishing on the full shape are dropped.
    """
    Fp = sp.csr_matrix(descr_part) if sp.issparse(descr_part) else np.asarray(descr_part, dtype=np.float64)
    Ff = sp.csr_matrix(descr_full) if sp.issparse(descr_full) else np.asarray(descr_full, dtype=np.float64)
    A = np.asarray((Fp.T @ (mass_part[:, None] * evecs_part)).T)
    B = np.asarray((Ff.T @ (mass_full[:, None] * evecs_full)).T)
    if sp.issparse(Ff):
        sq = np.asarray(Ff.multiply(Ff).T @ mass_full).ravel()
    else:
        sq = np.einsum("nq,n,nq->q", Ff, mass_full, Ff)
    keep = sq > 1e-24 * max(float(sq.max(initial=0.0)), 1e-300)
    norms = np.sqrt(sq[keep])
    return A[:, keep] / norms, B[:, keep] / norms


# ---------------------------------------------------------------------------------------------------------
# From Q to a vertex map


@dataclass
class ICPResult:
    """Output of :func:`spectral_icp`.

    R : (r, r) orthogonal; p2p_pf : (N_part,) nearest full vertex of each part vertex in the final embedding;
    residuals : (N_part,) embedding distance of each part vertex to its match; errors : (n+1,) mean residual
    (over the rows iterated on) of the initial matching and of every accepted iteration.
    """

    R: np.ndarray
    p2p_pf: np.ndarray
    residuals: np.ndarray
    errors: np.ndarray


def spectral_icp(
    emb_part: np.ndarray,
    emb_full: np.ndarray,
    *,
    max_iter: int = 25,
    tol: float = 1e-4,
    samples: np.ndarray | None = None,
) -> ICPResult:
    """Orthogonal-Procrustes ICP between spectral embeddings (dossier §5 step 4).

    emb_part : (N_part, r) rows of Psi[:, :r]; emb_full : (N_full, r) rows of Phi Q.
    Alternates the nearest full row of every rotated part row ``emb_part @ R`` with the rotation R (r, r)
    minimising ||emb_part R - emb_full[matches]||_F (SVD of the r x r cross-covariance), from R = I.
    Stops when the mean distance grows (the last rotation is undone) or improves by less than tol of itself.
    samples : optional (s,) part vertex ids the iterations run on (an r x r rotation needs far fewer rows
    than a dense scan has); the returned map and residuals are always dense, from the final R.
    """
    r = emb_part.shape[1]
    R = np.eye(r)
    iter_part = emb_part if samples is None else emb_part[samples]

    def match(rows, R):
        moved = rows @ R
        m = nearest_neighbors(emb_full, moved)
        return m, np.linalg.norm(moved - emb_full[m], axis=1)

    matches, dist = match(iter_part, R)
    errors = [float(dist.mean())]
    for _ in range(max_iter):
        u, _, vt = np.linalg.svd(iter_part.T @ emb_full[matches])
        R_new = u @ vt
        m_new, d_new = match(iter_part, R_new)
        err = float(d_new.mean())
        if err > errors[-1]:
            break
        R, matches, dist = R_new, m_new, d_new
        errors.append(err)
        if errors[-2] - err < tol * errors[-2]:
            break
    if samples is not None:
        matches, dist = match(emb_part, R)
    return ICPResult(R, matches, dist, np.asarray(errors))


def delta_functions(vertices: np.ndarray, centers: np.ndarray, radius: float) -> sp.csc_matrix:
    """Ball indicators (N, m) sparse: column j is 1 on the vertices within Euclidean `radius` of vertex
    centers[j] (always including it). vertices : (N, 3); centers : (m,) int."""
    balls = cKDTree(vertices).query_ball_point(vertices[centers], r=radius)
    rows = np.concatenate([np.asarray(b, dtype=np.int64) for b in balls])
    cols = np.repeat(np.arange(len(centers)), [len(b) for b in balls])
    return sp.csc_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(vertices), len(centers)))


def sparse_descriptors(
    vertices_part: np.ndarray,
    vertices_full: np.ndarray,
    p2p_pf: np.ndarray,
    residuals: np.ndarray,
    *,
    kept_fraction: float,
    n_deltas: int,
    radius: float,
    seed: int = 0,
) -> tuple[sp.csc_matrix, sp.csc_matrix, np.ndarray]:
    """Delta-function descriptors for the sparse re-solve (dossier §5 step 5, "as in LRBB17").

    The part vertices with the smallest embedding residuals (N_part,) (a fraction kept_fraction of them) are
    thinned to n_deltas centres by Euclidean farthest-point sampling; each centre c gets a ball indicator of
    `radius` around c on the part and around p2p_pf[c] on the full shape.
    vertices in one common unit (N_part, 3), (N_full, 3); p2p_pf (N_part,).
    Returns (F_part (N_part, m) sparse, F_full (N_full, m) sparse, centres (m,) part vertex ids).
    """
    n_kept = max(1, int(round(kept_fraction * len(residuals))))
    best = np.argsort(residuals, kind="stable")[:n_kept]
    centres = best[farthest_point_sampling(vertices_part[best], n_deltas, seed=seed)]
    return (
        delta_functions(vertices_part, centres, radius),
        delta_functions(vertices_full, p2p_pf[centres], radius),
        centres,
    )


def descriptor_nn_map(descr_part: np.ndarray, descr_full: np.ndarray) -> np.ndarray:
    """The simple initialiser's vertex map p2p_pf (N_part,): the full vertex with the nearest descriptor
    (Euclidean) for every part vertex. descr_part (N_part, q), descr_full (N_full, q)."""
    return nearest_neighbors(np.asarray(descr_full, dtype=np.float64), np.asarray(descr_part, dtype=np.float64))


# ---------------------------------------------------------------------------------------------------------
# Sanity check


@dataclass
class SanityReport:
    """Figures the sanity check looks at (see :func:`sanity_check`).

    orthonormality : max |Q^T Q - I|; objective_ratio : seed Eq. 5 objective at the dense solution over its
    value at Q of the descriptor-NN map; data_residual : relative L2,1 residual of the dense solution;
    coverage : distinct full vertices hit over the number expected; descriptor_gain : see sanity_check;
    rank_ratio : (r / k) / area ratio.
    """

    orthonormality: float
    objective_ratio: float
    data_residual: float
    coverage: float
    descriptor_gain: float
    rank_ratio: float


def stiefel_from_map(
    p2p_pf: np.ndarray, evecs_part_r: np.ndarray, mass_part: np.ndarray, evecs_full: np.ndarray
) -> np.ndarray:
    """The point of St(k, r) nearest to the transposed functional map of a vertex map: polar factor of
    fm_fp^T, fm_fp = Psi_r^T A_p Phi[p2p_pf] (r, k). p2p_pf (N_part,) values on the full shape;
    evecs_part_r (N_part, r), mass_part (N_part,), evecs_full (N_full, k), one common unit. Returns (k, r)."""
    fm_fp = fm_from_p2p(p2p_pf, evecs_full, evecs_part_r, mass_part)
    u, _, vt = np.linalg.svd(fm_fp.T, full_matrices=False)
    return u @ vt


def sanity_check(
    Q: np.ndarray,
    dense: MADMMResult,
    objective_baseline: float,
    A_r: np.ndarray,
    B: np.ndarray,
    p2p_pf: np.ndarray,
    p2p_nn: np.ndarray,
    descr_part: np.ndarray,
    descr_full: np.ndarray,
    area_ratio: float,
    settings: FSPMSettings,
) -> tuple[bool, str, SanityReport]:
    """Decide whether an FSPM result can be trusted. Returns (ok, reason, report); reason is "" when ok.

    Q (k, r): final solution; dense: the dense MADMM run; objective_baseline: seed Eq. 5 objective (dense
    problem) at the Stiefel point of the descriptor-NN map (:func:`stiefel_from_map`); A_r (r, q), B (k, q):
    the dense problem; p2p_pf (N_part,): the FSPM map; p2p_nn (N_part,): the descriptor-NN map;
    descr_part (N_part, q), descr_full (N_full, q); area_ratio: area of the part over the full shape's.
    Fails when
    - Q is not finite or not orthonormal (|Q^T Q - I|_max > 1e-8);
    - the dense objective did not decrease, or ended above objective_baseline: the optimiser lost to plain
      descriptor matching on its own objective;
    - the relative data residual ||A_r - Q^T B||_{2,1} / ||A_r||_{2,1} of the dense solution exceeds
      max_data_residual: no orthogonal Q explains the part's descriptors by the full shape's;
    - the map reaches fewer than min_coverage x min(N_part, area_ratio x N_full) distinct full vertices
      (a collapsed map);
    - the descriptor gain (d_random - d_map) / (d_random - d_nn) is below min_descriptor_gain, d being the mean
      descriptor distance between matched vertices under a random map, the FSPM map and the descriptor-NN
      map: FSPM must achieve a fair part of what plain descriptor matching does;
    - (r / k) / area_ratio lies outside rank_ratio_range, or the part is larger than the full shape: the two
      spectra do not share a length unit.
    """
    k, r = Q.shape
    n_full = len(descr_full)
    reasons = []
    ortho = float(np.abs(Q.T @ Q - np.eye(r)).max()) if np.all(np.isfinite(Q)) else np.inf
    if not ortho <= 1e-8:
        reasons.append(f"Q is not orthonormal (|Q^T Q - I| = {ortho:.1e})")
    start, end = float(dense.costs[0]), float(dense.costs[-1])
    if not end < start:
        reasons.append(f"MADMM did not lower the objective ({start:.4g} -> {end:.4g})")
    ratio = end / objective_baseline if objective_baseline > 0 else np.inf
    if not ratio <= 1.0:
        reasons.append(f"objective {end:.4g} above that of the descriptor-NN map ({objective_baseline:.4g})")
    data_res = l21_norm(A_r - dense.Q.T @ B) / max(l21_norm(A_r), 1e-300)
    if not data_res <= settings.max_data_residual:
        reasons.append(f"descriptors poorly explained (relative L2,1 residual {data_res:.2f})")
    hits = len(np.unique(p2p_pf))
    coverage = hits / max(1.0, min(len(p2p_pf), area_ratio * n_full))
    if coverage < settings.min_coverage:
        reasons.append(f"degenerate map: {hits} distinct full vertices (coverage {coverage:.2f})")
    Fp = np.asarray(descr_part, dtype=np.float64)
    Ff = np.asarray(descr_full, dtype=np.float64)
    random_map = np.random.default_rng(settings.seed).integers(0, n_full, len(Fp))
    d_map, d_nn, d_rand = (float(np.linalg.norm(Fp - Ff[m], axis=1).mean()) for m in (p2p_pf, p2p_nn, random_map))
    gain = (d_rand - d_map) / (d_rand - d_nn) if d_rand > d_nn else 0.0
    if gain < settings.min_descriptor_gain:
        reasons.append(f"descriptors barely better than a random map (gain {gain:.2f} of the descriptor-NN map)")
    rank_ratio = (r / k) / area_ratio
    lo, hi = settings.rank_ratio_range
    if not lo <= rank_ratio <= hi or area_ratio > 1.05:
        reasons.append(f"rank {r}/{k} disagrees with the area ratio {area_ratio:.2f} (do the units differ?)")
    report = SanityReport(ortho, ratio, data_res, coverage, gain, rank_ratio)
    return not reasons, "; ".join(reasons), report


# ---------------------------------------------------------------------------------------------------------
# Driver


@dataclass
class FSPMResult:
    """Output of :func:`fspm` (a = part, b = full).

    p2p_pf : (N_part,) int, vertex of the full shape matched to each part vertex (``x_ab``).
    rank : r; Q : (k, r) the final Stiefel matrix; fm_fp : (r, k) functional map full -> part, R Q^T with
      R the final ICP rotation (the pull-back by p2p_pf on the first r part eigenfunctions).
    ok, reason : the sanity check's verdict; the pipeline falls back to the simple initialiser when not ok.
    sanity : the figures behind the verdict.
    p2p_nn : (N_part,) int, the descriptor nearest-neighbour map (:func:`descriptor_nn_map`), the simple
      initialiser's starting point, computed for the check anyway.
    madmm : one MADMMResult per solve (dense first, then each sparse round); icp : one ICPResult per solve;
    timings : seconds per stage.
    """

    p2p_pf: np.ndarray
    rank: int
    Q: np.ndarray
    fm_fp: np.ndarray
    ok: bool
    reason: str
    sanity: SanityReport
    p2p_nn: np.ndarray
    madmm: list[MADMMResult] = field(default_factory=list)
    icp: list[ICPResult] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)


def _check_inputs(name: str, evals, evecs, mass, vertices, descr, k: int) -> tuple[np.ndarray, ...]:
    evals = np.asarray(evals, dtype=np.float64)
    evecs = np.asarray(evecs, dtype=np.float64)
    mass = np.asarray(mass, dtype=np.float64)
    vertices = np.asarray(vertices, dtype=np.float64)
    n = len(vertices)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise FSPMError(f"{name}: vertices must be (N, 3), got {vertices.shape}")
    if evecs.ndim != 2 or evecs.shape[0] != n or evecs.shape[1] < k or len(evals) < k:
        raise FSPMError(f"{name}: need {k} eigenpairs on {n} vertices, got evals {evals.shape}, evecs {evecs.shape}")
    if mass.shape != (n,) or not np.all(mass > 0):
        raise FSPMError(f"{name}: mass must be ({n},) and positive, got shape {mass.shape}")
    if np.ndim(descr) != 2 or np.shape(descr)[0] != n:
        raise FSPMError(f"{name}: descriptors must be ({n}, q), got {np.shape(descr)}")
    if not (np.all(np.isfinite(evals[:k])) and np.all(np.isfinite(evecs[:, :k])) and np.all(np.isfinite(descr))):
        raise FSPMError(f"{name}: eigenpairs or descriptors contain NaN or inf")
    return evals[:k], evecs[:, :k], mass, vertices


def fspm(
    evals_part,
    evecs_part,
    mass_part,
    vertices_part,
    evals_full,
    evecs_full,
    mass_full,
    vertices_full,
    descr_part,
    descr_full,
    *,
    settings: FSPMSettings | None = None,
    p2p_nn: np.ndarray | None = None,
) -> FSPMResult:
    """FSPM part-to-full (dossier §5): vertex map from a part to a full shape, with a sanity verdict.

    evals_* (>= k,), evecs_* (N, >= k), mass_* (N,), vertices_* (N, 3): eigenpairs, lumped vertex areas and
    positions of the part and of the full shape, **all in one common length unit** (e.g. both meshes' own
    units, or the full shape's unit-area units: see :func:`spectrum_in_full_units`). The sum of mass_full sets
    the scale; everything is rescaled internally to the full shape of unit area.
    descr_part (N_part, q), descr_full (N_full, q): the same q point descriptors on both shapes (SHOT in the
    paper), any per-column scale (columns are normalised, see :func:`descriptor_coefficients`).
    p2p_nn (N_part,): the descriptor-NN map (:func:`descriptor_nn_map`) when the caller already has it.
    Steps: rank r; dense MADMM from Q0 = [I_r; 0] with mu_dense; spectral ICP; then sparse_rounds times:
    delta functions around the best matches, MADMM from the previous Q with mu_sparse, ICP.
    """
    settings = settings or FSPMSettings()
    k = settings.k
    ev_p, phi_p, m_p, v_p = _check_inputs("part", evals_part, evecs_part, mass_part, vertices_part, descr_part, k)
    ev_f, phi_f, m_f, v_f = _check_inputs("full", evals_full, evecs_full, mass_full, vertices_full, descr_full, k)
    if np.shape(descr_part)[1] != np.shape(descr_full)[1]:
        q_p, q_f = np.shape(descr_part)[1], np.shape(descr_full)[1]
        raise FSPMError(f"part and full descriptors differ in width: {q_p} (part) vs {q_f} (full)")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    area = float(m_f.sum())
    ev_p, ev_f = ev_p * area, ev_f * area
    phi_p, phi_f = phi_p * np.sqrt(area), phi_f * np.sqrt(area)
    m_p, m_f = m_p / area, m_f / area
    v_p, v_f = v_p / np.sqrt(area), v_f / np.sqrt(area)
    area_ratio = float(m_p.sum())
    r = estimate_rank(ev_p, ev_f, k)
    if r < 1:
        raise FSPMError(f"part: no eigenvalue below the full shape's largest (rank 0); area ratio {area_ratio:.3g}")
    lam = ev_f / ev_f[-1]
    A, B = descriptor_coefficients(descr_part, descr_full, phi_p, m_p, phi_f, m_f)
    timings["setup"] = time.perf_counter() - t0

    solve = dict(
        n_iter=settings.madmm_iters,
        inner_iters=settings.stiefel_iters,
        inner_tol=settings.stiefel_tol,
        retraction=settings.retraction,
    )
    t0 = time.perf_counter()
    Q = np.eye(k, r)
    dense = madmm_l21(Q, lam, A[:r], B, settings.mu_dense, **solve)
    timings["madmm_dense"] = time.perf_counter() - t0
    icp_args = dict(max_iter=settings.icp_iters, tol=settings.icp_tol)
    if 0 < settings.icp_samples < len(v_p):
        icp_args["samples"] = farthest_point_sampling(v_p, settings.icp_samples, seed=settings.seed)
    t0 = time.perf_counter()
    icp = spectral_icp(phi_p[:, :r], phi_f @ dense.Q, **icp_args)
    timings["icp_dense"] = time.perf_counter() - t0
    madmms, icps = [dense], [icp]
    Q = dense.Q
    for round_ in range(settings.sparse_rounds):
        t0 = time.perf_counter()
        F_p, F_f, _ = sparse_descriptors(
            v_p,
            v_f,
            icp.p2p_pf,
            icp.residuals,
            kept_fraction=settings.kept_fraction,
            n_deltas=settings.n_deltas,
            radius=settings.delta_radius_rel,
            seed=settings.seed + round_,
        )
        A_s, B_s = descriptor_coefficients(F_p, F_f, phi_p, m_p, phi_f, m_f)
        res = madmm_l21(Q, lam, A_s[:r], B_s, settings.mu_sparse, **solve)
        timings[f"madmm_sparse_{round_}"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        icp = spectral_icp(phi_p[:, :r], phi_f @ res.Q, **icp_args)
        timings[f"icp_sparse_{round_}"] = time.perf_counter() - t0
        madmms.append(res)
        icps.append(icp)
        Q = res.Q
    t0 = time.perf_counter()
    if p2p_nn is None:
        p2p_nn = descriptor_nn_map(descr_part, descr_full)
    Q_nn = stiefel_from_map(p2p_nn, phi_p[:, :r], m_p, phi_f)
    baseline = fspm_cost(Q_nn, lam, A[:r], B, settings.mu_dense)
    ok, reason, report = sanity_check(
        Q, dense, baseline, A[:r], B, icp.p2p_pf, p2p_nn, descr_part, descr_full, area_ratio, settings
    )
    timings["sanity"] = time.perf_counter() - t0
    return FSPMResult(
        p2p_pf=icp.p2p_pf,
        rank=r,
        Q=Q,
        fm_fp=icp.R @ Q.T,
        ok=ok,
        reason=reason,
        sanity=report,
        p2p_nn=p2p_nn,
        madmm=madmms,
        icp=icps,
        timings=timings,
    )


def fspm_spectra(
    spec_part: Spectrum,
    vertices_part: np.ndarray,
    spec_full: Spectrum,
    vertices_full: np.ndarray,
    descr_part: np.ndarray,
    descr_full: np.ndarray,
    *,
    settings: FSPMSettings | None = None,
) -> FSPMResult:
    """:func:`fspm` on two spectra from :func:`core.spectra.compute_spectrum` (each of unit area), for meshes
    whose vertices (N, 3) are in the same length unit: the part's spectrum is brought to the full shape's
    units (:func:`spectrum_in_full_units`) and the vertices are divided by the full shape's scale."""
    evals_p, evecs_p, mass_p = spectrum_in_full_units(spec_part, spec_full)
    return fspm(
        evals_p,
        evecs_p,
        mass_p,
        np.asarray(vertices_part, dtype=np.float64) / spec_full.scale,
        spec_full.evals,
        spec_full.evecs,
        spec_full.mass,
        np.asarray(vertices_full, dtype=np.float64) / spec_full.scale,
        descr_part,
        descr_full,
        settings=settings,
    )
