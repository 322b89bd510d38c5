"""The pairwise stage of a collection: its network of directed vertex-map edges and the maps on them.

The network is the one of paper Fig. 2 (reference <-> every instance, consecutive instances) or the keys of
the user's initial maps. Each edge's initial map comes from match_pair's chain (full shapes prepared once;
partial pairs with the smaller shape as the part, nested scans only) or from the user, and is refined by
ZoomOut or, for partial pairs, by the extrinsic refinement or Bidirectional Partial ZoomOut. ``EdgeMaps``
holds the refined maps, keeping ZoomOut's edges as functional maps until a dense vertex map is asked for.
Shapes enter as ``Member``s: validated meshes with their spectra in the collection's common units.
"""

from __future__ import annotations

import json
from collections import deque
from dataclasses import dataclass

import numpy as np

from .diskcache import content_key
from .executor import Failure, Task
from .maps import fm_from_p2p, invert_p2p, p2p_from_fm
from .mesh import MeshReport, p2p_from_user
from .pairwise import PairMaps, PreparedShape, Sampling, match_prepared, prepare_full_shape
from .partial import bidirectional_partial_zoomout, covered_vertices, extrinsic_with_settings, match_partial
from .settings import Settings
from .spectra import SPECTRUM_VERSION, Spectrum
from .zoomout import zoomout

# what a failing pair raises (bad geometry for the chain, a degenerate part, a solver breakdown): the pair is
# dropped and reported, the rest of the collection goes on
MATCH_ERRORS = (ValueError, np.linalg.LinAlgError, RuntimeError)


@dataclass
class Member:
    """One validated shape in the groupwise step's common units.

    In a partial collection every shape is expressed in the units of the unit-area reference (its
    spectrum rescaled by ``ratio`` = area_i / area_0), so functional maps between parts and the full shape
    keep their slanted, norm-preserving structure; in a full collection ``ratio`` is 1 (unit area each).
    ``sampling`` : the shape's vertex samples and search index (core.pairwise.shape_sampling).
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    report: MeshReport
    spectrum: Spectrum
    ratio: float
    sampling: Sampling | None = None

    @property
    def n(self) -> int:
        return len(self.vertices)

    def basis(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(evals (k,), evecs (N, k), mass (N,)) in the common units."""
        s = self.spectrum
        return s.evals[:k] / self.ratio, s.evecs[:, :k] / np.sqrt(self.ratio), s.mass * self.ratio


class EdgeMaps:
    """The pairwise stage's vertex maps by directed edge (i, j), between the clean meshes.

    An edge that ZoomOut refined on vertex samples is kept as its final functional map C_ji and its vertex
    map on the samples: the dense vertex map costs a nearest-neighbour search over all vertices of both
    shapes (most of a subsampled ZoomOut's time), so it is recovered only where it is used (the ROI
    transfer's paths, the pairwise stage's answers), and the consistent refinement (core.groupwise) starts
    from the map on the samples.
    """

    def __init__(self):
        self._dense: dict[tuple[int, int], np.ndarray] = {}
        self._pending: dict[tuple[int, int], tuple] = {}
        self._sampled: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    def __setitem__(self, key, p2p_ij: np.ndarray) -> None:
        self._dense[key] = p2p_ij

    def add_sampled(self, key, fm_ji, evecs_j, evecs_i, samples_i, p2p_samples, search_j=None) -> None:
        """Edge i -> j as fm_ji (k, k) with the bases it maps (evecs_j (n_j, >=k), evecs_i (n_i, >=k)) and its
        vertex map on samples_i (s,): p2p_samples (s,) vertex ids on j; search_j : j's search index or None."""
        self._pending[key] = (fm_ji, evecs_j, evecs_i, search_j)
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
            fm_ji, evecs_j, evecs_i, search_j = self._pending.pop(key)
            self._dense[key] = p2p_from_fm(fm_ji, evecs_j, evecs_i, search_1=search_j)
        return self._dense[key]

    def on(self, key, rows: np.ndarray) -> np.ndarray:
        """(r,) the vertex map i -> j at the vertices ``rows`` of i: from the edge's map on its samples where a
        row is one of them (whether or not the dense map was recovered since, so that the answer does not
        depend on what else was asked), from its functional map elsewhere."""
        samples_i, p2p_samples = self._sampled.get(key, (np.zeros(0, dtype=np.int64), None))
        if not len(samples_i):
            return self.at(key, rows)
        where = np.full(int(max(rows.max(), samples_i.max())) + 1, -1, dtype=np.int64)
        where[samples_i] = np.arange(len(samples_i))
        pos = where[rows]
        out = np.empty(len(rows), dtype=np.int64)
        out[pos >= 0] = p2p_samples[pos[pos >= 0]]
        if (pos < 0).any():
            out[pos < 0] = self.at(key, rows[pos < 0])
        return out

    def at(self, key, rows: np.ndarray) -> np.ndarray:
        """(r,) the vertex map i -> j at the vertices ``rows`` of i, without recovering it elsewhere."""
        if key in self._pending:
            fm_ji, evecs_j, evecs_i, search_j = self._pending[key]
            return p2p_from_fm(fm_ji, evecs_j, evecs_i[rows], search_1=search_j)
        return self[key][rows]

    def renumbered(self, position: dict) -> EdgeMaps:
        """The edges between refined shapes, keyed by their positions."""
        out = EdgeMaps()
        for name in ("_dense", "_pending", "_sampled"):
            getattr(out, name).update(renumbered(getattr(self, name), position))
        return out


def network_edges(n: int) -> list[tuple[int, int]]:
    """The network of paper Fig. 2 as directed vertex-map edges: reference <-> every instance and
    consecutive instances, both directions."""
    star = [(0, i) for i in range(1, n)] + [(i, 0) for i in range(1, n)]
    chain = [(i, i + 1) for i in range(1, n - 1)] + [(i + 1, i) for i in range(1, n - 1)]
    return sorted(star + chain)


def match_network(members, prepared, edges, parts, settings, runner, report, warnings, cache=None, landmarks=None):
    """Initial and refined vertex maps on every edge with match_pair's chain, one fit per unordered pair.

    parts : {i: bool} the shapes that may be partial scans (a pair is matched as partial when one of its shapes
    is). prepared : {i: handle of shape i's (CleanMesh, Spectrum, Sampling)} on ``runner`` (core.executor), which
    runs one task per pair, the reference's pairs first. Full shapes are prepared once (descriptors and the fit's
    operators, one task per shape) and matched pair by pair; an instance pair's fit starts from the maps
    composed through the reference. In a partial collection the reference is the full shape of its pairs; of
    two instances the paper takes S_i as full and S_{i+1} as the part, we take the one of smaller area as the
    part (FSPM assumes the part is contained in the full shape, and a later scan can cover more); two
    instances whose coverages of the reference are not nested (Settings.partial_containment) are not matched
    directly, nor is a scan that its pair with the reference did not match (it is reported failed, not joined
    through another scan). cache : optional core.diskcache.DiskCache; a pair whose inputs (both clean meshes, names, the
    settings of this stage, the fit's start, its landmarks) it holds is read from it instead of matched.
    landmarks : optional {(i, 0): ((l,) vertex ids on shape i, (l,) their partners on the reference)}: those pairs
    are fitted with landmark descriptors and both orientations (full shapes, core.pairwise.match_prepared) or
    matched as the part or its mirror image with landmark-steered RANSAC (partial scans, core.partial.match_partial);
    a partial pair of instances of which one was matched to the reference as a mirror image (its diagnostics'
    "orientation") is matched reflected.
    A partial scan's Member.ratio is set in the reference's units once its pair with the reference gives its
    scale (the scan may be in other units). Returns (initial, refined, covered, edges): edges {(a, b):
    {"status": "computed", "cached" or "failed", "diagnostics": what the pair's match reports (a partial pair:
    its scale, initialiser, alignment inliers; a full pair with landmarks: its orientation), plain JSON values
    only}} per matched pair.
    """
    pairs = sorted({(min(i, j), max(i, j)) for i, j in edges})
    initial, refined, covered, info = {}, EdgeMaps(), {}, {}
    ready = {}
    full_pairs = [(i, j) for i, j in pairs if not (parts[i] or parts[j])]
    if full_pairs:
        used = sorted({x for pair in full_pairs for x in pair})
        tasks = [Task(_full_shape_task, (prepared[x], settings), f"ready-{x}", f"descriptors of {members[x].name}")
                 for x in used]
        # a large mesh's descriptors and operators take seconds: each shape done is reported
        ready = dict(zip(used, runner.run(tasks, lambda count, total, label: report(0.15, label)), strict=True))
    fm_to_ref: dict[int, np.ndarray] = {}  # fitted fm_x0 of the reference's pairs
    done = [0]

    def progress(count, total, label):
        report(0.15 + 0.6 * (done[0] + count) / len(pairs), label)

    # two waves: an instance pair needs its shapes' pairs with the reference (the fit's start, the coverages)
    for wave in ([p for p in pairs if p[0] == 0], [p for p in pairs if p[0] != 0]):
        tasks, keys, results, pair_partial = [], {}, {}, {}
        for i, j in wave:
            partial = parts[i] or parts[j]
            a, b = part_and_full(members, i, j) if partial else (j, i)
            label = f"pairwise maps {members[b].name} <-> {members[a].name}"
            start = None
            if partial:
                if b != 0 and any(parts[x] and x not in covered for x in (a, b)):
                    continue  # a scan that its pair with the reference did not match: reported failed, not joined
                if a in covered and b in covered:
                    mass_0 = members[0].spectrum.mass
                    inside = float(mass_0[covered[a] & covered[b]].sum() / mass_0[covered[a]].sum())
                    if inside < settings.partial_containment:
                        warnings.append(f"{members[a].name} <-> {members[b].name} not matched directly: only "
                                        f"{100 * inside:.0f} % of {members[a].name} lies on {members[b].name} "
                                        "(partial matching needs the part inside the other shape); they are joined "
                                        "through the reference")
                        continue
                names = (members[a].name, members[b].name)
                steer = (landmarks or {}).get((a, b))
                # two instances of which one is a mirror image of the reference: the part is matched reflected
                reflect = b != 0 and _reversing(info, a) != _reversing(info, b)
                task = Task(_partial_pair_task, (prepared[a], prepared[b], settings, names, steer, reflect),
                            f"edge-{a}-{b}", label)
                extra = (None,) if steer is None and not reflect else (*(steer or (None, None)), reflect)
            else:
                # a -> 0 -> b, with fm_0b ~ fm_b0^T (near-isometric): the fit of an instance pair starts there
                start = fm_to_ref[b].T @ fm_to_ref[a] if a in fm_to_ref and b in fm_to_ref else None
                # a shape matched to the reference with landmarks may be a mirror image: both orientations
                both = any((x, 0) in (landmarks or {}) for x in (a, b))
                if (a, b) in (landmarks or {}):
                    task = Task(_landmark_pair_task, (prepared[a], prepared[b], settings, landmarks[(a, b)]),
                                f"edge-{a}-{b}", label)
                else:
                    task = Task(_full_pair_task, (ready[a], ready[b], settings, start, both), f"edge-{a}-{b}", label)
                extra = (landmarks or {}).get((a, b), (None, None)) + (both,)
            keys[(a, b)] = None if cache is None else _edge_key(members[a], members[b], partial, settings, start, extra)
            results[(a, b)] = None if cache is None else _cached_pair(cache.load(keys[(a, b)]))
            pair_partial[(a, b)] = partial
            if results[(a, b)] is None:
                tasks.append(task)
        computed = [pair for pair, pm in results.items() if pm is None]
        for pair, pm in zip(computed, runner.fetch(runner.run(tasks, progress)), strict=True):
            results[pair] = pm
            if cache is not None and not isinstance(pm, Failure):
                cache.store(keys[pair], _pair_arrays(pm))
        for (a, b), pm in results.items():
            status = "failed" if isinstance(pm, Failure) else "computed" if (a, b) in computed else "cached"
            info[(a, b)] = {"status": status, "diagnostics": {} if isinstance(pm, Failure) else _plain(pm.diagnostics)}
            if isinstance(pm, Failure):
                warnings.append(f"matching {members[a].name} <-> {members[b].name} failed: {pm.reason}")
                continue
            warnings.extend(w for w in pm.warnings if w not in warnings)
            if b == 0:
                if pair_partial[(a, b)]:
                    covered[a] = pm.covered_b
                    # the part's area share in the reference's units, from its scale (part units per reference unit)
                    members[a].ratio /= info[(a, b)]["diagnostics"].get("scale", 1.0) ** 2
                else:
                    fm_to_ref[a] = pm.fm_ab
            initial[(a, b)], initial[(b, a)] = pm.initial_ab, pm.initial_ba
            refined[(a, b)], refined[(b, a)] = pm.refined_ab, pm.refined_ba
        done[0] += len(wave)
    return initial, refined, covered, info


# the settings read after the pairwise stage: changing them keeps a cached edge valid
_LATER_SETTINGS = ("cclb_", "lmh_", "roi_", "latent_", "cycle_weights", "partial_trust_tol", "sync_")
_EDGE_CACHE_VERSION = "pairwise-edge-2"  # 2: the pair's diagnostics are kept


def _edge_key(member_a: Member, member_b: Member, partial: bool, settings: Settings, start, extra: tuple) -> str:
    relevant = {k: v for k, v in settings.as_dict().items() if not k.startswith(_LATER_SETTINGS)}
    return content_key(_EDGE_CACHE_VERSION, SPECTRUM_VERSION, member_a.name, member_a.vertices, member_a.faces,
                       member_b.name, member_b.vertices, member_b.faces, partial, sorted(relevant.items()), start,
                       *extra)


def _pair_arrays(pm: PairMaps) -> dict:
    """What the collection keeps of a matched pair, as arrays for core.diskcache."""
    arrays = {"initial_ab": pm.initial_ab, "initial_ba": pm.initial_ba, "refined_ab": pm.refined_ab,
              "refined_ba": pm.refined_ba, "fm_ab": pm.fm_ab, "warnings": np.array(pm.warnings, dtype=str),
              "diagnostics": np.array(json.dumps(_plain(pm.diagnostics)))}
    if pm.covered_b is not None:
        arrays["covered_b"] = pm.covered_b
    return arrays


def _plain(diagnostics: dict) -> dict:
    """A pair's diagnostics as plain JSON values (numpy scalars and arrays as numbers and lists)."""
    def builtin(value):
        if isinstance(value, (np.generic, np.ndarray)):
            return value.tolist()
        raise TypeError(f"{type(value).__name__} in a pair's diagnostics")

    return json.loads(json.dumps(diagnostics, default=builtin))


def _cached_pair(arrays: dict | None) -> PairMaps | None:
    if arrays is None:
        return None
    return PairMaps(arrays["initial_ab"], arrays["initial_ba"], arrays["refined_ab"], arrays["refined_ba"],
                    arrays["fm_ab"], reports=(), warnings=[str(w) for w in arrays["warnings"]],
                    covered_b=arrays.get("covered_b"), diagnostics=json.loads(str(arrays["diagnostics"])))


def _full_shape_task(prepared, settings: Settings) -> PreparedShape:
    clean, spec, sampling = prepared
    return prepare_full_shape(clean.vertices, clean.faces, clean.report, spec, settings, sampling=sampling)


def _full_pair_task(a: PreparedShape, b: PreparedShape, settings: Settings, start, both_orientations: bool
                    ) -> PairMaps | Failure:
    try:
        return match_prepared(a, b, settings, fm_start=start, both_orientations=both_orientations)
    except MATCH_ERRORS as exc:
        return Failure(str(exc))


def _landmark_pair_task(prepared_a, prepared_b, settings: Settings, landmarks) -> PairMaps | Failure:
    """A full pair with landmarks: both shapes prepared with their landmark descriptors, for this pair only."""
    ready = [prepare_full_shape(c.vertices, c.faces, c.report, spec, settings, lm, sampling)
             for (c, spec, sampling), lm in zip((prepared_a, prepared_b), landmarks, strict=True)]
    try:
        return match_prepared(*ready, settings, landmarks=landmarks)
    except MATCH_ERRORS as exc:
        return Failure(str(exc))


def _partial_pair_task(part, full, settings: Settings, names, landmarks=None, reflect: bool = False
                       ) -> PairMaps | Failure:
    """landmarks: optional ((l,) ids on the part, (l,) their partners on the full shape); reflect: match the
    part's mirror image (core.partial.match_partial)."""
    # the clean meshes: cleaning them again is the identity, so the maps stay on clean vertices
    (clean_a, _, _), (clean_b, _, _) = part, full
    try:
        return match_partial((clean_a.vertices, clean_a.faces), (clean_b.vertices, clean_b.faces), settings=settings,
                             names=names, landmarks=landmarks, reflect=reflect)
    except MATCH_ERRORS as exc:
        return Failure(str(exc))


def _reversing(info: dict, x: int) -> bool:
    """Whether instance x was matched to the reference as a mirror image (a pair of the first wave)."""
    return info.get((x, 0), {}).get("diagnostics", {}).get("orientation") == "reversing"


def check_initial_maps(initial_maps, members, cleans, n, failed, warnings) -> dict[tuple[int, int], np.ndarray]:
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
    joined = reaching(list(out) + [(j, i) for i, j in out], 0)
    missing = [members[i].name for i in sorted(set(members) - joined)]
    if missing:
        raise ValueError(f"initial_maps: the network does not connect {', '.join(missing)} to the reference")
    return out


def refine_given(initial, members, prepared, parts, settings, runner, report, warnings):
    """Pairwise refinement of the user's maps, one task per edge on ``runner`` (prepared: {i: handle of shape
    i's (CleanMesh, Spectrum, Sampling)}): ZoomOut per edge (full shapes); per partial pair (the smaller shape is the
    part; a missing direction is the inversion) the extrinsic refinement or Bidirectional Partial ZoomOut
    (Settings.partial_refine). parts : {i: bool} the shapes that may be partial scans."""
    refined, covered = EdgeMaps(), {}

    def progress(count, total, label):
        report(0.15 + 0.6 * count / total, label)

    edges = sorted(e for e in initial if not (parts[e[0]] or parts[e[1]]))
    if edges:
        tasks = [Task(_zoomout_task, (initial[(i, j)], prepared[i], prepared[j], settings),
                      f"edge-{i}-{j}", f"ZoomOut {members[i].name} -> {members[j].name}") for i, j in edges]
        for (i, j), (fm_ji, p2p_ij) in zip(edges, runner.fetch(runner.run(tasks, progress)), strict=True):
            if members[i].sampling.samples is None:
                refined[(i, j)] = p2p_ij
            else:
                k = settings.zoomout_k_final
                refined.add_sampled((i, j), fm_ji, members[j].spectrum.evecs[:, :k], members[i].spectrum.evecs[:, :k],
                                    members[i].sampling.samples, p2p_ij, members[j].sampling.search)
    pairs = [part_and_full(members, a, b) for a, b in sorted({(min(i, j), max(i, j)) for i, j in initial})
             if parts[a] or parts[b]]
    tasks = []
    for m, f in pairs:
        p2p_mf = initial.get((m, f))
        p2p_fm = initial.get((f, m))
        # a missing direction starts from the inversion (paper §3.1), recorded as that edge's initial map
        if p2p_mf is None:
            p2p_mf = initial[(m, f)] = invert_p2p(p2p_fm, members[m].n, fill=settings.inversion_fill,
                                                  seed=settings.seed)[0]
        if p2p_fm is None:
            p2p_fm = initial[(f, m)] = invert_p2p(p2p_mf, members[f].n, fill=settings.inversion_fill,
                                                  vertices_i=members[f].vertices, seed=settings.seed)[0]
        tasks.append(Task(_partial_refine_task, (prepared[m], prepared[f], p2p_mf, p2p_fm, settings), f"edge-{m}-{f}",
                          f"partial refinement {members[m].name} <-> {members[f].name}"))
    for (m, f), result in zip(pairs, runner.fetch(runner.run(tasks, progress)), strict=True):
        if isinstance(result, Failure):
            warnings.append(f"refining {members[m].name} <-> {members[f].name} failed: {result.reason}")
            continue
        refined[(m, f)], refined[(f, m)] = result
        if f == 0:
            covered[m] = covered_vertices(result[0], members[0].vertices, members[0].faces)
    return refined, covered


def _zoomout_task(p2p_ij, prepared_i, prepared_j, settings: Settings):
    """(fm_ji, p2p_ij): ZoomOut of the user's map i -> j, on shape i's samples with their cell masses when it has
    them (then p2p_ij is the map at those samples)."""
    (_, spec_i, sampling_i), (_, spec_j, sampling_j) = prepared_i, prepared_j
    k0 = settings.zoomout_k_init
    fm_ji = fm_from_p2p(p2p_ij, spec_j.evecs[:, :k0], spec_i.evecs[:, :k0], spec_i.mass)
    return zoomout(fm_ji, spec_j.evecs, spec_i.evecs, spec_i.mass, k_final=settings.zoomout_k_final,
                   step=settings.zoomout_step, samples_2=sampling_i.samples, weights_2=sampling_i.weights,
                   dense_sizes=settings.zoomout_dense_sizes, dense=False, search_1=sampling_j.search)


def _partial_refine_task(prepared_m, prepared_f, p2p_mf, p2p_fm, settings: Settings):
    """(p2p part -> full, p2p full -> part) refined from the user's maps, or Failure."""
    (part, spec_m, _), (full, spec_f, _) = prepared_m, prepared_f
    try:
        if settings.partial_refine == "extrinsic":
            # the user's part -> full matches (given or inverted) seed the rigid alignment
            result = extrinsic_with_settings([p2p_mf], (part.vertices, part.faces), (full.vertices, full.faces),
                                             spec_m, spec_f, settings)
        else:
            result = bidirectional_partial_zoomout(p2p_mf, p2p_fm, spec_m, spec_f, k_full=settings.partial_k_full,
                                                   n_iter=settings.partial_iters, k_init=settings.partial_k_init)
    except MATCH_ERRORS as exc:
        return Failure(str(exc))
    return result.p2p_mn, result.p2p_nm


def part_and_full(members, i: int, j: int) -> tuple[int, int]:
    """(part, full) of a partial pair: the reference is always full, otherwise the shape covering less of the
    reference's area (Member.ratio, in the reference's units once its scale is known) is the part."""
    if 0 in (i, j):
        return (j, i) if i == 0 else (i, j)
    return (i, j) if members[i].ratio < members[j].ratio else (j, i)


def renumbered(maps: dict, position: dict) -> dict:
    """The maps between refined shapes, keyed by their positions."""
    return {(position[i], position[j]): m for (i, j), m in maps.items() if i in position and j in position}


def reaching(edges, target: int) -> set[int]:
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


def reference_paths(edges, n: int) -> dict[tuple[int, int], list[int]]:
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


def compose(maps, path: list[int], n_start: int) -> np.ndarray:
    image = np.arange(n_start, dtype=np.int64)
    for a, b in zip(path[:-1], path[1:], strict=True):
        image = maps[(a, b)][image]
    return image


__all__ = ["EdgeMaps", "MATCH_ERRORS", "Member", "network_edges"]
