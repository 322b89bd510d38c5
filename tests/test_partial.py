"""Partial shapes: rank/slope estimate, Bidirectional Partial ZoomOut (seed Alg. 1), match_pair(partial=True).

Truth comes from cutting a generated shape by planes: the kept vertex ids are the part -> full map.
"""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from core import Settings, match_pair
from core.evaluate import mean_geodesic_error
from core.maps import invert_p2p
from core.partial import (
    bidirectional_partial_zoomout,
    part_rank,
    partial_sizes,
    partial_zoomout,
)
from core.spectra import compute_spectrum
from core.synthetic import cut_by_plane, make_shape


@pytest.fixture(scope="module")
def full():
    shape = make_shape(2500, seed=0)
    return shape, compute_spectrum(shape.vertices, shape.faces, 100)


@pytest.fixture(
    scope="module", params=[("one plane", [(1.0, 0.3, 0.2)], 0.65), ("two planes", [(1, 0, 0), (0, 1, 0.5)], 0.8)]
)
def part(request, full):
    shape, _ = full
    V, F, kept = shape.vertices, shape.faces, np.arange(len(shape.vertices))
    for normal in request.param[1]:
        n = np.asarray(normal, float) / np.linalg.norm(normal)
        V, F, step = cut_by_plane(V, F, n, np.quantile(V @ n, request.param[2]))
        kept = kept[step]
    return V, F, kept, compute_spectrum(V, F, 100)


def _perturbed(kept, vertices_full, fraction, rng):
    """The true part -> full map with a fraction of rows moved to one of their 30 nearest full vertices."""
    _, neighbours = cKDTree(vertices_full).query(vertices_full[kept], k=30)
    p2p = kept.copy()
    moved = rng.random(len(kept)) < fraction
    p2p[moved] = neighbours[moved, rng.integers(1, 30, moved.sum())]
    return p2p


def test_rank_slope_tracks_area_ratio(full, part):
    _, spec_n = full
    _, _, _, spec_m = part
    area_ratio = (spec_m.scale / spec_n.scale) ** 2
    rank = part_rank(spec_m, spec_n, 60)
    assert abs(rank / 60 - area_ratio) <= 0.2 * area_ratio
    # the full shape against itself: every eigenvalue below the largest one
    assert part_rank(spec_n, spec_n, 60) == 59


def test_sizes_follow_the_slope_rule():
    sizes = partial_sizes(k_init=10, rank=40, k_full=60, n_iter=5)
    assert sizes == [(16, 24), (22, 33), (28, 42), (34, 51), (40, 60)]
    # a start above the rank keeps the sizes fixed at the rank
    assert partial_sizes(k_init=50, rank=40, k_full=60, n_iter=3) == [(40, 60)] * 3


def test_algorithm_1_lowers_both_errors(full, part):
    shape, spec_n = full
    Vp, Fp, kept, spec_m = part
    rng = np.random.default_rng(0)
    p2p_mn = _perturbed(kept, shape.vertices, 0.3, rng)
    p2p_nm, _ = invert_p2p(p2p_mn, len(shape.vertices), fill="random", seed=0)
    back = np.full(len(shape.vertices), -1)
    back[kept] = np.arange(len(kept))
    overlap = back >= 0

    def errors(mn, nm):
        return (
            mean_geodesic_error(shape.vertices, shape.faces, mn, kept),
            mean_geodesic_error(Vp, Fp, nm[overlap], back[overlap]),
        )

    before = errors(p2p_mn, p2p_nm)
    result = bidirectional_partial_zoomout(p2p_mn, p2p_nm, spec_m, spec_n, k_full=60, n_iter=5)
    after = errors(result.p2p_mn, result.p2p_nm)
    assert after[0] < before[0] and after[1] < before[1]
    assert after[1] < 0.5 * before[1]  # the random-filled inversion is what Alg. 1 mostly repairs
    assert result.fm_nm.shape == (result.rank, 60)
    assert result.fm_mn.shape == (60, result.rank)
    assert len(result.p2p_mn) == len(Vp) and result.p2p_mn.max() < len(shape.vertices)
    assert len(result.p2p_nm) == len(shape.vertices) and result.p2p_nm.max() < len(Vp)


def test_partial_zoomout_improves_a_perturbed_map(full, part):
    shape, spec_n = full
    _, _, kept, spec_m = part
    rng = np.random.default_rng(1)
    p2p_mn = _perturbed(kept, shape.vertices, 0.5, rng)
    before = mean_geodesic_error(shape.vertices, shape.faces, p2p_mn, kept)
    after = mean_geodesic_error(shape.vertices, shape.faces, partial_zoomout(p2p_mn, spec_m, spec_n), kept)
    assert after < before


def test_bad_lengths_are_refused(full, part):
    _, spec_n = full
    _, _, kept, spec_m = part
    with pytest.raises(ValueError, match="entries"):
        bidirectional_partial_zoomout(kept[:-1], np.zeros(spec_n.n_vertices, int), spec_m, spec_n)


def test_match_pair_partial_end_to_end(full, part):
    shape, _ = full
    Vp, Fp, kept, _ = part
    settings = Settings(partial_init="descriptor_nn")
    res = match_pair((Vp, Fp), (shape.vertices, shape.faces), partial=True, settings=settings)
    assert res.refined_ab.shape == (len(Vp),) and res.refined_ba.shape == (len(shape.vertices),)
    assert res.covered_b.shape == (len(shape.vertices),) and res.covered_b.dtype == bool
    err_initial = mean_geodesic_error(shape.vertices, shape.faces, res.initial_ab, kept)
    err_refined = mean_geodesic_error(shape.vertices, shape.faces, res.refined_ab, kept)
    assert err_refined <= err_initial
    assert err_refined < 0.1
    # covered vertices are mostly those the part really contains
    truly_covered = np.zeros(len(shape.vertices), bool)
    truly_covered[kept] = True
    assert (res.covered_b & truly_covered).sum() >= 0.7 * res.covered_b.sum()
    for key in ("rank", "slope", "area_ratio", "initialiser"):
        assert key in res.diagnostics


def test_one_landmark_pair_matches_the_parts_mirror_image(full, part):
    """A part mirrored left-right (faces reversed: outward normals) has no rigid motion onto the full shape; one
    landmark pair picks the reflection, and the map sends the landmark to its partner."""
    shape, _ = full
    Vp, Fp, kept, _ = part
    mirrored = (Vp * np.array([1.0, -1.0, 1.0]), Fp[:, ::-1])
    q = int(np.argmax(Vp[:, 1]))  # a part vertex far from the mirror plane
    plain = match_pair(mirrored, (shape.vertices, shape.faces), partial=True)
    res = match_pair(mirrored, (shape.vertices, shape.faces), partial=True, landmarks=np.array([[q, kept[q]]]))
    assert res.diagnostics["orientation"] == "reversing" and "orientation" not in plain.diagnostics
    err = mean_geodesic_error(shape.vertices, shape.faces, res.refined_ab, kept)
    assert err < 0.05 < mean_geodesic_error(shape.vertices, shape.faces, plain.refined_ab, kept)
    assert res.refined_ab[q] == kept[q] and res.initial_ab[q] == kept[q] and res.refined_ba[kept[q]] == q
    with pytest.raises(ValueError, match="outside shape a"):
        match_pair(mirrored, (shape.vertices, shape.faces), partial=True, landmarks=np.array([[len(Vp), 0]]))


def test_extrinsic_refinement_ignores_the_parts_frame(full, part):
    """The default chain (SHOT neighbours, RANSAC rigid alignment, ICP, deformation, geodesic correction)
    assumes one length unit but no common frame: a rotated, shifted part gives the same maps."""
    shape, _ = full
    Vp, Fp, kept, _ = part
    rng = np.random.default_rng(3)
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    Q *= np.sign(np.linalg.det(Q))
    moved = Vp @ Q.T + rng.normal(size=3)
    res = match_pair((Vp, Fp), (shape.vertices, shape.faces), partial=True)
    res_moved = match_pair((moved, Fp), (shape.vertices, shape.faces), partial=True)
    err = mean_geodesic_error(shape.vertices, shape.faces, res.refined_ab, kept)
    err_moved = mean_geodesic_error(shape.vertices, shape.faces, res_moved.refined_ab, kept)
    assert err < 0.05 and err_moved < 0.05
    assert err <= mean_geodesic_error(shape.vertices, shape.faces, res.initial_ab, kept)
    assert res.diagnostics["refinement"] == "extrinsic" and res.diagnostics["alignment_inliers"] > 0.05


def test_consistent_anchors_drop_a_wrong_match():
    from core.align import consistent_anchors

    rng = np.random.default_rng(0)
    pts = rng.random((12, 3))
    dist = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    wrong = dist.copy()
    wrong[4, :] = wrong[:, 4] = np.linalg.norm(pts - (pts[4] + 0.8), axis=1)  # anchor 4 matched far away
    wrong[4, 4] = 0
    keep = consistent_anchors(dist, wrong, 0.03)
    assert 4 not in keep and len(keep) == 11


def test_landmarks_steer_ransac_to_the_motion_they_agree_with():
    """Two rigid motions among the matches (the larger carries 35 %, the other 25 %): ransac_rigid finds the larger,
    a single landmark pair of the other steers ransac_with_landmarks to it."""
    from core.align import ransac_rigid, ransac_with_landmarks

    rng = np.random.default_rng(2)
    X = rng.random((400, 3))
    motions = []
    for _ in range(2):
        Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        motions.append((Q * np.sign(np.linalg.det(Q)), rng.normal(size=3)))
    group = rng.choice(3, size=400, p=[0.35, 0.25, 0.4])  # 2: wrong matches
    Y = rng.random((400, 3)) * 3
    for g, (Q, shift) in enumerate(motions):
        Y[group == g] = X[group == g] @ Q.T + shift
    Q_small, shift_small = motions[1]
    R, _, _ = ransac_rigid(X, Y, 0.01)
    assert np.allclose(R, motions[0][0], atol=1e-6)
    x_lm = np.array([[0.5, 0.5, 0.5]])
    R, t, inliers, carried = ransac_with_landmarks(X, Y, x_lm, x_lm @ Q_small.T + shift_small, 0.01, 0.05)
    assert np.allclose(R, Q_small, atol=1e-6) and np.allclose(t, shift_small, atol=1e-6)
    assert inliers[group == 1].all() and carried.all()


def test_ransac_rigid_recovers_a_motion_from_mostly_wrong_matches():
    from core.align import ransac_rigid

    rng = np.random.default_rng(1)
    X = rng.random((400, 3))
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    Q *= np.sign(np.linalg.det(Q))
    Y = X @ Q.T + [1.0, -2.0, 0.5]
    wrong = rng.random(400) < 0.8
    Y[wrong] = rng.random((wrong.sum(), 3)) * 3
    R, t, inliers = ransac_rigid(X, Y, 0.01)
    assert np.allclose(R, Q, atol=1e-6) and np.allclose(t, [1.0, -2.0, 0.5], atol=1e-6)
    assert inliers[~wrong].all()
