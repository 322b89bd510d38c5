"""Generated creatures: closed well-shaped meshes, accurate ground truth, near-isometric poses, no symmetry,
consistent cuts, seeded determinism. Every check is against geometry or invariants, not stored outputs."""

from collections import defaultdict

import numpy as np
import pytest
import robust_laplacian
import scipy.sparse as sp
import scipy.sparse.linalg as sla
from scipy.sparse.csgraph import connected_components

from core.synthetic import (
    PEAK_STRAIN,
    PROTRUSIONS,
    SyntheticError,
    cut_by_plane,
    make_collection,
    make_pair,
    make_shape,
)


def edges_of(faces):
    """(E, 2) undirected edges and how many faces hold each."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0, return_counts=True)


def mean_edge_length(vertices, faces):
    e, _ = edges_of(faces)
    return np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1).mean()


def triangle_angles(vertices, faces):
    """(F, 3) interior angles in degrees."""
    p = vertices[faces]
    out = []
    for k in range(3):
        a = p[:, (k + 1) % 3] - p[:, k]
        b = p[:, (k + 2) % 3] - p[:, k]
        cos = (a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
        out.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    return np.stack(out, axis=1)


def total_area(vertices, faces):
    p = vertices[faces]
    return 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum()


def signed_volume(vertices, faces):
    p = vertices[faces]
    return np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0


def fans_per_vertex(faces):
    """Number of edge-connected fans of faces around each vertex (1 on a manifold)."""
    incident = defaultdict(list)
    for f in faces:
        for k in range(3):
            incident[int(f[k])].append((int(f[(k + 1) % 3]), int(f[(k + 2) % 3])))
    fans = {}
    for v, opposite in incident.items():
        parent = list(range(len(opposite)))

        def find(i, parent=parent):
            while parent[i] != i:
                i = parent[i]
            return i

        by_vertex = defaultdict(list)
        for i, (a, b) in enumerate(opposite):
            by_vertex[a].append(i)
            by_vertex[b].append(i)
        for members in by_vertex.values():
            for i in members[1:]:
                parent[find(i)] = find(members[0])
        fans[v] = len({find(i) for i in range(len(opposite))})
    return fans


def boundary_loops(faces, n_vertices):
    e, count = edges_of(faces)
    border = e[count == 1]
    if len(border) == 0:
        return 0
    graph = sp.coo_matrix((np.ones(len(border)), (border[:, 0], border[:, 1])), shape=(n_vertices, n_vertices))
    n_comp, label = connected_components(graph, directed=False)
    return len(np.unique(label[np.unique(border)]))


def unit_area_spectrum(vertices, faces, k):
    v = vertices / np.sqrt(total_area(vertices, faces))
    stiffness, mass = robust_laplacian.mesh_laplacian(np.ascontiguousarray(v), faces)
    return np.sort(sla.eigsh(stiffness, k=k, M=mass, sigma=-1e-3, which="LM")[0])


@pytest.fixture(scope="module")
def rest():
    return make_shape(1500, seed=11)


@pytest.fixture(scope="module")
def posed():
    """Same seed as `rest`: same sphere points and faces, limbs bent as far as they go, moved and scaled."""
    return make_shape(1500, seed=11, deform=1.0, rigid=True, scale=2.5)


@pytest.fixture(scope="module")
def pair():
    return make_pair(1200, 1700, seed=3, deform=0.7)


def test_mesh_arrays_have_documented_shapes(rest):
    assert rest.vertices.shape == (1500, 3) and rest.vertices.dtype == np.float64
    assert rest.faces.ndim == 2 and rest.faces.shape[1] == 3 and rest.faces.dtype == np.int64
    assert rest.sphere_points.shape == (1500, 3)
    np.testing.assert_allclose(np.linalg.norm(rest.sphere_points, axis=1), 1.0, atol=1e-12)


@pytest.mark.parametrize("n, seed, deform", [(500, 0, 0.0), (1500, 11, 1.0), (2500, 7, 0.5)])
def test_meshes_are_closed_oriented_genus0_manifolds(n, seed, deform):
    shape = make_shape(n, seed=seed, deform=deform)
    v, f = shape.vertices, shape.faces
    e, count = edges_of(f)
    assert np.all(count == 2), "every edge must lie in exactly two faces"
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    assert len(np.unique(directed, axis=0)) == len(directed), "neighbouring faces must be oriented alike"
    assert len(v) - len(e) + len(f) == 2
    assert len(np.unique(f)) == len(v)
    assert all(k == 1 for k in fans_per_vertex(f).values())
    assert signed_volume(v, f) > 0, "faces must point outwards"


@pytest.mark.parametrize("seed", range(4))
def test_triangles_are_well_shaped(seed):
    shape = make_shape(1200, seed=seed, deform=1.0)
    angles = triangle_angles(shape.vertices, shape.faces)
    assert angles.min() > 15.0
    assert angles.max() < 130.0


def test_pair_sizes_and_truth_ranges(pair):
    a, b, truth_ab, truth_ba = pair
    assert len(a.vertices) == 1200 and len(b.vertices) == 1700
    assert truth_ab.shape == (1200,) and truth_ba.shape == (1700,)
    assert np.issubdtype(truth_ab.dtype, np.integer) and np.issubdtype(truth_ba.dtype, np.integer)
    assert truth_ab.min() >= 0 and truth_ab.max() < 1700
    assert truth_ba.min() >= 0 and truth_ba.max() < 1200
    assert not np.array_equal(a.faces[: len(b.faces)], b.faces[: len(a.faces)]), "b must be remeshed"


def test_truth_is_accurate_on_unposed_unmoved_shapes():
    a, b, truth_ab, truth_ba = make_pair(1300, 1800, seed=5, deform=0.0, rigid=False)
    h = mean_edge_length(b.vertices, b.faces)
    assert np.linalg.norm(a.vertices - b.vertices[truth_ab], axis=1).mean() < 0.6 * h
    assert np.linalg.norm(a.vertices - b.vertices[truth_ab], axis=1).max() < 1.5 * h
    assert np.linalg.norm(b.vertices - a.vertices[truth_ba], axis=1).mean() < 0.6 * h
    round_trip = np.linalg.norm(a.vertices - a.vertices[truth_ba[truth_ab]], axis=1)
    assert round_trip.mean() < h


def test_truth_maps_tips_to_tips(pair):
    a, b, truth_ab, _ = pair
    assert set(a.landmarks) == {p.name for p in PROTRUSIONS} == set(b.landmarks)
    h_b = mean_edge_length(b.vertices, b.faces)
    for name, tip in a.landmarks.items():
        assert np.linalg.norm(b.vertices[truth_ab[tip]] - b.vertices[b.landmarks[name]]) < 2 * h_b


def test_landmarks_are_limb_tips(rest):
    h = mean_edge_length(rest.vertices, rest.faces)
    for p in PROTRUSIONS:
        tip = rest.vertices[rest.landmarks[p.name]]
        assert abs(np.linalg.norm(tip) - p.reach) < h
        direction = np.asarray(p.direction) / np.linalg.norm(p.direction)
        assert tip @ direction > p.reach - h


def test_rigid_motion_and_scale_are_a_similarity(rest, posed):
    r = posed.rotation
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) > 0
    assert posed.scale == 2.5
    unposed_rest_frame = make_shape(1500, seed=11, deform=1.0)
    np.testing.assert_allclose(posed.unmoved_vertices(), unposed_rest_frame.vertices, atol=1e-10)
    e, _ = edges_of(posed.faces)
    ratio = np.linalg.norm(posed.vertices[e[:, 0]] - posed.vertices[e[:, 1]], axis=1) / np.linalg.norm(
        unposed_rest_frame.vertices[e[:, 0]] - unposed_rest_frame.vertices[e[:, 1]], axis=1
    )
    np.testing.assert_allclose(ratio, 2.5, rtol=1e-10)


def test_pair_is_moved_and_scaled(pair):
    a, b, _, _ = pair
    assert 0.25 <= b.scale <= 4.0
    area_ratio = total_area(b.vertices, b.faces) / total_area(a.vertices, a.faces)
    assert abs(area_ratio / b.scale**2 - 1) < 0.02
    assert np.linalg.norm(b.vertices.mean(0) - a.vertices.mean(0)) > 1e-3
    assert not np.allclose(b.rotation, np.eye(3))


def test_pose_is_near_isometric_and_not_trivial(rest, posed):
    assert np.array_equal(rest.faces, posed.faces)
    np.testing.assert_array_equal(rest.sphere_points, posed.sphere_points)
    x = posed.unmoved_vertices()
    assert abs(total_area(x, posed.faces) / total_area(rest.vertices, rest.faces) - 1) < 0.01
    e, _ = edges_of(rest.faces)
    log_stretch = np.log(
        np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1)
        / np.linalg.norm(rest.vertices[e[:, 0]] - rest.vertices[e[:, 1]], axis=1)
    )
    assert np.abs(log_stretch).mean() < 0.03
    assert np.abs(log_stretch).max() < np.log1p(PEAK_STRAIN) + 0.05
    tail = rest.landmarks["tail"]
    assert np.linalg.norm(x[tail] - rest.vertices[tail]) > 0.3, "the tail tip must move"


def test_pose_leaves_the_body_core_in_place(rest, posed):
    core = np.linalg.norm(rest.vertices, axis=1) < 0.7
    assert core.sum() > 50
    np.testing.assert_allclose(posed.unmoved_vertices()[core], rest.vertices[core], atol=1e-10)


def test_spectrum_has_no_repeated_eigenvalues_and_survives_pose_and_remeshing(pair):
    a, b, _, _ = pair
    lam_a = unit_area_spectrum(a.vertices, a.faces, 12)[1:11]
    gaps = np.diff(lam_a) / lam_a[1:]
    assert gaps.min() > 0.01, f"near-degenerate eigenvalues (relative gaps {np.round(gaps, 3)})"
    lam_b = unit_area_spectrum(b.vertices, b.faces, 12)[1:11]
    np.testing.assert_allclose(lam_b, lam_a, rtol=0.03)


def test_cut_by_plane_keeps_ids_consistent(rest):
    normal = np.array([0.2, 0.3, 1.0])
    unit = normal / np.linalg.norm(normal)
    offset = np.quantile(rest.vertices @ unit, 0.6)
    vertices, faces, kept = cut_by_plane(rest.vertices, rest.faces, normal, offset)
    assert np.all(np.diff(kept) > 0) and kept.max() < len(rest.vertices)
    np.testing.assert_array_equal(vertices, rest.vertices[kept])
    assert np.all(vertices @ unit <= offset)
    original = {tuple(np.roll(f, -np.argmin(f))) for f in rest.faces}
    assert all(tuple(np.roll(f, -np.argmin(f))) in original for f in kept[faces])
    assert faces.min() == 0 and faces.max() == len(vertices) - 1 and len(np.unique(faces)) == len(vertices)
    _, count = edges_of(faces)
    assert count.max() <= 2
    assert all(k == 1 for k in fans_per_vertex(faces).values())
    e, _ = edges_of(faces)
    graph = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(vertices), len(vertices)))
    assert connected_components(graph, directed=False)[0] == 1
    # a sphere with k holes has Euler characteristic 2 - k
    assert len(vertices) - len(e) + len(faces) == 2 - boundary_loops(faces, len(vertices))
    assert 0.4 * len(rest.vertices) < len(vertices) < 0.75 * len(rest.vertices)


def test_cut_by_plane_rejects_bad_planes(rest):
    with pytest.raises(ValueError, match="normal"):
        cut_by_plane(rest.vertices, rest.faces, np.zeros(3), 0.0)
    with pytest.raises(SyntheticError, match="no face"):
        cut_by_plane(rest.vertices, rest.faces, np.array([0.0, 0.0, 1.0]), -10.0)


@pytest.fixture(scope="module")
def partial_collection():
    return make_collection(4, 1000, seed=2, partial=True, deform=0.0, rigid=False)


def test_collection_layout(partial_collection):
    c = partial_collection
    assert len(c.shapes) == len(c.uncut) == len(c.kept_ids) == 4
    np.testing.assert_array_equal(c.kept_ids[0], np.arange(1000))
    assert c.shapes[0] is c.uncut[0]
    for i in range(1, 4):
        shape, whole, kept = c.shapes[i], c.uncut[i], c.kept_ids[i]
        assert 800 <= len(whole.vertices) <= 1200
        assert 0.3 * len(whole.vertices) < len(shape.vertices) < len(whole.vertices)
        np.testing.assert_array_equal(shape.vertices, whole.vertices[kept])
        np.testing.assert_array_equal(shape.sphere_points, whole.sphere_points[kept])
        for name, tip in shape.landmarks.items():
            assert kept[tip] == whole.landmarks[name]


def test_collection_truth_composes_through_cuts(partial_collection):
    c = partial_collection
    ref = c.shapes[0]
    whole = make_collection(4, 1000, seed=2, partial=False, deform=0.0, rigid=False)
    for i in range(1, 4):
        to_ref = c.truth(i, 0)
        assert to_ref.shape == (len(c.shapes[i].vertices),) and to_ref.min() >= 0 and to_ref.max() < 1000
        from_ref = c.truth(0, i)
        assert from_ref.shape == (1000,) and from_ref.min() >= -1 and from_ref.max() < len(c.shapes[i].vertices)
        found = from_ref >= 0
        h = mean_edge_length(c.shapes[i].vertices, c.shapes[i].faces)
        # rest pose, no motion: truth-mapped points coincide up to the sampling
        assert np.linalg.norm(ref.vertices[found] - c.shapes[i].vertices[from_ref[found]], axis=1).mean() < 0.6 * h
        # both samplings are area-uniform: the reference loses about the share of vertices the cut took
        assert abs(found.mean() - len(c.shapes[i].vertices) / len(c.uncut[i].vertices)) < 0.04
        # the uncut instance is the same shape made without cuts, and i -> 0 is kept_ids composed with it
        np.testing.assert_array_equal(c.uncut[i].vertices, whole.shapes[i].vertices)
        np.testing.assert_array_equal(whole.truth(i, 0)[c.kept_ids[i]], to_ref)
    between = c.truth(1, 2)
    assert between.shape == (len(c.shapes[1].vertices),) and between.min() >= -1


def test_partial_collection_cuts_moved_instances():
    c = make_collection(3, 800, seed=9, partial=True)
    assert c.shapes[0].scale == 1.0 and np.allclose(c.shapes[0].rotation, np.eye(3))
    for i in (1, 2):
        assert len(c.shapes[i].vertices) < len(c.uncut[i].vertices)
        assert 0.25 <= c.shapes[i].scale <= 4.0


def test_generation_is_deterministic_by_seed():
    first = make_shape(600, seed=4, deform=0.5, rigid=True, scale=1.5)
    again = make_shape(600, seed=4, deform=0.5, rigid=True, scale=1.5)
    other = make_shape(600, seed=5, deform=0.5, rigid=True, scale=1.5)
    np.testing.assert_array_equal(first.vertices, again.vertices)
    np.testing.assert_array_equal(first.faces, again.faces)
    assert first.landmarks == again.landmarks
    assert not np.allclose(first.sphere_points, other.sphere_points)
    a1, b1, t1, _ = make_pair(600, 700, seed=8)
    a2, b2, t2, _ = make_pair(600, 700, seed=8)
    np.testing.assert_array_equal(b1.vertices, b2.vertices)
    np.testing.assert_array_equal(t1, t2)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(n_vertices=100), "n_vertices"),
        (dict(n_vertices=800, deform=1.5), "deform"),
        (dict(n_vertices=800, scale=0.0), "scale"),
    ],
)
def test_make_shape_rejects_bad_requests(kwargs, message):
    with pytest.raises(SyntheticError, match=message):
        make_shape(**kwargs)


def test_make_collection_rejects_empty():
    with pytest.raises(ValueError, match="n_shapes"):
        make_collection(0)
