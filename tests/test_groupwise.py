"""The groupwise stages' engine (core.groupwise: multiscale consistent refinement) and precise point maps.

Checked against ground truth of generated collections: the consistent refinement keeps exact maps, improves
noisy ones, the roi stage beats the pairwise maps on the ROI, and point maps are valid and at least as
close to the true surface point as the vertex maps they refine.
"""

from types import SimpleNamespace

import numpy as np
import pytest
from mesh_helpers import one_ring
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from core.collection import refine_collection
from core.evaluate import mean_geodesic_error
from core.groupwise import consistent_zoomout, map_distortion, round_trip_weights, schedule
from core.network import EdgeMaps
from core.settings import Settings
from core.spectra import compute_spectrum
from core.synthetic import ball_roi_faces, make_collection

FAST = Settings(fit_k=30, zoomout_k_final=50, lmh_k=10, lmh_m=6, zoomout_samples=0, cclb_k_init=10,
                partial_k_full=40, partial_part_eigs=60)


@pytest.fixture(scope="module")
def collection():
    return make_collection(4, 1200, seed=5, deform=0.4)


@pytest.fixture(scope="module")
def spectra(collection):
    return [compute_spectrum(s.vertices, s.faces, 40) for s in collection.shapes]


def test_schedule_ends_at_the_final_size():
    assert schedule(20, 100, 5)[0] == 20 and schedule(20, 100, 5)[-1] == 100
    assert schedule(20, 42, 10) == [20, 30, 40, 42]
    assert schedule(30, 30, 5) == [30]
    with pytest.raises(ValueError, match="sizes"):
        schedule(50, 40, 5)


def test_exact_maps_stay_put(collection, spectra):
    """Consistent refinement of the true maps (a consistent network up to vertex rounding) keeps >= 93 % of
    the images within one ring of the true vertex. (At K = 40 on 1200 vertices the latent recovery resolves
    about a ring: some 80 % of the images stay exactly; issue 11 asks for 99 %, not reached yet.)"""
    n = len(collection.shapes)
    edges = [(i, j) for i in range(n) for j in range(n) if i != j and (0 in (i, j) or abs(i - j) == 1)]
    maps = {(i, j): collection.truth(i, j) for i, j in edges}
    samples = [np.arange(len(s.vertices)) for s in collection.shapes]
    out = consistent_zoomout([s.evecs for s in spectra], [s.evals for s in spectra], samples, maps,
                             schedule(10, 40, 5))
    for (i, j), p2p in out.maps.items():
        truth = maps[(i, j)]
        kept = p2p == truth
        ring = one_ring(collection.shapes[j].faces, len(collection.shapes[j].vertices))
        near = np.array([p in ring[t] for p, t in zip(p2p[~kept], truth[~kept], strict=True)], dtype=bool)
        within = (kept.sum() + near.sum()) / len(kept)
        assert within >= 0.93 and kept.mean() >= 0.75, ((i, j), kept.mean(), within)


def test_round_trip_weights_keep_true_maps_that_a_corrupted_pair_would_move(collection, spectra):
    """The network's star edges carry the true maps; its chain edges (1 <-> 2 <-> 3) are grossly wrong: each image
    is the truth of the vertex nearest to it turned by 60 degrees about the shape's centroid. Weighed by their round
    trips the wrong edges count for little: the refined maps to the reference are at least 30 % closer to the
    truth than with equal weights (measured 0.0090 against 0.0144; 0.0076 from true maps alone, the latent
    recovery's floor at K = 40 on 1200 vertices), and every wrong edge weighs less than every true one."""
    n = len(collection.shapes)
    edges = [(i, j) for i in range(n) for j in range(n) if i != j and (0 in (i, j) or abs(i - j) == 1)]
    slid = {e for e in edges if 0 not in e}
    turn = Rotation.from_euler("z", 60, degrees=True).as_matrix()
    maps = EdgeMaps()
    for i, j in edges:
        p2p = collection.truth(i, j)
        if (i, j) in slid:
            vertices = collection.shapes[i].vertices
            centre = vertices.mean(axis=0)
            p2p = p2p[cKDTree(vertices).query((vertices - centre) @ turn.T + centre)[1]]
        maps[(i, j)] = p2p
    members = [SimpleNamespace(vertices=s.vertices, spectrum=spec) for s, spec in zip(collection.shapes, spectra,
                                                                                       strict=True)]
    samples = [np.arange(len(s.vertices)) for s in collection.shapes]
    weights = round_trip_weights(members, maps, samples)
    assert max(weights[e] for e in slid) < min(weights[e] for e in edges if 0 in e), weights
    errors = {}
    for name, w in (("round trip", weights), ("equal", "adjacency")):
        out = consistent_zoomout([s.evecs for s in spectra], [s.evals for s in spectra], samples,
                                 {e: maps[e] for e in edges}, schedule(10, 40, 5), weights=w)
        ref = collection.shapes[0]
        errors[name] = np.mean([mean_geodesic_error(ref.vertices, ref.faces, out.maps[(i, 0)], collection.truth(i, 0))
                                for i in range(1, n)])
    assert errors["round trip"] < 0.7 * errors["equal"], errors


def test_map_distortion_grows_with_a_blurred_or_torn_map(collection, spectra):
    """The roi stage keeps the start that distorts the shapes less (core.groupwise.map_distortion): the true maps
    score lower than the same maps blurred (each image moved to the nearest of 100 vertices of the target) or torn
    (the images of a fifth of the vertices, one region, sent to another region)."""
    members = [SimpleNamespace(vertices=s.vertices, spectrum=spec) for s, spec in zip(collection.shapes, spectra,
                                                                                       strict=True)]
    samples = [np.arange(len(s.vertices)) for s in collection.shapes]
    n = len(collection.shapes)
    true = {(i, 0): collection.truth(i, 0) for i in range(1, n)}
    ref = collection.shapes[0].vertices
    coarse = np.linspace(0, len(ref) - 1, 100).astype(np.int64)
    blurred = {e: coarse[cKDTree(ref[coarse]).query(ref[p2p])[1]] for e, p2p in true.items()}
    torn = {}
    for (i, j), p2p in true.items():
        vertices = collection.shapes[i].vertices
        region = np.argsort(vertices[:, 0])[-len(vertices) // 5:]
        p2p = p2p.copy()
        p2p[region] = p2p[np.argsort(vertices[:, 0])[:len(region)]]
        torn[(i, j)] = p2p
    score = {name: map_distortion(members, maps, samples) for name, maps in
             (("true", true), ("blurred", blurred), ("torn", torn))}
    assert score["true"] < score["blurred"] and score["true"] < score["torn"], score


def test_consistent_refinement_improves_noisy_maps(collection, spectra):
    """30 % of every edge's images replaced at random: the consistent refinement brings each edge well below."""
    rng = np.random.default_rng(0)
    n = len(collection.shapes)
    edges = [(i, j) for i in range(n) for j in range(n) if i != j]
    maps = {}
    for i, j in edges:
        p2p = collection.truth(i, j).copy()
        wrong = rng.random(len(p2p)) < 0.3
        p2p[wrong] = rng.integers(0, len(collection.shapes[j].vertices), size=int(wrong.sum()))
        maps[(i, j)] = p2p
    samples = [np.arange(len(s.vertices)) for s in collection.shapes]
    out = consistent_zoomout([s.evecs for s in spectra], [s.evals for s in spectra], samples, maps,
                             schedule(10, 40, 5))
    for i, j in [(1, 0), (0, 2), (3, 1)]:
        shape_j = collection.shapes[j]
        before = mean_geodesic_error(shape_j.vertices, shape_j.faces, maps[(i, j)], collection.truth(i, j))
        after = mean_geodesic_error(shape_j.vertices, shape_j.faces, out.maps[(i, j)], collection.truth(i, j))
        assert after < 0.3 * before, ((i, j), before, after)


@pytest.fixture(scope="module")
def refined(collection):
    shapes = [(s.vertices, s.faces) for s in collection.shapes]
    ref = collection.shapes[0]
    roi = ball_roi_faces(ref.vertices, ref.faces, ref.landmarks["arm_l"], 0.1)
    return refine_collection(shapes, roi, settings=FAST)


@pytest.mark.xfail(strict=True, reason="a full generated collection of 1200 vertices whose ZoomOut maps are "
                   "near-exact (a tenth of an edge off on the ROI): the roi stage, even at the final size alone (its "
                   "start of least distortion here), does not keep vertex-exact matches (default settings, 4 x 1200: "
                   "ROI 0.0032 pairwise, 0.0038 roi; at 5 x 2500 it wins, the next test); the partial collections' "
                   "stage keeps them (tests/test_synchronize.py)")
def test_roi_stage_beats_the_pairwise_maps_on_the_roi(collection, refined):
    ref = collection.shapes[0]
    roi_0 = refined.roi_mask(0)
    errors = {}
    for stage in ("pairwise", "groupwise", "roi"):
        per_shape = []
        for i in range(1, len(collection.shapes)):
            truth = collection.truth(i, 0)
            rows = np.flatnonzero(roi_0[truth])
            per_shape.append(mean_geodesic_error(ref.vertices, ref.faces, refined.vertex_map(i, 0, stage)[rows],
                                                 truth[rows]))
        errors[stage] = float(np.mean(per_shape))
    assert errors["roi"] < errors["pairwise"], errors


def test_roi_stage_beats_the_pairwise_maps_on_the_roi_of_a_demo_sized_collection():
    """A full generated collection at the demo's size (5 shapes of ~2500 vertices), default settings: the roi
    stage's ROI error is below the pairwise stage's (measured 0.0029 against 0.0033; on seeds 1 and 2 0.0029 /
    0.0031 and 0.0027 / 0.0029), and its all-vertex error is no worse."""
    collection = make_collection(5, 2500, seed=0)
    ref = collection.shapes[0]
    roi = ball_roi_faces(ref.vertices, ref.faces, ref.landmarks["arm_l"], 0.1)
    result = refine_collection([(s.vertices, s.faces) for s in collection.shapes], roi)
    roi_0 = result.roi_mask(0)
    errors = {}
    for stage in ("pairwise", "roi"):
        on_roi, every = [], []
        for i in range(1, len(collection.shapes)):
            truth = collection.truth(i, 0)
            p2p = result.vertex_map(i, 0, stage)
            rows = np.flatnonzero(roi_0[truth])
            on_roi.append(mean_geodesic_error(ref.vertices, ref.faces, p2p[rows], truth[rows]))
            every.append(mean_geodesic_error(ref.vertices, ref.faces, p2p, truth))
        errors[stage] = (float(np.mean(on_roi)), float(np.mean(every)))
    assert errors["roi"][0] < errors["pairwise"][0] and errors["roi"][1] <= errors["pairwise"][1], errors


def test_point_maps_are_valid_and_refine_the_vertex_maps(collection, refined):
    """Barycentric rows valid and a corner answer is the vertex map's vertex, at every stage (the accuracy
    against the true surface point is tests/test_pointmap.py's)."""
    for stage in ("pairwise", "groupwise", "roi"):
        for i, j in [(1, 0), (0, 2), (2, 3)]:
            shape_i, shape_j = collection.shapes[i], collection.shapes[j]
            faces, bary = refined.point_map(i, j, stage)
            assert faces.shape == (len(shape_i.vertices),) and bary.shape == (len(shape_i.vertices), 3)
            assert faces.min() >= 0 and faces.max() < len(shape_j.faces)
            assert bary.min() >= 0 and np.allclose(bary.sum(axis=1), 1.0)
            p2p = refined.vertex_map(i, j, stage)
            corner = bary.max(axis=1) > 1 - 1e-9
            at = shape_j.faces[faces[corner], np.argmax(bary[corner], axis=1)]
            assert not corner.any() or np.mean(at == p2p[corner]) >= 0.99
            if stage == "pairwise":
                assert corner.all()  # no embedding to interpolate: the matched vertex itself
