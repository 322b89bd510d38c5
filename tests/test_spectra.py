"""Laplacian eigenpairs: A-orthonormality, the eigen-equation, ordering, scaling and rigid invariance,
one zero eigenvalue per connected component, the cache, the point-cloud operator, bad k.

Reference eigenvalues come from our own plain eigsh on the raw operator, so the shift-invert path,
the unit-area rescaling and the sort are checked against an independent solve.
"""

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as sla
from scipy.spatial.transform import Rotation

from core import Settings
from core.mesh import MeshError, face_areas
from core.spectra import clear_cache, compute_spectrum, laplacian, set_disk_cache
from core.synthetic import make_shape

K = 20


@pytest.fixture(scope="module")
def shape():
    s = make_shape(700, seed=11, deform=0.5)
    return s.vertices, s.faces


@pytest.fixture(scope="module")
def spec(shape):
    return compute_spectrum(*shape, K)


def reference_evals(L, mass, k):
    """The k smallest eigenvalues of L x = lam diag(mass) x in the mesh's own units, by a plain eigsh with
    scipy's default factorisation and another shift (independent of compute_spectrum's solve)."""
    shift = -0.01 / mass.sum()  # below the spectrum, whatever the units
    evals = sla.eigsh(L, k=k, M=sp.diags(mass), sigma=shift, which="LM", return_eigenvectors=False)
    return np.sort(evals)


def abs_overlap(spec_1, spec_2):
    """(K,) |<phi1_k, phi2_k>_A|: 1 where two spectra of the same mesh agree up to the sign of column k."""
    return np.abs(np.einsum("nk,n,nk->k", spec_1.evecs, spec_1.mass, spec_2.evecs))


def test_eigenvectors_are_mass_orthonormal(spec):
    gram = spec.evecs.T @ (spec.mass[:, None] * spec.evecs)
    np.testing.assert_allclose(gram, np.eye(K), atol=1e-8)


def test_pairs_solve_the_generalised_eigenproblem(spec):
    residual = spec.stiffness @ spec.evecs - spec.mass[:, None] * spec.evecs * spec.evals[None, :]
    # relative to |L phi| = lam |A phi|, the size of each term
    scale = np.linalg.norm(spec.mass[:, None] * spec.evecs, axis=0) * np.maximum(spec.evals, 1.0)
    assert (np.linalg.norm(residual, axis=0) / scale).max() < 1e-7


def test_evals_ascending_first_zero_and_match_a_dense_solve(shape, spec):
    assert spec.evals.shape == (K,) and spec.evecs.shape == (len(shape[0]), K)
    assert spec.evals[0] == 0.0
    assert np.all(np.diff(spec.evals) >= 0)
    assert spec.evals[1] > 1.0  # connected unit-area shape: a clear gap above the constant
    L, mass = laplacian(*shape)
    # unit area: the mass is divided by the area, so the eigenvalues are multiplied by it
    reference = reference_evals(L, mass, K) * mass.sum()
    np.testing.assert_allclose(spec.evals[1:], reference[1:], rtol=1e-8)
    assert abs(reference[0]) < 1e-8


def test_constant_is_first_eigenvector_and_in_the_kernel(shape, spec):
    # unit area: the A-normalised constant is 1 everywhere (positive by the sign convention)
    np.testing.assert_allclose(spec.evecs[:, 0], 1.0, atol=1e-8)
    ones = np.ones(spec.n_vertices)
    assert np.abs(spec.stiffness @ ones).max() < 1e-10 * np.abs(spec.stiffness.diagonal()).max()
    assert abs(spec.stiffness - spec.stiffness.T).max() < 1e-12 * abs(spec.stiffness).max()


def test_mass_is_unit_area_and_scale_is_sqrt_area(shape, spec):
    assert np.all(spec.mass > 0)
    assert spec.mass.sum() == pytest.approx(1.0, rel=1e-12)
    assert spec.scale == pytest.approx(np.sqrt(face_areas(*shape).sum()), rel=1e-4)


def test_sign_convention_largest_entry_positive(spec):
    cols = np.arange(K)
    assert np.all(spec.evecs[np.argmax(np.abs(spec.evecs), axis=0), cols] > 0)


@pytest.mark.parametrize("s", [0.01, 37.0])
def test_scaling_leaves_unit_area_spectrum_and_multiplies_scale(shape, spec, s):
    V, F = shape
    scaled = compute_spectrum(s * V, F, K)
    np.testing.assert_allclose(scaled.evals, spec.evals, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(abs_overlap(scaled, spec), 1.0, atol=1e-6)
    np.testing.assert_allclose(scaled.mass, spec.mass, rtol=1e-8)
    assert scaled.scale == pytest.approx(s * spec.scale, rel=1e-10)


def test_raw_laplacian_eigenvalues_scale_as_inverse_square(shape):
    V, F = shape
    s = 3.0
    L_1, m_1 = laplacian(V, F)
    L_s, m_s = laplacian(s * V, F)
    np.testing.assert_allclose(m_s, s**2 * m_1, rtol=1e-10)
    np.testing.assert_allclose(reference_evals(L_s, m_s, 8)[1:], reference_evals(L_1, m_1, 8)[1:] / s**2, rtol=1e-8)


def test_rigid_motion_leaves_the_spectrum_unchanged(shape, spec):
    V, F = shape
    R = Rotation.from_rotvec([0.3, -1.1, 2.0]).as_matrix()
    moved = compute_spectrum(V @ R.T + [4.0, -2.0, 7.5], F, K)
    np.testing.assert_allclose(moved.evals, spec.evals, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(abs_overlap(moved, spec), 1.0, atol=1e-6)
    assert moved.scale == pytest.approx(spec.scale, rel=1e-10)


@pytest.mark.parametrize("n_parts", [2, 3])
def test_one_zero_eigenvalue_per_connected_component(n_parts):
    parts = [make_shape(500 + 60 * i, seed=20 + i) for i in range(n_parts)]
    vertices, faces, offset = [], [], 0
    for i, p in enumerate(parts):
        vertices.append(p.vertices + [10.0 * i, 0, 0])  # far apart: no operator may bridge them
        faces.append(p.faces + offset)
        offset += len(p.vertices)
    spec = compute_spectrum(np.concatenate(vertices), np.concatenate(faces), 6, cache=False)
    n_zero = int(np.sum(spec.evals < 1e-8))
    assert n_zero == n_parts, spec.evals
    assert spec.evals[n_parts] > 1.0
    gram = spec.evecs.T @ (spec.mass[:, None] * spec.evecs)
    np.testing.assert_allclose(gram, np.eye(6), atol=1e-8)
    # the kernel is spanned by the component indicators: each kernel vector is constant on every part
    part_of_vertex = np.repeat(np.arange(n_parts), [len(p.vertices) for p in parts])
    for i in range(n_parts):
        assert np.ptp(spec.evecs[part_of_vertex == i, :n_parts], axis=0).max() < 1e-6


def test_cache_returns_the_same_arrays_and_a_truncated_prefix(shape):
    V, F = shape
    clear_cache()
    first = compute_spectrum(V, F, K)
    again = compute_spectrum(V.copy(), F.copy(), K)  # same content, new buffers: found by content
    assert np.shares_memory(again.evecs, first.evecs)
    np.testing.assert_array_equal(again.evals, first.evals)
    np.testing.assert_array_equal(again.evecs, first.evecs)
    fewer = compute_spectrum(V, F, 7)
    assert fewer.k == 7 and fewer.evecs.shape == (len(V), 7)
    assert np.shares_memory(fewer.evecs, first.evecs)
    np.testing.assert_array_equal(fewer.evals, first.evals[:7])
    np.testing.assert_array_equal(fewer.evecs, first.evecs[:, :7])
    np.testing.assert_array_equal(fewer.mass, first.mass)


def test_cache_does_not_serve_other_geometry_or_more_pairs(shape):
    V, F = shape
    base = compute_spectrum(V, F, K)
    nudged = V.copy()
    nudged[0] += 1e-3
    other = compute_spectrum(nudged, F, K)
    assert not np.shares_memory(other.evecs, base.evecs)
    assert not np.array_equal(other.evals, base.evals)
    more = compute_spectrum(V, F, K + 5)
    assert more.k == K + 5
    np.testing.assert_allclose(more.evals[:K], base.evals, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(abs_overlap(more.truncated(K), base), 1.0, atol=1e-6)


def test_disk_cache_serves_a_fresh_memory_cache_and_survives_a_corrupt_file(shape, spec, tmp_path):
    V, F = shape
    set_disk_cache(tmp_path)
    try:
        clear_cache()
        first = compute_spectrum(V, F, K)
        files = list(tmp_path.glob("*.npz"))
        assert len(files) == 1
        clear_cache()  # as in a new process: only the disk copy is left
        loaded = compute_spectrum(V, F, K)
        assert not np.shares_memory(loaded.evecs, first.evecs)
        np.testing.assert_array_equal(loaded.evecs, first.evecs)
        np.testing.assert_array_equal(loaded.evals, first.evals)
        assert abs(loaded.stiffness - first.stiffness).max() == 0
        assert loaded.scale == first.scale and loaded.laplacian == first.laplacian
        files[0].write_bytes(b"not an npz")
        clear_cache()
        recomputed = compute_spectrum(V, F, K)
        np.testing.assert_allclose(recomputed.evals, first.evals, rtol=1e-10, atol=1e-12)
    finally:
        set_disk_cache(None)
        clear_cache()


def test_uncached_recomputation_is_deterministic(shape, spec):
    again = compute_spectrum(*shape, K, cache=False)
    assert not np.shares_memory(again.evecs, spec.evecs)
    np.testing.assert_allclose(again.evals, spec.evals, rtol=1e-10, atol=1e-12)
    # the sign convention makes the columns themselves reproducible, not only their span
    np.testing.assert_allclose(again.evecs, spec.evecs, atol=1e-7)


def test_truncated_refuses_more_pairs_than_computed(spec):
    with pytest.raises(ValueError, match=f"only {K} computed"):
        spec.truncated(K + 1)


def test_project_gives_coefficients_of_band_limited_functions(spec):
    coefs = np.arange(1.0, K + 1.0)
    np.testing.assert_allclose(spec.project(spec.evecs @ coefs), coefs, atol=1e-8)
    pair = np.stack([spec.evecs @ coefs, spec.evecs[:, 3]], axis=1)
    np.testing.assert_allclose(spec.project(pair), np.stack([coefs, np.eye(K)[3]], axis=1), atol=1e-8)


def test_point_cloud_laplacian_option(shape, spec):
    V, F = shape
    pc = compute_spectrum(V, F, K, laplacian_kind="point_cloud")
    assert pc.laplacian == "point_cloud" and spec.laplacian == "mesh"
    np.testing.assert_allclose(pc.evecs.T @ (pc.mass[:, None] * pc.evecs), np.eye(K), atol=1e-8)
    assert pc.evals[0] == 0.0 and np.all(np.diff(pc.evals) >= 0)
    L, mass = laplacian(V, F, "point_cloud")
    np.testing.assert_allclose(pc.evals[1:], reference_evals(L, mass, K)[1:] * mass.sum(), rtol=1e-8)
    # another discretisation of the same surface: the same low spectrum within a factor 2, not equal to it
    assert not np.allclose(pc.evals, spec.evals)
    ratio = pc.evals[1:6] / spec.evals[1:6]
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio


def test_unknown_laplacian_kind_is_rejected(shape):
    with pytest.raises(ValueError, match="laplacian must be one of"):
        compute_spectrum(*shape, K, laplacian_kind="cotan", cache=False)


@pytest.mark.parametrize("sigma", [0.0, 1e-3, np.nan])
def test_a_shift_that_is_not_negative_is_rejected(shape, sigma):
    # the LUs of L - sigma A pivot on the diagonal only, sound while that matrix is positive definite
    with pytest.raises(ValueError, match="plate: the shift sigma must be negative"):
        compute_spectrum(*shape, K, sigma=sigma, name="plate", cache=False)
    with pytest.raises(ValueError, match="Settings.eigsh_sigma must be negative"):
        Settings(eigsh_sigma=sigma)


@pytest.mark.parametrize("k", [0, -3, 700, 701])
def test_bad_k_raises_mesh_error_naming_the_shape(shape, k):
    with pytest.raises(MeshError, match=f"camel: cannot compute {k} eigenpairs on a mesh of 700 vertices"):
        compute_spectrum(*shape, k, name="camel")


def test_invalid_mesh_is_rejected_before_any_solve(shape):
    V, F = shape
    bad = V.copy()
    bad[5, 0] = np.nan
    with pytest.raises(MeshError, match="camel: 1 vertices have NaN"):
        compute_spectrum(bad, F, K, name="camel")


@pytest.fixture(scope="module")
def large():
    """A mesh above a small budget: 6000 vertices, solved exactly and on the coarse space of budget 4000."""
    shape = make_shape(6000, seed=3, deform=0.4)
    exact = compute_spectrum(shape.vertices, shape.faces, 40, cache=False, budget=0)
    coarse = compute_spectrum(shape.vertices, shape.faces, 40, cache=False, budget=4000)
    return shape, exact, coarse


def test_coarse_space_solve_matches_the_exact_eigenpairs(large):
    """Above the budget: eigenvalues within 1 % of shift-invert Lanczos on the whole mesh, A-orthonormal
    eigenvectors spanning the exact ones' subspace (principal angles), the generalised eigenproblem solved."""
    _, exact, coarse = large
    assert coarse.evals[0] == 0.0 and np.all(np.diff(coarse.evals) >= 0)
    assert np.max(np.abs(coarse.evals[1:] - exact.evals[1:]) / exact.evals[1:]) < 0.01
    gram = coarse.evecs.T @ (coarse.mass[:, None] * coarse.evecs)
    assert np.abs(gram - np.eye(40)).max() < 1e-6
    # the first 30 exact eigenvectors lie in the span of the 40 computed (cosines of the principal angles)
    cosines = np.linalg.svd(exact.evecs[:, :30].T @ (exact.mass[:, None] * coarse.evecs), compute_uv=False)
    assert cosines.min() > 0.999
    residual = coarse.stiffness @ coarse.evecs - (coarse.mass[:, None] * coarse.evecs) * coarse.evals
    relative = np.sqrt(np.einsum("nk,nk->k", residual, residual / coarse.mass[:, None]))[1:] / coarse.evals[1:]
    assert relative.max() < 0.1


def test_a_mesh_within_the_budget_is_solved_exactly_and_cached_apart(large):
    shape, exact, coarse = large
    within = compute_spectrum(shape.vertices, shape.faces, 40, cache=False, budget=len(shape.vertices))
    assert np.array_equal(within.evals, exact.evals) and np.array_equal(within.evecs, exact.evecs)
    clear_cache()
    first = compute_spectrum(shape.vertices, shape.faces, 40, budget=4000)
    again = compute_spectrum(shape.vertices, shape.faces, 40, budget=0)  # another method: not served the coarse
    assert np.array_equal(first.evals, coarse.evals) and np.array_equal(again.evals, exact.evals)
    assert not np.array_equal(first.evals, again.evals)
    clear_cache()


def test_coarse_space_keeps_one_zero_eigenvalue_per_piece():
    """Two pieces, one far smaller than a coarse cell and inside a cell of the other (so the grid gives it no seed
    of its own): the coarse solve still finds both constants."""
    big, small = make_shape(3000, seed=2), make_shape(500, seed=4)
    vertices = np.concatenate([big.vertices, 1e-3 * small.vertices + big.vertices[0]])
    faces = np.concatenate([big.faces, small.faces + len(big.vertices)])
    spec = compute_spectrum(vertices, faces, 12, cache=False, budget=2000)
    exact = compute_spectrum(vertices, faces, 12, cache=False, budget=0)
    assert np.sum(spec.evals < 1e-6) == np.sum(exact.evals < 1e-6) == 2
    assert np.max(np.abs(spec.evals[2:] - exact.evals[2:]) / exact.evals[2:]) < 0.01
