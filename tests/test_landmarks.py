"""Landmarks (refine_collection(..., landmarks=...)): a mirrored instance, which the automatic match confuses
with its mirror image, is matched with three landmark pairs, and each landmark keeps its partner at every
stage."""

import numpy as np
import pytest

from core import Settings, match_pair, refine_collection
from core.synthetic import ball_roi_faces, make_collection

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
    with pytest.raises(ValueError, match="partial"):
        refine_collection(shapes, roi, settings=FAST, partial=True, landmarks={(0, 2): (lm, lm)})
