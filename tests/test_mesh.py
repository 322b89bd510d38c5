"""Mesh input: validate_mesh refuses every malformed array with a MeshError naming the shape, and
inspect_mesh finds the defects planted in small hand-built meshes."""

import numpy as np
import pytest

from core.mesh import MeshError, face_areas, inspect_mesh, require_clean, validate_mesh
from core.synthetic import make_shape

TETRA_V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
TETRA_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
TETRA_AREA = 1.5 + np.sqrt(3) / 2  # three right triangles with unit legs and an equilateral one of side sqrt 2


def planted_mesh():
    """Two tetrahedra, an unreferenced vertex, a duplicate of vertex 0 in a separate triangle and a
    zero-area face glued to the second tetrahedron. Returns vertices, faces and the planted defects."""
    second = TETRA_V + [5.0, 0, 0]
    extra = np.array(
        [
            [9.0, 9, 9],  # 8: unreferenced
            [0.0, 0, 0],  # 9: duplicate of vertex 0, in its own triangle
            [0.0, 0, -1],  # 10
            [0.0, -1, 0],  # 11
            [5.5, 0, 0],  # 12: midpoint of vertices 4 and 5 -> the face (4, 5, 12) has zero area
        ]
    )
    vertices = np.concatenate([TETRA_V, second, extra])
    faces = np.concatenate([TETRA_F, TETRA_F + 4, [[9, 10, 11], [4, 12, 5]]])
    defects = {
        "unreferenced": [8],
        "duplicates": [[0, 9]],
        "zero_area": [len(faces) - 1],
        "components": [[0, 1, 2, 3], [4, 5, 6, 7, 12], [9, 10, 11]],
        "area": 2 * TETRA_AREA + 0.5,
    }
    return vertices, faces, defects


# ---------------------------------------------------------------- validate_mesh


def test_valid_mesh_is_converted_to_contiguous_float64_and_int64():
    v = np.asfortranarray(TETRA_V.astype(np.float32))
    f = TETRA_F.astype(np.int32)
    V, F = validate_mesh(v, f)
    assert V.dtype == np.float64 and F.dtype == np.int64
    assert V.flags.c_contiguous and F.flags.c_contiguous
    np.testing.assert_array_equal(V, TETRA_V)
    np.testing.assert_array_equal(F, TETRA_F)


def test_integer_valued_float_faces_are_accepted():
    _, F = validate_mesh(TETRA_V, TETRA_F.astype(np.float64))
    assert F.dtype == np.int64
    np.testing.assert_array_equal(F, TETRA_F)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_coordinates_are_rejected(bad):
    v = TETRA_V.copy()
    v[2, 1] = bad
    with pytest.raises(MeshError, match=r"bunny.*NaN or infinite.*\[2\]"):
        validate_mesh(v, TETRA_F, name="bunny")


@pytest.mark.parametrize("bad_id", [4, 100, -1])
def test_out_of_range_face_ids_are_rejected(bad_id):
    f = TETRA_F.copy()
    f[3, 1] = bad_id
    with pytest.raises(MeshError, match=r"bunny.*outside \[0, 4\).*first face: 3"):
        validate_mesh(TETRA_V, f, name="bunny")


@pytest.mark.parametrize("bad_faces", [TETRA_F + 0.5, np.where(TETRA_F == 3, np.nan, TETRA_F)])
def test_non_integer_float_faces_are_rejected(bad_faces):
    with pytest.raises(MeshError, match="bunny.*integers"):
        validate_mesh(TETRA_V, bad_faces, name="bunny")


@pytest.mark.parametrize(
    "vertices, faces, what",
    [
        (TETRA_V[:, :2], TETRA_F, r"vertices must have shape \(N, 3\)"),
        (TETRA_V.ravel(), TETRA_F, r"vertices must have shape \(N, 3\)"),
        (TETRA_V[:2], np.array([[0, 1, 0]]), "at least 3 vertices"),
        (TETRA_V, np.array([[0, 1, 2, 3]]), r"faces must be triangles with shape \(F, 3\)"),
        (TETRA_V, TETRA_F.ravel(), r"faces must be triangles with shape \(F, 3\)"),
        (TETRA_V, np.zeros((0, 3), np.int64), "no faces"),
        (TETRA_V.astype(complex), TETRA_F, "real numbers"),
        (TETRA_V.astype(str), TETRA_F, "real numbers"),
        (TETRA_V, TETRA_F.astype(str), "integers"),
    ],
)
def test_wrong_shapes_and_dtypes_are_rejected(vertices, faces, what):
    with pytest.raises(MeshError, match=f"bunny: .*{what}"):
        validate_mesh(vertices, faces, name="bunny")


def test_mesh_error_is_a_value_error():
    assert issubclass(MeshError, ValueError)


# ---------------------------------------------------------------- inspect_mesh


def test_inspect_finds_every_planted_defect():
    vertices, faces, d = planted_mesh()
    rep = inspect_mesh(*validate_mesh(vertices, faces, "planted"), name="planted")
    assert rep.name == "planted"
    assert (rep.n_vertices, rep.n_faces) == (len(vertices), len(faces))
    np.testing.assert_array_equal(rep.unreferenced_vertices, d["unreferenced"])
    np.testing.assert_array_equal(rep.duplicate_vertices, d["duplicates"])
    np.testing.assert_array_equal(rep.zero_area_faces, d["zero_area"])
    assert rep.area == pytest.approx(d["area"], rel=1e-12)
    assert rep.scale == pytest.approx(np.sqrt(d["area"]), rel=1e-12)
    assert rep.n_components == len(d["components"])


def test_component_labels_group_exactly_the_connected_vertices():
    vertices, faces, d = planted_mesh()
    labels = inspect_mesh(vertices, faces).component_of_vertex
    assert labels.shape == (len(vertices),)
    assert labels[d["unreferenced"]].tolist() == [-1]
    seen = set()
    for comp in d["components"]:
        ids = np.unique(labels[comp])
        assert len(ids) == 1, f"vertices {comp} split over components {ids}"
        seen.add(int(ids[0]))
    assert seen == set(range(len(d["components"])))


def test_warnings_name_the_shape_and_each_defect():
    vertices, faces, _ = planted_mesh()
    text = " | ".join(inspect_mesh(vertices, faces, name="planted").warnings)
    for part in ("1 unreferenced", "1 duplicate", "1 zero-area", "3 connected components"):
        assert f"planted: {part}" in text


def test_clean_generated_shape_has_no_defects():
    shape = make_shape(600, seed=5)
    rep = inspect_mesh(shape.vertices, shape.faces, name="creature")
    assert rep.warnings == []
    assert rep.n_components == 1
    assert (rep.component_of_vertex == 0).all()
    require_clean(rep)


def test_zero_area_surface_is_rejected():
    flat = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    with pytest.raises(MeshError, match="flat: .*zero area"):
        inspect_mesh(flat, np.array([[0, 1, 2]]), name="flat")


def test_require_clean_refuses_unreferenced_vertices():
    vertices, faces, _ = planted_mesh()
    with pytest.raises(MeshError, match=r"planted: 1 vertices belong to no face \(first: \[8\]\)"):
        require_clean(inspect_mesh(vertices, faces, name="planted"))


def test_face_areas_of_known_triangles():
    np.testing.assert_allclose(face_areas(TETRA_V, TETRA_F), [0.5, 0.5, 0.5, np.sqrt(3) / 2], rtol=1e-14)
