"""Spectral point descriptors (dossier §3.1): Wave Kernel Signature and Heat Kernel Signature.

Both take the eigenpairs of a unit-area shape, so the energy and time scales are unit-free.
"""

from __future__ import annotations

import numpy as np

_ZERO_EIGENVALUE = 1e-5  # below this (unit area) an eigenvalue belongs to the constant of a component


def wks(evals: np.ndarray, evecs: np.ndarray, n_energies: int = 100, variance: float = 7.0) -> np.ndarray:
    """Wave Kernel Signature, (N, n_energies), scaled by the energy normalisation of Aubry et al.

    evals : (K,) ascending, evecs : (N, K). Log-energies span [log lam_1 + 2s, log lam_max - 2s] with
    s = variance * (log lam_max - log lam_1) / n_energies; the constant eigenpair is skipped.
    """
    keep = np.abs(evals) > _ZERO_EIGENVALUE
    log_lam = np.log(np.abs(evals[keep]))
    phi2 = np.square(evecs[:, keep])
    e_min, e_max = log_lam[0], log_lam[-1]
    sigma = variance * (e_max - e_min) / n_energies
    energies = np.linspace(e_min + 2 * sigma, e_max - 2 * sigma, n_energies)
    coefs = np.exp(-np.square(energies[:, None] - log_lam[None, :]) / (2 * sigma**2))  # (n_energies, K)
    return (phi2 @ coefs.T) / coefs.sum(axis=1)[None, :]


def hks(evals: np.ndarray, evecs: np.ndarray, n_times: int = 100) -> np.ndarray:
    """Heat Kernel Signature, (N, n_times), times log-spaced over [4 ln10 / lam_max, 4 ln10 / lam_1].

    Each column is divided by its heat trace so that columns are comparable across times.
    """
    keep = np.abs(evals) > _ZERO_EIGENVALUE
    lam = np.abs(evals[keep])
    t = np.geomspace(4 * np.log(10) / lam[-1], 4 * np.log(10) / lam[0], n_times)
    coefs = np.exp(-np.outer(t, lam))  # (n_times, K)
    return (np.square(evecs[:, keep]) @ coefs.T) / coefs.sum(axis=1)[None, :]


def normalize_l2(descr: np.ndarray, mass: np.ndarray) -> np.ndarray:
    """Columns of descr (N, p) scaled to unit L2(A) norm: f / sqrt(f^T A f)."""
    norms = np.sqrt(np.einsum("np,n,np->p", descr, mass, descr))
    return descr / np.where(norms > 0, norms, 1.0)[None, :]
