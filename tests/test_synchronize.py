"""A partial collection's groupwise and roi stages (core.synchronize: every scan placed onto the reference at once),
checked against ground truth: exact maps of cut-out scans stay exact, a scan whose map slid is brought back by the
scans it overlaps, and on a generated partial collection the stages move images by one ring at most and the roi
stage beats the pairwise maps on the ROI."""

import numpy as np
import pytest
from mesh_helpers import one_ring
from scipy.spatial.transform import Rotation

from core import Settings, refine_collection
from core.evaluate import mean_geodesic_error
from core.mesh import inspect_mesh
from core.network import Member
from core.shot import vertex_areas, vertex_normals
from core.spectra import compute_spectrum
from core.synchronize import Placed, mean_edge, orthogonal_fit, overlap_matches, synchronized_stages
from core.synthetic import ball_roi_faces, cut_by_plane, make_collection, make_shape, midpoint_subdivide

FAST = Settings(fit_k=30, zoomout_k_final=40, lmh_k=10, lmh_m=6)


@pytest.fixture(scope="module")
def cut_scans():
    """A generated reference and three overlapping scans cut out of it (same vertices, moved rigidly), with the
    truth: kept_ids, the reference vertex each scan vertex is."""
    ref = make_shape(2500, seed=3)
    V, F = ref.vertices, ref.faces
    center = V.mean(axis=0)
    scans = []
    for k, normal in enumerate(([1.0, 0.0, 0.0], [-1.0, 0.3, 0.0], [0.0, 1.0, 0.2])):
        n = np.asarray(normal) / np.linalg.norm(normal)
        Vc, Fc, kept = cut_by_plane(V, F, n, float(center @ n) + 0.15 * np.ptp(V @ n))
        rotation = Rotation.from_rotvec([0.3 * k, 0.2, -0.1 * k]).as_matrix()
        scans.append((Vc @ rotation.T + [k, -1.0, 0.5], Fc, kept))
    return ref, scans


def test_exact_maps_of_cut_out_scans_stay_exact(cut_scans):
    """Scans that are pieces of the reference get exact pairwise maps; >= 99 % of their vertices keep that image
    through the groupwise and roi stages, the rest within one ring."""
    ref, scans = cut_scans
    shapes = [(ref.vertices, ref.faces)] + [(Vc, Fc) for Vc, Fc, _ in scans]
    roi = ball_roi_faces(ref.vertices, ref.faces, ref.landmarks["head"], 0.1)
    result = refine_collection(shapes, roi, partial=True, settings=FAST)
    ring = one_ring(ref.faces, len(ref.vertices))
    for i, (_, _, kept_ids) in enumerate(scans, start=1):
        pairwise = result.vertex_map(i, 0, "pairwise")
        assert np.mean(pairwise == kept_ids) >= 0.99, i
        for stage in ("groupwise", "roi"):
            p2p = result.vertex_map(i, 0, stage)
            same = p2p == pairwise
            assert same.mean() >= 0.99, (i, stage, same.mean())
            assert all(p in ring[q] for p, q in zip(p2p[~same], pairwise[~same], strict=True)), (i, stage)


def test_scans_that_do_not_overlap_are_placed_alone_and_reported(cut_scans):
    ref, _ = cut_scans
    V, F = ref.vertices, ref.faces
    x = V[:, 0]
    left = cut_by_plane(V, F, np.array([1.0, 0.0, 0.0]), float(x.min() + 0.3 * np.ptp(x)))
    right = cut_by_plane(V, F, np.array([-1.0, 0.0, 0.0]), float(-(x.max() - 0.3 * np.ptp(x))))
    shapes = [(V, F), left[:2], right[:2]]
    roi = ball_roi_faces(V, F, ref.landmarks["head"], 0.1)
    result = refine_collection(shapes, roi, partial=True, settings=FAST)
    assert any("no two scans overlap" in w for w in result.diagnostics["warnings"])
    assert result.diagnostics["synchronization"]["overlaps"] == []
    for i, (_, _, kept_ids) in enumerate((left, right), start=1):
        assert np.mean(result.vertex_map(i, 0, "roi") == kept_ids) >= 0.99


def _member(name, vertices, faces):
    return Member(name, vertices, faces, inspect_mesh(vertices, faces, name), compute_spectrum(vertices, faces, 40),
                  1.0)


def test_overlapping_scans_bring_back_a_scan_whose_map_slid(cut_scans):
    """Scan 2's pairwise map is made to slide along the surface (a smooth shear of its images); placed alone it
    keeps the slide, placed together with the exactly mapped scans it overlaps it lands back near its truth."""
    ref, scans = cut_scans
    V0 = ref.vertices
    members = [_member("reference", V0, ref.faces)] + [_member(f"scan {i}", Vc, Fc)
                                                       for i, (Vc, Fc, _) in enumerate(scans, start=1)]
    maps = {(i, 0): kept.copy() for i, (_, _, kept) in enumerate(scans, start=1)}
    true_2 = scans[1][2]
    X = V0[true_2]
    span = np.ptp(V0, axis=0).max()
    sheared = X + 0.08 * span * np.sin(np.pi * (X[:, 0] - X[:, 0].min()) / np.ptp(X[:, 0]))[:, None] * [0.0, 1.0, 0.0]
    maps[(2, 0)] = np.argmin(((sheared[:, None, :] - V0[None, :, :]) ** 2).sum(axis=2), axis=1)
    parts = [False, True, True, True]

    def error(settings):
        embedding = synchronized_stages(members, maps, parts, {}, settings, "groupwise").embeddings["groupwise"]
        p2p = np.argmin(((embedding[2][:, None, :] - V0[None, :, :].astype(np.float32)) ** 2).sum(axis=2), axis=1)
        return mean_geodesic_error(V0, ref.faces, p2p, true_2)

    slid = mean_geodesic_error(V0, ref.faces, maps[(2, 0)], true_2)
    alone = error(Settings(sync_coupling=0.0))
    together = error(Settings())
    assert slid > 0.02, slid  # the slide is several edges long
    assert together < 0.4 * alone, (slid, alone, together)  # measured 0.010 against 0.043


def _placed(vertices, faces):
    """What overlap_matches reads of a scan already placed in the reference's frame (no displacement basis)."""
    n = len(vertices)
    return Placed(vertices, np.zeros((n, 1)), np.full(n, 1.0 / n), vertex_normals(vertices, faces), vertices,
                  vertex_areas(vertices, faces), mean_edge(vertices, faces))


def test_two_scans_overlap_on_as_much_surface_whatever_their_densities(cut_scans):
    """Two pieces of the reference that share a band of it, in place: their overlap covers the same surface
    unsubdivided as with one subdivided twice and the other once (16x and 4x the vertices); counted in the
    scans' own edges and vertices it shrank with the density (0.5 of the denser scan's edge misses the vertices
    between the other's)."""
    ref, _ = cut_scans
    V, F = ref.vertices, ref.faces
    x = V[:, 0]
    a = cut_by_plane(V, F, np.array([1.0, 0.0, 0.0]), float(x.min() + 0.6 * np.ptp(x)))[:2]
    b = cut_by_plane(V, F, np.array([-1.0, 0.0, 0.0]), float(-(x.min() + 0.4 * np.ptp(x))))[:2]
    spacing = mean_edge(V, F)
    areas = []
    for scan_a, scan_b in ((a, b), (midpoint_subdivide(*midpoint_subdivide(*a)), midpoint_subdivide(*b))):
        placed_a, placed_b = _placed(*scan_a), _placed(*scan_b)
        rows, _ = overlap_matches(scan_a[0], scan_b[0], placed_a, placed_b, spacing)
        areas.append(placed_a.area[rows].sum())
    band = vertex_areas(V, F)[(x >= x.min() + 0.4 * np.ptp(x)) & (x <= x.min() + 0.6 * np.ptp(x))].sum()
    assert areas[0] >= 0.8 * band
    assert areas[1] == pytest.approx(areas[0], rel=0.1)


def test_generated_partial_collection_moves_images_by_one_ring_and_the_roi_stage_beats_pairwise():
    """On a generated partial collection whose pairwise maps are near-exact (a third of an edge off on average), the
    groupwise and roi stages move >= 99 % of the images by one ring at most; both are no worse than the pairwise
    maps, and the roi stage's ROI error is below the pairwise stage's."""
    coll = make_collection(4, 1500, seed=0, partial=True)
    shapes = [(s.vertices, s.faces) for s in coll.shapes]
    ref = coll.shapes[0]
    roi = ball_roi_faces(ref.vertices, ref.faces, ref.landmarks["arm_l"], 0.1)
    result = refine_collection(shapes, roi, partial=True, settings=FAST)
    ring = one_ring(ref.faces, len(ref.vertices))
    roi_0 = result.roi_mask(0)
    errors = {stage: [] for stage in ("pairwise", "groupwise", "roi")}
    for i in range(1, len(shapes)):
        pairwise = result.vertex_map(i, 0, "pairwise")
        truth = coll.truth(i, 0)
        rows = np.flatnonzero(truth >= 0)
        in_roi = rows[roi_0[truth[rows]]]
        for stage in errors:
            p2p = result.vertex_map(i, 0, stage)
            every = mean_geodesic_error(ref.vertices, ref.faces, p2p[rows], truth[rows])
            on_roi = mean_geodesic_error(ref.vertices, ref.faces, p2p[in_roi], truth[in_roi]) if len(in_roi) else None
            errors[stage].append((every, on_roi))
            moved = np.flatnonzero(p2p != pairwise)
            far = [q for q in moved if p2p[q] not in ring[pairwise[q]]]
            assert len(far) <= 0.01 * len(p2p), (i, stage, len(far))
    mean = {stage: (np.mean([e for e, _ in v]), np.mean([r for _, r in v if r is not None])) for stage, v in
            errors.items()}
    for stage in ("groupwise", "roi"):
        assert mean[stage][0] <= mean["pairwise"][0], mean
    assert mean["roi"][1] < mean["pairwise"][1], mean


def test_orthogonal_fit_takes_the_reflection_a_mirrored_point_set_needs():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(200, 3))
    rotation = Rotation.from_rotvec([0.4, -0.3, 0.8]).as_matrix()
    for Q in (rotation, rotation @ np.diag([1.0, -1.0, 1.0])):
        fitted, shift = orthogonal_fit(X, X @ Q.T + [1.0, 2.0, 3.0])
        np.testing.assert_allclose(fitted, Q, atol=1e-9)
        np.testing.assert_allclose(shift, [1.0, 2.0, 3.0], atol=1e-9)


def test_partial_stage_weights_are_validated_settings():
    """Settings.sync_coupling and sync_roi_weight are weights >= 0."""
    for name in ("sync_coupling", "sync_roi_weight"):
        for bad in (-1.0, float("nan"), float("inf")):
            with pytest.raises(ValueError, match=name):
                Settings(**{name: bad})
