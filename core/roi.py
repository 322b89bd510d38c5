"""The reference's ROI on every shape and the localized harmonics built on it (paper Alg. 2 step 1-2).

The user's ROI faces become a vertex mask on the reference; it is carried to each shape through the
pairwise maps composed along the network's paths (pointwise, or the functional low-pass transfer), and each
shape's localized manifold harmonics (core.lmh) are built on its ROI, complementing its global harmonics of
the reference's band.
"""

from __future__ import annotations

import numpy as np

from .lmh import LocalHarmonics, auto_localized_harmonics, lmh_weights, localized_harmonics
from .maps import fm_from_p2p
from .mesh import CleanMesh
from .network import Member, compose
from .settings import Settings

# the localized functional maps pull back through the vertices holding this share of their harmonics' mass
LOCAL_SUPPORT_SHARE = 0.999


class RoiError(ValueError):
    """Invalid region of interest; the message names the shape and the problem."""


def reference_roi(roi_faces, reference: Member, clean: CleanMesh) -> np.ndarray:
    """(n_0,) bool: vertices of the clean reference on at least one ROI face (roi_faces: the user's face ids)."""
    faces = np.asarray(roi_faces)
    if faces.ndim != 1 or (faces.size and not np.issubdtype(faces.dtype, np.integer)):
        raise RoiError(f"{reference.name}: roi_faces must be a 1-D array of face indices, got shape {faces.shape}")
    if faces.size == 0:
        raise RoiError(f"{reference.name}: the ROI is empty (no face selected)")
    n_faces = len(clean.face_from_user)
    if faces.min() < 0 or faces.max() >= n_faces:
        raise RoiError(f"{reference.name}: ROI face ids must lie in [0, {n_faces}), got {faces.min()}..{faces.max()}")
    faces = clean.faces_from_user_ids(faces)
    if faces.size == 0:
        raise RoiError(f"{reference.name}: every ROI face was dropped by the cleaning (degenerate faces or "
                       "another connected component)")
    mask = np.zeros(reference.n, dtype=bool)
    mask[reference.faces[faces].ravel()] = True
    return mask


def faces_inside(faces: np.ndarray, mask: np.ndarray) -> np.ndarray:
    return mask[faces].all(axis=1)


def transfer_roi(roi_0, members, refined, paths, settings, warnings, names):
    """([(N_i,) bool ROI masks], [(N_i,) float functional transfers]) of the reference's ROI on every shape
    (dossier §11): pointwise through the maps composed along the network's paths to the reference, or
    the functional transfer thresholded at 1/2 (Settings.roi_transfer; also where the pointwise one is empty)."""
    masks, functions = [roi_0], [roi_0.astype(np.float64)]
    for i in range(1, len(members)):
        to_ref = compose(refined, paths[(i, 0)], members[i].n)
        functions.append(_functional_transfer(roi_0, members[0], members[i], to_ref, settings.lmh_complement))
        mask = roi_0[to_ref] if settings.roi_transfer == "pointwise" else functions[i] >= 0.5
        if not mask.any() and functions[i].max() >= 0.5:
            warnings.append(f"{names[i]}: the pointwise ROI transfer is empty; used the functional transfer")
            mask = functions[i] >= 0.5
        masks.append(mask)
    return masks, functions


def _functional_transfer(roi_0, reference: Member, member: Member, p2p_i0: np.ndarray, k: int) -> np.ndarray:
    """(N_i,) u_i = Phi_i C_0i Phi_0^T A_0 u_0 clipped to [0, 1], with C_0i pulled back by p2p_i0 (dossier §11)."""
    _, phi_0, mass_0 = reference.basis(k)
    _, phi_i, mass_i = member.basis(k)
    fm_0i = fm_from_p2p(p2p_i0, phi_0, phi_i, mass_i)
    return np.clip(phi_i @ (fm_0i @ (phi_0.T @ (mass_0 * roi_0))), 0.0, 1.0)


def band_size(member: Member, reference: Member, k: int) -> int:
    """How many of a shape's global harmonics share the band of the reference's first k: all k on a full
    shape; on a part, those whose eigenvalue (in the reference's units) is at most the reference's k-th,
    since a part's eigenvalues grow like 1 / its area (Weyl) and its first k reach higher frequencies."""
    if member.ratio == 1.0:
        return k
    lam = member.spectrum.evals[:k] / member.ratio
    return int(np.clip(np.searchsorted(lam, reference.spectrum.evals[k - 1], side="right"), 1, k))


def shape_local_harmonics(member: Member, roi: np.ndarray, settings: Settings, k: int) -> tuple[LocalHarmonics | None,
                                                                                            dict]:
    """Localized harmonics on one shape's ROI, complementing its first k global harmonics (band_size: on a
    part fewer than settings.lmh_complement, so that its localized functions span the reference's band), in the
    settings' parameter form, and what to report."""
    if not roi.any():
        return None, {"warnings": [f"{member.name}: the ROI falls outside this shape (no ROI vertex): its "
                                   "localized block is left empty"], "lmh": None}
    spec = member.spectrum
    u = roi.astype(np.float64)
    if settings.lmh_mode == "auto":
        harmonics = auto_localized_harmonics(spec.stiffness, spec.mass, spec.evecs[:, :k], spec.evals[:k], u,
                                             settings.lmh_k, mass_target=settings.lmh_mass_target,
                                             eta_rel=settings.lmh_eta, name=member.name)
    else:
        mu, eta = lmh_weights(settings.lmh_mode, settings.lmh_mu, settings.lmh_eta, evals_global=spec.evals[:k],
                              area=spec.scale**2)
        harmonics = localized_harmonics(spec.stiffness, spec.mass, spec.evecs[:, :k], u, settings.lmh_k, mu, eta,
                                        name=member.name)
    area = spec.scale**2
    info = {
        "warnings": list(getattr(harmonics, "warnings", [])),
        "lmh": {
            "k": int(harmonics.evecs.shape[1]),
            "k_global": int(k),
            # unit-area weights and the paper's absolute form (user units, 1/area)
            "mu": float(harmonics.mu),
            "eta": float(harmonics.eta),
            "mu_absolute": float(harmonics.mu / area),
            "eta_absolute": float(harmonics.eta / area),
            "mean_roi_mass": float(np.mean(harmonics.roi_mass)),
            "ortho_residual": float(harmonics.ortho_residual),
        },
    }
    return harmonics, info


def support(psi: np.ndarray, mass: np.ndarray, share: float = LOCAL_SUPPORT_SHARE) -> np.ndarray:
    """Sorted vertex ids holding ``share`` of the total mass sum_k A psi_k^2 of localized harmonics (N, K')."""
    weight = mass * np.einsum("nk,nk->n", psi, psi)
    order = np.argsort(weight)[::-1]
    count = int(np.searchsorted(np.cumsum(weight[order]), share * weight.sum())) + 1
    return np.sort(order[: min(count, len(order))])


__all__ = ["RoiError", "band_size", "reference_roi", "shape_local_harmonics", "support", "transfer_roi"]
