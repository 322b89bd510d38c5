"""Partial-to-full refinement: rank/slope estimate, partial ZoomOut and Bidirectional Partial ZoomOut.

Shape M is a part (a scan with holes or cut-offs), shape N the full shape, both in one length unit.
Spectra are unit-area per shape (core.spectra), so eigenvalues are compared in N's units after
rescaling M's by the area ratio (core.fspm.spectrum_in_full_units).
The default refinement of match_partial is extrinsic (core.align: rigid alignment from putative matches,
smooth deformation, nearest vertices); ``Settings.partial_refine="spectral"`` runs
seed paper Algorithm 1 instead, with the dossier's reading of its k_N update (§10, §20.1): a partial
eigenfunction of index a corresponds to a full frequency of about a / slope, hence
``k_N = ceil(k_M / slope)`` (the paper prints ``k_M * slope``, which contradicts its own r x 60 output).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .align import deform_part, geodesic_correction, icp_rigid, ransac_rigid
from .fspm import descriptor_nn_map, estimate_rank, fspm, spectrum_in_full_units
from .maps import fm_from_p2p, invert_p2p
from .pairmaps import PairMaps, maps_to_user, prepare_shape
from .sampling import farthest_point_sampling
from .settings import Settings
from .shot import shot, vertex_normals
from .spectra import Spectrum
from .zoomout import bijective_step, zoomout_schedule


def part_rank(spec_m: Spectrum, spec_n: Spectrum, k_full: int) -> int:
    """Rank r of the part -> full functional map at full size k_full, eigenvalues compared in N's units.

    slope = r / k_full estimates area(part) / area(full) (dossier §10, count form).
    """
    return estimate_rank(spectrum_in_full_units(spec_m, spec_n)[0], spec_n.evals, k_full)


def partial_sizes(k_init: int, rank: int, k_full: int, n_iter: int) -> list[tuple[int, int]]:
    """The (k_M, k_N) sizes of Algorithm 1's iterations: k_M grows by ceil((r - k_init) / n_iter) up to r,
    and k_N = min(k_full, ceil(k_M / slope)) with slope = r / k_full."""
    slope = rank / k_full
    increment = max(math.ceil((rank - k_init) / n_iter), 0)
    sizes, k_m = [], k_init
    for _ in range(n_iter):
        k_m = min(k_m + increment, rank)
        sizes.append((k_m, min(k_full, math.ceil(k_m / slope))))
    return sizes


@dataclass(frozen=True)
class PartialRefinement:
    """Result of Bidirectional Partial ZoomOut between part M and full N.

    p2p_mn (N_M,) values on N; p2p_nm (N_N,) values on M; fm_nm (k_M, k_N) functions on N -> M (pulled
    back by p2p_mn); fm_mn (k_N, k_M); rank r; slope r / k_full; area_ratio area(M) / area(N);
    sizes: the (k_M, k_N) of each iteration.
    """

    p2p_mn: np.ndarray
    p2p_nm: np.ndarray
    fm_nm: np.ndarray
    fm_mn: np.ndarray
    rank: int
    slope: float
    area_ratio: float
    sizes: list[tuple[int, int]]


def bidirectional_partial_zoomout(
    p2p_mn: np.ndarray,
    p2p_nm: np.ndarray,
    spec_m: Spectrum,
    spec_n: Spectrum,
    *,
    k_full: int = 60,
    n_iter: int = 5,
    k_init: int | None = None,
) -> PartialRefinement:
    """Seed paper Algorithm 1: refine a part -> full map and its reverse together.

    p2p_mn (N_M,) initial map part -> full (e.g. FSPM); p2p_nm (N_N,) initial map full -> part (e.g. its
    inversion). spec_m needs more eigenpairs than the estimated rank, spec_n at least k_full.
    k_init defaults to min(20, r // 2). Each iteration is a Bijective ZoomOut step (dossier §9) at
    rectangular sizes; the returned vertex maps come from the last step.
    """
    if len(p2p_mn) != spec_m.n_vertices or len(p2p_nm) != spec_n.n_vertices:
        raise ValueError(
            f"p2p_mn must have {spec_m.n_vertices} entries and p2p_nm {spec_n.n_vertices}, "
            f"got {len(p2p_mn)} and {len(p2p_nm)}"
        )
    rank = part_rank(spec_m, spec_n, k_full)
    if rank < 2:
        raise ValueError(f"the part's estimated rank is {rank}: too small a part for k_full = {k_full}")
    if k_init is None:
        k_init = min(20, rank // 2)
    sizes = partial_sizes(k_init, rank, k_full, n_iter)
    fm_mn = fm_nm = None
    for k_m, k_n in sizes:
        p2p_mn, p2p_nm, fm_mn, fm_nm = bijective_step(
            p2p_mn, p2p_nm, spec_m.evecs[:, :k_m], spec_n.evecs[:, :k_n], spec_m.mass, spec_n.mass
        )
    return PartialRefinement(
        p2p_mn=p2p_mn,
        p2p_nm=p2p_nm,
        fm_nm=fm_nm,
        fm_mn=fm_mn,
        rank=rank,
        slope=rank / k_full,
        area_ratio=(spec_m.scale / spec_n.scale) ** 2,
        sizes=sizes,
    )


def partial_zoomout(
    p2p_mn: np.ndarray, spec_m: Spectrum, spec_n: Spectrum, *, k_full: int = 60, n_iter: int = 10, k_init: int = 10
) -> np.ndarray:
    """One-directional partial ZoomOut of a part -> full vertex map (ZoomOut §5.2.5 with the slope rule).

    p2p_mn (N_M,) values on N. Returns the refined p2p_mn (N_M,).
    """
    rank = part_rank(spec_m, spec_n, k_full)
    k_init = min(k_init, rank)
    sizes = partial_sizes(k_init, rank, k_full, n_iter)
    k_n0 = min(k_full, math.ceil(k_init * k_full / rank))
    fm_nm = fm_from_p2p(p2p_mn, spec_n.evecs[:, :k_n0], spec_m.evecs[:, :k_init], spec_m.mass)
    # zoomout_schedule's shape 1 is the full shape here: sizes are (k_N, k_M)
    return zoomout_schedule(fm_nm, spec_n.evecs, spec_m.evecs, spec_m.mass, [(k_n, k_m) for k_m, k_n in sizes])[1]


@dataclass(frozen=True)
class ExtrinsicRefinement:
    """Result of :func:`extrinsic_refinement` between part M and full N.

    p2p_mn (N_M,) values on N; p2p_nm (N_N,) values on M (nearest vertex of the deformed part); rotation
    (3, 3) and translation (3,) of the rigid alignment; inlier_fraction: putative matches it carries within
    the tolerance; deformed (N_M, 3): the part's vertices moved onto their images (a smooth fit);
    anchors, rematched: geodesic anchors kept and fraction of part vertices the geodesic step re-matched.
    """

    p2p_mn: np.ndarray
    p2p_nm: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    inlier_fraction: float
    deformed: np.ndarray
    anchors: int
    rematched: float


def extrinsic_refinement(
    matches_mn: list[np.ndarray],
    vertices_m: np.ndarray,
    faces_m: np.ndarray,
    vertices_n: np.ndarray,
    faces_n: np.ndarray,
    spec_m: Spectrum,
    *,
    tol: float,
    n_samples: int = 1000,
    deform_sizes: tuple[int, ...] = (4, 8, 12, 16, 20, 30),
    n_anchors: int = 60,
    unit: float = 1.0,
    seed: int = 0,
) -> ExtrinsicRefinement:
    """Refine a part -> full map extrinsically (core.align): RANSAC rigid motion from putative matches,
    trimmed ICP, spectral deformation of the part, nearest vertices, then the geodesic correction
    (``n_anchors`` candidates, 0 = off; ``unit`` = sqrt(area of the full shape)); the reverse map is the
    nearest vertex of the part moved onto its images.

    matches_mn: one or more (N_M,) putative part -> full maps (e.g. the initial map and SHOT nearest
    neighbours); their matches at ``n_samples`` farthest-point samples of the part are pooled for RANSAC.
    tol: RANSAC inlier distance in the vertices' units. Part and full shape must share one length unit.
    """
    samples = farthest_point_sampling(vertices_m, n_samples, seed=seed)
    X = np.concatenate([vertices_m[samples]] * len(matches_mn))
    Y = np.concatenate([vertices_n[m[samples]] for m in matches_mn])
    R, t, inliers = ransac_rigid(X, Y, tol, seed=seed)
    tree_n = cKDTree(vertices_n)
    normals_m, normals_n = vertex_normals(vertices_m, faces_m), vertex_normals(vertices_n, faces_n)
    R, t = icp_rigid(
        vertices_m[samples], tree_n, vertices_n, R, t, normals_part=normals_m[samples], normals_full=normals_n
    )
    deformed = deform_part(
        vertices_m @ R.T + t,
        tree_n,
        vertices_n,
        spec_m.evecs,
        spec_m.mass,
        sizes=deform_sizes,
        normals=normals_m @ R.T,
        normals_full=normals_n,
    )
    dist, p2p_mn = tree_n.query(deformed, workers=-1)
    p2p_mn = p2p_mn.astype(np.int64)
    info = {"anchors": 0, "rematched": 0.0}
    if n_anchors > 0:
        confident = (dist <= np.median(dist)) & (np.einsum("ij,ij->i", normals_m @ R.T, normals_n[p2p_mn]) > 0.5)
        p2p_mn, info = geodesic_correction(
            p2p_mn, confident, vertices_m, faces_m, vertices_n, faces_n, unit=unit, n_anchors=n_anchors, seed=seed
        )
        # the part moved onto its (corrected) images by the smooth field of the last deformation step
        aligned = vertices_m @ R.T + t
        phi = spec_m.evecs[:, : min(max(deform_sizes), spec_m.evecs.shape[1])]
        deformed = aligned + phi @ (phi.T @ (spec_m.mass[:, None] * (vertices_n[p2p_mn] - aligned)))
    p2p_nm = cKDTree(deformed).query(vertices_n, workers=-1)[1].astype(np.int64)
    return ExtrinsicRefinement(
        p2p_mn, p2p_nm, R, t, float(inliers.mean()), deformed, info["anchors"], info["rematched"]
    )


def extrinsic_with_settings(
    matches_mn: list[np.ndarray], part, full, spec_m: Spectrum, spec_n: Spectrum, settings: Settings
) -> ExtrinsicRefinement:
    """extrinsic_refinement of part (V_M, F_M) onto full (V_N, F_N) with the Settings' parameters; its
    lengths are fractions of sqrt(area of the full shape)."""
    return extrinsic_refinement(
        matches_mn,
        *part,
        *full,
        spec_m,
        tol=settings.partial_align_tol * spec_n.scale,
        n_samples=settings.partial_align_samples,
        deform_sizes=settings.partial_deform_sizes,
        n_anchors=settings.partial_geodesic_anchors,
        unit=spec_n.scale,
        seed=settings.seed,
    )


def covered_vertices(
    p2p_mn: np.ndarray, vertices_n: np.ndarray, faces_n: np.ndarray, radius: float = 1.0
) -> np.ndarray:
    """(N_N,) bool: vertices of the full shape within ``radius`` mean edge lengths of an image of p2p_mn.

    The images of the part's vertices trace the region the part covers; the dilation closes the gaps
    between images where the part is sampled more coarsely than the full shape. (A round-trip test through
    p2p_nm was tried first: it passes wherever the two maps agree, also where both are wrong.)
    """
    edges = vertices_n[faces_n[:, [1, 2, 0]]] - vertices_n[faces_n]
    mean_edge = float(np.linalg.norm(edges, axis=2).mean())
    distance = cKDTree(vertices_n[np.unique(p2p_mn)]).query(vertices_n)[0]
    return distance <= radius * mean_edge


def match_partial(a, b, *, settings: Settings, names=("a", "b")) -> PairMaps:
    """Vertex maps between a part a and a full shape b (core.match_pair with partial=True).

    Chain: spectra; SHOT with one absolute radius (from b's area) on both; the initial map part -> full
    (``settings.partial_init``: SHOT nearest neighbours; FSPM, falling back to descriptor_nn when it fails its
    sanity check; or descriptor_nn, SHOT nearest neighbours refined by partial ZoomOut); then
    ``settings.partial_refine``: "extrinsic" (RANSAC rigid alignment from the initial map's and SHOT's
    matches, ICP, spectral deformation, nearest vertices) or "spectral" (inversion full -> part and
    Bidirectional Partial ZoomOut). Returns PairMaps with covered_b and diagnostics (rank, slope, area
    ratio, initialiser, FSPM verdict, alignment inlier fraction).
    """
    timings: dict[str, float] = {}
    t = time.perf_counter()
    clean_a, spec_a = prepare_shape(a, names[0], settings, settings.partial_part_eigs)
    clean_b, spec_b = prepare_shape(b, names[1], settings, max(settings.partial_k_full, settings.fspm.k))
    Va, Fa, Vb, Fb = clean_a.vertices, clean_a.faces, clean_b.vertices, clean_b.faces
    timings["spectra"] = time.perf_counter() - t
    warnings: list[str] = []

    t = time.perf_counter()
    radius = settings.shot_radius_rel * spec_b.scale
    descr_a = shot(Va, Fa, radius=radius, n_bins=settings.shot_bins, name=names[0])
    descr_b = shot(Vb, Fb, radius=radius, n_bins=settings.shot_bins, name=names[1])
    descr_nn = descriptor_nn_map(descr_a, descr_b)
    timings["descriptors"] = time.perf_counter() - t

    t = time.perf_counter()
    diagnostics: dict = {"initialiser": settings.partial_init, "refinement": settings.partial_refine}
    initial_ab = descr_nn if settings.partial_init == "descriptor" else None
    if settings.partial_init == "fspm":
        ev_a, phi_a, m_a = spectrum_in_full_units(spec_a, spec_b)
        unit = 1.0 / spec_b.scale
        result = fspm(
            ev_a,
            phi_a,
            m_a,
            Va * unit,
            spec_b.evals,
            spec_b.evecs,
            spec_b.mass,
            Vb * unit,
            descr_a,
            descr_b,
            settings=settings.fspm,
            p2p_nn=descr_nn,
        )
        diagnostics.update(fspm_ok=result.ok, fspm_reason=result.reason, fspm_rank=result.rank)
        if result.ok:
            initial_ab = result.p2p_pf
        else:
            warnings.append(f"{names[0]}: FSPM failed its sanity check ({result.reason}); used descriptor_nn")
            diagnostics["initialiser"] = "descriptor_nn"
    if initial_ab is None:
        initial_ab = partial_zoomout(descr_nn, spec_a, spec_b, k_full=settings.partial_k_full)
    initial_ba, hit = invert_p2p(initial_ab, len(Vb), fill=settings.inversion_fill, vertices_i=Vb, seed=settings.seed)
    timings["initial"] = time.perf_counter() - t

    t = time.perf_counter()
    rank = part_rank(spec_a, spec_b, settings.partial_k_full)
    if settings.partial_refine == "extrinsic":
        matches = [initial_ab] if settings.partial_init == "descriptor" else [initial_ab, descr_nn]
        ext = extrinsic_with_settings(matches, (Va, Fa), (Vb, Fb), spec_a, spec_b, settings)
        refined_ab, refined_ba = ext.p2p_mn, ext.p2p_nm
        k_a = max(min(rank, spec_a.k), 1)
        fm_ab = fm_from_p2p(refined_ba, spec_a.evecs[:, :k_a], spec_b.evecs[:, : settings.partial_k_full], spec_b.mass)
        sizes: list[tuple[int, int]] = []
        diagnostics.update(
            alignment_inliers=ext.inlier_fraction, geodesic_anchors=ext.anchors, geodesic_rematched=ext.rematched
        )
        if ext.inlier_fraction < 0.05:
            warnings.append(
                f"{names[0]}: only {ext.inlier_fraction:.0%} of the putative matches agree with one rigid motion; "
                "the alignment may be wrong"
            )
    else:
        refined = bidirectional_partial_zoomout(
            initial_ab,
            initial_ba,
            spec_a,
            spec_b,
            k_full=settings.partial_k_full,
            n_iter=settings.partial_iters,
            k_init=settings.partial_k_init,
        )
        refined_ab, refined_ba, fm_ab, sizes = refined.p2p_mn, refined.p2p_nm, refined.fm_mn, refined.sizes
    timings["zoomout"] = time.perf_counter() - t
    slope, area_ratio = rank / settings.partial_k_full, (spec_a.scale / spec_b.scale) ** 2
    covered = covered_vertices(refined_ab, Vb, Fb)
    diagnostics.update(
        rank=rank,
        slope=slope,
        area_ratio=area_ratio,
        sizes=sizes,
        initial_coverage=float(hit.mean()),
        covered_fraction=float(covered.mean()),
    )
    if abs(slope - area_ratio) > 0.5 * area_ratio:
        warnings.append(
            f"{names[0]}: rank slope {slope:.2f} far from the area ratio {area_ratio:.2f} "
            "(extra components or too few eigenpairs?)"
        )
    maps = PairMaps(
        initial_ab=initial_ab,
        initial_ba=initial_ba,
        refined_ab=refined_ab,
        refined_ba=refined_ba,
        fm_ab=fm_ab,
        reports=(clean_a.report, clean_b.report),
        timings=timings,
        warnings=warnings,
        covered_b=covered,
        diagnostics=diagnostics,
    )
    return maps_to_user(maps, clean_a, clean_b)
