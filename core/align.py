"""Extrinsic refinement of a part -> full vertex map: rigid alignment found from putative matches, then a
smooth non-rigid deformation of the part, then nearest vertices.

Partial scans of a body are often a different body in a different pose and frame than the full template:
the pair is non-isometric as well as partial, and spectral refinement (partial ZoomOut, Bidirectional
Partial ZoomOut) on such pairs moves even a near-exact map away (on PFARM, cut-4--13-2 0.008 -> 0.46).
Extrinsic geometry does not depend on isometry. A part may come in another length unit than the full shape
(a scan in mm against a reference in m): core.partial estimates the part's scale first (a unit, edge-length or
searched guess scored by :func:`ransac_rigid` on the part divided by it, refined by :func:`refine_similarity`), so
that what follows works on the part in the full shape's units, where a rigid motion (rotation, translation) brings
it over the full shape; the two together are a similarity (rotation, translation, uniform scale):

1. :func:`ransac_rigid` finds it from putative matches (e.g. SHOT nearest neighbours, or an initial map),
   of which a small fraction may be right: the rigid motion of three matches, scored by the matches it
   carries within ``tau``, refitted on those. Nothing about the frame or orientation of the input is assumed.
2. :func:`icp_rigid` polishes it with a trimmed point-to-point ICP against the full shape's vertices,
   matches with opposite normals rejected.
3. :func:`deform_part` lets the aligned part follow the full shape's surface by a displacement field
   spanned by the part's first eigenfunctions (coarse to fine), fitted to closest points.
4. :func:`geodesic_correction` fixes what closest points cannot: limbs in another pose (a scan's arm hanging
   down lies against the template's torso). Confident matches whose pairwise geodesic distances agree on
   both shapes become anchors; a part vertex whose geodesic distances to the anchors disagree with those
   of its image is re-matched by nearest neighbours in that geodesic embedding (pose-invariant).

Lengths (``tau``) are in the vertices' units; callers pass fractions of sqrt(area of the full shape).
"""

from __future__ import annotations

import numpy as np
import potpourri3d as pp3d
from scipy.spatial import cKDTree

from .sampling import farthest_point_sampling


def rigid_fit(X: np.ndarray, Y: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R (3, 3) and translation t (3,) minimising sum w |R x + t - y|^2 (Kabsch), X, Y (n, 3)."""
    w = np.ones(len(X)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    mx, my = w @ X, w @ Y
    H = ((Y - my) * w[:, None]).T @ (X - mx)
    U, _, Vt = np.linalg.svd(H)
    d = 1.0 if np.linalg.det(U @ Vt) >= 0 else -1.0
    R = (U * np.array([1.0, 1.0, d])) @ Vt
    return R, my - R @ mx


def similarity_fit(
    X: np.ndarray, Y: np.ndarray, weights: np.ndarray | None = None
) -> tuple[float, np.ndarray, np.ndarray]:
    """Scale c > 0, rotation R (3, 3) and translation t (3,) minimising sum w |c R x + t - y|^2 (Umeyama),
    X, Y (n, 3)."""
    w = np.ones(len(X)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    mx, my = w @ X, w @ Y
    Xc, Yc = X - mx, Y - my
    U, S, Vt = np.linalg.svd((Yc * w[:, None]).T @ Xc)
    d = 1.0 if np.linalg.det(U @ Vt) >= 0 else -1.0
    signs = np.array([1.0, 1.0, d])
    R = (U * signs) @ Vt
    var_x = float(w @ np.einsum("ij,ij->i", Xc, Xc))
    c = float(S @ signs) / var_x if var_x > 0 else 1.0
    return c, R, my - c * R @ mx


def refine_similarity(
    X: np.ndarray, Y: np.ndarray, R: np.ndarray, t: np.ndarray, tau: float, *, n_iter: int = 3,
    max_change: float = 1.5,
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """A rigid motion (R, t) of putative matches X -> Y (n, 3) refitted as a similarity on the matches it carries
    within tau, ``n_iter`` times (the inliers of each fit feed the next). Returns (c, R, t, inliers (n,) bool):
    c R x + t carries x near y; c = 1 and the rigid motion when fewer than 3 matches agree. A fit whose scale
    leaves [1 / max_change, max_change] is not taken and c is NaN then (shrinking everything into tau carries
    every match: the degenerate fit of matches that agree with no motion)."""
    c = 1.0
    inliers = np.linalg.norm(X @ R.T + t - Y, axis=1) < tau
    for _ in range(n_iter):
        if inliers.sum() < 3:
            break
        c_new, R_new, t_new = similarity_fit(X[inliers], Y[inliers])
        if not (np.isfinite(c_new) and 1 / max_change <= c_new <= max_change):
            return float("nan"), R, t, inliers
        c, R, t = c_new, R_new, t_new
        inliers = np.linalg.norm(c * X @ R.T + t - Y, axis=1) < tau
    return c, R, t, inliers


def ransac_rigid(
    X: np.ndarray, Y: np.ndarray, tau: float, *, n_hypotheses: int = 4000, seed: int = 0, batch: int = 200
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rigid motion carrying the most putative matches X[i] -> Y[i] (X, Y (n, 3)) within tau.

    Hypotheses are the Kabsch fits of random triplets (triplets spanning less than tau are skipped); the
    best one is refitted three times on its inliers. Returns (R (3, 3), t (3,), inliers (n,) bool).
    """
    if len(X) < 3:
        raise ValueError(f"ransac_rigid needs at least 3 matches, got {len(X)}")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(X), size=(n_hypotheses, 3))
    R, t, spread = _triplet_motions(X[idx], Y[idx])
    scores = np.where(spread > tau**2, _inlier_counts(R, t, X, Y, tau, batch), -1)
    best = int(np.argmax(scores))
    return _refit_on_inliers(X, Y, R[best], t[best], tau)


def ransac_with_landmarks(
    X: np.ndarray, Y: np.ndarray, X_lm: np.ndarray, Y_lm: np.ndarray, tau: float, tau_lm: float, *,
    n_hypotheses: int = 4000, seed: int = 0, batch: int = 200,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`ransac_rigid` steered by trusted correspondences X_lm[k] -> Y_lm[k] (l, 3), l >= 1 (user landmarks).

    Every hypothesis holds landmarks: the Kabsch fit of one (l = 1) or two of them (l >= 2, a random pair) with
    random putative matches X[i] -> Y[i] (n, 3) filling the triplet, and for l >= 3 the fit of all landmarks. A
    hypothesis carrying more landmarks within ``tau_lm`` wins, then the one carrying more putative matches within
    tau: a landmark need not lie within tau (a limb in another pose moves its tip off the body's motion), but a
    motion that sends it far from its partner (the mirror image of a symmetric shape fits its matches as well) is
    not taken. The best is refitted on its inliers and the landmarks while it carries no fewer landmarks. Returns
    (R (3, 3), t (3,), inliers (n,) bool, carried (l,) bool: the landmarks within tau_lm).
    """
    n_lm = len(X_lm)
    if n_lm < 1 or len(X) < 3:
        raise ValueError(f"ransac_with_landmarks needs a landmark and 3 matches, got {n_lm} and {len(X)}")
    rng = np.random.default_rng(seed)
    first = rng.integers(0, n_lm, size=n_hypotheses)
    held = [first] if n_lm == 1 else [first, (first + rng.integers(1, n_lm, size=n_hypotheses)) % n_lm]
    idx = rng.integers(0, len(X), size=(n_hypotheses, 3 - len(held)))
    Xs = np.concatenate([X_lm[np.stack(held, axis=1)], X[idx]], axis=1)
    Ys = np.concatenate([Y_lm[np.stack(held, axis=1)], Y[idx]], axis=1)
    R, t, spread = _triplet_motions(Xs, Ys)
    if n_lm >= 3:
        R_lm, t_lm = rigid_fit(X_lm, Y_lm)
        R, t = np.concatenate([R, R_lm[None]]), np.concatenate([t, t_lm[None]])
        spread = np.append(spread, np.mean(np.sum((X_lm - X_lm.mean(axis=0)) ** 2, axis=1)))
    carried = _inlier_counts(R, t, X_lm, Y_lm, tau_lm, batch)
    scores = np.where(spread > tau**2, carried * (len(X) + 1) + _inlier_counts(R, t, X, Y, tau, batch), -1)
    best = int(np.argmax(scores))
    R, t = R[best], t[best]

    def fit(R, t):
        return (np.linalg.norm(X @ R.T + t - Y, axis=1) < tau, np.linalg.norm(X_lm @ R.T + t - Y_lm, axis=1) < tau_lm)

    inliers, kept = fit(R, t)
    for _ in range(3):
        if inliers.sum() < 3:
            break
        R_new, t_new = rigid_fit(np.concatenate([X[inliers], X_lm]), np.concatenate([Y[inliers], Y_lm]))
        inliers_new, kept_new = fit(R_new, t_new)
        if kept_new.sum() < kept.sum():
            break
        R, t, inliers, kept = R_new, t_new, inliers_new, kept_new
    return R, t, inliers, kept


def _triplet_motions(Xs: np.ndarray, Ys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Kabsch fits of h triplets Xs -> Ys (h, 3, 3: hypothesis, match, coordinate): (R (h, 3, 3), t (h, 3),
    spread (h,): the mean squared distance of each triplet's X points from their centroid)."""
    mx, my = Xs.mean(axis=1), Ys.mean(axis=1)
    Xc, Yc = Xs - mx[:, None], Ys - my[:, None]
    U, _, Vt = np.linalg.svd(np.einsum("hki,hkj->hij", Yc, Xc))
    d = np.where(np.linalg.det(U @ Vt) >= 0, 1.0, -1.0)
    R = np.einsum("hij,hj,hjk->hik", U, np.stack([np.ones_like(d), np.ones_like(d), d], axis=1), Vt)
    t = my - np.einsum("hij,hj->hi", R, mx)
    return R, t, np.einsum("hki,hki->h", Xc, Xc) / 3


def _inlier_counts(R: np.ndarray, t: np.ndarray, X: np.ndarray, Y: np.ndarray, tau: float, batch: int) -> np.ndarray:
    """(h,) how many matches X -> Y (n, 3) each motion (R (h, 3, 3), t (h, 3)) carries within tau, ``batch``
    motions at a time (an (batch, n, 3) array)."""
    counts = np.empty(len(R), dtype=np.int64)
    for h0 in range(0, len(R), batch):
        sl = slice(h0, h0 + batch)
        moved = np.einsum("hij,nj->hni", R[sl], X) + t[sl, None]
        counts[sl] = (np.einsum("hni,hni->hn", moved - Y, moved - Y) < tau**2).sum(axis=1)
    return counts


def _refit_on_inliers(X, Y, R, t, tau: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R, t, inliers (n,) bool): the motion refitted three times on the matches X -> Y it carries within tau."""
    inliers = np.linalg.norm(X @ R.T + t - Y, axis=1) < tau
    for _ in range(3):
        if inliers.sum() < 3:
            break
        R, t = rigid_fit(X[inliers], Y[inliers])
        inliers = np.linalg.norm(X @ R.T + t - Y, axis=1) < tau
    return R, t, inliers


def icp_rigid(
    X: np.ndarray,
    tree_full: cKDTree,
    vertices_full: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    *,
    normals_part: np.ndarray | None = None,
    normals_full: np.ndarray | None = None,
    n_iter: int = 30,
    trim: float = 2.5,
    min_cos: float = 0.3,
) -> tuple[np.ndarray, np.ndarray]:
    """Trimmed point-to-point ICP of part points X (n, 3) onto the full shape's vertices from (R, t).

    Each iteration keeps the closest-point matches within ``trim`` times their median distance (a part
    only overlaps the full shape where it has a counterpart) and, with normals, whose rotated part normal
    and full normal have cosine above ``min_cos``. Returns (R, t).
    """
    for _ in range(n_iter):
        dist, j = tree_full.query(X @ R.T + t, workers=-1)
        keep = dist <= trim * np.median(dist)
        if normals_part is not None and normals_full is not None:
            keep &= np.einsum("ij,ij->i", normals_part @ R.T, normals_full[j]) > min_cos
        if keep.sum() < 3:
            break
        R, t = rigid_fit(X[keep], vertices_full[j[keep]])
    return R, t


def deform_part(
    X: np.ndarray,
    tree_full: cKDTree,
    vertices_full: np.ndarray,
    evecs: np.ndarray,
    mass: np.ndarray,
    *,
    sizes: tuple[int, ...] = (4, 8, 12, 16, 20, 30),
    inner: int = 3,
    normals: np.ndarray | None = None,
    normals_full: np.ndarray | None = None,
    trim: float = 2.5,
    min_cos: float = 0.3,
) -> np.ndarray:
    """Aligned part X (n, 3) moved onto the full shape by a displacement ``evecs[:, :k] @ D`` (D (k, 3)).

    For each k of ``sizes`` (coarse to fine), ``inner`` times: closest full vertices of the deformed part,
    matches trimmed as in :func:`icp_rigid` (normals: those of X, not re-rotated), and D the mass-weighted
    least-squares fit of the displacements to them. evecs (n, >= max(sizes)), mass (n,) of the part.
    Returns the deformed part (n, 3).
    """
    sizes = tuple(k for k in sizes if k <= evecs.shape[1]) or (evecs.shape[1],)
    moved = X
    for k in sizes:
        phi = evecs[:, :k]
        for _ in range(inner):
            dist, j = tree_full.query(moved, workers=-1)
            w = (dist <= trim * np.median(dist)).astype(float)
            if normals is not None and normals_full is not None:
                w *= np.einsum("ij,ij->i", normals, normals_full[j]) > min_cos
            w *= mass
            gram = phi.T @ (w[:, None] * phi) + 1e-9 * np.eye(k)
            D = np.linalg.solve(gram, phi.T @ (w[:, None] * (vertices_full[j] - X)))
            moved = X + phi @ D
    return moved


def consistent_anchors(dist_m: np.ndarray, dist_n: np.ndarray, tol: float) -> np.ndarray:
    """Indices of anchors whose geodesic distances to each other agree on both shapes.

    dist_m, dist_n (a, a): pairwise geodesic distances of a candidate anchors on the part and of their images
    on the full shape. The candidate with the largest median disagreement is dropped while that exceeds tol
    (at least 4 are kept).
    """
    keep = np.arange(len(dist_m))
    while len(keep) > 4:
        dev = np.median(np.abs(dist_m[np.ix_(keep, keep)] - dist_n[np.ix_(keep, keep)]), axis=1)
        worst = int(np.argmax(dev))
        if dev[worst] <= tol:
            break
        keep = np.delete(keep, worst)
    return keep


def heat_solvers(vertices_m, faces_m, vertices_n, faces_n) -> tuple:
    """potpourri3d heat-method distance solvers of two meshes (each factorizes its mesh's operators once: on a scan
    of 85k vertices ~1.5 s, so a pair's geodesic correction and confidence share them)."""
    return (pp3d.MeshHeatMethodDistanceSolver(vertices_m, faces_m),
            pp3d.MeshHeatMethodDistanceSolver(vertices_n, faces_n))


def geodesic_correction(
    p2p_mn: np.ndarray,
    confident: np.ndarray,
    vertices_m: np.ndarray,
    faces_m: np.ndarray,
    vertices_n: np.ndarray,
    faces_n: np.ndarray,
    *,
    unit: float,
    n_anchors: int = 60,
    anchor_tol: float = 0.03,
    mismatch_tol: float = 0.1,
    seed: int = 0,
    solvers: tuple | None = None,
) -> tuple[np.ndarray, dict]:
    """Re-match the part vertices whose map disagrees with the geodesic distances to trusted anchors.

    p2p_mn (N_M,) part -> full map; confident (N_M,) bool, the vertices allowed as anchor candidates (e.g.
    small closest-point residual, agreeing normals). ``n_anchors`` candidates are farthest-point sampled
    among them; heat-method geodesics (potpourri3d) from them on the part and from their images on the full
    shape, divided by ``unit`` (sqrt of the full shape's area), give each vertex an embedding. Candidates are
    filtered by :func:`consistent_anchors` (``anchor_tol``); a part vertex whose embedding is farther than
    ``mismatch_tol`` (RMS over anchors) from its image's gets the full vertex nearest in the embedding.
    solvers: (part, full) potpourri3d heat-method solvers of these meshes, when the caller holds them (built here
    otherwise). Returns (p2p_mn (N_M,), info: anchors kept, fraction re-matched).
    """
    pool = np.flatnonzero(confident)
    if len(pool) < 4:
        return p2p_mn, {"anchors": 0, "rematched": 0.0}
    cand = pool[farthest_point_sampling(vertices_m[pool], min(n_anchors, len(pool)), seed=seed)]
    solver_m, solver_n = solvers or heat_solvers(vertices_m, faces_m, vertices_n, faces_n)
    geo_m = np.stack([solver_m.compute_distance(int(v)) for v in cand], axis=1) / unit
    geo_n = np.stack([solver_n.compute_distance(int(v)) for v in p2p_mn[cand]], axis=1) / unit
    keep = consistent_anchors(geo_m[cand], geo_n[p2p_mn[cand]], anchor_tol)
    geo_m, geo_n = geo_m[:, keep], geo_n[:, keep]
    mismatch = np.linalg.norm(geo_m - geo_n[p2p_mn], axis=1) / np.sqrt(len(keep))
    bad = np.flatnonzero(mismatch > mismatch_tol)
    out = p2p_mn.copy()
    if len(bad):
        out[bad] = cKDTree(geo_n).query(geo_m[bad], workers=-1)[1]
    return out, {"anchors": int(len(keep)), "rematched": float(len(bad) / len(p2p_mn))}
