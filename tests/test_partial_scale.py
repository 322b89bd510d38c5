"""Partial scans in other length units (issue 13 item 2): the scale estimate of match_pair(partial=True), the
similarity fit behind it, and the data-free confidence of a part -> full map.

Truth: a generated partial pair (core.synthetic.make_collection(..., partial=True)), whose part is scaled by a
known factor; its maps are scored against the synthetic correspondence.
"""

import numpy as np
import pytest

from core import Settings, match_pair, refine_collection
from core.align import refine_similarity, similarity_fit
from core.evaluate import mean_geodesic_error
from core.partial import UNIT_FACTORS, PartialMatchError, confidence_verdict, map_confidence, scale_bounds
from core.shot import shot
from core.synthetic import make_collection, make_shape


@pytest.fixture(scope="module")
def pair():
    col = make_collection(2, 1500, seed=4, partial=True)
    return col.shapes[0], col.shapes[1], col.truth(1, 0)


@pytest.fixture(scope="module")
def unscaled(pair):
    ref, part, _ = pair
    return match_pair((part.vertices, part.faces), (ref.vertices, ref.faces), partial=True)


def _error(ref, p2p, truth) -> float:
    return mean_geodesic_error(ref.vertices, ref.faces, p2p, truth)


def test_a_part_in_the_same_units_keeps_the_unit_scale(pair, unscaled):
    ref, _, truth = pair
    d = unscaled.diagnostics
    assert d["scale"] == 1.0 and d["scale_source"] == "unit"
    assert len(d["scale_candidates"]) == 1  # taken at once: no search
    assert _error(ref, unscaled.refined_ab, truth) < 0.05
    assert d["verdict"] == "ok" and d["confidence"] >= 0.6


@pytest.mark.parametrize("factor", [2.5, 1000.0, 0.001])
def test_the_scale_of_a_scaled_part_is_recovered_and_its_maps_are_as_good(pair, unscaled, factor):
    ref, part, truth = pair
    offset = np.array([3.0, -1.0, 2.0]) * factor
    scaled = (part.vertices * factor + offset, part.faces)
    maps = match_pair(scaled, (ref.vertices, ref.faces), partial=True)
    d = maps.diagnostics
    assert abs(d["scale"] / factor - 1) <= 0.05, d["scale_candidates"]
    base = _error(ref, unscaled.refined_ab, truth)
    error = _error(ref, maps.refined_ab, truth)
    assert error <= 1.1 * base, (error, base)
    assert d["verdict"] == "ok"
    # the area ratio is reported in the full shape's units
    assert abs(d["area_ratio"] - unscaled.diagnostics["area_ratio"]) <= 0.05 * unscaled.diagnostics["area_ratio"]
    assert any("scale" in w for w in maps.warnings)


def test_a_given_scale_is_used_as_it_is(pair):
    ref, part, truth = pair
    maps = match_pair((part.vertices * 7.0, part.faces), (ref.vertices, ref.faces), partial=True,
                      settings=Settings(partial_scale=7.0))
    assert maps.diagnostics["scale"] == 7.0 and maps.diagnostics["scale_source"] == "given"
    assert _error(ref, maps.refined_ab, truth) < 0.05


def test_similarity_fit_recovers_a_known_similarity():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(50, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R = q * np.sign(np.linalg.det(q))
    Y = 3.7 * X @ R.T + np.array([1.0, 2.0, -3.0])
    c, R_fit, t_fit = similarity_fit(X, Y)
    assert c == pytest.approx(3.7) and np.allclose(R_fit, R) and np.allclose(t_fit, [1.0, 2.0, -3.0])
    # from a rigid start, with 40 % outliers among the matches
    Y_out = Y.copy()
    Y_out[:20] += rng.normal(size=(20, 3)) * 10
    c, _, _, inliers = refine_similarity(X * 3.5, Y_out, R, np.array([1.0, 2.0, -3.0]), tau=1.0)
    assert c == pytest.approx(3.7 / 3.5) and inliers[20:].all() and not inliers[:20].any()


def test_scale_bounds_and_units():
    lo, hi = scale_bounds(4.0, 1.0, 0.1)  # a part of area 4 against a full shape of area 1: scale >= 2
    assert lo == pytest.approx(1.6) and hi == pytest.approx(2 / np.sqrt(0.1))
    assert 1000.0 in UNIT_FACTORS and 0.001 in UNIT_FACTORS and 25.4 in UNIT_FACTORS


def test_shot_on_query_vertices_equals_those_rows():
    shape = make_shape(600, seed=1)
    full = shot(shape.vertices, shape.faces)
    rows = np.array([5, 100, 3, 599])
    np.testing.assert_allclose(shot(shape.vertices, shape.faces, query=rows), full[rows], atol=1e-12)


def test_confidence_is_high_for_the_truth_and_low_for_a_wrong_map(pair):
    ref, part, truth = pair
    good = map_confidence(part.vertices, part.faces, ref.vertices, ref.faces, truth)
    assert good["confidence"] >= 0.9 and good["geodesic_scale"] == pytest.approx(1.0, rel=0.1)
    # the same map of the part scaled by 1000: unchanged, the scale is divided out
    scaled = map_confidence(part.vertices * 1000, part.faces, ref.vertices, ref.faces, truth)
    assert scaled["confidence"] == good["confidence"]
    wrong = np.random.default_rng(0).permutation(len(ref.vertices))[: len(part.vertices)]
    bad = map_confidence(part.vertices, part.faces, ref.vertices, ref.faces, wrong)
    assert bad["confidence"] <= 0.1
    settings = Settings()
    assert confidence_verdict(good, settings)[0] == "ok"
    verdict, reason = confidence_verdict(bad, settings, "scan")
    assert verdict == "failed" and reason.startswith("scan: could not be matched")


def test_another_object_is_not_matched(pair):
    ref, _, _ = pair
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 40, endpoint=False), np.linspace(0, 2 * np.pi, 16, endpoint=False))
    u, v = u.ravel(), v.ravel()
    torus = np.stack([(1 + 0.35 * np.cos(v)) * np.cos(u), (1 + 0.35 * np.cos(v)) * np.sin(u), 0.35 * np.sin(v)], 1)
    i, j = np.meshgrid(np.arange(40), np.arange(16))
    a, b = (j * 40 + i).ravel(), (j * 40 + (i + 1) % 40).ravel()
    c, d = (((j + 1) % 16) * 40 + i).ravel(), (((j + 1) % 16) * 40 + (i + 1) % 40).ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    with pytest.raises(PartialMatchError, match="could not be matched"):
        match_pair((torus, faces), (ref.vertices, ref.faces), partial=True)


def test_refine_collection_matches_a_scan_in_mm_and_fails_another_object():
    """A partial collection whose second scan is in mm (x 1000): its pairwise map is as good as in the reference's
    units; a torus among the scans is reported failed, with the reason in the warnings."""
    col = make_collection(3, 900, seed=4, partial=True)
    shapes = [(s.vertices, s.faces) for s in col.shapes]
    roi = np.arange(len(col.shapes[0].faces) // 10)
    settings = Settings(fit_k=20, zoomout_k_final=30)
    base = refine_collection(shapes, roi, partial=True, settings=settings, last_stage="pairwise")
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 30, endpoint=False), np.linspace(0, 2 * np.pi, 12, endpoint=False))
    u, v = u.ravel(), v.ravel()
    torus = np.stack([(1 + 0.35 * np.cos(v)) * np.cos(u), (1 + 0.35 * np.cos(v)) * np.sin(u), 0.35 * np.sin(v)], 1)
    i, j = np.meshgrid(np.arange(30), np.arange(12))
    a, b = (j * 30 + i).ravel(), (j * 30 + (i + 1) % 30).ravel()
    c, d = (((j + 1) % 12) * 30 + i).ravel(), (((j + 1) % 12) * 30 + (i + 1) % 30).ravel()
    torus_faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    mm = [shapes[0], shapes[1], (shapes[2][0] * 1000.0, shapes[2][1]), (torus, torus_faces)]
    res = refine_collection(mm, roi, partial=True, settings=settings, last_stage="pairwise")
    assert set(res.failed) == {3}
    assert any("could not be matched" in w for w in res.diagnostics["warnings"])
    ref = col.shapes[0]
    for k in (1, 2):
        before = _error(ref, base.vertex_map(k, 0, "pairwise"), col.truth(k, 0))
        after = _error(ref, res.vertex_map(k, 0, "pairwise"), col.truth(k, 0))
        assert after <= 1.1 * before, (k, after, before)


def test_every_stage_of_a_scan_in_mm_is_as_good_as_in_the_reference_units():
    """The groupwise and roi stages take a scan's areas and trusted vertices in the reference's units: a collection
    whose second scan is in mm gives every stage's maps of that scan as good as the same collection in metres, and
    the pair's estimated scale is in the run's diagnostics."""
    col = make_collection(3, 900, seed=4, partial=True)
    shapes = [(s.vertices, s.faces) for s in col.shapes]
    roi = np.arange(len(col.shapes[0].faces) // 10)
    settings = Settings(fit_k=20, zoomout_k_final=30, cclb_k=20, lmh_k=10, lmh_m=5)
    base = refine_collection(shapes, roi, partial=True, settings=settings)
    mm = [shapes[0], shapes[1], (shapes[2][0] * 1000.0, shapes[2][1])]
    res = refine_collection(mm, roi, partial=True, settings=settings)
    edge = next(e for e in res.diagnostics["pairwise_edges"] if e["shapes"] == [2, 0])
    assert edge["diagnostics"]["scale"] == pytest.approx(1000.0, rel=0.05)
    assert "scale" in next(e for e in base.diagnostics["pairwise_edges"] if e["shapes"] == [1, 0])["diagnostics"]
    ref = col.shapes[0]
    for stage in ("pairwise", "groupwise", "roi"):
        before = _error(ref, base.vertex_map(2, 0, stage), col.truth(2, 0))
        after = _error(ref, res.vertex_map(2, 0, stage), col.truth(2, 0))
        assert after <= 1.1 * before + 1e-3, (stage, after, before)
