"""Spectral upsampling refinement: ZoomOut (dossier §8) and the Bijective ZoomOut iteration (§9).

Both alternate a vertex map recovered by nearest neighbours with a functional map one size larger.
ZoomOut's iterations may query a vertex sample of the shape the map starts from (ZoomOut §4.2.3), the
images staying free among all vertices of the other; the last vertex map is always dense.
"""

from __future__ import annotations

import numpy as np

from .executor import tick
from .maps import fm_from_p2p, fm_from_p2p_weighted, p2p_from_fm, weighted_gram
from .nn import nearest_neighbors, stacked_search
from .recovery import SearchIndex, nearest_vertices


def _sizes(k_start: int, k_final: int, step: int) -> list[int]:
    if step < 1:
        raise ValueError(f"ZoomOut step must be >= 1, got {step}")
    return list(range(k_start, k_final, step)) + [k_final] if k_start < k_final else [k_start]


def zoomout(
    fm_12: np.ndarray,
    evecs_1: np.ndarray,
    evecs_2: np.ndarray,
    mass_2: np.ndarray,
    *,
    k_final: int,
    step: int = 1,
    samples_2: np.ndarray | None = None,
    weights_2: np.ndarray | None = None,
    dense_sizes: int = 0,
    dense: bool | None = True,
    search_1: SearchIndex | None = None,
    p2p_21: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Refine a square functional map 1 -> 2 from size k to k_final.

    fm_12 : (k, k); evecs_1 : (n1, >=k_final); evecs_2 : (n2, >=k_final); mass_2 : (n2,).
    samples_2 : optional (s2,) vertices of shape 2 on which the iterations run, weights_2 their (s2,) masses
    (core.sampling.sample_mass), dense_sizes the first sizes run on every vertex anyway; search_1 : shape 1's
    search index (core.recovery; None: exhaustive searches); p2p_21 : optional (n2,) the dense vertex map of fm_12
    where the caller has it; see zoomout_schedule.
    Returns (fm_12 (k_final, k_final), p2p_21 (n2,) values on shape 1), the dense map of the final fm_12;
    see zoomout_schedule for ``dense=False``.
    """
    k2, k1 = fm_12.shape
    if k1 != k2:
        raise ValueError(f"zoomout expects a square functional map, got {fm_12.shape}")
    sizes = [(k, k) for k in _sizes(k1, k_final, step)[1:]]
    return zoomout_schedule(fm_12, evecs_1, evecs_2, mass_2, sizes, samples_2=samples_2, weights_2=weights_2,
                            dense_sizes=dense_sizes, dense=dense, search_1=search_1, p2p_21=p2p_21)


def zoomout_schedule(
    fm_12: np.ndarray,
    evecs_1: np.ndarray,
    evecs_2: np.ndarray,
    mass_2: np.ndarray,
    sizes: list[tuple[int, int]],
    *,
    samples_2: np.ndarray | None = None,
    weights_2: np.ndarray | None = None,
    dense_sizes: int = 0,
    dense: bool | None = True,
    search_1: SearchIndex | None = None,
    p2p_21: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """ZoomOut through a list of (k1, k2) basis sizes; rectangular sizes serve partial shapes.

    fm_12 : (k2_0, k1_0); each iteration takes the vertex map of the current fm_12 and pulls back a
    functional map of the next size. Returns (last fm_12, its dense p2p_21 (n2,)).

    samples_2 (s2,): the iterations query these vertices of shape 2 only, each against every vertex of shape 1,
    and the functional map is the least-squares fit on them weighted by weights_2 (s2,), the mass of each
    sample's cell (core.sampling.sample_mass; None: equal weights). Both halves matter (bench/README.md, ZoomOut
    ablation): images restricted to samples of shape 1 too cost 1-60 % on some edges of the TOSCA cats and cactus,
    where the whole map jumps to another fixed point, and unweighted least squares cost 1-2 % on FAUST.
    The first ``dense_sizes`` sizes run on every vertex all the same: the coarse sizes decide which fixed point
    the iteration reaches (on cactus, 4 of 34 edges ended 10-27 % behind dense ZoomOut without, none with 2, nor
    with 1 and match_pair's bijective final recovery),
    and the search there is the cheapest, its basis being smallest.
    With ``dense=False`` the vertex map of the last fm_12 is recovered on samples_2 only: p2p_21 (s2,) holds a
    vertex id of shape 1 for each vertex samples_2[q]; with ``dense=None`` it is not recovered (None), for a
    caller that recovers it otherwise (bijective_vertex_maps).
    p2p_21 : optional (n2,) the dense vertex map of the starting fm_12 (p2p_from_fm with search_1), e.g. a pair's
    initial map: a first size that runs on every vertex takes it instead of searching again.
    """
    k_need_1 = max([fm_12.shape[1]] + [k1 for k1, _ in sizes])
    k_need_2 = max([fm_12.shape[0]] + [k2 for _, k2 in sizes])
    if evecs_1.shape[1] < k_need_1 or evecs_2.shape[1] < k_need_2:
        raise ValueError(
            f"zoomout needs {k_need_1} and {k_need_2} eigenvectors, got {evecs_1.shape[1]} and {evecs_2.shape[1]}"
        )
    sub = samples_2 is not None
    e2 = evecs_2[samples_2] if sub else evecs_2
    gram_2 = weighted_gram(e2[:, :k_need_2], weights_2) if sub and len(sizes) > dense_sizes else None
    for step, (k1, k2) in enumerate(sizes):
        if sub and step >= dense_sizes:
            p2p_21 = p2p_from_fm(fm_12, evecs_1, e2, search_1=search_1)
            fm_12 = fm_from_p2p_weighted(p2p_21, evecs_1[:, :k1], e2[:, :k2], weights_2, gram_2=gram_2)
        else:
            if step or p2p_21 is None:
                p2p_21 = p2p_from_fm(fm_12, evecs_1, evecs_2, search_1=search_1)
            fm_12 = fm_from_p2p(p2p_21, evecs_1[:, :k1], evecs_2[:, :k2], mass_2)
        tick(f"ZoomOut size {k1}")
    if dense is None:
        return fm_12, None
    if sub and not dense:
        return fm_12, p2p_from_fm(fm_12, evecs_1, e2, search_1=search_1)
    return fm_12, p2p_from_fm(fm_12, evecs_1, evecs_2, search_1=search_1)


def bijective_step(
    p2p_12: np.ndarray,
    p2p_21: np.ndarray,
    evecs_1: np.ndarray,
    evecs_2: np.ndarray,
    mass_1: np.ndarray | None,
    mass_2: np.ndarray | None,
    *,
    w_bij: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One Bijective ZoomOut iteration at the sizes of the given bases (dossier §9).

    p2p_12 : (n1,) values on 2; p2p_21 : (n2,) values on 1; evecs_1 : (n1, k1); evecs_2 : (n2, k2);
    masses (n1,), (n2,) or None for subsampled rows (Euclidean least squares).
    Returns (p2p_12, p2p_21, fm_12 (k2, k1), fm_21 (k1, k2)): the maps of this iteration's functional maps,
    each vertex map from one nearest-neighbour query in the concatenated embedding
    [usual ZoomOut term, bijectivity term]; ``w_bij`` weights the second block.
    """
    fm_12 = fm_from_p2p(p2p_21, evecs_1, evecs_2, mass_2)
    fm_21 = fm_from_p2p(p2p_12, evecs_2, evecs_1, mass_1)
    new_12, new_21 = bijective_vertex_maps(fm_12, fm_21, evecs_1, evecs_2, w_bij)
    return new_12, new_21, fm_12, fm_21


def bijective_zoomout(
    p2p_12: np.ndarray,
    p2p_21: np.ndarray,
    evecs_1: np.ndarray,
    evecs_2: np.ndarray,
    mass_1: np.ndarray,
    mass_2: np.ndarray,
    *,
    k_init: int,
    k_final: int,
    step: int = 1,
    samples_1: np.ndarray | None = None,
    samples_2: np.ndarray | None = None,
    w_bij: float = 1.0,
    search_1: SearchIndex | None = None,
    search_2: SearchIndex | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Bijective ZoomOut on square sizes k_init, k_init + step, ..., k_final.

    p2p_12 : (n1,), p2p_21 : (n2,) initial vertex maps; evecs (n, >=k_final); masses (n,); search indices of the
    shapes (core.recovery) for the final dense recovery.
    Returns refined dense (p2p_12 (n1,), p2p_21 (n2,)).
    """
    sub = samples_1 is not None and samples_2 is not None
    if sub:
        # restrict the maps to the samples: each image moves to its spectrally nearest sample
        s12 = nearest_neighbors(evecs_2[samples_2, :k_init], evecs_2[p2p_12[samples_1], :k_init])
        s21 = nearest_neighbors(evecs_1[samples_1, :k_init], evecs_1[p2p_21[samples_2], :k_init])
        e1, e2, m1, m2 = evecs_1[samples_1], evecs_2[samples_2], None, None
    else:
        s12, s21, e1, e2, m1, m2 = p2p_12, p2p_21, evecs_1, evecs_2, mass_1, mass_2
    for k in _sizes(k_init, k_final, step):
        s12, s21, fm_12, fm_21 = bijective_step(s12, s21, e1[:, :k], e2[:, :k], m1, m2, w_bij=w_bij)
    if not sub:
        return s12, s21
    # final dense pass from the last functional maps built on the samples
    fm_12 = fm_from_p2p(s21, e1[:, :k_final], e2[:, :k_final], None)
    fm_21 = fm_from_p2p(s12, e2[:, :k_final], e1[:, :k_final], None)
    return bijective_vertex_maps(fm_12, fm_21, evecs_1[:, :k_final], evecs_2[:, :k_final], w_bij, search_1=search_1,
                                 search_2=search_2)


def bijective_vertex_maps(
    fm_12: np.ndarray, fm_21: np.ndarray, evecs_1: np.ndarray, evecs_2: np.ndarray, w_bij: float = 1.0, *,
    search_1: SearchIndex | None = None, search_2: SearchIndex | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Vertex maps (p2p_12 (n1,), p2p_21 (n2,)) of fm_12 (k2, k1) and fm_21 (k1, k2), each from one query in
    the embedding [usual ZoomOut term, bijectivity term]; evecs_1 (n1, k1), evecs_2 (n2, k2); the shapes' search
    indices (core.recovery; None: exhaustive)."""
    # the stacked embedding [Phi_1 C_12^T, sqrt(w) Phi_1 C_21] against queries [Phi_2, sqrt(w) Phi_2] is one search
    # in k dimensions, not 2 k (core.nn.stacked_search): half the products of the final dense recovery
    points_1, norms_1 = stacked_search([evecs_1 @ fm_12.T, evecs_1 @ fm_21], [1.0, w_bij])
    points_2, norms_2 = stacked_search([evecs_2 @ fm_21.T, evecs_2 @ fm_12], [1.0, w_bij])
    p2p_21 = nearest_vertices(points_1, evecs_2, search_1, sq_norms=norms_1)
    p2p_12 = nearest_vertices(points_2, evecs_1, search_2, sq_norms=norms_2)
    return p2p_12, p2p_21
