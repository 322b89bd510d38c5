"""The engine of the groupwise and roi stages: multiscale consistent refinement of a network of vertex maps.

Consistent ZoomOut (Huang, Ren, Wonka, Ovsjanikov 2020; dossier §15) on vertex samples: starting from the
pairwise maps, at growing spectral sizes k it alternates
  functional maps pulled back by the current vertex maps (least squares on the samples)
  -> a consistent latent basis of the network (CCLB, core.cclb) with m = ratio * k latent vectors
  -> vertex maps from the latent embeddings Phi_i Y_i (from the samples to any vertex, nearest neighbours).
In the roi stage each shape's localized harmonics Psi_i join the embedding at every size: their network's
functional maps are pulled back by the same vertex maps on the samples that carry them, its CCLB Z_i gives
the block beta Psi_i Z_i (seed Eq. 7), so the ROI's harmonics steer the maps at every scale and the global
harmonics keep them coherent outside it. The dense vertex maps are recovered afterwards from the final
embeddings (core.cclb.latent_p2p), one pair at a time, where they are asked for.

A partial collection's groupwise and roi stages are core.synchronize's (a part's eigenbasis does not resolve
the reference's functions near its cut).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .cclb import CCLB, consistent_latent_basis
from .maps import fm_from_p2p, fm_from_p2p_weighted, weighted_gram
from .network import reaching
from .pairwise import shape_sampling
from .recovery import nearest_vertices
from .roi import support
from .sampling import farthest_point_sampling
from .settings import Settings

# round trips per shape behind an edge's weight (round_trip_weights): a third of the cost of starting from all
# 1500 samples, with the same cactus figures to 2 % (groupwise all-vertex 0.00585 against 0.00587)
ROUND_TRIP_STARTS = 500


@dataclass(frozen=True)
class LocalBasis:
    """Localized harmonics of the shapes holding the ROI, in the collection's common units.

    evecs : {i: (N_i, K')} Psi_i; evals : {i: (K',)}; rows : {i: (r_i,) positions in shape i's samples
    where Psi_i lives (its localized functional maps are pulled back there)}; m : local latent size M'.
    """

    evecs: dict
    evals: dict
    rows: dict
    m: int


@dataclass(frozen=True)
class ConsistentMaps:
    """Result of :func:`consistent_zoomout`.

    Y : n arrays (k, m) of the last size; Z : {i: (K', M')} for the shapes with localized harmonics, or None;
    k : last basis size; sizes : the sizes run; maps : {(i, j): (s_i,) vertex ids on j} at shape i's samples
    after the last size; cclb, local_cclb : the last CCLBs (diagnostics).
    """

    Y: list
    Z: dict | None
    k: int
    sizes: list
    maps: dict
    cclb: CCLB
    local_cclb: CCLB | None


def schedule(k_start: int, k_final: int, step: int) -> list[int]:
    """Basis sizes k_start, k_start + step, ..., k_final (k_final always last)."""
    if step < 1 or k_start < 1 or k_final < k_start:
        raise ValueError(f"consistent refinement sizes: need 1 <= k_start <= k_final and step >= 1, got "
                         f"{k_start}, {k_final}, {step}")
    return list(range(k_start, k_final, step)) + [k_final]


def consistent_zoomout(
    evecs: list,
    evals: list,
    samples: list,
    maps: dict,
    sizes: list,
    *,
    ratio: float = 0.9,
    weights="adjacency",
    local: LocalBasis | None = None,
    beta: float = 1.0,
    searches: list | None = None,
    progress=None,
) -> ConsistentMaps:
    """Multiscale consistent refinement of a network of vertex maps on samples.

    evecs : n arrays (N_i, >= max(sizes)) Phi_i; evals : n arrays (>= max(sizes),); samples : n arrays (s_i,)
    vertex ids the iterations run on; maps : {(i, j): (s_i,) vertex ids on j}, the vertex map i -> j at
    samples[i] (the network's edges; any vertex of j, e.g. from the pairwise stage). sizes : ascending basis
    sizes. ratio : latent size m = max(1, int(ratio * k)) (pyFM's cclb_ratio). weights : CCLB edge weights, "icsm",
    "adjacency" or {(i, j): w >= 0} keyed like ``maps`` (e.g. round_trip_weights).
    local : the roi stage's localized harmonics (None: global only); beta weights their block. searches :
    optional n search indices (core.recovery; None entries: exhaustive) for the images. progress : optional
    callable(k) after each size.
    """
    n = len(evecs)
    maps = {e: np.asarray(p, dtype=np.int64) for e, p in maps.items()}
    for (i, j), p2p in maps.items():
        if p2p.shape != (len(samples[i]),):
            raise ValueError(f"edge ({i}, {j}): expected a vertex map at the {len(samples[i])} samples of shape {i}, "
                             f"got shape {p2p.shape}")
    if isinstance(weights, dict):
        missing = sorted(set(maps) - set(weights))
        if missing:
            raise ValueError(f"consistent_zoomout: no weight for the edges {missing}")
        # the functional map j -> i of edge (i, j) carries its weight
        weights = {(j, i): weights[(i, j)] for i, j in maps}
    rows = [evecs[i][samples[i]] for i in range(n)]
    # every size's fit on shape i's samples takes the leading block of one normal matrix: building it per edge and
    # size was most of the fits' cost
    grams = [weighted_gram(r[:, :max(sizes)], None) for r in rows]
    local_rows = None if local is None else {i: local.evecs[i][samples[i]] for i in local.evecs}
    cclb = local_cclb = Z = None
    for k in sizes:
        # the functional map j -> i is the pull-back by the vertex map i -> j (dossier §0.1)
        fms = {(j, i): fm_from_p2p_weighted(p2p, evecs[j][:, :k], rows[i][:, :k], None, gram_2=grams[i])
               for (i, j), p2p in maps.items()}
        cclb = consistent_latent_basis(fms, [lam[:k] for lam in evals], max(1, int(ratio * k)), weights=weights)
        # queries at the samples, images among all vertices: images restricted to samples cost pairwise
        # ZoomOut 1-60 % on some edges (bench/README.md, ZoomOut ablation)
        emb = [rows[i][:, :k] @ cclb.Y[i] for i in range(n)]
        if local is not None:
            Z, local_cclb, blocks = _local_step(local, local_rows, maps, weights)
            emb = [np.hstack([e, beta * blocks.get(i, np.zeros((len(e), local.m)))]) for i, e in enumerate(emb)]
        # every vertex's embedding, one shape at a time in float32 (what the search compares in): a collection of
        # 200k-vertex scans holds them all at once
        emb_all = [_embedding(evecs[i][:, :k], cclb.Y[i], local, Z, beta, i) for i in range(n)]
        maps = _images(maps, emb, emb_all, searches or [None] * n, sharp=local is not None)
        if progress is not None:
            progress(k)
    return ConsistentMaps(cclb.Y, Z, sizes[-1], list(sizes), maps, cclb, local_cclb)


def _embedding(evecs: np.ndarray, y: np.ndarray, local: LocalBasis | None, Z: dict | None, beta: float, i: int
               ) -> np.ndarray:
    """(N_i, m [+ M']) float32: Phi_i Y_i, and beta Psi_i Z_i beside it in the roi stage (zeros on a shape without
    localized harmonics)."""
    m = y.shape[1]
    # written into one float32 array: an hstack of the float64 blocks, then its cast, copied every vertex's
    # embedding twice more (21 of the roi stage's 95 s on 10 shapes of 200k vertices)
    emb = np.zeros((len(evecs), m + (0 if local is None else local.m)), dtype=np.float32)
    emb[:, :m] = evecs @ y
    if local is not None and i in Z:
        emb[:, m:] = beta * (local.evecs[i] @ Z[i])
    return emb


def _images(maps: dict, emb: list, emb_all: list, searches: list, sharp: bool = False) -> dict:
    """{(i, j): (s_i,) the vertex of j nearest to each sample of i in the embeddings}, the edges into one shape
    searched together (one pass over that shape's vertices serves them all); sharp : the roi stage's embeddings
    (core.recovery.nearest_vertices)."""
    out, groups = {}, {}
    for i, j in maps:
        groups.setdefault(j, []).append(i)
    for j, sources in groups.items():
        found = nearest_vertices(emb_all[j], np.vstack([emb[i] for i in sources]), searches[j], sharp=sharp)
        for i, part in zip(sources, np.split(found, np.cumsum([len(emb[i]) for i in sources])[:-1]), strict=True):
            out[(i, j)] = part
    return {e: out[e] for e in maps}


def _local_step(local: LocalBasis, local_rows: dict, maps: dict, weights):
    """The localized network's CCLB from the current vertex maps; ({i: Z_i}, its CCLB, {i: (s_i, M') blocks})."""
    shapes = sorted(local.evecs)
    index = {i: a for a, i in enumerate(shapes)}
    fms = {}
    for (i, j), p2p in maps.items():
        if i in index and j in index and len(local.rows[i]) > local.evecs[i].shape[1]:
            r = local.rows[i]
            fms[(index[j], index[i])] = fm_from_p2p(p2p[r], local.evecs[j], local_rows[i][r], None)
    if isinstance(weights, dict):
        weights = {(a, b): weights[(shapes[a], shapes[b])] for a, b in fms}
    cclb = consistent_latent_basis(fms, [local.evals[i] for i in shapes], local.m, weights=weights)
    Z = {i: cclb.Y[index[i]] for i in shapes}
    return Z, cclb, {i: local_rows[i] @ Z[i] for i in shapes}


@dataclass(frozen=True)
class Stages:
    """Result of :func:`consistent_stages`.

    embeddings : {stage: per shape the (N_i, d) float32 latent embedding its dense vertex maps are read from};
    global_latent : per shape the groupwise stage's (k, m) latent basis Y_i (ROI-independent: what a rerun with
    another ROI may reuse); cclb : the groupwise stage's last CCLB, None when global_latent was given;
    local_cclb : the roi stage's last localized CCLB, or None; roi_start : how the roi stage's first size was
    chosen ({"sizes": the sizes run, "distortion": {first size: map_distortion of its maps}}), or None.
    """

    embeddings: dict
    global_latent: list
    cclb: CCLB | None
    local_cclb: CCLB | None
    roi_start: dict | None = None


def consistent_stages(members, refined, local, settings: Settings, last_stage: str, roi_share: float,
                      warnings: list, report=None, global_latent: list | None = None) -> Stages:
    """The groupwise stage (global harmonics) and, with last_stage "roi", the roi stage (global and localized) of a
    collection of full shapes.

    members : the refined shapes (core.network.Member, shape 0 the reference); refined : their EdgeMaps;
    local : per shape its LocalHarmonics or None (no ROI on it); roi_share : the ROI's share of the reference's
    area. report : optional callable(fraction of this step in [0, 1], message), called after every basis size.
    global_latent : the groupwise stage's latent bases of an earlier run on the same shapes, pairwise maps and
    settings (Stages.global_latent): that stage is then not run again.
    """
    k_final = settings.consistent_k
    sizes = schedule(min(settings.cclb_k_init, k_final) if settings.cclb_k_init else k_final, k_final,
                     settings.cclb_step)
    # views, not copies: the eigenvectors of 10 scans of 200k vertices take 1.6 GB
    evecs = [m.spectrum.evecs[:, :k_final] for m in members]
    evals = [m.spectrum.evals[:k_final] for m in members]
    # the consistent refinement runs on ZoomOut's samples (sorted), or on every vertex of an unsampled shape
    samplings = [m.sampling or shape_sampling(m.vertices, m.faces, m.spectrum.mass, settings) for m in members]
    samples = [np.arange(m.n) if g.samples is None else np.sort(g.samples)
               for m, g in zip(members, samplings, strict=True)]
    searches = [None if m.sampling is None else m.sampling.search for m in members]
    network = sorted(refined)
    start = {(i, j): refined.on((i, j), samples[i]) for i, j in network}
    # the roi stage's sizes follow the groupwise stage's in the progress fraction
    roi_sizes = schedule(min(settings.roi_k_init, k_final), k_final, settings.cclb_step)
    steps = (len(sizes) if global_latent is None else 0) + (len(roi_sizes) + (len(roi_sizes) > 1)
                                                             if last_stage == "roi" else 0)
    done = [0]

    def step(k: int | None, stage: str, message: str = "") -> None:
        """Progress after a basis size k, or between sizes (k None: the fraction stays)."""
        done[0] += k is not None
        if report is not None:
            report(done[0] / steps, f"{stage} stage, basis size {k}" if k is not None else f"{stage} stage: {message}")

    weights = settings.cycle_weights
    if weights == "round_trip" and (global_latent is None or last_stage == "roi"):
        # from the first ROUND_TRIP_STARTS farthest-point samples (a prefix is a farthest-point sample too)
        starts = [full if g.samples is None else g.samples[:ROUND_TRIP_STARTS]
                  for full, g in zip(samples, samplings, strict=True)]
        weights = round_trip_weights(members, refined, starts)
    cclb = None
    if global_latent is None:
        run = consistent_zoomout(evecs, evals, samples, start, sizes, ratio=settings.latent_ratio,
                                 weights=weights, searches=searches,
                                 progress=lambda k: step(k, "groupwise"))
        global_latent, cclb = run.Y, run.cclb
    embeddings = {"groupwise": [_embedding(e, y, None, None, 0.0, i)
                                for i, (e, y) in enumerate(zip(evecs, global_latent, strict=True))]}
    if last_stage != "roi":
        return Stages(embeddings, global_latent, cclb, None)
    with_roi = _local_network(local, network)
    if len(with_roi) < 2:
        warnings.append("fewer than two shapes hold the ROI: the 'roi' stage equals 'groupwise'")
        embeddings["roi"] = embeddings["groupwise"]
        return Stages(embeddings, global_latent, cclb, None)
    # on 10 scans of 200k vertices the embeddings above, the localized basis and the maps at its samples take ~10 s
    step(None, "roi", "localized basis")
    basis, samples_roi = _local_basis(members, local, with_roi, samples, settings)
    # the roi stage starts again from the pairwise maps, at a larger first size than the groupwise stage: the
    # restart from a coarse size corrects gross errors but blurs fine matches the pairwise maps hold (cats: 55 %
    # of the head's truth rows exact after ZoomOut, 30 % after the groupwise stage), and the ROI needs those
    start = {(i, j): refined.on((i, j), samples_roi[i]) for i, j in network}
    step(None, "roi", "starting maps at the ROI samples")
    runs = {}
    # from roi_k_init, the restart corrects gross errors of the pairwise maps (cactus, roi all-vertex error with
    # heat geodesics: 0.0050 from 40, 0.0059 at the final size alone, pairwise 0.0061) but blurs maps that are
    # already near-exact (generated 5 x 2500: 0.0054 against 0.0028, pairwise 0.0030); whichever distorts the
    # shapes less is kept (bench/collection.py prints both scores: cactus and the cats keep the start from 40)
    for first in sorted({roi_sizes[0], k_final}):
        run_sizes = roi_sizes if first < k_final else [k_final]
        # Psi_i is A-orthonormal on the ROI, so its values there are ~1 / sqrt(roi_share) times those of the global
        # harmonics: scaled back, beta = 1 weighs a localized and a global function alike on the ROI
        beta = (settings.latent_beta if first < k_final else settings.latent_beta_final) * np.sqrt(roi_share)
        runs[first] = (beta, consistent_zoomout(evecs, evals, samples_roi, start, run_sizes,
                                                ratio=settings.latent_ratio, weights=weights, local=basis, beta=beta,
                                                searches=searches, progress=lambda k: step(k, "roi")))
    distortion = ({first: map_distortion(members, run.maps, samples_roi) for first, (_, run) in runs.items()}
                  if len(runs) > 1 else {})
    beta, roi_run = runs[min(distortion, key=distortion.get) if distortion else roi_sizes[0]]
    embeddings["roi"] = [_embedding(e[:, :roi_run.k], y, basis, roi_run.Z, beta, i)
                         for i, (e, y) in enumerate(zip(evecs, roi_run.Y, strict=True))]
    return Stages(embeddings, global_latent, cclb, roi_run.local_cclb,
                  {"sizes": roi_run.sizes, "distortion": distortion})


def map_distortion(members, maps: dict, samples: list, neighbours: int = 6) -> float:
    """How much a network's vertex maps stretch the shapes: the mean over edges (i, j) of
    mean |d_j(p(a), p(b)) - d_i(a, b)| / mean d_i(a, b) over each sample a of i and its ``neighbours`` nearest
    samples b, d the Euclidean distance / sqrt(area) (core.network.Member vertices and spectrum scale).

    maps : {(i, j): (s_i,) vertex ids on j at samples[i]}; samples : per shape (s_i,) vertex ids. A data-free score
    of near-isometric maps: a blurred map collapses neighbours, a wrong region tears them apart. On cactus, the
    cats and a generated collection it ranked the roi stage's two starts as their errors against the truth do.
    """
    pairs = {}
    scores = []
    for (i, j), p2p in maps.items():
        if i not in pairs:
            points = members[i].vertices[samples[i]] / members[i].spectrum.scale
            k = min(neighbours + 1, len(points))
            near = cKDTree(points).query(points, k=k)[1][:, 1:]
            a, b = np.repeat(np.arange(len(points)), k - 1), near.ravel()
            pairs[i] = (a, b, np.linalg.norm(points[a] - points[b], axis=1))
        a, b, d_i = pairs[i]
        images = members[j].vertices[p2p] / members[j].spectrum.scale
        d_j = np.linalg.norm(images[a] - images[b], axis=1)
        scores.append(float(np.abs(d_j - d_i).mean() / d_i.mean()))
    return float(np.mean(scores))


def round_trip_weights(members, refined, starts: list) -> dict:
    """{(i, j): w_ij} CCLB weights of the network's edges from their pairwise maps' round trips i -> j -> i.

    members : the shapes (core.network.Member); refined : their EdgeMaps; starts : per shape the (r_i,) vertices
    the round trips start from. d_ij is the mean distance / sqrt(area_i) between a sample and its image through
    j and back; w_ij = 1 / (1 + d_ij / median d), so the edges as faithful as the usual one weigh about the same
    and an edge whose two maps disagree weighs less. An edge without its reverse takes the median.
    Why: an edge's functional-map residual in the latent basis does not tell an exact map from a noisy one (on
    cactus the exact edges 0 <-> 7 had larger residuals than their noisy neighbours 6 <-> 7, 7 <-> 8), and with
    equal weights the consensus moved an exact map 7 -> 0 by 0.003 sqrt(area); a vertex map's round trip is 0
    where both directions are exact and grows with gross errors (1 <-> 2: 0.016, 0 <-> 7: 0).
    """
    trip = {}
    for i, j in refined:
        if (j, i) in refined:
            back = refined.on((j, i), refined.on((i, j), starts[i]))
            gap = np.linalg.norm(members[i].vertices[back] - members[i].vertices[starts[i]], axis=1)
            trip[(i, j)] = float(gap.mean() / members[i].spectrum.scale)
    usual = float(np.median(list(trip.values()))) if trip else 0.0
    if usual <= 0.0:  # every round trip exact (or none known): nothing tells the edges apart
        return dict.fromkeys(refined, 1.0)
    return {e: 1.0 / (1.0 + trip.get(e, usual) / usual) for e in refined}


def _local_network(local, network) -> list[int]:
    """Shapes with localized harmonics joined to the reference by edges between such shapes (a localized
    network must be connected; a shape outside it keeps a zero localized block)."""
    holding = {i for i, h in enumerate(local) if h is not None}
    edges = [(i, j) for i, j in network if i in holding and j in holding]
    return sorted(reaching(edges + [(j, i) for i, j in edges], 0)) if 0 in holding else []


def _local_basis(members, local, with_roi, samples, settings: Settings) -> tuple[LocalBasis, list]:
    """The localized harmonics in common units and each shape's samples with settings.roi_samples farthest-point
    samples of the harmonics' support added (the localized maps are pulled back there)."""
    psi, nus, rows, samples_roi = {}, {}, {}, list(samples)
    for i in with_roi:
        psi[i], nus[i] = local[i].evecs, local[i].evals
        held = support(psi[i], members[i].spectrum.mass)
        extra = held[farthest_point_sampling(members[i].vertices[held], settings.roi_samples, seed=settings.seed)]
        samples_roi[i] = np.union1d(samples[i], extra)
        rows[i] = np.flatnonzero(np.isin(samples_roi[i], held))
    k_local = min(p.shape[1] for p in psi.values())
    basis = LocalBasis({i: p[:, :k_local] for i, p in psi.items()}, {i: v[:k_local] for i, v in nus.items()}, rows,
                       min(settings.lmh_m, k_local))
    return basis, samples_roi


__all__ = ["ConsistentMaps", "LocalBasis", "Stages", "consistent_stages", "consistent_zoomout", "map_distortion",
           "round_trip_weights", "schedule"]
