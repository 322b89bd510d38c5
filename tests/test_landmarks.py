"""Landmarks (refine_collection(..., landmarks=...)): a mirrored instance, which the automatic match confuses
with its mirror image, is matched with three landmark pairs, a mirrored partial scan with two, and each landmark
keeps its partner at every stage."""

import numpy as np
import pytest

from core import Settings, match_pair, refine_collection
from core.evaluate import mean_geodesic_error
from core.synthetic import ball_roi_faces, make_collection, parameter_truth

STAGES = ("initial", "pairwise", "groupwise", "roi")
FAST = Settings(fit_k=30, zoomout_k_final=40, lmh_k=10, lmh_m=6)
MIRROR = np.array([1.0, -1.0, 1.0])  # a left-right flip (y): the generated shapes' left and right limbs swap sides


@pytest.fixture(scope="module")
def mirrored():
    """(shapes, ROI faces, ROI vertices, landmark ids): reference, a posed instance, the reference mirrored
    (its vertex q is the reference's vertex q: the truth is the identity)."""
    coll = make_collection(2, 1500, seed=6)
    ref = coll.shapes[0]
    shapes = [(ref.vertices, ref.faces), (coll.shapes[1].vertices, coll.shapes[1].faces),
              (ref.vertices * MIRROR, ref.faces[:, ::-1])]  # faces reversed: outward normals, as a mirror gives
    roi = ball_roi_faces(ref.vertices, ref.faces, ref.landmarks["arm_l"], 0.1)
    landmarks = np.array([ref.landmarks[k] for k in ("arm_l", "head", "leg_r")])
    return shapes, roi, np.unique(ref.faces[roi]), landmarks


def _precision(p2p_20: np.ndarray, roi_vertices: np.ndarray) -> float:
    """Share of the mirrored shape's ROI vertices (the reference's, by the identity truth) mapped into the ROI."""
    return float(np.isin(p2p_20[roi_vertices], roi_vertices).mean())


def _roi_error(p2p_20: np.ndarray, roi_vertices: np.ndarray, vertices_0: np.ndarray) -> float:
    """Mean distance on the reference between the image of each ROI vertex and its truth (itself)."""
    return float(np.linalg.norm(vertices_0[p2p_20[roi_vertices]] - vertices_0[roi_vertices], axis=1).mean())


def test_three_landmark_pairs_match_a_mirrored_instance_at_every_stage(mirrored):
    shapes, roi, roi_vertices, lm = mirrored
    vertices_0, faces_0 = shapes[0]
    # without landmarks the ROI lands in place but twisted, as its mirror image (about 0.3 off on a body of 4)
    plain = refine_collection(shapes, roi, settings=FAST, last_stage="pairwise")
    plain_error = _roi_error(plain.vertex_map(2, 0, "pairwise"), roi_vertices, vertices_0)
    result = refine_collection(shapes, roi, settings=FAST, landmarks={(0, 2): (lm, lm)})
    for stage in STAGES:
        p2p_20, p2p_02 = result.vertex_map(2, 0, stage), result.vertex_map(0, 2, stage)
        assert _precision(p2p_20, roi_vertices) >= 0.9, stage
        assert _roi_error(p2p_20, roi_vertices, vertices_0) < 0.2 * plain_error, stage
        # each landmark lands on its partner or one of its neighbours (one ring), both ways
        for a, b in ((p2p_20[lm], lm), (p2p_02[lm], lm)):
            ring = [np.unique(faces_0[(faces_0 == v).any(axis=1)]) for v in b]
            assert all(x in r for x, r in zip(a, ring, strict=True)), stage


def test_the_fit_keeps_the_orientation_that_preserves_the_descriptors():
    coll = make_collection(2, 1000, seed=8)
    ref, posed = coll.shapes
    lm = np.array([ref.landmarks[k] for k in ("arm_l", "head", "tail")])
    flipped = match_pair((ref.vertices * MIRROR, ref.faces[:, ::-1]), (ref.vertices, ref.faces), settings=FAST,
                         landmarks=np.stack([lm, lm], axis=1))
    assert flipped.diagnostics["orientation"] == "reversing"
    assert np.mean(flipped.refined_ab == np.arange(len(ref.vertices))) > 0.9
    lm_posed = np.array([posed.landmarks[k] for k in ("arm_l", "head", "tail")])  # a remeshed instance's ids
    same = match_pair((posed.vertices, posed.faces), (ref.vertices, ref.faces), settings=FAST,
                      landmarks=np.stack([lm_posed, lm], axis=1))
    assert same.diagnostics["orientation"] == "preserving"


def test_bad_landmarks_are_refused_with_the_shape_named(mirrored):
    shapes, roi, _, lm = mirrored
    with pytest.raises(ValueError, match="keys must be"):
        refine_collection(shapes, roi, settings=FAST, landmarks={(2, 0): (lm, lm)})
    with pytest.raises(ValueError, match="shape 2"):
        refine_collection(shapes, roi, settings=FAST, landmarks={(0, 2): (lm, lm + 10**6)})


@pytest.fixture(scope="module")
def mirrored_scan():
    """(shapes, ROI faces, truths, landmark ids): the reference, a full posed instance and a cut scan of another
    instance mirrored left-right (vertex ids kept, so its truths are the cut scan's: 2 -> 0 and 2 -> 1), and the
    scan's limb tips with their true partners on the reference."""
    coll = make_collection(3, 1200, seed=6, partial=True)
    ref, full, scan = coll.shapes[0], coll.uncut[1], coll.shapes[2]
    shapes = [(ref.vertices, ref.faces), (full.vertices, full.faces), (scan.vertices * MIRROR, scan.faces[:, ::-1])]
    truths = {0: coll.truth(2, 0), 1: parameter_truth(scan.sphere_points, full.sphere_points)}
    ids_2 = np.array([scan.landmarks[k] for k in ("arm_l", "head")])  # the tips the cut kept
    roi = ball_roi_faces(ref.vertices, ref.faces, ref.landmarks["arm_l"], 0.1)
    return shapes, roi, truths, (truths[0][ids_2], ids_2)


def _scan_error(result, shapes, truths, j: int, stage: str) -> float:
    """Mean geodesic error on shape j (sqrt-area units) of the mirrored scan's map 2 -> j at ``stage``."""
    rows = np.flatnonzero(truths[j] >= 0)
    return mean_geodesic_error(*shapes[j], result.vertex_map(2, j, stage)[rows], truths[j][rows])


def test_two_landmark_pairs_match_a_mirrored_partial_scan_at_every_stage(mirrored_scan):
    shapes, roi, truths, (ids_0, ids_2) = mirrored_scan
    plain = refine_collection(shapes, roi, settings=FAST, partial=[False, False, True])
    result = refine_collection(shapes, roi, settings=FAST, partial=[False, False, True],
                               landmarks={(0, 2): (ids_0, ids_2)})
    orientation = {tuple(e["shapes"]): e["diagnostics"].get("orientation")
                   for e in result.diagnostics["pairwise_edges"]}
    # the scan is matched as its mirror image, to the reference and (taking that orientation) to the instance
    assert orientation[(2, 0)] == "reversing" and orientation[(2, 1)] == "reversing"
    for stage in STAGES[1:]:
        plain_error = _scan_error(plain, shapes, truths, 0, stage)
        # without landmarks the scan lands twisted, its left on the reference's right (about 0.3 of sqrt(area))
        assert plain_error > 0.2, stage
        assert _scan_error(result, shapes, truths, 0, stage) < 0.15 * plain_error, stage
        assert _scan_error(result, shapes, truths, 1, stage) < 0.15 * _scan_error(plain, shapes, truths, 1, stage)
    # the groupwise stages place the mirrored scan by a reflection and keep or improve its pairwise map
    # (measured 0.0184 pairwise, 0.0144 groupwise, 0.0140 roi; a rotation only placed it at 0.031)
    for stage in ("groupwise", "roi"):
        assert _scan_error(result, shapes, truths, 0, stage) <= _scan_error(result, shapes, truths, 0, "pairwise")
    for stage in STAGES:
        assert _within_one_ring(result.vertex_map(2, 0, stage)[ids_2], ids_0, shapes[0][1]), stage
        assert _within_one_ring(result.vertex_map(0, 2, stage)[ids_0], ids_2, shapes[2][1]), stage


def _within_one_ring(images: np.ndarray, partners: np.ndarray, faces: np.ndarray) -> bool:
    """Whether each image (l,) is its partner (l,) or one of the partner's neighbours on the mesh of ``faces``."""
    return all(x in np.unique(faces[(faces == v).any(axis=1)]) for x, v in zip(images, partners, strict=True))
