"""Localized manifold harmonics (dossier §12; Melzi, Rodolà, Castellani, Bronstein 2017): K' functions on a
shape, concentrated on a soft region of interest u and orthogonal to the K global harmonics they complement.

    min_Psi  tr(Psi^T L Psi) + mu tr(Psi^T A diag(1-u) Psi) + eta ||Phi^T A Psi||_F^2   s.t.  Psi^T A Psi = I

is the generalised eigenproblem Q psi = nu A psi with Q = L + mu A diag(1-u) + eta (A Phi)(A Phi)^T. Q is a
sparse matrix plus a dense rank-K term, so it is never formed: eigsh runs on a LinearOperator with a Woodbury
shift-invert built on one sparse LU. Everything lives on the unit-area shape (core.spectra), where mu, eta,
nu and the shift are unit-free; `lmh_weights` converts the paper's absolute weights (Table 1, user units)
and the relative form mu = mu_rel * lam_K. `auto_localized_harmonics` goes beyond the paper: it searches
per shape the smallest mu whose harmonics keep a target share of their mass inside the ROI.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import scipy.linalg as sla_dense
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from .executor import tick
from .spectra import _factor as symmetric_lu
from .spectra import _fix_signs, solve_in_blocks

LMH_MODES = ("relative", "absolute")
SOLVES_PER_TICK = 20
# auto search range of mu_rel = mu / lam_K: below it locality has no effect, above it the LMH are ROI noise
MU_REL_RANGE = (0.1, 1e6)


class LMHError(ValueError):
    """Invalid input to the localized harmonics; the message names the shape and the problem."""


@dataclass(frozen=True)
class LocalHarmonics:
    """K' localized harmonics of one unit-area shape.

    evecs          : (N, K') A-orthonormal: evecs.T @ (mass[:, None] * evecs) = I
    evals          : (K',) ascending nu of Q psi = nu A psi (the LMH "eigenvalues" of the CCLB canonical step)
    roi_mass       : (K',) sum_v a_v u_v psi_k(v)^2, the share of each function's mass inside the ROI
    ortho_residual : max |Phi^T A Psi| against the global harmonics (0 when there are none)
    mu, eta        : the weights used, unit-area shape
    search         : (mu, eta, mean roi mass, ortho residual) of every solve auto_localized_harmonics ran
    warnings       : what fell short of the request (K' reduced, targets missed), in words for the user
    """

    evecs: np.ndarray
    evals: np.ndarray
    roi_mass: np.ndarray
    ortho_residual: float
    mu: float
    eta: float
    search: list[tuple[float, float, float, float]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def k(self) -> int:
        return self.evecs.shape[1]

    @property
    def mean_roi_mass(self) -> float:
        return float(self.roi_mass.mean())


def _check_weight(value: float, what: str, name: str) -> float:
    value = float(value)
    if not (np.isfinite(value) and value >= 0):
        raise LMHError(f"{name}: {what} must be a finite number >= 0, got {value}")
    return value


def _check_inputs(stiffness, mass, evecs_global, roi, k_local, sigma, name):
    """Validated (L csr (N, N), mass (N,), Phi (N, K), u (N,), K') as float64 arrays."""
    mass = np.asarray(mass, dtype=np.float64)
    if mass.ndim != 1 or not np.all(np.isfinite(mass)) or not np.all(mass > 0):
        raise LMHError(f"{name}: mass must be a (N,) array of positive finite vertex areas")
    n = len(mass)
    if not sp.issparse(stiffness):
        raise LMHError(f"{name}: stiffness must be a scipy.sparse matrix (an N x N dense one is never formed)")
    if stiffness.shape != (n, n):
        raise LMHError(f"{name}: stiffness has shape {stiffness.shape}, expected ({n}, {n}) to match mass")
    phi = np.asarray(evecs_global, dtype=np.float64)
    if phi.ndim != 2 or phi.shape[0] != n or not np.all(np.isfinite(phi)):
        raise LMHError(f"{name}: evecs_global must be a finite ({n}, K) array, got shape {phi.shape}")
    u = np.asarray(roi, dtype=np.float64)
    if u.shape != (n,):
        raise LMHError(f"{name}: roi must have one value per vertex, shape ({n},), got {u.shape}")
    if not np.all(np.isfinite(u)) or u.min() < 0 or u.max() > 1:
        raise LMHError(f"{name}: roi values must lie in [0, 1], got range [{np.nanmin(u)}, {np.nanmax(u)}]")
    if not isinstance(k_local, (int, np.integer)) or k_local < 1:
        raise LMHError(f"{name}: k_local must be an integer >= 1, got {k_local!r}")
    if phi.shape[1] + k_local >= n:
        raise LMHError(
            f"{name}: {k_local} localized + {phi.shape[1]} global harmonics need more than {n} vertices (K' + K < N)"
        )
    if not (np.isfinite(sigma) and sigma < 0):
        raise LMHError(f"{name}: the shift sigma must be a finite negative number (Q is only PSD), got {sigma}")
    return sp.csr_matrix(stiffness, dtype=np.float64), mass, phi, u, int(k_local)


def _factor(L: sp.csr_matrix, mass: np.ndarray, u: np.ndarray, mu: float, sigma: float) -> sla.SuperLU:
    """LU of S_sigma = L + mu A diag(1-u) - sigma A (SPD for sigma < 0); it does not depend on eta."""
    # SuperLU's symmetric mode (core.spectra): at 50k vertices half the fill of COLAMD, factor 0.64 -> 0.40 s and
    # each solve 20 -> 7.5 ms, and the eigensolve is ~50 solves plus one with K right-hand sides
    return symmetric_lu(L + sp.diags(mass * (mu * (1.0 - u) - sigma)))


def _solve(L, mass, phi, u, k_local, mu, eta, sigma, lu) -> LocalHarmonics:
    """The k_local smallest eigenpairs of Q psi = nu A psi, given the LU of S_sigma for this mu.

    Solved in the standard form D^-1/2 Q D^-1/2 y = nu y (D = A, psi = D^-1/2 y), as core.spectra does: there
    the rank-K term becomes eta B B^T with B = D^1/2 Phi Euclidean-orthonormal, and the shift-invert is
    (S + eta B B^T)^-1 = S^-1 - G (I/eta + B^T G)^-1 G^T (Woodbury), S = D^-1/2 S_sigma D^-1/2, G = S^-1 B.
    The capacitance I/eta + B^T G is SPD (S is) and tends to B^T G as eta grows, so large eta stays stable.
    """
    n = len(mass)
    root = np.sqrt(mass)
    basis = root[:, None] * phi

    solves = 0

    def s_inv(x):
        # reported every SOLVES_PER_TICK solves: at 200k vertices the eigensolve's ~80 solves take ~5 s
        nonlocal solves
        solves += 1
        if solves % SOLVES_PER_TICK == 0:
            tick(f"localized harmonics, {solves} solves")
        return root * lu.solve(root * x)

    if eta > 0 and phi.shape[1] > 0:
        g = root[:, None] * solve_in_blocks(lu, root[:, None] * basis, "localized harmonics, Woodbury block {} of {}")
        cap = sla_dense.cho_factor(np.eye(phi.shape[1]) / eta + basis.T @ g)

        def op_inv(x):
            x = np.ravel(x)
            return s_inv(x) - g @ sla_dense.cho_solve(cap, g.T @ x)

    else:

        def op_inv(x):
            return s_inv(np.ravel(x))

    def q_matvec(x):
        x = np.ravel(x)
        return (L @ (x / root)) / root + mu * (1.0 - u) * x + eta * (basis @ (basis.T @ x))

    # ARPACK's shift-invert mode applies only OPinv; q_op is the true D^-1/2 Q D^-1/2 all the same, never a stand-in
    q_op = sla.LinearOperator((n, n), matvec=q_matvec, dtype=np.float64)
    inv_op = sla.LinearOperator((n, n), matvec=op_inv, dtype=np.float64)
    # a fixed start vector keeps repeated runs bit-identical (ARPACK's own start depends on call history)
    v0 = np.random.default_rng(0).standard_normal(n)
    evals, y = sla.eigsh(q_op, k=k_local, sigma=sigma, which="LM", OPinv=inv_op, tol=1e-10, v0=v0)
    order = np.argsort(evals)
    psi = _fix_signs(y[:, order] / root[:, None])
    roi_mass = np.einsum("nk,n,nk->k", psi, mass * u, psi)
    residual = float(np.abs(phi.T @ (mass[:, None] * psi)).max()) if phi.shape[1] else 0.0
    return LocalHarmonics(np.ascontiguousarray(psi), evals[order], roi_mass, residual, float(mu), float(eta))


def localized_harmonics(
    stiffness,
    mass,
    evecs_global,
    roi,
    k_local: int,
    mu: float,
    eta: float,
    *,
    sigma: float = -1e-3,
    name: str = "shape",
) -> LocalHarmonics:
    """K' localized harmonics for fixed weights (unit-area shape: use lmh_weights for other forms).

    stiffness    : (N, N) sparse PSD weak Laplacian (core.spectra.Spectrum.stiffness)
    mass         : (N,) lumped vertex areas (Spectrum.mass)
    evecs_global : (N, K) A-orthonormal global harmonics the LMH must complement (K = 0 allowed)
    roi          : (N,) soft ROI indicator u in [0, 1]. An empty ROI (u = 0) is accepted: the problem is then
                   the global one shifted by mu (nu = lam + mu), not an error; auto_localized_harmonics rejects it.
    k_local      : K', with K + K' < N
    mu, eta      : locality and orthogonality weights >= 0; sigma < 0 : shift of the shift-invert
    """
    L, mass, phi, u, k_local = _check_inputs(stiffness, mass, evecs_global, roi, k_local, sigma, name)
    mu = _check_weight(mu, "mu", name)
    eta = _check_weight(eta, "eta", name)
    return _solve(L, mass, phi, u, k_local, mu, eta, sigma, _factor(L, mass, u, mu, sigma))


def auto_localized_harmonics(
    stiffness,
    mass,
    evecs_global,
    evals_global,
    roi,
    k_local: int,
    *,
    mass_target: float = 0.95,
    eta_rel: float = 1e4,
    mu_rel_start: float | None = None,
    mu_step: float = 1.5,
    search_down: bool = False,
    residual_target: float = 1e-3,
    max_solves: int = 8,
    vertices_per_function: float = 4.0,
    sigma: float = -1e-3,
    name: str = "shape",
) -> LocalHarmonics:
    """Localized harmonics with the smallest locality weight mu that keeps the mean ROI mass >= mass_target.

    Inputs as localized_harmonics, plus evals_global (K,), the unit-area eigenvalues of evecs_global: the
    search runs over mu_rel = mu / lam_K (lam_K = evals_global[-1]) from mu_rel_start up by factors mu_step
    until the target is met. The default start is 1.5 times Weyl's estimate of the K'-th Dirichlet eigenvalue
    of the ROI, 4 pi K' / area(ROI) on the unit-area shape: the locality weight must dominate the energies of
    the wanted functions, and on generated shapes the smallest mu meeting the target came out 1.1-1.5 times
    that estimate, so one solve usually suffices (a start of 30 lam_K with steps of 10 and a bisection took 5).
    With search_down (or when the start already meets the target and a smaller mu is wanted) the search also
    steps down until the target is bracketed, then bisects in log space to a bracket narrower than 1.5.
    The mean ROI mass is non-decreasing in mu (the sum of the K' smallest nu is concave in mu, by Ky Fan, and
    its derivative is the mass outside the ROI), so bisection is sound. eta starts at eta_rel * lam_K and is
    raised whenever max |Phi^T A Psi| exceeds residual_target (the residual falls like 1/eta; raising eta
    reuses the LU, which depends on mu only). At most max_solves eigensolves, one LU per mu.

    K' is capped by the ROI's size: an ROI of n = sum(u) vertices keeps at most max(1, n // vertices_per_function)
    functions, since fewer vertices per function cannot resolve them. An empty ROI raises LMHError (the caller
    should fall back, e.g. to the functional ROI transfer). Whatever falls short (K' reduced, the mass target or
    the residual missed: then the solve with the highest mean ROI mass is returned) is listed in `warnings`;
    `search` lists every solve as (mu, eta, mean ROI mass, residual).
    """
    L, mass, phi, u, k_local = _check_inputs(stiffness, mass, evecs_global, roi, k_local, sigma, name)
    lam = np.asarray(evals_global, dtype=np.float64)
    if lam.shape != (phi.shape[1],) or phi.shape[1] == 0 or not lam[-1] > 0:
        raise LMHError(
            f"{name}: auto LMH needs evals_global with one positive value per global harmonic "
            f"({phi.shape[1]}), got shape {lam.shape}"
        )
    if not 0 < mass_target < 1:
        raise LMHError(f"{name}: mass_target must lie in (0, 1), got {mass_target}")
    if not (residual_target > 0 and max_solves >= 1 and vertices_per_function > 0 and mu_step > 1):
        raise LMHError(f"{name}: residual_target, max_solves and vertices_per_function must be > 0, mu_step > 1")
    if mu_rel_start is not None and not mu_rel_start > 0:
        raise LMHError(f"{name}: mu_rel_start must be > 0, got {mu_rel_start}")
    eta = _check_weight(eta_rel, "eta_rel", name) * lam[-1]
    n_roi = float(u.sum())
    if n_roi == 0:
        raise LMHError(f"{name}: the ROI is empty (roi is 0 at every vertex), there is nothing to localize to")
    warnings: list[str] = []
    k_cap = max(1, int(n_roi // vertices_per_function))
    if k_local > k_cap:
        warnings.append(
            f"{name}: the ROI holds only {n_roi:.0f} vertices, too few for {k_local} localized harmonics "
            f"({vertices_per_function:g} vertices per function); using K' = {k_cap}"
        )
        k_local = k_cap

    search: list[tuple[float, float, float, float]] = []
    tried: list[LocalHarmonics] = []
    lo = hi = None  # largest mu_rel known to miss the mass target, smallest known to meet it
    best = None
    if mu_rel_start is None:
        roi_area = float(np.sum(mass * u))
        mu_rel_start = float(np.clip(1.5 * 4.0 * np.pi * k_local / roi_area / lam[-1], *MU_REL_RANGE))
    mu_rel = float(mu_rel_start)
    while len(search) < max_solves:
        lu = _factor(L, mass, u, mu_rel * lam[-1], sigma)
        tick(f"localized harmonics, factorized for solve {len(search) + 1}")  # 3 s of ~9 at 200k vertices
        while True:
            res = _solve(L, mass, phi, u, k_local, mu_rel * lam[-1], eta, sigma, lu)
            search.append((res.mu, res.eta, res.mean_roi_mass, res.ortho_residual))
            tick(f"localized harmonics, solve {len(search)}: ROI mass {res.mean_roi_mass:.3f}")
            tried.append(res)
            if res.ortho_residual <= residual_target or len(search) >= max_solves:
                break
            eta *= min(1e4, 10.0 * res.ortho_residual / residual_target)
        if res.mean_roi_mass < mass_target:
            lo = mu_rel
        elif res.ortho_residual <= residual_target:
            hi, best = mu_rel, res
        if hi is None:
            mu_rel *= mu_step
        elif lo is None:
            if not search_down:
                break
            mu_rel /= mu_step
        elif hi / lo > 1.5:
            mu_rel = float(np.sqrt(lo * hi))
        else:
            break
        if not MU_REL_RANGE[0] <= mu_rel <= MU_REL_RANGE[1]:
            break
    if best is None:
        best = max(tried, key=lambda r: r.mean_roi_mass)
        if best.mean_roi_mass < mass_target:
            warnings.append(
                f"{name}: the localized harmonics reach a mean ROI mass of only {best.mean_roi_mass:.3f} "
                f"(target {mass_target:g}) at mu = {best.mu:.3g}; the ROI may be too small or too soft (u < 1) "
                f"for {k_local} functions"
            )
        if best.ortho_residual > residual_target:
            warnings.append(
                f"{name}: the localized harmonics stay {best.ortho_residual:.2g} away from orthogonal to the "
                f"global ones (target {residual_target:g}) at eta = {best.eta:.3g}"
            )
    return replace(best, search=search, warnings=warnings)


def lmh_weights(mode: str, mu: float, eta: float, *, evals_global=None, area: float | None = None):
    """(mu_unit, eta_unit): the weights on the unit-area shape from the user's form.

    mode "relative": mu = mu_rel * lam_K, eta = eta_rel * lam_K with lam_K = evals_global[-1], the largest
      unit-area global eigenvalue used; scale-free.
    mode "absolute": the paper's Table 1 values in the user's units (1/area); area = the surface area in user
      units (Spectrum.scale ** 2).

    Why the absolute law is mu_unit = mu_abs * area: with the user's mesh A_u = area A_1 (L is scale-free),
    and A-normalised functions Psi_u = Psi_1 / sqrt(area), Phi_u = Phi_1 / sqrt(area), the user energy is
      tr(Psi_u^T L Psi_u) = tr(Psi_1^T L Psi_1) / area,
      mu_abs tr(Psi_u^T A_u (1-u) Psi_u) = mu_abs tr(Psi_1^T A_1 (1-u) Psi_1),
      eta_abs ||Phi_u^T A_u Psi_u||^2 = eta_abs ||Phi_1^T A_1 Psi_1||^2,
    so area times it is the unit-area energy with mu_abs * area and eta_abs * area (and nu_unit = area nu_u).
    """
    mu = _check_weight(mu, "LMH mu", "lmh_weights")
    eta = _check_weight(eta, "LMH eta", "lmh_weights")
    if mode == "relative":
        if evals_global is None or len(evals_global) == 0 or not np.asarray(evals_global)[-1] > 0:
            raise LMHError("lmh_weights: relative mode needs evals_global with a positive last eigenvalue lam_K")
        lam_k = float(np.asarray(evals_global)[-1])
        return mu * lam_k, eta * lam_k
    if mode == "absolute":
        if area is None or not (np.isfinite(area) and area > 0):
            raise LMHError(f"lmh_weights: absolute mode needs the surface area in user units > 0, got {area}")
        return mu * float(area), eta * float(area)
    raise LMHError(f"lmh_weights: mode must be one of {LMH_MODES}, got {mode!r}")


def dirichlet_matrix(stiffness, evecs_local: np.ndarray) -> np.ndarray:
    """(K', K') Psi^T L Psi: the LMH Dirichlet energies, independent of mu and eta, not diagonal (the
    "dirichlet" alternative to nu for the CCLB canonical step, dossier §12 and §20 item 8)."""
    d = evecs_local.T @ (stiffness @ evecs_local)
    return 0.5 * (d + d.T)
