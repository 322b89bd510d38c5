"""Bad geometry (issue 6, item 1): each case is refused with a MeshError naming the shape and the problem,
or cleaned by core.mesh.clean_mesh with exact index maps back to the user's vertices.

The defects are planted in a generated creature (a closed genus-0 mesh of 500 distinct vertices) or a
small planar grid, so the clean mesh each case must give back is known without running the code.
"""

import numpy as np
import pytest

from core import MeshError, Settings, compute_spectrum, match_pair
from core.mesh import clean_mesh, p2p_from_user, p2p_to_user
from core.synthetic import make_shape

SETTINGS = Settings(fit_k=20, zoomout_k_final=30, zoomout_samples=0)


def grid(n, spacing=1.0):
    """An n x n planar grid of vertices (n^2, 3) split into 2 (n - 1)^2 triangles."""
    x, y = np.meshgrid(np.arange(n) * spacing, np.arange(n) * spacing, indexing="ij")
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    ids = np.arange(n * n).reshape(n, n)
    a, b, c, d = ids[:-1, :-1].ravel(), ids[1:, :-1].ravel(), ids[1:, 1:].ravel(), ids[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return vertices, faces


@pytest.fixture(scope="module")
def creature():
    shape = make_shape(500, seed=11)
    return shape.vertices, shape.faces


def nearest(points, query):
    """Index of the point nearest to query, by brute force."""
    return int(np.argmin(np.linalg.norm(points - query, axis=1)))


def assert_is_original(clean, vertices, faces):
    """The clean mesh is (vertices, faces) itself and the first len(vertices) user vertices map to themselves."""
    np.testing.assert_array_equal(clean.vertices, vertices)
    np.testing.assert_array_equal(clean.faces, faces)
    np.testing.assert_array_equal(clean.to_user, np.arange(len(vertices)))
    np.testing.assert_array_equal(clean.from_user[: len(vertices)], np.arange(len(vertices)))


# ---------------------------------------------------------------- refused


def refused_cases(vertices, faces):
    """(label, vertices, faces, words the message must contain) for every refused geometry."""
    nan, inf, past, negative = vertices.copy(), vertices.copy(), faces.copy(), faces.copy()
    nan[7, 1] = np.nan
    inf[9, 2] = -np.inf
    past[3, 1] = len(vertices)
    negative[5, 0] = -2
    collinear = np.stack([np.arange(len(vertices), dtype=float), np.zeros(len(vertices)), np.zeros(len(vertices))], 1)
    return [
        ("nan", nan, faces, ["NaN or infinite", "[7]"]),
        ("inf", inf, faces, ["NaN or infinite", "[9]"]),
        ("past the array", vertices, past, [f"outside [0, {len(vertices)})", "first face: 3"]),
        ("negative id", vertices, negative, [f"outside [0, {len(vertices)})", "first face: 5"]),
        ("no faces", vertices, np.zeros((0, 3), np.int64), ["no faces"]),
        ("one face", vertices[:3], faces[:1] * 0 + [0, 1, 2], ["single face"]),
        ("zero area", collinear, faces, ["zero area"]),
        ("overflowing area", vertices * 1e160, faces, ["area overflows"]),
    ]


@pytest.mark.parametrize("case", range(8))
def test_clean_mesh_refuses_unusable_geometry_naming_shape_and_problem(creature, case):
    label, vertices, faces, words = refused_cases(*creature)[case]
    with pytest.raises(MeshError) as info:
        clean_mesh(vertices, faces, name="bunny")
    message = str(info.value)
    assert message.startswith("bunny: "), (label, message)
    for word in words:
        assert word in message, (label, message)


@pytest.mark.parametrize("case", range(8))
@pytest.mark.parametrize("side", [0, 1])
def test_match_pair_surfaces_the_refusal_as_mesh_error_naming_the_shape(creature, case, side):
    label, vertices, faces, words = refused_cases(*creature)[case]
    shapes = [creature, creature]
    shapes[side] = (vertices, faces)
    with pytest.raises(MeshError) as info:
        match_pair(shapes[0], shapes[1], settings=SETTINGS, names=("left", "right"))
    message = str(info.value)
    name = ("left", "right")[side]
    assert message.startswith(f"{name}: "), (label, message)
    if label == "one face":  # prepare_shape without clean_mesh refuses it for its 3 vertices
        assert "single face" in message or ("too few" in message and "eigenpairs" in message), message
    else:
        for word in words:
            assert word in message, (label, message)


def test_too_few_vertices_for_the_eigenpairs_says_how_many_are_needed():
    vertices, faces = grid(5)
    with pytest.raises(MeshError, match=r"^plate: 25 vertices is too few for 30 eigenpairs; .*at least 31 vertices"):
        clean_mesh(vertices, faces, name="plate", n_eigs=30)
    assert len(clean_mesh(vertices, faces, name="plate", n_eigs=24).vertices) == 25


def test_too_few_vertices_left_after_cleaning_is_refused_as_such():
    vertices, faces = grid(6)
    loose = np.vstack([vertices, np.random.default_rng(0).normal(size=(200, 3))])
    with pytest.raises(MeshError, match="plate: 36 vertices after cleaning is too few for 40 eigenpairs"):
        clean_mesh(loose, faces, name="plate", n_eigs=40)


def test_match_pair_refuses_a_mesh_smaller_than_its_basis(creature):
    with pytest.raises(MeshError, match=r"^plate: 36 vertices is too few for \d+ eigenpairs"):
        match_pair(grid(6), creature, settings=SETTINGS, names=("plate", "creature"))


def test_single_face_left_after_dropping_a_zero_area_face_is_refused():
    vertices = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0]])
    with pytest.raises(MeshError, match="sliver: the mesh has a single face after cleaning"):
        clean_mesh(vertices, np.array([[0, 1, 2], [0, 1, 3]]), name="sliver")


# ---------------------------------------------------------------- cleaned


def test_a_clean_mesh_is_returned_unchanged(creature):
    clean = clean_mesh(*creature, name="creature")
    assert_is_original(clean, *creature)
    assert clean.unchanged and clean.notes == [] and clean.represented.all()


def test_split_vertices_are_welded_back_to_the_original(creature):
    vertices, faces = creature
    rng = np.random.default_rng(1)
    split = rng.choice(len(vertices), 40, replace=False)
    copies = len(vertices) + np.arange(len(split))
    messy = faces.copy()
    for v, c in zip(split, copies, strict=True):
        rows = np.flatnonzero((faces == v).any(axis=1))[::2]  # every other face around v uses the copy
        messy[rows] = np.where(messy[rows] == v, c, messy[rows])
    clean = clean_mesh(np.vstack([vertices, vertices[split]]), messy, name="seams")
    assert_is_original(clean, vertices, faces)
    np.testing.assert_array_equal(clean.from_user[copies], split)
    assert clean.represented.all() and not clean.unchanged
    assert clean.notes == ["seams: welded 40 duplicate vertices (exactly equal coordinates)"]


def test_a_triangle_soup_is_welded_into_the_mesh_in_order_of_first_use(creature):
    vertices, faces = creature
    soup_vertices, soup_faces = vertices[faces.ravel()], np.arange(faces.size).reshape(-1, 3)
    clean = clean_mesh(soup_vertices, soup_faces, name="stl")
    # soup vertex s sits on creature vertex faces.ravel()[s]; the kept copy is the first use
    original_of_clean = faces.ravel()[clean.to_user]
    np.testing.assert_array_equal(np.sort(original_of_clean), np.arange(len(vertices)))
    np.testing.assert_array_equal(clean.vertices, vertices[original_of_clean])
    np.testing.assert_array_equal(original_of_clean[clean.faces], faces)
    np.testing.assert_array_equal(original_of_clean[clean.from_user], faces.ravel())
    assert clean.notes == [f"stl: welded {faces.size - len(vertices)} duplicate vertices (exactly equal coordinates)"]


def test_unreferenced_vertices_are_dropped_and_map_to_their_nearest_vertex(creature):
    vertices, faces = creature
    extra = np.array([vertices[17] + [1e-3, 0, 0], [9.0, 9.0, 9.0], vertices[17]])  # the last duplicates 17
    clean = clean_mesh(np.vstack([vertices, extra]), faces, name="loose")
    assert_is_original(clean, vertices, faces)
    n = len(vertices)
    assert clean.from_user[n] == 17 and clean.from_user[n + 1] == nearest(vertices, extra[1])
    assert clean.from_user[n + 2] == 17
    np.testing.assert_array_equal(clean.represented[n:], [False, False, True])
    assert "loose: dropped 2 vertices that belong to no face" in clean.notes


def test_degenerate_and_repeated_faces_are_dropped(creature):
    vertices, faces = creature
    extra = np.array([[4, 4, 9], faces[10, ::-1], faces[20], [3, 3, 3]])
    messy = np.vstack([faces[:50], extra, faces[50:]])
    clean = clean_mesh(vertices, messy, name="dirty")
    assert_is_original(clean, vertices, faces)
    user_of_clean = np.r_[np.arange(50), np.arange(50, len(faces)) + len(extra)]
    np.testing.assert_array_equal(clean.face_to_user, user_of_clean)
    np.testing.assert_array_equal(clean.face_from_user[50:54], -1)
    np.testing.assert_array_equal(clean.faces_from_user_ids([3, 51, 60, 52]), [3, 60 - len(extra)])
    assert clean.notes == [
        "dirty: dropped 2 degenerate faces (a vertex used twice)",
        "dirty: dropped 2 faces repeating the vertices of another face",
    ]


def test_zero_area_face_and_the_vertex_only_it_uses_are_dropped(creature):
    vertices, faces = creature
    a, b = faces[0, 0], faces[0, 1]
    on_edge = vertices[a] + (vertices[b] - vertices[a]) / 3  # collinear with the edge (a, b)
    n = len(vertices)
    clean = clean_mesh(np.vstack([vertices, on_edge]), np.vstack([faces, [[a, n, b]]]), name="sliver")
    assert_is_original(clean, vertices, faces)
    assert clean.from_user[n] == nearest(vertices, on_edge) and not clean.represented[n]
    assert clean.notes == ["sliver: dropped 1 zero-area faces", "sliver: dropped 1 vertices used only by dropped faces"]


def test_welding_that_collapses_a_face_drops_it(creature):
    vertices, faces = creature
    n = len(vertices)
    # a face between vertex 0, a copy of vertex 0 and vertex 1: a zero-area sliver until welded, then degenerate
    clean = clean_mesh(np.vstack([vertices, vertices[:1]]), np.vstack([faces, [[0, n, 1]]]), name="collapsed")
    assert_is_original(clean, vertices, faces)
    assert clean.from_user[n] == 0 and clean.represented[n]
    assert "collapsed: dropped 1 degenerate faces (a vertex used twice)" in clean.notes


def two_islands(creature, small_scale):
    """The creature and a 10 x 10 grid far from it; returns vertices, faces and the grid's vertex ids."""
    vertices, faces = creature
    plate_v, plate_f = grid(10, spacing=small_scale)
    n = len(vertices)
    return np.vstack([vertices, plate_v + [20.0, 0, 0]]), np.vstack([faces, plate_f + n]), n + np.arange(100)


def test_several_components_keep_the_largest_and_name_every_component(creature):
    vertices, faces = creature
    all_v, all_f, plate = two_islands(creature, small_scale=0.01)
    clean = clean_mesh(all_v, all_f, name="scan")
    assert_is_original(clean, vertices, faces)
    assert not clean.represented[plate].any()
    np.testing.assert_array_equal(clean.from_user[plate], [nearest(vertices, p) for p in all_v[plate]])
    (note,) = clean.notes
    assert note.startswith("scan: 2 connected components (500 vertices / ")
    assert ", 100 vertices / " in note and "kept the largest" in note


def test_the_largest_component_is_chosen_by_area_not_vertex_count(creature):
    all_v, all_f, plate = two_islands(creature, small_scale=2.0)  # 100 vertices, far larger than the creature
    clean = clean_mesh(all_v, all_f, name="scan")
    np.testing.assert_array_equal(clean.to_user, plate)
    np.testing.assert_array_equal(clean.vertices, all_v[plate])
    assert clean.notes[0].startswith("scan: 2 connected components (100 vertices / ")


def test_two_islands_give_two_zero_eigenvalues_and_clean_mesh_leaves_one(creature):
    """Why the largest component is kept: each island adds a zero eigenvalue, whose eigenvectors are
    constant on each island, so the 'constant' first basis function the chain fixes is not constant."""
    all_v, all_f, plate = two_islands(creature, small_scale=0.03)
    spec = compute_spectrum(all_v, all_f, 6, cache=False)
    assert spec.evals[1] < 1e-8 < spec.evals[2]
    for island in (np.arange(len(creature[0])), plate):
        assert np.ptp(spec.evecs[island, :2], axis=0).max() < 1e-8
    clean = clean_mesh(all_v, all_f, name="scan")
    clean_spec = compute_spectrum(clean.vertices, clean.faces, 6, cache=False)
    assert clean_spec.evals[1] > 1.0


def test_non_manifold_edges_are_reported_and_the_spectrum_copes(creature):
    vertices, faces = creature
    a, b, c = faces[0]
    normal = np.cross(vertices[b] - vertices[a], vertices[c] - vertices[a])
    tips = (vertices[a] + vertices[b]) / 2 + np.outer([1, 2], 0.1 * normal / np.linalg.norm(normal))
    n = len(vertices)
    finned_v = np.vstack([vertices, tips])
    finned_f = np.vstack([faces, [[a, b, n], [b, a, n + 1]]])  # two fins: edge (a, b) has four faces
    clean = clean_mesh(finned_v, finned_f, name="fin")
    np.testing.assert_array_equal(clean.vertices, finned_v)
    np.testing.assert_array_equal(clean.faces, finned_f)
    assert clean.notes == ["fin: 1 non-manifold edges (shared by more than two faces); kept, the robust Laplacian "
                           "handles them"]
    spec = compute_spectrum(clean.vertices, clean.faces, 20, cache=False)
    gram = spec.evecs.T @ (spec.mass[:, None] * spec.evecs)
    np.testing.assert_allclose(gram, np.eye(20), atol=1e-8)
    assert np.all(np.isfinite(spec.evecs)) and spec.evals[1] > 1.0  # still one component
    residual = spec.stiffness @ spec.evecs - spec.mass[:, None] * spec.evecs * spec.evals
    assert np.abs(residual).max() < 1e-6


def test_user_vertex_maps_go_through_the_clean_meshes_exactly(creature):
    """Maps between the user's vertices and the clean vertices of a mesh with a duplicate whose lower copy is
    unused, an unused duplicate and a loose vertex."""
    vertices, faces = creature
    n = len(vertices)
    messy_v = np.vstack([vertices, vertices[[5, 6]], [[7.0, 7, 7]]])
    messy_f = np.where(faces == 5, n, faces)  # vertex 5 is left unused, its copy n is used: n is the kept copy
    clean = clean_mesh(messy_v, messy_f, name="messy")
    kept = np.r_[0:5, 6:n, n]
    np.testing.assert_array_equal(clean.to_user, kept)
    np.testing.assert_array_equal(clean.vertices, messy_v[kept])
    np.testing.assert_array_equal(kept[clean.faces], messy_f)
    assert clean.from_user[5] == n - 1 and clean.from_user[n] == n - 1 and clean.from_user[n + 1] == 5
    assert clean.from_user[n + 2] == nearest(clean.vertices, messy_v[n + 2])
    np.testing.assert_array_equal(clean.represented, np.arange(n + 3) < n + 2)
    # the identity on the user's vertices is the identity on the clean ones, and back up to exact copies
    np.testing.assert_array_equal(p2p_from_user(np.arange(n + 3), clean, clean), np.arange(n))
    back = p2p_to_user(np.arange(n), clean, clean)
    np.testing.assert_array_equal(messy_v[back[: n + 2]], messy_v[: n + 2])
    truth = np.random.default_rng(3).permutation(n)
    np.testing.assert_array_equal(p2p_from_user(p2p_to_user(truth, clean, clean), clean, clean), truth)
