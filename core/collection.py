"""Groupwise refinement of a collection with a region-of-interest focus: the seed paper's Algorithm 2.

``refine_collection`` runs the whole chain on a reference (shape 0, full, with the user's ROI) and its
instances: spectra -> pairwise maps on the network of paper Fig. 2 (or on the user's own initial maps)
-> ROI transfer -> localized manifold harmonics on every shape -> global and local functional maps ->
a consistent latent basis (CCLB) for each network -> vertex maps from the concatenated latent
embeddings (paper Eq. 7). Every vertex map follows the API's rule: ``(i, j)`` is from shape i to shape j
and ``vertex_map(i, j)[q]`` is the vertex of shape j matched to vertex q of shape i.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from .cclb import consistent_latent_basis, latent_embedding, latent_p2p
from .lmh import LocalHarmonics, auto_localized_harmonics, lmh_weights, localized_harmonics
from .maps import fm_from_p2p, invert_p2p, p2p_from_fm
from .mesh import CleanMesh, MeshError, MeshReport, face_areas, p2p_from_user, p2p_to_user
from .pairwise import PreparedShape, match_pair, match_prepared, prepare_full_shape, prepare_shape, zoomout_samples
from .partial import bidirectional_partial_zoomout, covered_vertices, extrinsic_with_settings
from .settings import Settings
from .spectra import Spectrum
from .zoomout import zoomout

STAGES = ("initial", "pairwise", "groupwise", "roi")
LAST_STAGES = ("pairwise", "groupwise", "roi")  # where refine_collection may stop
# the localized functional maps pull back through the vertices holding this share of their harmonics' mass
LOCAL_SUPPORT_SHARE = 0.999
# what a failing pair raises (bad geometry for the chain, a degenerate part, a solver breakdown): the pair is
# dropped and reported, the rest of the collection goes on
MATCH_ERRORS = (ValueError, np.linalg.LinAlgError, RuntimeError)


class Cancelled(Exception):
    """Raised by a progress callback to stop refine_collection; nothing is returned."""


class RoiError(ValueError):
    """Invalid region of interest; the message names the shape and the problem."""


@dataclass
class _Shape:
    """One validated shape in the groupwise step's common units.

    In a partial collection every shape is expressed in the units of the unit-area reference (its
    spectrum rescaled by ``ratio`` = area_i / area_0), so functional maps between parts and the full shape
    keep their slanted, norm-preserving structure; in a full collection ``ratio`` is 1 (unit area each).
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    report: MeshReport
    spectrum: Spectrum
    ratio: float

    @property
    def n(self) -> int:
        return len(self.vertices)

    def basis(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(evals (k,), evecs (N, k), mass (N,)) in the common units."""
        s = self.spectrum
        return s.evals[:k] / self.ratio, s.evecs[:, :k] / np.sqrt(self.ratio), s.mass * self.ratio


class _EdgeMaps:
    """The pairwise stage's vertex maps by directed edge (i, j), between the clean meshes.

    An edge that ZoomOut refined on vertex samples is kept as its final functional map C_ji and its vertex
    map on the samples: the dense vertex map costs a nearest-neighbour search over all vertices of both
    shapes (most of a subsampled ZoomOut's time), so it is recovered only where it is used (the ROI
    transfer's paths, the pairwise stage's answers), and the CCLB pulls bases back through the map on the
    samples (least squares, as the ZoomOut iterations themselves do).
    """

    def __init__(self):
        self._dense: dict[tuple[int, int], np.ndarray] = {}
        self._pending: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._sampled: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    def __setitem__(self, key, p2p_ij: np.ndarray) -> None:
        self._dense[key] = p2p_ij

    def add_sampled(self, key, fm_ji, evecs_j, evecs_i, samples_i, p2p_samples) -> None:
        """Edge i -> j as fm_ji (k, k) with the bases it maps (evecs_j (n_j, >=k), evecs_i (n_i, >=k)) and its
        vertex map on samples_i (s,): p2p_samples (s,) vertex ids on j."""
        self._pending[key] = (fm_ji, evecs_j, evecs_i)
        self._sampled[key] = (samples_i, p2p_samples)

    def __contains__(self, key) -> bool:
        return key in self._dense or key in self._pending

    def __iter__(self):
        return iter(sorted(set(self._dense) | set(self._pending)))

    def __len__(self) -> int:
        return len(set(self._dense) | set(self._pending))

    def __getitem__(self, key) -> np.ndarray:
        """(n_i,) the dense vertex map i -> j (recovered now if it was kept as a functional map)."""
        if key in self._pending:
            fm_ji, evecs_j, evecs_i = self._pending.pop(key)
            self._dense[key] = p2p_from_fm(fm_ji, evecs_j, evecs_i)
        return self._dense[key]

    def at(self, key, rows: np.ndarray) -> np.ndarray:
        """(r,) the vertex map i -> j at the vertices ``rows`` of i, without recovering it elsewhere."""
        if key in self._pending:
            fm_ji, evecs_j, evecs_i = self._pending[key]
            return p2p_from_fm(fm_ji, evecs_j, evecs_i[rows])
        return self[key][rows]

    def pullback(self, key, evecs_j: np.ndarray, evecs_i: np.ndarray, mass_i: np.ndarray) -> np.ndarray:
        """C_ji (k_i, k_j) = Phi_i^T A_i Phi_j[p2p_ij], or its least-squares form on the edge's samples
        (where they outnumber the coefficients to fit)."""
        samples_i, p2p_samples = self._sampled.get(key, ((), None))
        if len(samples_i) > evecs_i.shape[1]:
            return fm_from_p2p(p2p_samples, evecs_j, evecs_i[samples_i], None)
        return fm_from_p2p(self[key], evecs_j, evecs_i, mass_i)

    def renumbered(self, position: dict) -> _EdgeMaps:
        """The edges between refined shapes, keyed by their positions."""
        out = _EdgeMaps()
        for name in ("_dense", "_pending", "_sampled"):
            getattr(out, name).update(_renumbered(getattr(self, name), position))
        return out


@dataclass
class CollectionResult:
    """Vertex maps of every stage, the ROI on every shape and diagnostics.

    vertex_map(i, j, stage) -> (N_i,) int64 vertex ids on shape j. Stages: "initial" (the automatic or the
    user's initial maps), "pairwise" (ZoomOut or Bidirectional Partial ZoomOut of each edge), "groupwise"
    (CCLB on the global harmonics only, Huang et al. 2019) and "roi" (global and localized: the paper's
    method). "initial" and "pairwise" answer the network's edges and every pair with the reference on one
    side (composed along the network's shortest path where no edge joins them); "groupwise" and "roi"
    answer every pair. Each vertex map is computed when first asked for (one nearest-neighbour search
    over both shapes) and kept. A result of refine_collection(..., last_stage=s) answers the stages up
    to s.
    roi_mask(i) (N_i,) bool: the ROI on shape i that its localized harmonics were built on.
    roi_function(i) (N_i,) float in [0, 1]: the functional (low-pass) transfer of the reference's ROI.
    covered(i) (N_0,) bool or None: in a partial collection, the reference vertices with a counterpart on
    shape i.
    failed: {i: reason} for the instances that could not be refined (invalid mesh, or no successful match
    joining them to the reference); asking for their maps raises ValueError with the reason. The other
    shapes are refined without them.
    diagnostics: timings per stage, warnings, per-shape ROI area in the user's units, the LMH weights and
    their ROI mass, CCLB weights, cycle costs and latent column norms.
    """

    names: list[str]
    edges: list[tuple[int, int]]
    failed: dict[int, str]
    diagnostics: dict
    _order: list[int]
    _maps: dict[str, dict[tuple[int, int], np.ndarray] | _EdgeMaps]
    _roi_masks: list[np.ndarray]
    _roi_functions: list[np.ndarray]
    _covered: list[np.ndarray | None]
    _embeddings: dict[str, list[np.ndarray]]
    _cleans: list[CleanMesh]
    _paths: dict[tuple[int, int], list[int]] = field(default_factory=dict)
    _last_stage: str = "roi"

    @property
    def n_shapes(self) -> int:
        return len(self.names)

    def _check_shape(self, i) -> int:
        """The position of shape i in the refined arrays (failed shapes are left out of them)."""
        if not isinstance(i, (int, np.integer)) or not 0 <= i < self.n_shapes:
            raise IndexError(f"shape index must be an integer in [0, {self.n_shapes}), got {i!r}")
        if int(i) in self.failed:
            raise ValueError(f"{self.names[i]} was not refined: {self.failed[int(i)]}")
        return self._order.index(int(i))

    def vertex_map(self, i: int, j: int, stage: str = "roi") -> np.ndarray:
        """(N_i,) int64: the vertex of shape j matched to each vertex of shape i at ``stage``."""
        i, j = self._check_shape(i), self._check_shape(j)
        if stage not in STAGES:
            raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
        if STAGES.index(stage) > STAGES.index(self._last_stage):
            raise ValueError(f"stage {stage!r} was not computed: refine_collection ran with "
                             f"last_stage={self._last_stage!r}")
        if i == j:
            return np.arange(len(self._cleans[i].from_user), dtype=np.int64)
        return p2p_to_user(self._clean_map(i, j, stage), self._cleans[i], self._cleans[j])

    def _clean_map(self, i: int, j: int, stage: str) -> np.ndarray:
        """(n_i,) the vertex map i -> j between the clean meshes."""
        maps = self._maps[stage]
        if (i, j) in maps:
            return maps[(i, j)]
        if stage in self._embeddings:
            emb = self._embeddings[stage]
            maps[(i, j)] = latent_p2p(emb[i], emb[j])
            return maps[(i, j)]
        if 0 not in (i, j):
            name_i, name_j = self.names[self._order[i]], self.names[self._order[j]]
            raise ValueError(
                f"stage {stage!r} answers the network's edges and pairs with the reference only; "
                f"({name_i} -> {name_j}) is neither: use 'groupwise' or 'roi'"
            )
        if (i, j) not in self._paths:
            name_i, name_j = self.names[self._order[i]], self.names[self._order[j]]
            raise ValueError(f"stage {stage!r}: the network has no vertex maps leading from {name_i} to {name_j}; "
                             "use 'groupwise' or 'roi'")
        image = _compose(maps, self._paths[(i, j)], len(self._cleans[i].vertices))
        maps[(i, j)] = image
        return image

    def _check_roi(self, i) -> int:
        p = self._check_shape(i)
        if p >= len(self._roi_masks):
            raise ValueError(f"the ROI was not carried to {self.names[i]}: refine_collection ran with "
                             f"last_stage={self._last_stage!r} (the ROI transfer belongs to the 'roi' stage)")
        return p

    def roi_mask(self, i: int) -> np.ndarray:
        p = self._check_roi(i)
        clean = self._cleans[p]
        return self._roi_masks[p][clean.from_user] & clean.represented

    def roi_function(self, i: int) -> np.ndarray:
        p = self._check_roi(i)
        clean = self._cleans[p]
        return np.where(clean.represented, self._roi_functions[p][clean.from_user], 0.0)

    def covered(self, i: int) -> np.ndarray | None:
        covered, reference = self._covered[self._check_shape(i)], self._cleans[0]
        return None if covered is None else covered[reference.from_user] & reference.represented


def refine_collection(
    shapes,
    roi_faces,
    *,
    partial: bool = False,
    initial_maps: dict | None = None,
    settings: Settings | None = None,
    progress=None,
    names=None,
    last_stage: str = "roi",
) -> CollectionResult:
    """Refine dense correspondences across a collection, most accurately on the reference's ROI.

    shapes : list of (vertices (N_i, 3), faces (F_i, 3)); shapes[0] is the reference (full). With
      ``partial=True`` the instances may be partial scans, all in the reference's length unit.
    roi_faces : (f,) int face ids on shapes[0].
    initial_maps : optional {(i, j): (N_i,) int vertex ids on shape j}; replaces the automatic initial maps,
      and its keys define the network (a connected graph containing the reference).
    progress : optional callable(fraction in [0, 1], message); raising Cancelled inside it stops the run.
    names : optional list of shape names for messages (default "shape 0 (reference)", "shape 1", ...).
    last_stage : "roi" (everything), "groupwise" (stop after the global CCLB: no ROI transfer, no localized
      harmonics) or "pairwise" (stop after the pairwise maps).
    Returns a CollectionResult.
    """
    settings = settings or Settings()
    if last_stage not in LAST_STAGES:
        raise ValueError(f"last_stage must be one of {LAST_STAGES}, got {last_stage!r}")
    report = _Progress(progress)
    if not isinstance(shapes, (list, tuple)) or len(shapes) < 2:
        raise ValueError("refine_collection needs a list of at least two (vertices, faces) shapes: a reference "
                         "and one instance")
    n = len(shapes)
    names = _shape_names(names, n)
    timings: dict[str, float] = {}
    warnings: list[str] = []

    t = time.perf_counter()
    prepared, failed = {}, {}
    for i, shape in enumerate(shapes):
        report(0.15 * i / n, f"spectrum of {names[i]}")
        n_eigs = settings.partial_part_eigs if partial and i > 0 else settings.n_eigs
        try:
            prepared[i] = prepare_shape(shape, names[i], settings, max(n_eigs, settings.n_eigs))
        except MeshError as exc:
            if i == 0:
                raise  # without the reference there is nothing to refine
            failed[i] = str(exc)
            continue
        warnings.extend(prepared[i][0].notes)
    area_0 = prepared[0][1].scale ** 2
    members = {
        i: _Shape(names[i], c.vertices, c.faces, c.report, spec, (spec.scale**2 / area_0) if partial else 1.0)
        for i, (c, spec) in prepared.items()
    }
    cleans = {i: c for i, (c, _) in prepared.items()}
    roi_0 = _reference_roi(roi_faces, members[0], cleans[0])
    timings["spectra"] = time.perf_counter() - t

    t = time.perf_counter()
    if initial_maps is None:
        edges = [(i, j) for i, j in network_edges(n) if i in members and j in members]
        initial, refined, covered = _match_network(members, edges, partial, settings, report, warnings)
    else:
        initial = _check_initial_maps(initial_maps, members, cleans, n, failed, warnings)
        refined, covered = _refine_given(initial, members, partial, settings, report, warnings)
    timings["pairwise"] = time.perf_counter() - t
    for i in sorted(set(members) - _reaching(list(refined), 0)):
        failed[i] = "no successful vertex map joins it to the reference (see the warnings)"
    if len(failed) == n - 1:
        raise ValueError("no instance could be refined: " + "; ".join(f"{names[i]}: {r}" for i, r in failed.items()))
    # from here on shapes are numbered by position among those refined
    order = [i for i in range(n) if i not in failed]
    position = {i: p for p, i in enumerate(order)}
    members = [members[i] for i in order]
    cleans = [cleans[i] for i in order]
    names_in = [names[i] for i in order]
    initial, refined = _renumbered(initial, position), refined.renumbered(position)
    covered = {position[i]: c for i, c in covered.items() if i in position}
    edges = sorted(refined)
    paths = _reference_paths(edges, len(order))
    n = len(order)

    roi_masks, roi_functions, local, shape_diag = [roi_0], [roi_0.astype(np.float64)], [], []
    if last_stage == "roi":
        t = time.perf_counter()
        report(0.75, "ROI transfer")
        roi_masks, roi_functions = _transfer_roi(roi_0, members, refined, paths, settings, warnings, names_in)
        timings["roi_transfer"] = time.perf_counter() - t

        t = time.perf_counter()
        for i, member in enumerate(members):
            report(0.78 + 0.1 * i / n, f"localized harmonics on {names_in[i]}")
            k_global = _band_size(member, members[0], settings.cclb_k)
            harmonics, info = _local_harmonics(member, roi_masks[i], settings, k_global)
            warnings.extend(info.pop("warnings"))
            local.append(harmonics)
            info["roi_area"] = float(face_areas(member.vertices, member.faces)[_faces_inside(member.faces,
                                                                                              roi_masks[i])].sum())
            info["roi_vertices"] = int(roi_masks[i].sum())
            if covered.get(i) is not None:
                fraction = float((covered[i] & roi_0).sum() / roi_0.sum())
                info["roi_covered_fraction"] = fraction
                if fraction < 0.5:
                    warnings.append(f"{names_in[i]}: this scan covers only {100 * fraction:.0f} % of the ROI")
            shape_diag.append(info)
        timings["lmh"] = time.perf_counter() - t

    embeddings, global_cclb, local_cclb = {}, None, None
    if last_stage != "pairwise":
        t = time.perf_counter()
        report(0.9, "consistent latent bases")
        k = settings.cclb_k
        bases = [m.basis(k) for m in members]
        network = _network_edges(refined, members, partial)
        fms_global = {(j, i): refined.pullback((i, j), bases[j][1], bases[i][1], bases[i][2]) for i, j in network}
        global_cclb = consistent_latent_basis(fms_global, [b[0] for b in bases], settings.cclb_m,
                                              weights=settings.cycle_weights)
        embeddings["groupwise"] = [latent_embedding(b[1], y) for b, y in zip(bases, global_cclb.Y, strict=True)]
        if last_stage == "roi":
            with_roi = [i for i in range(n) if local[i] is not None]
            local_edges = [(i, j) for i, j in network if i in with_roi and j in with_roi]
            embeddings["roi"], local_cclb = _local_embeddings(members, local, with_roi, local_edges, refined,
                                                              embeddings["groupwise"], settings, warnings)
        timings["cclb"] = time.perf_counter() - t
    report(1.0, "done")

    diagnostics = {
        "timings": timings,
        "warnings": warnings,
        "failed": {names[i]: reason for i, reason in failed.items()},
        "shapes": shape_diag,
        "global_cclb": None if global_cclb is None else _cclb_diagnostics(global_cclb),
        "local_cclb": None if local_cclb is None else _cclb_diagnostics(local_cclb),
        "settings": settings.as_dict(),
        "last_stage": last_stage,
    }
    return CollectionResult(
        names=names,
        edges=[(order[i], order[j]) for i, j in edges],
        failed=failed,
        diagnostics=diagnostics,
        _order=order,
        _maps={"initial": dict(initial), "pairwise": refined, "groupwise": {}, "roi": {}},
        _roi_masks=roi_masks,
        _roi_functions=roi_functions,
        _covered=[None] + [covered.get(i) for i in range(1, n)],
        _embeddings=embeddings,
        _cleans=cleans,
        _paths=paths,
        _last_stage=last_stage,
    )


def _transfer_roi(roi_0, members, refined, paths, settings, warnings, names):
    """([(N_i,) bool ROI masks], [(N_i,) float functional transfers]) of the reference's ROI on every shape
    (dossier §11): pointwise through the maps composed along the network's paths to the reference, or
    the functional transfer thresholded at 1/2 (Settings.roi_transfer; also where the pointwise one is empty)."""
    masks, functions = [roi_0], [roi_0.astype(np.float64)]
    for i in range(1, len(members)):
        to_ref = _compose(refined, paths[(i, 0)], members[i].n)
        functions.append(_functional_transfer(roi_0, members[0], members[i], to_ref, settings.cclb_k))
        mask = roi_0[to_ref] if settings.roi_transfer == "pointwise" else functions[i] >= 0.5
        if not mask.any() and functions[i].max() >= 0.5:
            warnings.append(f"{names[i]}: the pointwise ROI transfer is empty; used the functional transfer")
            mask = functions[i] >= 0.5
        masks.append(mask)
    return masks, functions


class _Progress:
    """Calls the user's progress callback; a Cancelled it raises propagates untouched."""

    def __init__(self, callback):
        if callback is not None and not callable(callback):
            raise TypeError(f"progress must be callable(fraction, message), got {type(callback).__name__}")
        self.callback = callback

    def __call__(self, fraction: float, message: str) -> None:
        if self.callback is not None:
            self.callback(float(min(max(fraction, 0.0), 1.0)), message)


def _shape_names(names, n: int) -> list[str]:
    if names is None:
        return ["shape 0 (reference)"] + [f"shape {i}" for i in range(1, n)]
    names = [str(x) for x in names]
    if len(names) != n:
        raise ValueError(f"names: expected {n} names, one per shape, got {len(names)}")
    return names


def network_edges(n: int) -> list[tuple[int, int]]:
    """The network of paper Fig. 2 as directed vertex-map edges: reference <-> every instance and
    consecutive instances, both directions."""
    star = [(0, i) for i in range(1, n)] + [(i, 0) for i in range(1, n)]
    chain = [(i, i + 1) for i in range(1, n - 1)] + [(i + 1, i) for i in range(1, n - 1)]
    return sorted(star + chain)


def _reference_roi(roi_faces, reference: _Shape, clean: CleanMesh) -> np.ndarray:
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


def _faces_inside(faces: np.ndarray, mask: np.ndarray) -> np.ndarray:
    return mask[faces].all(axis=1)


def _match_network(members, edges, partial, settings, report, warnings):
    """Initial and refined vertex maps on every edge with match_pair's chain, one fit per unordered pair.

    Full shapes are prepared once (descriptors and the fit's operators) and matched pair by pair. In a
    partial collection the reference is the full shape of its pairs; of two instances the paper takes S_i
    as full and S_{i+1} as the part, we take the one of smaller area as the part (FSPM assumes the part is
    contained in the full shape, and a later scan can cover more); two instances whose coverages of the
    reference are not nested (Settings.partial_containment) are not matched directly.
    """
    pairs = sorted({(min(i, j), max(i, j)) for i, j in edges})  # the reference's pairs first
    initial, refined, covered = {}, _EdgeMaps(), {}
    ready: dict[int, PreparedShape] = {}
    fm_to_ref: dict[int, np.ndarray] = {}  # fitted fm_x0 of the reference's pairs
    for count, (i, j) in enumerate(pairs):
        report(0.15 + 0.6 * count / len(pairs), f"pairwise maps {members[j].name} <-> {members[i].name}")
        a, b = _part_and_full(members, i, j) if partial else (j, i)
        if partial and a in covered and b in covered:
            mass_0 = members[0].spectrum.mass
            inside = float(mass_0[covered[a] & covered[b]].sum() / mass_0[covered[a]].sum())
            if inside < settings.partial_containment:
                warnings.append(f"{members[a].name} <-> {members[b].name} not matched directly: only "
                                f"{100 * inside:.0f} % of {members[a].name} lies on {members[b].name} (partial "
                                "matching needs the part inside the other shape); they are joined through the "
                                "reference")
                continue
        try:
            if partial:
                # the clean meshes: cleaning them again is the identity, so the maps stay on clean vertices
                pm = match_pair((members[a].vertices, members[a].faces), (members[b].vertices, members[b].faces),
                                settings=settings, partial=True, names=(members[a].name, members[b].name))
            else:
                for x in (a, b):
                    if x not in ready:
                        m = members[x]
                        ready[x] = prepare_full_shape(m.vertices, m.faces, m.report, m.spectrum, settings)
                # a -> 0 -> b, with fm_0b ~ fm_b0^T (near-isometric): the fit of an instance pair starts there
                start = fm_to_ref[b].T @ fm_to_ref[a] if a in fm_to_ref and b in fm_to_ref else None
                pm = match_prepared(ready[a], ready[b], settings, fm_start=start)
                if b == 0:
                    fm_to_ref[a] = pm.fm_ab
        except MATCH_ERRORS as exc:
            warnings.append(f"matching {members[a].name} <-> {members[b].name} failed: {exc}")
            continue
        warnings.extend(w for w in pm.warnings if w not in warnings)
        if partial and b == 0:
            covered[a] = pm.covered_b
        initial[(a, b)], initial[(b, a)] = pm.initial_ab, pm.initial_ba
        refined[(a, b)], refined[(b, a)] = pm.refined_ab, pm.refined_ba
    return initial, refined, covered


def _check_initial_maps(initial_maps, members, cleans, n, failed, warnings) -> dict[tuple[int, int], np.ndarray]:
    """The user's maps {(i, j): (N_user_i,) user vertex ids on j}, checked, as maps between the clean meshes
    (members, cleans: {i: ...} of the shapes that were prepared; maps touching a failed shape are dropped)."""
    if not isinstance(initial_maps, dict) or not initial_maps:
        raise ValueError("initial_maps must be a non-empty dict {(i, j): vertex ids on shape j, one per vertex of i}")
    out = {}
    for key, value in initial_maps.items():
        if not (isinstance(key, tuple) and len(key) == 2 and all(isinstance(x, (int, np.integer)) for x in key)):
            raise ValueError(f"initial_maps: keys must be (i, j) shape index pairs, got {key!r}")
        i, j = int(key[0]), int(key[1])
        if not (0 <= i < n and 0 <= j < n) or i == j:
            raise ValueError(f"initial_maps: key {key} must name two different shapes in [0, {n})")
        if i in failed or j in failed:
            warnings.append(f"initial_maps[{key}] is not used: shape {i if i in failed else j} failed")
            continue
        p2p = np.asarray(value)
        n_i, n_j = len(cleans[i].from_user), len(cleans[j].from_user)
        if p2p.shape != (n_i,) or not np.issubdtype(p2p.dtype, np.integer):
            raise ValueError(
                f"initial_maps[{key}]: expected ({n_i},) integers (a vertex of {members[j].name} for each "
                f"vertex of {members[i].name}), got {p2p.dtype} {p2p.shape}"
            )
        if p2p.min() < 0 or p2p.max() >= n_j:
            raise ValueError(f"initial_maps[{key}]: vertex ids must lie in [0, {n_j}) ({members[j].name})")
        out[(i, j)] = p2p_from_user(p2p.astype(np.int64), cleans[i], cleans[j])
    # connected when maps are taken in either direction
    joined = _reaching(list(out) + [(j, i) for i, j in out], 0)
    missing = [members[i].name for i in sorted(set(members) - joined)]
    if missing:
        raise ValueError(f"initial_maps: the network does not connect {', '.join(missing)} to the reference")
    return out


def _refine_given(initial, members, partial, settings, report, warnings):
    """Pairwise refinement of the user's maps: ZoomOut per edge (full shapes); per partial pair (the smaller
    shape is the part; a missing direction is the inversion) the extrinsic refinement or Bidirectional
    Partial ZoomOut (Settings.partial_refine)."""
    refined, covered = _EdgeMaps(), {}
    if not partial:
        k0, k_final = settings.zoomout_k_init, settings.zoomout_k_final
        samples = {i: zoomout_samples(m.vertices, settings) for i, m in members.items()}
        for count, (i, j) in enumerate(sorted(initial)):
            report(0.15 + 0.6 * count / len(initial), f"ZoomOut {members[i].name} -> {members[j].name}")
            spec_i, spec_j = members[i].spectrum, members[j].spectrum
            fm_ji = fm_from_p2p(initial[(i, j)], spec_j.evecs[:, :k0], spec_i.evecs[:, :k0], spec_i.mass)
            # zoomout runs dense unless both shapes are subsampled
            fm_ji, p2p_ij = zoomout(fm_ji, spec_j.evecs, spec_i.evecs, spec_i.mass, k_final=k_final,
                                    step=settings.zoomout_step, samples_1=samples[j], samples_2=samples[i],
                                    dense=False)
            if samples[i] is None or samples[j] is None:
                refined[(i, j)] = p2p_ij
            else:
                refined.add_sampled((i, j), fm_ji, spec_j.evecs[:, :k_final], spec_i.evecs[:, :k_final], samples[i],
                                    p2p_ij)
        return refined, covered
    pairs = sorted({(min(i, j), max(i, j)) for i, j in initial})
    for count, (a, b) in enumerate(pairs):
        m, f = _part_and_full(members, a, b)
        report(0.15 + 0.6 * count / len(pairs), f"partial refinement {members[m].name} <-> {members[f].name}")
        p2p_mf = initial.get((m, f))
        p2p_fm = initial.get((f, m))
        # a missing direction starts from the inversion (paper §3.1), recorded as that edge's initial map
        if p2p_mf is None:
            p2p_mf = initial[(m, f)] = invert_p2p(p2p_fm, members[m].n, fill=settings.inversion_fill,
                                                  seed=settings.seed)[0]
        if p2p_fm is None:
            p2p_fm = initial[(f, m)] = invert_p2p(p2p_mf, members[f].n, fill=settings.inversion_fill,
                                                  vertices_i=members[f].vertices, seed=settings.seed)[0]
        part, full = members[m], members[f]
        try:
            if settings.partial_refine == "extrinsic":
                # the user's part -> full matches (given or inverted) seed the rigid alignment
                result = extrinsic_with_settings([p2p_mf], (part.vertices, part.faces), (full.vertices, full.faces),
                                                 part.spectrum, full.spectrum, settings)
            else:
                result = bidirectional_partial_zoomout(p2p_mf, p2p_fm, part.spectrum, full.spectrum,
                                                       k_full=settings.partial_k_full, n_iter=settings.partial_iters,
                                                       k_init=settings.partial_k_init)
        except MATCH_ERRORS as exc:
            warnings.append(f"refining {members[m].name} <-> {members[f].name} failed: {exc}")
            continue
        refined[(m, f)], refined[(f, m)] = result.p2p_mn, result.p2p_nm
        if f == 0:
            covered[m] = covered_vertices(result.p2p_mn, members[0].vertices, members[0].faces)
    return refined, covered


def _part_and_full(members, i: int, j: int) -> tuple[int, int]:
    """(part, full) of a partial pair: the reference is always full, otherwise the smaller shape is the part."""
    if 0 in (i, j):
        return (j, i) if i == 0 else (i, j)
    return (i, j) if members[i].spectrum.scale < members[j].spectrum.scale else (j, i)


def _renumbered(maps: dict, position: dict) -> dict:
    """The maps between refined shapes, keyed by their positions."""
    return {(position[i], position[j]): m for (i, j), m in maps.items() if i in position and j in position}


def _reaching(edges, target: int) -> set[int]:
    """Shapes with a directed path of vertex maps to ``target`` (what carrying the ROI over needs)."""
    incoming: dict[int, list[int]] = {}
    for i, j in edges:
        incoming.setdefault(j, []).append(i)
    seen, todo = {target}, [target]
    while todo:
        for a in incoming.get(todo.pop(), []):
            if a not in seen:
                seen.add(a)
                todo.append(a)
    return seen


def _reference_paths(edges, n: int) -> dict[tuple[int, int], list[int]]:
    """Shortest directed paths i -> 0 and 0 -> i through the network's vertex maps (breadth first)."""
    forward = {i: [] for i in range(n)}
    backward = {i: [] for i in range(n)}
    for i, j in edges:
        forward[i].append(j)
        backward[j].append(i)
    paths = {}
    for start, adjacent, to_key in ((0, forward, lambda i: (0, i)), (0, backward, lambda i: (i, 0))):
        parent = {start: None}
        queue = deque([start])
        while queue:
            a = queue.popleft()
            for b in sorted(adjacent[a]):
                if b not in parent:
                    parent[b] = a
                    queue.append(b)
        for i in range(1, n):
            if i not in parent:
                continue  # e.g. a user network of maps into the reference only: no path 0 -> i
            chain = [i]
            while chain[-1] != start:
                chain.append(parent[chain[-1]])
            # forward search: chain runs i <- ... <- 0, the path 0 -> i is its reverse
            paths[to_key(i)] = chain[::-1] if adjacent is forward else chain
    return paths


def _compose(maps, path: list[int], n_start: int) -> np.ndarray:
    image = np.arange(n_start, dtype=np.int64)
    for a, b in zip(path[:-1], path[1:], strict=True):
        image = maps[(a, b)][image]
    return image


def _functional_transfer(roi_0, reference: _Shape, member: _Shape, p2p_i0: np.ndarray, k: int) -> np.ndarray:
    """(N_i,) u_i = Phi_i C_0i Phi_0^T A_0 u_0 clipped to [0, 1], with C_0i pulled back by p2p_i0 (dossier §11)."""
    _, phi_0, mass_0 = reference.basis(k)
    _, phi_i, mass_i = member.basis(k)
    fm_0i = fm_from_p2p(p2p_i0, phi_0, phi_i, mass_i)
    return np.clip(phi_i @ (fm_0i @ (phi_0.T @ (mass_0 * roi_0))), 0.0, 1.0)


def _band_size(member: _Shape, reference: _Shape, k: int) -> int:
    """How many of a shape's global harmonics share the band of the reference's first k: all k on a full
    shape; on a part, those whose eigenvalue (in the reference's units) is at most the reference's k-th,
    since a part's eigenvalues grow like 1 / its area (Weyl) and its first k reach higher frequencies."""
    if member.ratio == 1.0:
        return k
    lam = member.spectrum.evals[:k] / member.ratio
    return int(np.clip(np.searchsorted(lam, reference.spectrum.evals[k - 1], side="right"), 1, k))


def _local_harmonics(member: _Shape, roi: np.ndarray, settings: Settings, k: int) -> tuple[LocalHarmonics | None,
                                                                                            dict]:
    """Localized harmonics on one shape's ROI, complementing its first k global harmonics (_band_size: on a
    part fewer than settings.cclb_k, so that its localized functions span the reference's band), in the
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


def _network_edges(refined, members, partial: bool) -> list[tuple[int, int]]:
    """The vertex-map edges the CCLB networks are built from. In a partial collection only part -> full
    maps: a map from the full shape into a part is arbitrary where the part has no counterpart, and the
    functional map it pulls back (part -> full) would tie the latent functions there to noise."""
    return [(i, j) for i, j in refined if not partial or _part_and_full(members, i, j)[0] == i]


def _support(psi: np.ndarray, mass: np.ndarray, share: float = LOCAL_SUPPORT_SHARE) -> np.ndarray:
    """Sorted vertex ids holding ``share`` of the total mass sum_k A psi_k^2 of localized harmonics (N, K')."""
    weight = mass * np.einsum("nk,nk->n", psi, psi)
    order = np.argsort(weight)[::-1]
    count = int(np.searchsorted(np.cumsum(weight[order]), share * weight.sum())) + 1
    return np.sort(order[: min(count, len(order))])


def _local_embeddings(members, local, with_roi, local_edges, refined, emb_global, settings, warnings):
    """([Phi_i Y_i, beta Psi_i Z_i] per shape, the local CCLB): shapes without ROI get a zero local block
    (all of them lies outside the ROI); with fewer than two ROI shapes the local block is dropped."""
    if len(with_roi) < 2 or not local_edges:
        warnings.append("fewer than two shapes hold the ROI: the 'roi' stage equals 'groupwise'")
        return emb_global, None
    index = {i: a for a, i in enumerate(with_roi)}
    psi, nus = {}, {}
    for i in with_roi:
        ratio = members[i].ratio
        psi[i] = local[i].evecs / np.sqrt(ratio)
        nus[i] = local[i].evals / ratio
    k_local = min(p.shape[1] for p in psi.values())
    m_local = min(settings.lmh_m, k_local)
    masses = {i: members[i].spectrum.mass * members[i].ratio for i in with_roi}
    # C_ji = Psi_i^T A_i Psi_j[p2p_ij] needs the map only where Psi_i lives (the ROI and a thin margin)
    rows = {i: _support(psi[i][:, :k_local], masses[i]) for i in with_roi}
    fms = {
        (index[j], index[i]): fm_from_p2p(refined.at((i, j), rows[i]), psi[j][:, :k_local],
                                          psi[i][rows[i], :k_local], masses[i][rows[i]])
        for i, j in local_edges
    }
    cclb = consistent_latent_basis(fms, [nus[i][:k_local] for i in with_roi], m_local,
                                   weights=settings.cycle_weights)
    out = []
    for i, emb in enumerate(emb_global):
        if i in index:
            block = latent_embedding(psi[i][:, :k_local], cclb.Y[index[i]])
        else:
            block = np.zeros((len(emb), m_local))
        out.append(np.hstack([emb, settings.latent_beta * block]))
    return out, cclb


def _cclb_diagnostics(cclb) -> dict:
    norms = np.asarray(cclb.column_norms)
    return {
        "nu": np.asarray(cclb.nu).tolist(),
        "W_evals": np.asarray(cclb.W_evals).tolist(),
        "column_norm_min": norms.min(axis=0).tolist(),
        "column_norm_max": norms.max(axis=0).tolist(),
        "weights": {f"{i}->{j}": float(w) for (i, j), w in cclb.weights.items()},
        "cycle_costs": {"->".join(map(str, c)): float(v) for c, v in cclb.cycle_costs.items()},
    }


__all__ = ["Cancelled", "CollectionResult", "RoiError", "STAGES", "network_edges", "refine_collection"]
