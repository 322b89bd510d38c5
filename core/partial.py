"""Partial-to-full refinement: scale estimate, rank/slope estimate, partial ZoomOut and Bidirectional Partial
ZoomOut, and a data-free confidence of the result.

Shape M is a part (a scan with holes or cut-offs), shape N the full shape. The part may come in another length
unit (a scan in mm against a reference in m, an object scaled by 2.5): SHOT's support radius is absolute, so
match_partial first estimates the part's scale (:func:`estimate_part_scale`: the unit guess, unit conversions and
the ratio of median edge lengths, else a geometric search between the bounds the areas give, each candidate scored
by the putative matches one rigid motion carries, its scale refined by a similarity fit on those) and then works on
a copy of the part divided by it, in N's units; the maps are vertex ids, so they are on the user's vertices as
ever, and the scale is reported (``diagnostics["scale"]``). Spectra are unit-area per shape (core.spectra), so
eigenvalues are compared in N's units after rescaling M's by the area ratio (core.fspm.spectrum_in_full_units,
with M's area in N's units). :func:`map_confidence` scores a finished part -> full map without any truth: the
share of farthest-point samples of the part whose geodesic distances to the other samples the map keeps (up to
one scale); :func:`confidence_verdict` turns it into "ok", "suspect" or "failed" with the reason. Before any match,
:func:`detect_partial` tells from the meshes alone whether a target looks like a part of its reference (the
boundary a cut adds, scale-free), so a collection can mark its partial scans itself.
The default refinement of match_partial is extrinsic (core.align: rigid alignment from putative matches,
smooth deformation, nearest vertices); ``Settings.partial_refine="spectral"`` runs
seed paper Algorithm 1 instead, with the dossier's reading of its k_N update (§10, §20.1): a partial
eigenfunction of index a corresponds to a full frequency of about a / slope, hence
``k_N = ceil(k_M / slope)`` (the paper prints ``k_M * slope``, which contradicts its own r x 60 output).
User landmarks (match_partial's ``landmarks``) choose between the part and its mirror image and steer its RANSAC
(core.partial_landmarks), and every map sends each landmark to its partner.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .align import deform_part, geodesic_correction, heat_solvers, icp_rigid, ransac_rigid, refine_similarity
from .fspm import descriptor_nn_map, estimate_rank, fspm, spectrum_in_full_units
from .maps import fm_from_p2p, invert_p2p
from .mesh import clean_mesh, face_areas, p2p_from_user
from .pairmaps import PairMaps, maps_to_user, prepare_shape
from .partial_landmarks import reflected, steer_part
from .sampling import farthest_point_sampling
from .settings import Settings
from .shot import SurfaceShot, describe, descriptor_map, grid_support, shot, vertex_areas, vertex_normals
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
    samples: np.ndarray | None = None,
    motion: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    solvers: tuple | None = None,
) -> ExtrinsicRefinement:
    """Refine a part -> full map extrinsically (core.align): RANSAC rigid motion from putative matches,
    trimmed ICP, spectral deformation of the part, nearest vertices, then the geodesic correction
    (``n_anchors`` candidates, 0 = off; ``unit`` = sqrt(area of the full shape)); the reverse map is the
    nearest vertex of the part moved onto its images.

    matches_mn: one or more (N_M,) putative part -> full maps (e.g. the initial map and SHOT nearest
    neighbours); their matches at ``n_samples`` farthest-point samples of the part are pooled for RANSAC.
    tol: RANSAC inlier distance in the vertices' units. Part and full shape must share one length unit (a part
    in another unit is divided by its estimated scale first: match_partial). samples: the part's samples (default
    ``n_samples`` farthest points); motion: (R, t, inliers) of a RANSAC already run on those samples' matches
    (the scale search's), which is then not run again; solvers: the meshes' heat-method solvers
    (core.align.heat_solvers) for the geodesic correction.
    """
    if samples is None:
        samples = farthest_point_sampling(vertices_m, n_samples, seed=seed)
    if motion is None:
        X = np.concatenate([vertices_m[samples]] * len(matches_mn))
        Y = np.concatenate([vertices_n[m[samples]] for m in matches_mn])
        R, t, inliers = ransac_rigid(X, Y, tol, seed=seed)
    else:
        R, t, inliers = motion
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
            p2p_mn, confident, vertices_m, faces_m, vertices_n, faces_n, unit=unit, n_anchors=n_anchors, seed=seed,
            solvers=solvers,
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
    matches_mn: list[np.ndarray], part, full, spec_m: Spectrum, spec_n: Spectrum, settings: Settings, **given
) -> ExtrinsicRefinement:
    """extrinsic_refinement of part (V_M, F_M) onto full (V_N, F_N) with the Settings' parameters; its
    lengths are fractions of sqrt(area of the full shape). ``given``: samples and motion, passed on."""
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
        **given,
    )


class PartialMatchError(ValueError):
    """A part that cannot be matched to the full shape (another object?): the message says why. refine_collection
    reports such a shape failed, with the reason in its warnings."""


# length units a scan may come in against its reference (part units per reference unit, and their reciprocals):
# metric steps, inches, feet
_UNITS = (10.0, 100.0, 1000.0, 25.4, 2.54, 0.0254, 12.0, 0.3048, 304.8, 30.48, 1 / 0.0254, 1 / 0.3048)
UNIT_FACTORS = tuple(sorted({round(f, 12) for u in _UNITS for f in (u, 1.0 / u)}))


@dataclass(frozen=True)
class ScaleEstimate:
    """The part's length unit against the full shape's: the part's vertices / ``scale`` are in the full shape's units.

    source: "given" (Settings.partial_scale), "unit" (the same unit), "unit conversion", "edge length" (ratio of
    median edge lengths) or "search"; candidates: (scale tried, the share of matches its RANSAC carries, the scale its
    similarity fit gives) in the order tried; inlier_fraction and consistent (its fitted scale agrees with it)
    of the chosen one; samples (n,): the part samples the RANSACs ran on; motion: (R, t, inliers) of that
    RANSAC on the samples divided by ``scale`` (None when the scale is not exactly a candidate tried);
    descriptors: the part's SHOT at ``scale`` (core.shot.describe) when the search computed it (the unit guess),
    else None.
    """

    scale: float
    source: str
    candidates: list[tuple[float, float, float]]
    inlier_fraction: float
    consistent: bool
    samples: np.ndarray
    motion: tuple[np.ndarray, np.ndarray, np.ndarray] | None
    descriptors: SurfaceShot | None = None


def median_edge(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Median length of the triangles' edges (each interior edge counted twice)."""
    return float(np.median(np.linalg.norm(vertices[faces[:, [1, 2, 0]]] - vertices[faces], axis=2)))


def scale_bounds(area_part: float, area_full: float, min_area: float) -> tuple[float, float]:
    """(lowest, highest) plausible scale of a part of area ``area_part`` (its units) against a full shape of area
    ``area_full``: a part covers at most the whole full shape (with 20 % slack for a scan of a larger subject)
    and at least ``min_area`` of it."""
    ratio = math.sqrt(area_part / area_full)
    return 0.8 * ratio, ratio / math.sqrt(min_area)


# farthest-point samples are drawn among this many times their count of grid vertices on a denser part: the same
# spread at a cost bounded by the count, not the part's vertices (FPS is O(N) per sample: 1.5 s at 85k vertices)
SAMPLE_POOL = 10


def part_samples(vertices: np.ndarray, faces: np.ndarray, n_samples: int, seed: int) -> np.ndarray:
    """(min(n_samples, N),) vertex ids spread over a part (vertices (N, 3), faces): farthest points among all its
    vertices, or on a part of more than SAMPLE_POOL x n_samples vertices among a grid_support of that many
    (unit-free: the grid follows the part's own area)."""
    pool = np.arange(len(vertices))
    if len(vertices) > SAMPLE_POOL * n_samples:
        pool = grid_support(vertices, vertex_areas(vertices, faces), SAMPLE_POOL * n_samples).ids
    return pool[farthest_point_sampling(vertices[pool], n_samples, seed=seed)]


def estimate_part_scale(
    vertices_m: np.ndarray,
    faces_m: np.ndarray,
    vertices_n: np.ndarray,
    faces_n: np.ndarray,
    descr_n: SurfaceShot,
    *,
    area_m: float,
    area_n: float,
    radius: float,
    tol: float,
    settings: Settings,
    name: str = "part",
) -> ScaleEstimate:
    """The scale of part M against full shape N (part units per full unit), before descriptors are compared.

    Candidates, in order: the same unit (unless below :func:`scale_bounds`), unit conversions (mm, cm, m, inch,
    foot) and the ratio of median edge lengths (a scan cut from a copy of the reference keeps its sampling), these
    only inside the bounds.
    The samples are :func:`part_samples`.
    A candidate c is scored on the part's samples divided by c: SHOT (radius in N's units, as ``descr_n``) ->
    nearest descriptors of N -> ``ransac_rigid`` (inlier distance ``tol``) -> a similarity refitted on its
    inliers (core.align.refine_similarity), whose scale says what c should have been. A guess whose fit agrees
    (within Settings.partial_scale_unit_agree for a unit, a scan of another subject or pose fits a few per cent
    off; Settings.partial_scale_agree otherwise) and carries at least Settings.partial_scale_accept of the
    matches is taken at once: exactly for a unit, the fitted scale for the edge ratio. Otherwise a geometric
    search between the bounds (ratio Settings.partial_scale_step) is scored too and the best agreeing candidate
    (most inliers) gives its scale (fitted, but for a unit). ``consistent`` False: none agrees (match_partial then
    raises PartialMatchError). Settings.partial_scale > 0 skips all this.
    """
    samples = part_samples(vertices_m, faces_m, settings.partial_align_samples, settings.seed)
    if settings.partial_scale > 0:
        return ScaleEstimate(float(settings.partial_scale), "given", [], float("nan"), True, samples, None, None)
    lo, hi = scale_bounds(area_m, area_n, settings.partial_scale_min_area)
    agree = {"unit": math.log1p(settings.partial_scale_unit_agree), "other": math.log1p(settings.partial_scale_agree)}
    tried: list[dict] = []

    def evaluate(c: float, source: str) -> dict:
        X = vertices_m[samples] / c
        full = None
        if source == "unit":  # the likeliest guess: the part's descriptors, which match_partial needs anyway
            full = describe(vertices_m, faces_m, radius=radius, n_bins=settings.shot_bins,
                            max_neighbors=settings.shot_max_neighbors, name=name)
        if full is not None and full.every_vertex:
            descr = full.values[samples]
        else:  # at the samples themselves: a support cell's descriptor sits up to a cell away from its sample
            descr = shot(vertices_m / c, faces_m, radius=radius, n_bins=settings.shot_bins, query=samples,
                         max_neighbors=settings.shot_max_neighbors, name=name)
        Y = vertices_n[descr_n.ids[descriptor_nn_map(descr, descr_n.values)]]
        R, t, inliers = ransac_rigid(X, Y, tol, seed=settings.seed)
        sigma, _, _, _ = refine_similarity(X, Y, R, t, tol)
        fraction = float(inliers.mean())
        band = agree["unit" if source in ("unit", "unit conversion") else "other"]
        agrees = bool(np.isfinite(sigma) and abs(math.log(sigma)) <= band and fraction >= settings.partial_fail_inliers)
        out = {"c": c, "source": source, "fraction": fraction, "fitted": c / sigma if np.isfinite(sigma) else c,
               "sigma": sigma, "agrees": agrees, "motion": (R, t, inliers), "descriptors": full}
        tried.append(out)
        return out

    def near_tried(c: float, rel: float) -> bool:
        return any(abs(math.log(c / x["c"])) < math.log1p(rel) for x in tried)

    def estimate(best: dict, source: str) -> ScaleEstimate:
        # a unit (the same or a conversion) is kept as it is: the fit of a scan of another subject or pose is off
        # by several per cent (PFARM: 0.86-1.17), and a unit is the likelier explanation
        exact = best["source"] in ("unit", "unit conversion")
        scale = best["c"] if exact else best["fitted"]
        return ScaleEstimate(
            float(scale),
            source if exact or source == "search" else f"{source}, refined by the fit",
            [(x["c"], x["fraction"], x["fitted"]) for x in tried],
            best["fraction"],
            bool(best["agrees"]),
            samples,
            best["motion"] if exact else None,
            best["descriptors"] if exact else None,
        )

    guesses = [(1.0, "unit")] if lo <= 1.0 else []  # a part in the same unit may be a small one
    guesses += [(f, "unit conversion") for f in UNIT_FACTORS if lo <= f <= hi]
    edge = median_edge(vertices_m, faces_m) / median_edge(vertices_n, faces_n)
    if lo <= edge <= hi:
        guesses.append((edge, "edge length"))
    for c, source in guesses:
        if near_tried(c, 0.02):
            continue
        x = evaluate(c, source)
        if x["agrees"] and x["fraction"] >= settings.partial_scale_accept:
            return estimate(x, source)
    n_grid = max(2, int(math.ceil(math.log(hi / lo) / math.log(settings.partial_scale_step))) + 1)
    for c in np.geomspace(lo, hi, n_grid):
        if not near_tried(float(c), 0.5 * (settings.partial_scale_step - 1)):
            evaluate(float(c), "search")
    agreeing = [x for x in tried if x["agrees"]] or tried
    best = max(agreeing, key=lambda x: x["fraction"])
    return estimate(best, best["source"])


def map_confidence(
    vertices_m: np.ndarray,
    faces_m: np.ndarray,
    vertices_n: np.ndarray,
    faces_n: np.ndarray,
    p2p_mn: np.ndarray,
    *,
    n_samples: int = 40,
    tol: float = 0.25,
    seed: int = 0,
    solvers: tuple | None = None,
) -> dict:
    """A data-free confidence of a part -> full vertex map p2p_mn (N_M,) (ids on N), clean meshes M and N.

    ``n_samples`` farthest-point samples of the part and their images: heat-method geodesic distances among the
    samples on M and among the images on N; one scale (the median ratio) brings M's to N's, so any unit and any
    near-isometric deformation keep them. A sample is consistent when the median over the other samples of
    |d_N - s d_M| / (s d_M + 10 % of their median) is at most ``tol``; a cut rarely shortens a part's geodesics
    much, a wrong map (another object, a mirrored or misplaced match) breaks them. Returns {"confidence": share of
    consistent samples in [0, 1], "geodesic_scale": s (N units per M unit), "distortion": median of the samples'
    deviations, "samples": count}. solvers: (M's, N's) heat-method solvers (core.align.heat_solvers) when the
    caller holds them.
    """
    k = min(int(n_samples), len(vertices_m))
    samples = farthest_point_sampling(vertices_m, k, seed=seed)
    images = np.asarray(p2p_mn)[samples]
    solver_m, solver_n = solvers or heat_solvers(vertices_m, faces_m, vertices_n, faces_n)
    geo_m = np.stack([solver_m.compute_distance(int(v))[samples] for v in samples])
    geo_n = np.stack([solver_n.compute_distance(int(v))[images] for v in images])
    valid = ~np.eye(k, dtype=bool) & np.isfinite(geo_m) & np.isfinite(geo_n) & (geo_m > 0)
    if valid.sum() < k:
        return {"confidence": 0.0, "geodesic_scale": float("nan"), "distortion": float("inf"), "samples": k}
    scale = float(np.median(geo_n[valid] / geo_m[valid]))
    expected = scale * geo_m
    floor = 0.1 * float(np.median(expected[valid]))
    deviation = np.where(valid, np.abs(geo_n - expected) / (expected + floor), np.nan)
    per_sample = np.nanmedian(deviation, axis=1)
    return {
        "confidence": float(np.mean(per_sample <= tol)),
        "geodesic_scale": scale,
        "distortion": float(np.median(per_sample)),
        "samples": k,
    }


def user_map_confidence(part, full, p2p_user: np.ndarray, *, settings: Settings, names=("part", "full")) -> dict:
    """:func:`map_confidence` of a part -> full map given on the user's meshes (part, full: (vertices, faces)),
    on their clean copies (core.mesh.clean_mesh) as the matching saw them."""
    clean_m = clean_mesh(*part, names[0])
    clean_n = clean_mesh(*full, names[1])
    p2p = p2p_from_user(np.asarray(p2p_user, dtype=np.int64), clean_m, clean_n)
    return map_confidence(clean_m.vertices, clean_m.faces, clean_n.vertices, clean_n.faces, p2p,
                          n_samples=settings.partial_confidence_samples, tol=settings.partial_confidence_tol,
                          seed=settings.seed)


def confidence_verdict(info: dict, settings: Settings, name: str = "part") -> tuple[str, str]:
    """("ok" | "suspect" | "failed", reason) for a :func:`map_confidence` result: failed below
    Settings.partial_fail_confidence (the part is not matched: another object?), suspect below
    Settings.partial_suspect_confidence."""
    conf = info["confidence"]
    share = f"{100 * conf:.0f} % of {info['samples']} sample points keep their geodesic distances through the map"
    if conf < settings.partial_fail_confidence:
        return "failed", (f"{name}: could not be matched to the reference: only {share} (below "
                          f"{100 * settings.partial_fail_confidence:.0f} %; a scan of another object?)")
    if conf < settings.partial_suspect_confidence:
        return "suspect", (f"{name}: doubtful match: only {share} (below "
                           f"{100 * settings.partial_suspect_confidence:.0f} %); check it")
    return "ok", ""


# a target is taken for a partial scan when its boundary exceeds the reference's by this many sqrt(area): a plane cut
# of a generated partial scan adds at least 0.89 (core.synthetic, 48 scans), a half of Suzanne 2.5; full copies,
# remeshed and posed, differ from their reference by under 0.01, and a cap of 2 % of a sphere's area adds 0.5
DETECT_BOUNDARY_EXCESS = 0.5
# with a known unit (Settings.partial_scale), a target covering this share of the reference's area is partial; below
# the lower bound (Settings.partial_scale_min_area's default) the area says that the unit does not fit the target
DETECT_AREA_SHARE = (0.05, 0.9)


@dataclass(frozen=True)
class BoundaryFigures:
    """A mesh's total area and the length of its boundary (edges of one triangle), in the mesh's own units.

    ratio = boundary / sqrt(area) is scale-free: a scan in other units has the same ratio as in the reference's."""

    area: float
    boundary: float

    @property
    def ratio(self) -> float:
        return self.boundary / math.sqrt(self.area) if self.area > 0 else 0.0


def boundary_figures(vertices: np.ndarray, faces: np.ndarray, *, clean: bool = True) -> BoundaryFigures:
    """The BoundaryFigures of the mesh (vertices (N, 3), faces (F, 3)); with ``clean``, of its clean copy
    (core.mesh.clean_mesh: welded, the largest piece), as the matching sees it: an extra island (Suzanne's eyes)
    would add its own boundary and area. MeshError when the mesh cannot be used."""
    if clean:
        mesh = clean_mesh(vertices, faces)
        vertices, faces = mesh.vertices, mesh.faces
    V, F = np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    edges = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    boundary = unique[counts == 1]
    length = float(np.linalg.norm(V[boundary[:, 0]] - V[boundary[:, 1]], axis=1).sum())
    return BoundaryFigures(area=float(face_areas(V, F).sum()), boundary=length)


@dataclass(frozen=True)
class PartialDetection:
    """Whether a target looks like a partial scan of its reference, and the figures that say so.

    boundary_ratio, reference_ratio: boundary / sqrt(area) of the target and of the reference (BoundaryFigures.ratio);
    excess: their difference, what a cut or a hole adds (scale-free); area_share: the target's area against the
    reference's in the reference's units, when the target's unit is known (else None: a scan in mm has a million
    times the area); reason: one sentence for the user, naming the target."""

    partial: bool
    boundary_ratio: float
    reference_ratio: float
    area_share: float | None
    reason: str

    @property
    def excess(self) -> float:
        return self.boundary_ratio - self.reference_ratio

    def as_dict(self) -> dict:
        return {**dataclasses.asdict(self), "excess": self.excess}


def detect_partial(target, reference, *, scale: float | None = None, name: str = "target") -> PartialDetection:
    """Decide from the meshes alone whether `target` looks like a partial scan of `reference`, in any unit.

    target, reference: (vertices, faces) or their boundary_figures. A cut or a hole adds boundary, so the target is
    partial when its boundary / sqrt(area) exceeds the reference's by DETECT_BOUNDARY_EXCESS (the reference's own
    boundaries, eye sockets or an open neck, are in both). scale: the target's length unit per reference unit when
    it is known (Settings.partial_scale); then a target whose area is a share of the reference's within
    DETECT_AREA_SHARE is partial too (a scan whose holes were filled). A partial scan closed by hole filling in an
    unknown unit looks full.
    """
    figures_t = target if isinstance(target, BoundaryFigures) else boundary_figures(*target)
    figures_r = reference if isinstance(reference, BoundaryFigures) else boundary_figures(*reference)
    area_share = figures_t.area / (scale * scale) / figures_r.area if scale else None
    excess = figures_t.ratio - figures_r.ratio
    by_boundary = excess > DETECT_BOUNDARY_EXCESS
    by_area = area_share is not None and DETECT_AREA_SHARE[0] <= area_share < DETECT_AREA_SHARE[1]
    boundary = (f"its boundary is {figures_t.ratio:.2f} x sqrt(area) against the reference's {figures_r.ratio:.2f}")
    area = f"; it covers {100 * area_share:.0f} % of the reference's area" if area_share is not None else ""
    if by_boundary:
        reason = f"{name}: looks like a partial scan: {boundary} (a cut or holes){area}"
    elif by_area:
        reason = f"{name}: looks like a partial scan: it covers only {100 * area_share:.0f} % of the reference's area"
    else:
        reason = f"{name}: looks like a full shape: {boundary}{area}"
    return PartialDetection(bool(by_boundary or by_area), figures_t.ratio, figures_r.ratio, area_share, reason)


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


def match_partial(a, b, *, settings: Settings, names=("a", "b"), landmarks=None, reflect: bool = False) -> PairMaps:
    """Vertex maps between a part a and a full shape b (core.match_pair with partial=True).

    Chain: spectra; the part's scale (:func:`estimate_part_scale`; from there on the part is a copy divided by
    it, in b's units); SHOT with one absolute radius (from b's area) on both; the initial map part -> full
    (``settings.partial_init``: SHOT nearest neighbours; FSPM, falling back to descriptor_nn when it fails its
    sanity check; or descriptor_nn, SHOT nearest neighbours refined by partial ZoomOut); then
    ``settings.partial_refine``: "extrinsic" (RANSAC rigid alignment from the initial map's and SHOT's
    matches, ICP, spectral deformation, nearest vertices) or "spectral" (inversion full -> part and
    Bidirectional Partial ZoomOut). Returns PairMaps with covered_b and diagnostics (scale, its source and
    candidates, rank, slope, area ratio in b's units, initialiser, FSPM verdict, alignment inlier fraction, the
    map's confidence (:func:`map_confidence`) and verdict ("ok", "suspect" or "failed"; a warning says why). A
    part that cannot be matched at all raises PartialMatchError: no scale agrees with its descriptor matches
    (:func:`estimate_part_scale`).
    landmarks : optional ((l,) vertex ids on a, (l,) their partners on b), the user's ids: the part is matched as it
    is or as its mirror image, whichever they agree with, its RANSAC hypotheses hold them
    (core.partial_landmarks), and every map sends each landmark to its partner; ``diagnostics["orientation"]``
    says which. reflect : match the part's mirror image (e.g. two instances of which one is a mirror image).
    """
    timings: dict[str, float] = {}
    t = time.perf_counter()
    clean_a, spec_a = prepare_shape(a, names[0], settings, settings.partial_part_eigs)
    clean_b, spec_b = prepare_shape(b, names[1], settings, max(settings.partial_k_full, settings.fspm.k))
    Va, Fa, Vb, Fb = clean_a.vertices, clean_a.faces, clean_b.vertices, clean_b.faces
    if reflect:  # the mirror image has the same spectrum and vertex ids
        Va, Fa = reflected(Va, Fa)
    timings["spectra"] = time.perf_counter() - t
    warnings: list[str] = []

    t = time.perf_counter()
    radius = settings.shot_radius_rel * spec_b.scale
    tol = settings.partial_align_tol * spec_b.scale
    describe_settings = {"radius": radius, "n_bins": settings.shot_bins, "max_neighbors": settings.shot_max_neighbors}
    descr_b = describe(Vb, Fb, **describe_settings, name=names[1])
    t_scale = time.perf_counter()
    est = estimate_part_scale(
        Va, Fa, Vb, Fb, descr_b, area_m=spec_a.scale**2, area_n=spec_b.scale**2, radius=radius, tol=tol,
        settings=settings, name=names[0],
    )
    timings["scale"] = time.perf_counter() - t_scale
    if not est.consistent:
        best = max(est.candidates, key=lambda x: x[1])
        raise PartialMatchError(
            f"{names[0]}: could not be matched to {names[1]}: no scale of it agrees with its descriptor matches (at "
            f"best {best[1]:.0%} of them agree with one motion, at scale {best[0]:.3g}; a scan of another object?)"
        )
    if est.scale != 1.0:
        # a copy of the part in the full shape's units; the maps are vertex ids, so nothing else changes
        Va = Va / est.scale
        spec_a = dataclasses.replace(spec_a, scale=spec_a.scale / est.scale)
    descr_a = est.descriptors
    if descr_a is None:
        descr_a = describe(Va, Fa, **describe_settings, name=names[0])
    descr_nn = descriptor_map(descr_a, descr_b)
    steered = None
    if landmarks is not None:
        lm_a, lm_b = clean_a.from_user[landmarks[0]], clean_b.from_user[landmarks[1]]
        steered = steer_part(Va, Fa, descr_a, descr_nn, Vb, descr_b, est.samples, (lm_a, lm_b), tol=tol,
                             unit=spec_b.scale, settings=settings, describe_settings=describe_settings,
                             name=names[0])
        Va, Fa, descr_a, descr_nn = steered.vertices, steered.faces, steered.descriptors, steered.descr_nn
    timings["descriptors"] = time.perf_counter() - t - timings["scale"]

    t = time.perf_counter()
    diagnostics: dict = {
        "initialiser": settings.partial_init,
        "refinement": settings.partial_refine,
        "scale": est.scale,
        "scale_source": est.source,
        "scale_candidates": est.candidates,
        "scale_inliers": est.inlier_fraction,
    }
    if steered is not None or reflect:
        diagnostics["orientation"] = "reversing" if reflect != bool(steered and steered.reversing) else "preserving"
    if steered is not None:
        diagnostics.update(landmark_inliers=steered.inliers, landmarks_carried=steered.carried)
    if est.source not in ("unit", "given"):
        warnings.append(f"{names[0]}: in other units than {names[1]}: scale {est.scale:.4g} ({est.source}); "
                        "matched by a similarity (rotation, translation and that scale)")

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
            descr_a.dense(),
            descr_b.dense(),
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
    correction = settings.partial_refine == "extrinsic" and settings.partial_geodesic_anchors > 0
    # the correction and the confidence both measure geodesics on the same meshes: one factorization each
    solvers = heat_solvers(Va, Fa, Vb, Fb) if correction and settings.partial_confidence_samples > 0 else None
    if settings.partial_refine == "extrinsic":
        matches = [initial_ab] if settings.partial_init == "descriptor" else [initial_ab, descr_nn]
        reuse = settings.partial_init == "descriptor" and est.motion is not None
        motion = steered.motion if steered is not None else est.motion if reuse else None
        ext = extrinsic_with_settings(matches, (Va, Fa), (Vb, Fb), spec_a, spec_b, settings, samples=est.samples,
                                      motion=motion, solvers=solvers)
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
    if steered is not None:
        for p2p_ab, p2p_ba in ((initial_ab, initial_ba), (refined_ab, refined_ba)):
            p2p_ab[lm_a], p2p_ba[lm_b] = lm_b, lm_a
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
    if settings.partial_confidence_samples > 0:
        t = time.perf_counter()
        confidence = map_confidence(Va, Fa, Vb, Fb, refined_ab, n_samples=settings.partial_confidence_samples,
                                    tol=settings.partial_confidence_tol, seed=settings.seed, solvers=solvers)
        verdict, reason = confidence_verdict(confidence, settings, names[0])
        diagnostics.update(confidence=confidence["confidence"], confidence_info=confidence, verdict=verdict)
        if reason:
            warnings.append(reason)
        timings["confidence"] = time.perf_counter() - t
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
