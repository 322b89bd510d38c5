"""Collections and ROIs at the edges (issue 6 items 2-3): one instance, an identical or mirrored instance,
very different resolutions, an instance that fails, and ROIs that are tiny, whole, on a boundary, on a
dropped island or outside a partial scan. Each is refined correctly or refused/reported clearly."""

import numpy as np
import pytest

from core.collection import RoiError, refine_collection
from core.evaluate import mean_geodesic_error
from core.settings import Settings
from core.synthetic import ball_roi_faces, cut_by_plane, make_pair, make_shape, parameter_truth

FAST = Settings(fit_k=30, zoomout_k_final=50, cclb_k=30, cclb_m=20, lmh_k=10, lmh_m=6, zoomout_samples=0,
                partial_k_full=40, partial_part_eigs=60)


@pytest.fixture(scope="module")
def pair():
    return make_pair(900, 1000, seed=7, deform=0.4)


def tip_roi(shape, fraction=0.08):
    return ball_roi_faces(shape.vertices, shape.faces, shape.landmarks["arm_l"], fraction)


def error_to_reference(result, i, ref, truth_i0, stage="roi"):
    return mean_geodesic_error(ref.vertices, ref.faces, result.vertex_map(i, 0, stage), truth_i0)


def test_one_instance_is_a_collection(pair):
    a, b, _, truth_ba = pair
    res = refine_collection([(a.vertices, a.faces), (b.vertices, b.faces)], tip_roi(a), settings=FAST)
    assert res.edges == [(0, 1), (1, 0)]
    assert error_to_reference(res, 1, a, truth_ba) < 0.03


def test_an_instance_identical_to_the_reference_maps_to_itself(pair):
    a, b, _, truth_ba = pair
    shapes = [(a.vertices, a.faces), (a.vertices.copy(), a.faces.copy()), (b.vertices, b.faces)]
    res = refine_collection(shapes, tip_roi(a), settings=FAST)
    for stage in ("pairwise", "groupwise", "roi"):
        assert (res.vertex_map(1, 0, stage) == np.arange(len(a.vertices))).mean() > 0.97, stage
    assert error_to_reference(res, 2, a, truth_ba) < 0.03


def test_a_mirrored_instance_is_matched_to_its_mirror_image(pair):
    a, b, _, truth_ba = pair
    mirrored = a.vertices * np.array([-1.0, 1.0, 1.0])
    # mirroring reverses the faces' orientation; a mesh importer would keep the winding, so do we
    shapes = [(a.vertices, a.faces), (mirrored, a.faces), (b.vertices, b.faces)]
    res = refine_collection(shapes, tip_roi(a), settings=FAST)
    # the true map of the mirrored copy is the identity on vertex ids; the orientation term must not flip it
    assert error_to_reference(res, 1, a, np.arange(len(a.vertices))) < 0.05


def test_very_different_resolutions(pair):
    a, _, _, _ = pair
    fine = make_shape(6000, seed=8, deform=0.4)
    coarse = make_shape(600, seed=9, deform=0.4)
    shapes = [(a.vertices, a.faces), (fine.vertices, fine.faces), (coarse.vertices, coarse.faces)]
    res = refine_collection(shapes, tip_roi(a), settings=FAST)
    for i, s in ((1, fine), (2, coarse)):
        truth = parameter_truth(s.sphere_points, a.sphere_points)
        assert error_to_reference(res, i, a, truth) < 0.05, i


def test_an_instance_that_fails_is_reported_and_the_rest_is_refined(pair):
    a, b, _, truth_ba = pair
    broken = b.vertices.copy()
    broken[5] = np.nan
    shapes = [(a.vertices, a.faces), (broken, b.faces), (b.vertices, b.faces)]
    res = refine_collection(shapes, tip_roi(a), settings=FAST, names=["ref", "broken scan", "good scan"])
    assert set(res.failed) == {1} and "NaN" in res.failed[1]
    assert res.diagnostics["failed"] == {"broken scan": res.failed[1]}
    with pytest.raises(ValueError, match="broken scan was not refined.*NaN"):
        res.vertex_map(1, 0)
    assert error_to_reference(res, 2, a, truth_ba) < 0.03
    assert all(1 not in e for e in res.edges)
    # the refined shapes keep their own indices: shape 2's ROI is shape 2's
    assert res.roi_mask(2).shape == res.roi_function(2).shape == (len(b.vertices),)
    np.testing.assert_array_equal(res.roi_mask(2), res.roi_mask(0)[res.vertex_map(2, 0, "pairwise")])
    with pytest.raises(ValueError, match="broken scan was not refined"):
        res.roi_mask(1)


def test_a_broken_reference_is_refused(pair):
    a, b, _, _ = pair
    with pytest.raises(ValueError, match="ref: .*NaN"):
        refine_collection([(a.vertices * np.nan, a.faces), (b.vertices, b.faces)], [0], settings=FAST,
                          names=["ref", "scan"])


def test_roi_of_one_face_and_of_the_whole_mesh(pair):
    a, b, _, truth_ba = pair
    shapes = [(a.vertices, a.faces), (b.vertices, b.faces)]
    one = refine_collection(shapes, [int(tip_roi(a)[0])], settings=FAST)
    assert one.roi_mask(0).sum() == 3
    assert any("too few for" in w for w in one.diagnostics["warnings"])  # K' capped to what 3 vertices hold
    whole = refine_collection(shapes, np.arange(len(a.faces)), settings=FAST)
    assert whole.roi_mask(1).all()
    for res in (one, whole):
        assert error_to_reference(res, 1, a, truth_ba) < 0.03


def test_roi_touching_the_boundary_of_an_open_reference(pair):
    a, b, _, _ = pair
    V, F, _ = cut_by_plane(a.vertices, a.faces, np.array([0.0, 0.0, 1.0]), float(np.quantile(a.vertices[:, 2], 0.85)))
    boundary_faces = np.flatnonzero(np.isin(F, _boundary_vertices(F)).any(axis=1))
    res = refine_collection([(V, F), (b.vertices, b.faces)], boundary_faces[:40], settings=FAST)
    assert res.roi_mask(0).sum() > 0 and res.roi_mask(1).sum() > 0


def _boundary_vertices(faces):
    edges = np.sort(np.vstack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    return np.unique(unique[counts == 1])


def test_roi_on_an_island_the_cleaning_drops_is_refused(pair):
    a, b, _, _ = pair
    offset = a.vertices.max(axis=0) + 5.0
    island = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]]) + offset
    vertices = np.vstack([a.vertices, island])
    faces = np.vstack([a.faces, [[len(a.vertices), len(a.vertices) + 1, len(a.vertices) + 2]]])
    with pytest.raises(RoiError, match="dropped"):
        refine_collection([(vertices, faces), (b.vertices, b.faces)], [len(a.faces)], settings=FAST)


def test_roi_outside_a_partial_scan_is_reported_for_that_shape(pair):
    a = pair[0]
    b = make_shape(1000, seed=11, deform=0.4)  # a scan in the reference's units, as partial matching needs
    roi = tip_roi(a, 0.05)
    tip = b.vertices[b.landmarks["arm_l"]]
    normal = tip - b.vertices.mean(axis=0)
    normal /= np.linalg.norm(normal)
    # cut the instance so that the arm (the ROI) is gone
    heights = b.vertices @ normal
    V, F, _ = cut_by_plane(b.vertices, b.faces, normal, float(heights.max() - 0.55 * np.ptp(heights)))
    res = refine_collection([(a.vertices, a.faces), (V, F)], roi, partial=True,
                            settings=FAST, names=["ref", "scan"])
    assert res.diagnostics["shapes"][1]["roi_covered_fraction"] < 0.5
    assert any(w.startswith("scan: this scan covers only") for w in res.diagnostics["warnings"])
    assert res.roi_mask(1).sum() < 0.5 * res.roi_mask(0).sum()  # stray matches by the cut, not the ROI
