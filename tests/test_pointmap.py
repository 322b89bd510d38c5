"""Precise point maps (core/pointmap.py, issue 11 item 3): vertices of i mapped to points on triangles of j.

Ground truth comes from constructions, never from the code under test:
- the simplex-constrained projection against a dense grid of the simplex and against hand-placed points
  (inside, beyond an edge, beyond a corner, degenerate triangles);
- exact recovery: queries built as barycentric combinations of j's embedding rows on known triangles;
- a brute-force nearest vertex, which the point map must never fit worse than;
- the issue's acceptance test on a generated remeshed pair, whose true image of a vertex of a is the
  point of b's mesh with the same sphere parameter (found by central projection onto b's triangulation
  of its sphere points).
"""

from functools import lru_cache

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from core import pointmap
from core.maps import fm_from_p2p
from core.nn import nearest_neighbors
from core.pointmap import (
    interpolate_on_faces,
    point_map_from_embeddings,
    project_on_triangles,
    vertex_map_from_point_map,
)
from core.spectra import compute_spectrum
from core.synthetic import make_pair, make_shape

SOME = settings(max_examples=25, deadline=None, derandomize=True)


@lru_cache(maxsize=1)
def small_shape():
    """A 600-vertex creature: vertices (N, 3), faces (F, 3)."""
    shape = make_shape(600, seed=11, deform=0.4)
    return shape.vertices, shape.faces


def brute_sq_dist(points, queries):
    """(m, n) squared distances, float64 (small inputs only)."""
    return ((queries[:, None, :] - points[None, :, :]) ** 2).sum(axis=2)


def simplex_grid(n):
    """(G, 3) barycentric weights of a regular grid of the simplex with n steps per side."""
    s, t = np.meshgrid(np.arange(n + 1) / n, np.arange(n + 1) / n)
    keep = s + t <= 1 + 1e-12
    s, t = s[keep], t[keep]
    return np.stack([np.maximum(1 - s - t, 0.0), s, t], axis=1)


# ---------------------------------------------------------------------------------------------------
# the per-triangle constrained least squares


@pytest.mark.parametrize("d", [2, 3, 7])
def test_projection_is_the_minimum_over_the_simplex(d):
    rng = np.random.default_rng(d)
    n = 400
    queries = rng.normal(size=(n, d))
    corners = rng.normal(size=(n, 3, d))
    bary, sq = project_on_triangles(queries, corners)
    assert np.all(bary >= 0) and np.allclose(bary.sum(axis=1), 1.0, atol=1e-12)
    # the returned distance is the distance of the returned point
    point = np.einsum("pk,pkd->pd", bary, corners)
    np.testing.assert_allclose(sq, ((point - queries) ** 2).sum(axis=1), atol=1e-12)
    # and no point of a fine grid of the triangle is nearer
    grid = simplex_grid(120)
    grid_sq = np.array([((grid @ corners[p] - queries[p]) ** 2).sum(axis=1).min() for p in range(n)])
    assert np.all(sq <= grid_sq + 1e-12)


def test_projection_known_answers():
    c = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    lift = np.array([0.0, 0.0, 0.7])  # off the plane: adds 0.49 to every squared distance
    cases = [
        # (query, barycentric, squared distance)
        (np.array([0.5, 0.25, 0.0]), [0.5, 0.25, 0.25], 0.0),  # inside
        (np.array([0.5, 0.25, 0.0]) + lift, [0.5, 0.25, 0.25], 0.49),  # above the inside
        (np.array([0.5, -0.3, 0.0]) + lift, [0.75, 0.25, 0.0], 0.09 + 0.49),  # beyond edge c0 c1
        (np.array([-0.4, 0.5, 0.0]), [0.5, 0.0, 0.5], 0.16),  # beyond edge c0 c2
        (np.array([3.0, -1.0, 0.0]) + lift, [0.0, 1.0, 0.0], 2.0 + 0.49),  # beyond corner c1
        (np.array([-1.0, -1.0, 0.0]), [1.0, 0.0, 0.0], 2.0),  # beyond corner c0
    ]
    # beyond edge c1 c2 (the hypotenuse x + 2y = 2): its midpoint plus the outward normal
    normal = np.array([1.0, 2.0, 0.0]) / np.sqrt(5.0)
    cases.append((np.array([1.0, 0.5, 0.0]) + 0.3 * normal, [0.0, 0.5, 0.5], 0.09))
    queries = np.array([q for q, _, _ in cases])
    bary, sq = project_on_triangles(queries, np.repeat(c[None], len(cases), axis=0))
    np.testing.assert_allclose(bary, [b for _, b, _ in cases], atol=1e-12)
    np.testing.assert_allclose(sq, [s for _, _, s in cases], atol=1e-12)
    # on an edge, the opposite corner's weight is exactly zero (the walk's test relies on it)
    assert bary[2, 2] == 0.0 and bary[3, 1] == 0.0 and bary[6, 0] == 0.0


def test_projection_on_degenerate_triangles():
    # a segment (c2 on the line c0 c1) and a point (all corners equal) in 3-D
    seg = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    dot = np.ones((3, 3))
    queries = np.array([[1.5, 1.0, 0.0], [1.0, 1.0, 1.0]])
    bary, sq = project_on_triangles(queries, np.stack([seg, dot]))
    assert np.all(np.isfinite(bary)) and np.all(bary >= 0)
    np.testing.assert_allclose(bary.sum(axis=1), 1.0)
    np.testing.assert_allclose(bary[0] @ seg, [1.5, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(sq, [1.0, 0.0], atol=1e-12)


# ---------------------------------------------------------------------------------------------------
# point maps on meshes


@SOME
@given(seed=st.integers(0, 2**32 - 1), d=st.integers(1, 12), n_i=st.integers(1, 60), noise=st.floats(0.0, 1.0))
def test_point_map_is_valid_and_never_worse_than_the_nearest_vertex(seed, d, n_i, noise):
    V, F = small_shape()
    rng = np.random.default_rng(seed)
    # a smooth random embedding of j, and queries near it (or far from it)
    emb_j = np.tanh(V @ rng.normal(size=(3, d)) + rng.normal(size=d))
    emb_i = emb_j[rng.integers(0, len(V), n_i)] + noise * rng.normal(size=(n_i, d)) * rng.random((n_i, 1))
    face_ids, bary = point_map_from_embeddings(emb_i, emb_j, F)
    assert face_ids.shape == (n_i,) and face_ids.dtype == np.int64
    assert np.all((face_ids >= 0) & (face_ids < len(F)))
    assert bary.shape == (n_i, 3) and bary.dtype == np.float64
    assert np.all(bary >= 0) and np.allclose(bary.sum(axis=1), 1.0, atol=1e-12)
    fit = ((interpolate_on_faces(emb_j, F, face_ids, bary) - emb_i) ** 2).sum(axis=1)
    nearest_sq = brute_sq_dist(emb_j, emb_i).min(axis=1)
    assert np.all(fit <= nearest_sq * (1 + 1e-9) + 1e-12)
    # an image at a corner is a nearest vertex
    corner = bary.max(axis=1) == 1.0
    at = vertex_map_from_point_map(face_ids, bary, F)[corner]
    np.testing.assert_allclose(
        ((emb_j[at] - emb_i[corner]) ** 2).sum(axis=1), nearest_sq[corner], rtol=1e-9, atol=1e-12
    )


@pytest.mark.parametrize("embedding", ["positions", "lifted"])
@pytest.mark.parametrize("block", [None, 64])
def test_exact_points_are_recovered(embedding, block, monkeypatch):
    if block is not None:  # many tiny blocks: the blocking must not change the answer
        monkeypatch.setattr(pointmap, "_BLOCK_ELEMENTS", block)
    V, F = small_shape()
    emb_j = V if embedding == "positions" else np.hstack([V, 0.3 * np.sin(3.0 * V), 0.2 * V**2])
    rng = np.random.default_rng(5)
    n = 1500
    true_face = rng.integers(0, len(F), n)
    # weights at least 0.05 each: the point is interior, so its triangle is unique
    w = 0.05 + 0.85 * rng.dirichlet(np.ones(3), n)
    emb_i = np.einsum("nk,nkd->nd", w, emb_j[F[true_face]])
    face_ids, bary = point_map_from_embeddings(emb_i, emb_j, F)
    true_points = np.einsum("nk,nkd->nd", w, V[F[true_face]])
    np.testing.assert_allclose(interpolate_on_faces(V, F, face_ids, bary), true_points, atol=1e-8)
    np.testing.assert_array_equal(face_ids, true_face)
    np.testing.assert_allclose(bary, w, atol=1e-8)


def test_vertices_of_a_permuted_copy_map_to_their_own_vertex():
    V, F = small_shape()
    perm = np.random.default_rng(2).permutation(len(V))  # vertex q of i is vertex perm[q] of j
    emb_j = np.hstack([V, np.cos(2.0 * V)])
    face_ids, bary = point_map_from_embeddings(emb_j[perm], emb_j, F)
    np.testing.assert_allclose(bary.max(axis=1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(vertex_map_from_point_map(face_ids, bary, F), perm)


def test_points_on_edges_are_recovered():
    # midpoints of edges: either face of the edge is right, and the far corner's weight is 0
    V, F = small_shape()
    rng = np.random.default_rng(8)
    pick = rng.integers(0, len(F), 500)
    k = rng.integers(0, 3, 500)
    a, b = F[pick, k], F[pick, (k + 1) % 3]
    t = rng.uniform(0.1, 0.9, 500)[:, None]
    queries = (1 - t) * V[a] + t * V[b]
    face_ids, bary = point_map_from_embeddings(queries, V, F)
    np.testing.assert_allclose(interpolate_on_faces(V, F, face_ids, bary), queries, atol=1e-8)
    on_face = F[face_ids]
    assert np.all((on_face == a[:, None]).any(axis=1) & (on_face == b[:, None]).any(axis=1))


def test_walk_leaves_the_nearest_vertex_ring():
    # a flat pair of triangles: the query lies inside (A, B, C) but its nearest vertex is D, whose ring is
    # only (B, A, D); the best point there is on edge AB with no weight on D, so the walk must go on
    A, B, C, D = [0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [2.0, 3.0, 0.0], [2.0, -0.5, 0.0]
    V = np.array([A, B, C, D])
    F = np.array([[0, 1, 2], [1, 0, 3]])
    query = np.array([[2.0, 0.3, 0.0]])
    assert nearest_neighbors(V, query)[0] == 3
    face_ids, bary = point_map_from_embeddings(query, V, F)
    assert face_ids[0] == 0
    np.testing.assert_allclose(bary[0], [0.45, 0.45, 0.1], atol=1e-12)


def test_no_queries():
    V, F = small_shape()
    face_ids, bary = point_map_from_embeddings(np.zeros((0, 3)), V, F)
    assert face_ids.shape == (0,) and bary.shape == (0, 3)


# ---------------------------------------------------------------------------------------------------
# the acceptance test


def true_surface_points(shape_a, shape_b):
    """(N_a, 3) posed points of b's mesh with the sphere parameters of a's vertices.

    The triangle of b's triangulation of its sphere points containing u = sphere_points_a[q] is found
    among the 16 faces of nearest centroid; its weights are those of the central projection of u onto
    the triangle's plane (u = sum beta_k v_k, normalised). b's faces were Delaunay-flipped in 3-D, so a
    few triangles overlap on the sphere; where no candidate contains u the one that comes closest is
    taken (its weights then dip slightly below zero).
    """
    u, P, F = shape_a.sphere_points, shape_b.sphere_points, shape_b.faces
    centroid = P[F].mean(axis=1)
    _, cand = cKDTree(centroid / np.linalg.norm(centroid, axis=1, keepdims=True)).query(u, k=16)
    M = P[F[cand]]  # (N_a, 16, 3 corners, 3 coordinates)
    beta = np.linalg.solve(np.swapaxes(M, -1, -2), np.repeat(u[:, None, :, None], 16, axis=1))[..., 0]
    total = beta.sum(axis=2, keepdims=True)
    w = np.where(total > 0, beta / np.where(total > 0, total, 1.0), -np.inf)
    best = w.min(axis=2).argmax(axis=1)
    rows = np.arange(len(u))
    w, face = w[rows, best], F[cand[rows, best]]
    return np.einsum("nk,nkd->nd", w, shape_b.vertices[face])


def test_point_map_beats_vertex_map_on_a_remeshed_pair():
    k = 40
    shape_a, shape_b, truth_ab, _ = make_pair(1500, 2000, seed=3, deform=0.5, rigid=False)
    target = true_surface_points(shape_a, shape_b)
    # the parameter truth's vertex is the nearest vertex of b's mesh point: half an edge or so away
    edge = np.linalg.norm(shape_b.vertices[shape_b.faces[:, 0]] - shape_b.vertices[shape_b.faces[:, 1]], axis=1)
    assert np.linalg.norm(shape_b.vertices[truth_ab] - target, axis=1).mean() < 0.6 * edge.mean()

    spec_a = compute_spectrum(shape_a.vertices, shape_a.faces, k)
    spec_b = compute_spectrum(shape_b.vertices, shape_b.faces, k)
    # fm_ba (k_a, k_b) is the pull-back by the truth map a -> b; the vertex map a -> b compares rows of
    # Phi_a with rows of Phi_b fm_ba^T (core/maps.py p2p_from_fm with 1 = b, 2 = a)
    fm_ba = fm_from_p2p(truth_ab, spec_b.evecs, spec_a.evecs, spec_a.mass)
    emb_a, emb_b = spec_a.evecs, spec_b.evecs @ fm_ba.T
    p2p_ab = nearest_neighbors(emb_b, emb_a)
    vertex_error = np.linalg.norm(shape_b.vertices[p2p_ab] - target, axis=1).mean()

    face_ids, bary = point_map_from_embeddings(emb_a, emb_b, shape_b.faces, p2p_ij=p2p_ab)
    assert face_ids.shape == (len(shape_a.vertices),)
    points = interpolate_on_faces(shape_b.vertices, shape_b.faces, face_ids, bary)
    point_error = np.linalg.norm(points - target, axis=1).mean()
    corner = bary.max(axis=1) > 1 - 1e-9
    assert point_error <= 0.7 * vertex_error, (point_error, vertex_error)
    assert corner.mean() < 0.2
    # consistent with the vertex map: an image at a corner is the nearest vertex
    rounded = vertex_map_from_point_map(face_ids, bary, shape_b.faces)
    assert np.mean(rounded[corner] == p2p_ab[corner]) >= 0.99 if corner.any() else True
    # without the given vertex map the function finds the same one
    face_again, bary_again = point_map_from_embeddings(emb_a, emb_b, shape_b.faces)
    points_again = interpolate_on_faces(shape_b.vertices, shape_b.faces, face_again, bary_again)
    assert np.mean(np.linalg.norm(points_again - points, axis=1) < 1e-9) >= 0.99


def test_pairwise_point_maps_of_a_partial_scan_beat_its_vertex_map():
    """A cut, remeshed scan's pairwise point map to the reference (extrinsic: the scan placed onto the reference
    by its pairwise map) lies nearer the true surface points than its vertex map, with valid weights both ways."""
    from core import Settings, refine_collection
    from core.synthetic import make_collection

    col = make_collection(2, 2000, seed=6, partial=True)
    ref, scan = col.shapes
    result = refine_collection([(s.vertices, s.faces) for s in col.shapes], np.arange(10), partial=True,
                               settings=Settings(fit_k=20, zoomout_k_final=30), last_stage="pairwise")
    target = true_surface_points(scan, ref)
    vertex_error = np.linalg.norm(ref.vertices[result.vertex_map(1, 0, "pairwise")] - target, axis=1).mean()
    face_ids, bary = result.point_map(1, 0, "pairwise")
    points = interpolate_on_faces(ref.vertices, ref.faces, face_ids, bary)
    point_error = np.linalg.norm(points - target, axis=1).mean()
    assert point_error <= 0.8 * vertex_error, (point_error, vertex_error)
    assert (bary.max(axis=1) > 1 - 1e-9).mean() < 0.2
    face_ids, bary = result.point_map(0, 1, "pairwise")
    assert face_ids.shape == (len(ref.vertices),) and face_ids.max() < len(scan.faces)
    assert np.all(bary >= 0) and np.allclose(bary.sum(axis=1), 1.0)


# ---------------------------------------------------------------------------------------------------
# helpers and input checks


def test_interpolate_on_faces_by_hand():
    faces = np.array([[0, 1, 2], [1, 3, 2]])
    values = np.array([1.0, 10.0, 100.0, 1000.0])
    face_ids = np.array([0, 1, 1])
    bary = np.array([[0.2, 0.3, 0.5], [1.0, 0.0, 0.0], [0.0, 0.25, 0.75]])
    np.testing.assert_allclose(interpolate_on_faces(values, faces, face_ids, bary), [53.2, 10.0, 325.0])
    vectors = np.stack([values, -values], axis=1)  # (N_j, 2)
    np.testing.assert_allclose(
        interpolate_on_faces(vectors, faces, face_ids, bary), [[53.2, -53.2], [10.0, -10.0], [325.0, -325.0]]
    )


def test_vertex_map_from_point_map_takes_the_heaviest_corner():
    faces = np.array([[4, 5, 6], [6, 5, 7]])
    bary = np.array([[0.2, 0.3, 0.5], [0.6, 0.3, 0.1], [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(vertex_map_from_point_map(np.array([0, 1, 1]), bary, faces), [6, 6, 7])


def test_bad_input_is_refused():
    V, F = small_shape()
    with pytest.raises(ValueError, match="equal widths"):
        point_map_from_embeddings(np.zeros((4, 2)), V, F)
    with pytest.raises(ValueError, match="outside"):
        point_map_from_embeddings(V[:4], V, F + 1)
    with pytest.raises(ValueError, match="p2p_ij"):
        point_map_from_embeddings(V[:4], V, F, p2p_ij=np.array([0, 1, 2]))
    with pytest.raises(ValueError, match="p2p_ij"):
        point_map_from_embeddings(V[:4], V, F, p2p_ij=np.array([0, 1, 2, len(V)]))
    with pytest.raises(ValueError, match="lie on a face"):
        point_map_from_embeddings(V[:4], np.vstack([V, [[9.0, 9.0, 9.0]]]), F)
    with pytest.raises(ValueError, match=r"\(P, 3, d\)"):
        project_on_triangles(np.zeros((2, 3)), np.zeros((2, 3, 2)))
