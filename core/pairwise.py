"""Pairwise matching of two full shapes: spectra -> descriptors -> fitted functional map -> refinement.

``match_pair`` is the public entry point; its maps follow the API's direction rule: ``x_ab[q]`` is
the vertex of b matched to vertex q of a.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from .descriptors import hks, normalize_l2, wks
from .executor import tick
from .fmap import FitWeights, ShapeOperators, fit_functional_map, shape_operators
from .maps import p2p_from_fm
from .mesh import MeshReport
from .pairmaps import PairMaps, maps_to_user, prepare_shape
from .partial import match_partial
from .recovery import SearchIndex, search_index
from .sampling import farthest_point_sampling, sample_mass
from .settings import Settings
from .spectra import Spectrum
from .zoomout import bijective_vertex_maps, bijective_zoomout, zoomout


def shape_descriptors(spec: Spectrum, settings: Settings, landmarks: np.ndarray | None = None) -> np.ndarray:
    """Descriptors (N, p) of one unit-area shape, L2(A)-normalised, every ``descriptor_step``-th column kept.

    landmarks : optional (l,) vertex ids; each adds WKS-weighted landmark functions (dossier §3.1).
    """
    k = settings.descriptor_k or settings.fit_k
    evals, evecs = spec.evals[:k], spec.evecs[:, :k]
    signature = wks if settings.descriptor == "wks" else hks
    descr = signature(evals, evecs, settings.descriptor_energies)[:, :: settings.descriptor_step]
    if landmarks is not None and len(landmarks):
        descr = np.hstack([descr, landmark_descriptors(evals, evecs, landmarks, settings)])
    return normalize_l2(descr, spec.mass)


def landmark_descriptors(evals: np.ndarray, evecs: np.ndarray, landmarks: np.ndarray, settings: Settings) -> np.ndarray:
    """(N, l * e) functions sum_k g_e(lam_k) phi_k(l) phi_k(x): a band-limited bump around each landmark l."""
    keep = evals > 1e-5
    log_lam = np.log(evals[keep])
    n_bands = max(1, settings.descriptor_energies // (5 * settings.descriptor_step))
    sigma = 7.0 * (log_lam[-1] - log_lam[0]) / settings.descriptor_energies
    centres = np.linspace(log_lam[0] + 2 * sigma, log_lam[-1] - 2 * sigma, n_bands)
    gains = np.exp(-np.square(centres[:, None] - log_lam[None, :]) / (2 * sigma**2))  # (bands, k)
    phi = evecs[:, keep]
    # (N, k) * (bands, k) * (l, k) -> (N, l, bands)
    out = np.einsum("nk,bk,lk->nlb", phi, gains, phi[landmarks], optimize=True)
    return out.reshape(len(phi), -1)


def _check_landmarks(landmarks, n_a: int, n_b: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    if landmarks is None:
        return None, None
    lm = np.asarray(landmarks)
    if lm.ndim != 2 or lm.shape[1] != 2 or not np.issubdtype(lm.dtype, np.integer):
        raise ValueError(f"landmarks must be an (l, 2) integer array of (vertex on a, vertex on b), got {lm.shape}")
    if (lm[:, 0] < 0).any() or (lm[:, 0] >= n_a).any() or (lm[:, 1] < 0).any() or (lm[:, 1] >= n_b).any():
        raise ValueError(f"landmarks index vertices outside shape a ({n_a}) or shape b ({n_b})")
    return lm[:, 0], lm[:, 1]


@dataclass(frozen=True)
class PreparedShape:
    """One full shape ready to be matched: validated mesh, its MeshReport, spectrum, the fit's operators, the
    vertex samples ZoomOut queries from it (samples (s,) with their cell masses sample_weights (s,); None when it
    runs on every vertex) and its search index (core.recovery; None: searched exhaustively).

    A collection prepares each shape once and matches it against several others.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    report: MeshReport
    spectrum: Spectrum
    operators: ShapeOperators
    samples: np.ndarray | None = None
    sample_weights: np.ndarray | None = None
    search: SearchIndex | None = None


@dataclass(frozen=True)
class Sampling:
    """The vertex samples the iterations on a shape run on, and its search index.

    samples : (s,) farthest-point samples (Settings.zoomout_samples) or None for every vertex; weights : (s,) their
    cell masses (core.sampling.sample_mass) or None; search : the core.recovery.SearchIndex of their cells when the
    shape has more than Settings.search_budget vertices, else None (exhaustive searches).
    """

    samples: np.ndarray | None
    weights: np.ndarray | None
    search: SearchIndex | None


def shape_sampling(vertices: np.ndarray, faces: np.ndarray, mass: np.ndarray, settings: Settings) -> Sampling:
    """The Sampling of a shape (vertices (N, 3), faces (F, 3), vertex masses (N,)), computed once per shape."""
    samples = zoomout_samples(vertices, settings)
    if samples is None:
        return Sampling(None, None, None)
    large = settings.search_budget and len(vertices) > settings.search_budget
    return Sampling(samples, sample_mass(vertices, mass, samples),
                    search_index(vertices, faces, samples) if large else None)


def prepare_full_shape(
    vertices: np.ndarray,
    faces: np.ndarray,
    report: MeshReport,
    spec: Spectrum,
    settings: Settings,
    landmarks: np.ndarray | None = None,
    sampling: Sampling | None = None,
) -> PreparedShape:
    """Descriptors and reduced operators (basis size settings.fit_k) of a shape from prepare_shape, and ZoomOut's
    samples (``sampling``, when the caller computed them already)."""
    k = settings.fit_k
    descr = shape_descriptors(spec, settings, landmarks)
    tick("descriptors")
    ops = shape_operators(
        vertices, faces, spec.evals[:k], spec.evecs[:, :k], spec.mass, descr, orientation=settings.w_orient > 0
    )
    sampling = sampling or shape_sampling(vertices, faces, spec.mass, settings)
    return PreparedShape(report.name, vertices, faces, report, spec, ops, sampling.samples, sampling.weights,
                         sampling.search)


def match_pair(
    a, b, *, settings: Settings | None = None, landmarks=None, partial: bool = False, names=("a", "b")
) -> PairMaps:
    """Dense vertex maps in both directions between two shapes.

    a, b : (vertices (N, 3) float, faces (F, 3) int) in the user's units (for ``partial=True`` in one
    common unit: a is the part, b the full shape).
    landmarks : optional (l, 2) int array of corresponding vertex pairs (vertex on a, vertex on b); they steer the
    fit (full shapes: core.pairwise.match_prepared; a part: its orientation and rigid alignment,
    core.partial.match_partial) and every map sends each landmark to its partner.
    Returns PairMaps with initial_ab (N_a,), initial_ba (N_b,), refined_ab (N_a,), refined_ba (N_b,).
    """
    settings = settings or Settings()
    if partial:
        lm_a, lm_b = _check_landmarks(landmarks, len(a[0]), len(b[0]))
        steer = None if lm_a is None or not len(lm_a) else (lm_a, lm_b)
        return match_partial(a, b, settings=settings, names=names, landmarks=steer)
    t = time.perf_counter()
    clean_a, spec_a = prepare_shape(a, names[0], settings)
    clean_b, spec_b = prepare_shape(b, names[1], settings)
    lm_a, lm_b = _check_landmarks(landmarks, len(clean_a.from_user), len(clean_b.from_user))
    if lm_a is not None:  # the user's vertex ids, on the clean meshes
        lm_a, lm_b = clean_a.from_user[lm_a], clean_b.from_user[lm_b]
    timings = {"spectra": time.perf_counter() - t}

    t = time.perf_counter()
    prep_a = prepare_full_shape(clean_a.vertices, clean_a.faces, clean_a.report, spec_a, settings, lm_a)
    prep_b = prepare_full_shape(clean_b.vertices, clean_b.faces, clean_b.report, spec_b, settings, lm_b)
    timings["descriptors"] = time.perf_counter() - t
    maps = match_prepared(prep_a, prep_b, settings, landmarks=None if lm_a is None else (lm_a, lm_b))
    maps.timings = {**timings, **maps.timings}
    return maps_to_user(maps, clean_a, clean_b)


def match_prepared(
    a: PreparedShape, b: PreparedShape, settings: Settings, fm_start: np.ndarray | None = None, landmarks=None,
    both_orientations: bool = False,
) -> PairMaps:
    """match_pair on two prepared full shapes: fitted functional map, its vertex maps, refinement.

    fm_start (k_b, k_a): optional guess of the fitted map a -> b, e.g. composed through a third shape; the
    fit's optimum is the same, it is only reached in fewer iterations.
    landmarks : optional ((l,) vertex ids on a, (l,) their partners on b), the landmarks both shapes were
    prepared with (prepare_full_shape(..., landmarks)). The fit then tries both orientations and keeps the
    map that preserves the descriptors better: a mirrored shape (which only landmarks tell from its mirror
    image) needs the orientation-reversing map, which the orientation term otherwise rules out. Every map
    sends each landmark to its partner. both_orientations : try both without landmarks too (a pair of which one
    shape may be mirrored, e.g. matched to the reference with landmarks).
    """
    t = time.perf_counter()
    spec_a, spec_b = a.spectrum, b.spectrum
    weights = FitWeights(settings.w_descr, settings.w_lap, settings.w_dcomm, settings.w_orient)
    both = (landmarks is not None or both_orientations) and b.operators.orient_ops is not None
    reversals = (False, True) if both else (False,)
    fits = {}
    for reverse in reversals:
        ops_b = dataclasses.replace(b.operators, orient_ops=-b.operators.orient_ops) if reverse else b.operators
        # both constants are positive (sign convention) and of norm 1 on unit-area shapes
        # the fit's optimum does not depend on its start (its energy is quadratic), only its iteration count
        fm = fit_functional_map(a.operators, ops_b, weights, first_coefficient=1.0, lap_mask=settings.lap_mask,
                                start=fm_start)
        coefs_a, coefs_b = a.operators.descr_coefs, b.operators.descr_coefs
        fits[reverse] = (float(np.linalg.norm(fm @ coefs_a - coefs_b) / np.linalg.norm(coefs_b)), fm)
    reverse = min(fits, key=lambda r: fits[r][0])
    fm_ab = fits[reverse][1]
    fm_ba = fm_ab.T  # near-isometric pairs: the inverse of an orthogonal map is its transpose
    tick("functional map fitted")
    initial_ba = p2p_from_fm(fm_ab, spec_a.evecs, spec_b.evecs, search_1=a.search)
    tick("initial map one way")
    initial_ab = p2p_from_fm(fm_ba, spec_b.evecs, spec_a.evecs, search_1=b.search)
    tick("initial maps")
    timings = {"initial": time.perf_counter() - t}

    t = time.perf_counter()
    refined_ab, refined_ba = refine_pair(initial_ab, initial_ba, fm_ab, a, b, settings)
    timings["zoomout"] = time.perf_counter() - t
    diagnostics = {}
    if landmarks is not None:
        lm_a, lm_b = landmarks
        for p2p_ab, p2p_ba in ((initial_ab, initial_ba), (refined_ab, refined_ba)):
            p2p_ab[lm_a], p2p_ba[lm_b] = lm_b, lm_a
    if both:
        diagnostics = {"orientation": "reversing" if reverse else "preserving",
                       "descriptor_residual": {"reversing" if r else "preserving": e for r, (e, _) in fits.items()}}
    return PairMaps(
        initial_ab=initial_ab,
        initial_ba=initial_ba,
        refined_ab=refined_ab,
        refined_ba=refined_ba,
        fm_ab=fm_ab,
        reports=(a.report, b.report),
        timings=timings,
        diagnostics=diagnostics,
    )


def zoomout_samples(vertices: np.ndarray, settings: Settings) -> np.ndarray | None:
    """(s,) farthest-point samples the ZoomOut iterations run on, or None for all vertices."""
    if not settings.zoomout_samples or settings.zoomout_samples >= len(vertices):
        return None
    return farthest_point_sampling(vertices, settings.zoomout_samples, seed=settings.seed)


def refine_pair(
    p2p_ab: np.ndarray, p2p_ba: np.ndarray, fm_ab: np.ndarray, a: PreparedShape, b: PreparedShape, settings: Settings
) -> tuple[np.ndarray, np.ndarray]:
    """Refined (p2p_ab (N_a,), p2p_ba (N_b,)) by ZoomOut in each direction or by Bijective ZoomOut, from the initial
    maps p2p_ab (N_a,), p2p_ba (N_b,): the dense vertex maps of the fitted fm_ab^T and fm_ab (p2p_from_fm)."""
    k_final = settings.zoomout_k_final
    spec_a, spec_b = a.spectrum, b.spectrum
    if settings.refine == "bijective":
        # both shapes' samples, or dense unless both are subsampled
        return bijective_zoomout(
            p2p_ab,
            p2p_ba,
            spec_a.evecs,
            spec_b.evecs,
            spec_a.mass,
            spec_b.mass,
            k_init=fm_ab.shape[0],
            k_final=k_final,
            step=settings.zoomout_step,
            samples_1=a.samples,
            samples_2=b.samples,
            search_1=a.search,
            search_2=b.search,
        )
    # each direction queries the samples of the shape it maps from
    w_bij = settings.zoomout_bijective_final
    args = dict(k_final=k_final, step=settings.zoomout_step, dense_sizes=settings.zoomout_dense_sizes,
                dense=None if w_bij else True)
    # the initial maps are the vertex maps of fm_ab and fm_ab^T: ZoomOut's first (dense) size starts from them
    final_ab, refined_ba = zoomout(fm_ab, spec_a.evecs, spec_b.evecs, spec_b.mass, samples_2=b.samples,
                                   weights_2=b.sample_weights, search_1=a.search, p2p_21=p2p_ba, **args)
    final_ba, refined_ab = zoomout(fm_ab.T, spec_b.evecs, spec_a.evecs, spec_a.mass, samples_2=a.samples,
                                   weights_2=a.sample_weights, search_1=b.search, p2p_21=p2p_ab, **args)
    if w_bij:
        tick("ZoomOut done both ways")
        # both directions' last functional maps recover each vertex map (Bijective ZoomOut's last step)
        return bijective_vertex_maps(final_ab, final_ba, spec_a.evecs[:, :k_final], spec_b.evecs[:, :k_final], w_bij,
                                     search_1=a.search, search_2=b.search)
    return refined_ab, refined_ba
