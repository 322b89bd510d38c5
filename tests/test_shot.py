"""SHOT descriptors (core.shot): layout, invariances, the flat-patch histogram, robustness to resampling,
locality (what a partial shape needs) and input checks, on generated meshes."""

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

import core.shot as shot_module
from core.mesh import MeshError
from core.nn import nearest_neighbors
from core.shot import N_VOLUMES, describe, descriptor_map, shot, surface_support, vertex_areas
from core.synthetic import cut_by_plane, make_pair, make_shape, midpoint_subdivide


@pytest.fixture(scope="module")
def creature():
    return make_shape(1500, seed=3)


@pytest.fixture(scope="module")
def creature_shot(creature):
    return shot(creature.vertices, creature.faces)


def planar_grid(n: int, rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An n x n vertex grid on the unit square, triangulated, then rotated: (n*n, 3), (2(n-1)^2, 3)."""
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    vertices = np.stack([u.ravel(), v.ravel(), np.zeros(n * n)], axis=1) @ rotation.T
    ids = np.arange(n * n).reshape(n, n)
    a, b, c, d = ids[:-1, :-1].ravel(), ids[1:, :-1].ravel(), ids[1:, 1:].ravel(), ids[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], axis=1), np.stack([a, c, d], axis=1)])
    return vertices, faces


def test_dimension_is_32_volumes_times_bins(creature, creature_shot):
    assert creature_shot.shape == (len(creature.vertices), 512)
    assert creature_shot.dtype == np.float64
    assert shot(creature.vertices, creature.faces, n_bins=11).shape == (len(creature.vertices), 32 * 11)


def test_rows_have_unit_norm(creature_shot):
    np.testing.assert_allclose(np.linalg.norm(creature_shot, axis=1), 1.0, atol=1e-12)
    assert creature_shot.min() >= 0.0


def test_invariant_to_rigid_motion_and_uniform_scale(creature, creature_shot):
    rotation = Rotation.random(random_state=7).as_matrix()
    moved = 3.7 * creature.vertices @ rotation.T + np.array([1.0, -2.0, 5.0])
    np.testing.assert_allclose(shot(moved, creature.faces), creature_shot, atol=1e-6)


def test_vertex_order_and_chunking_do_not_matter(creature, creature_shot, monkeypatch):
    rng = np.random.default_rng(0)
    order = rng.permutation(len(creature.vertices))  # new vertex k is old vertex order[k]
    new_id = np.argsort(order)
    monkeypatch.setattr(shot_module, "_PAIR_BUDGET", 5000)  # many chunks, one query vertex minimum
    permuted = shot(creature.vertices[order], new_id[creature.faces])
    np.testing.assert_allclose(permuted, creature_shot[order], atol=1e-12)


@pytest.mark.parametrize("flip", [False, True])
def test_flat_patch_votes_only_in_the_top_cosine_bin(flip):
    vertices, faces = planar_grid(30, Rotation.random(random_state=1).as_matrix())
    if flip:  # the other orientation: normals reverse, and the LRF's z follows them
        faces = faces[:, ::-1]
    n_bins = 16
    descr = shot(vertices, faces, radius_rel=0.15, n_bins=n_bins).reshape(-1, N_VOLUMES, n_bins)
    np.testing.assert_allclose(np.linalg.norm(descr, axis=(1, 2)), 1.0, atol=1e-12)
    np.testing.assert_allclose(descr[:, :, :-1], 0.0, atol=1e-12)
    # every neighbour lies in the tangent plane, on the border of the two elevation halves: equal split
    grid = descr[:, :, -1].reshape(-1, 8, 2, 2)  # (vertex, azimuth, elevation, shell)
    np.testing.assert_allclose(grid[:, :, 0], grid[:, :, 1], atol=1e-9)


def test_denser_sampling_of_half_the_surface_keeps_descriptors():
    """Splitting every face with centroid x > 0 at its centroid keeps the surface and triples the vertex
    density on that half; area-weighted votes keep the histograms (measured: median dot 0.9987, 10 %
    quantile 0.98; with plain point counts instead of areas 0.983 and 0.78)."""
    shape = make_shape(2000, seed=4)
    vertices, faces = shape.vertices, shape.faces
    centroid = vertices[faces].mean(axis=1)
    split = centroid[:, 0] > 0
    c = len(vertices) + np.arange(split.sum())
    f = faces[split]
    dense_faces = np.concatenate(
        [
            np.stack([f[:, 0], f[:, 1], c], 1),
            np.stack([f[:, 1], f[:, 2], c], 1),
            np.stack([f[:, 2], f[:, 0], c], 1),
            faces[~split],
        ]
    )
    dense_vertices = np.concatenate([vertices, centroid[split]])
    dot = np.einsum("ij,ij->i", shot(vertices, faces), shot(dense_vertices, dense_faces)[: len(vertices)])
    assert np.median(dot) >= 0.99
    assert np.quantile(dot, 0.1) >= 0.9


def test_nearest_descriptor_across_remeshings_lands_near_the_truth():
    """Two independent samplings (2000 and 3000 vertices) of the rest pose, b rotated, moved and scaled:
    the nearest SHOT descriptor of a vertex of a lies within 0.1 sqrt(area) of its true point on b for
    a fraction measured at 0.876 (0.873-0.878 over seeds 0-2; 0.59 with radius 0.08 sqrt(area))."""
    shape_a, shape_b, truth_ab, _ = make_pair(2000, 3000, seed=0, deform=0.0)
    descr_a = shot(shape_a.vertices, shape_a.faces)
    descr_b = shot(shape_b.vertices, shape_b.faces)
    match_ab = nearest_neighbors(descr_b, descr_a)
    scale_b = np.sqrt(vertex_areas(shape_b.vertices, shape_b.faces).sum())
    error = np.linalg.norm(shape_b.vertices[match_ab] - shape_b.vertices[truth_ab], axis=1) / scale_b
    assert np.mean(error < 0.1) >= 0.75


def test_a_dense_meshs_support_follows_its_area_not_its_vertex_count(creature):
    """The creature's own density (68 vertices per ball) is under the bound: every vertex supports. Subdivided
    once (272 per ball) and twice (1090), the support holds about the bound's density whatever the vertex
    count, carries the whole area, and every support vertex stands for its own cell, which lies around it."""
    area = vertex_areas(creature.vertices, creature.faces)
    radius = 0.12 * np.sqrt(area.sum())
    own = surface_support(creature.vertices, area, radius, 150)
    assert np.array_equal(own.ids, np.arange(len(creature.vertices))) and np.array_equal(own.area, area)
    wanted = 150 * area.sum() / (np.pi * radius**2)
    once = midpoint_subdivide(creature.vertices, creature.faces)
    sizes = []
    for vertices, faces in (once, midpoint_subdivide(*once)):
        dense_area = vertex_areas(vertices, faces)
        support = surface_support(vertices, dense_area, radius, 150)
        sizes.append(len(support.ids))
        assert len(support.ids) <= 1.1 * wanted
        assert support.area.sum() == pytest.approx(dense_area.sum())
        assert np.array_equal(support.owner[support.ids], np.arange(len(support.ids)))
        reach = np.linalg.norm(vertices - vertices[support.ids[support.owner]], axis=1)
        assert reach.max() <= 2 * np.sqrt(area.sum() / wanted)
    assert abs(sizes[1] - sizes[0]) <= 0.1 * sizes[0]


def test_support_descriptors_agree_with_the_dense_computation_they_replace(creature):
    """A mesh under the bound is described exactly as shot() does; a twice-subdivided one (24k vertices, a
    support of 6.6k at 300 per ball) agrees at the support vertices with SHOT over every vertex (median
    cosine measured 0.985; the dense mesh against the creature itself: 0.937)."""
    radius = 0.12 * np.sqrt(vertex_areas(creature.vertices, creature.faces).sum())
    exact = describe(creature.vertices, creature.faces, radius=radius, max_neighbors=300)
    np.testing.assert_array_equal(exact.values, shot(creature.vertices, creature.faces))
    np.testing.assert_array_equal(exact.dense(), exact.values)
    vertices, faces = midpoint_subdivide(*midpoint_subdivide(creature.vertices, creature.faces))
    sparse = describe(vertices, faces, radius=radius, max_neighbors=300)
    assert len(sparse.ids) < 0.35 * len(vertices)
    dense = shot(vertices, faces, radius=radius, query=sparse.ids)
    cosine = np.einsum("ij,ij->i", dense, sparse.values)
    assert np.median(cosine) >= 0.97


def test_nearest_descriptor_on_a_dense_remeshing_lands_as_near_as_on_the_mesh_itself():
    """b of test_nearest_descriptor_across_remeshings... subdivided twice (48k vertices) and described from its
    bounded support (300 per ball: 14 % of its vertices): its nearest descriptors land within 0.1 sqrt(area) of
    the truth as often as on b itself (measured 0.884 against 0.876; SHOT on every dense vertex: 0.902, 60x the
    time)."""
    shape_a, shape_b, truth_ab, _ = make_pair(2000, 3000, seed=0, deform=0.0)
    scale_b = np.sqrt(vertex_areas(shape_b.vertices, shape_b.faces).sum())
    descr_a = describe(shape_a.vertices, shape_a.faces,
                       radius=0.12 * np.sqrt(vertex_areas(shape_a.vertices, shape_a.faces).sum()))
    hits = []
    for vertices, faces, bound in ((shape_b.vertices, shape_b.faces, None),
                                   (*midpoint_subdivide(*midpoint_subdivide(shape_b.vertices, shape_b.faces)), 300)):
        descr_b = describe(vertices, faces, radius=0.12 * scale_b, max_neighbors=bound)
        if bound:
            assert len(descr_b.ids) < 0.2 * len(vertices)
        match_ab = descriptor_map(descr_a, descr_b)
        hits.append(np.mean(np.linalg.norm(vertices[match_ab] - vertices[truth_ab], axis=1) / scale_b < 0.1))
    assert hits[1] >= hits[0] - 0.02


def test_a_part_keeps_the_descriptors_of_its_interior(creature):
    """With the same absolute radius, a vertex of a cut shape whose ball, widened by one edge, stays away
    from the removed faces sees exactly the neighbours, areas and normals it had on the full shape."""
    full_area = vertex_areas(creature.vertices, creature.faces).sum()
    radius = 0.1 * np.sqrt(full_area)
    part_vertices, part_faces, kept = cut_by_plane(creature.vertices, creature.faces, np.array([1.0, 0.3, 0.0]), 0.2)
    removed = np.setdiff1d(np.arange(len(creature.vertices)), kept)
    edge = np.linalg.norm(creature.vertices[creature.faces[:, 0]] - creature.vertices[creature.faces[:, 1]], axis=1)
    distance, _ = cKDTree(creature.vertices[removed]).query(part_vertices)
    interior = distance > radius + 2 * edge.max()
    assert interior.sum() > 100
    full = shot(creature.vertices, creature.faces, radius=radius)
    part = shot(part_vertices, part_faces, radius=radius)
    np.testing.assert_allclose(part[interior], full[kept[interior]], atol=1e-12)
    # the part's own sqrt(area) would give another radius, hence other descriptors
    assert not np.allclose(shot(part_vertices, part_faces)[interior], full[kept[interior]], atol=1e-3)


def test_vertices_with_too_few_neighbours_get_zero_rows(creature):
    far = creature.vertices.max(axis=0) + 10.0
    speck = far + 1e-3 * np.eye(3)
    vertices = np.concatenate([creature.vertices, speck])
    n = len(creature.vertices)
    faces = np.concatenate([creature.faces, [[n, n + 1, n + 2]]])
    descr = shot(vertices, faces, min_neighbors=5)
    np.testing.assert_array_equal(descr[n:], 0.0)
    np.testing.assert_allclose(np.linalg.norm(descr[:n], axis=1), 1.0, atol=1e-12)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda v, f: (np.where(np.arange(len(v))[:, None] == 5, np.nan, v), f, {}), "NaN"),
        (lambda v, f: (v, f + len(v), {}), "outside"),
        (lambda v, f: (v[:, :2], f, {}), "shape"),
        (lambda v, f: (v, f, {"normals": np.ones((3, 3))}), "normals"),
        (lambda v, f: (v, f, {"normals": np.zeros_like(v)}), "normals"),
        (lambda v, f: (v, f, {"radius_rel": 0.0}), "radius_rel"),
        (lambda v, f: (v, f, {"radius": -1.0}), "radius"),
        (lambda v, f: (v, f, {"radius": "big"}), "radius"),
        (lambda v, f: (v, f, {"n_bins": 1}), "n_bins"),
        (lambda v, f: (v, f, {"min_neighbors": -1}), "min_neighbors"),
        (lambda v, f: (np.outer(np.arange(len(v)), [1.0, 2.0, 3.0]), f, {}), "zero area"),
    ],
)
def test_bad_input_raises_mesh_error_naming_the_shape(creature, change, message):
    vertices, faces, kwargs = change(creature.vertices, creature.faces)
    with pytest.raises(MeshError, match=message) as info:
        shot(vertices, faces, name="bunny", **kwargs)
    assert "bunny" in str(info.value)
    assert isinstance(info.value, ValueError)
