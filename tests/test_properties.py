"""Property tests (hypothesis, few small examples) of the core's invariants (issue 6, item 6).

- vertex map <-> functional map round trips on a signed, permuted copy of a basis and on an isometric
  copy (permuted, rigidly moved and scaled) with its own spectrum;
- flipping eigenvector signs leaves p2p_from_fm(fm_from_p2p(...)) unchanged, exactly;
- invert_p2p inverts permutations exactly and gives every hit vertex its smallest preimage;
- rigid motion and uniform scaling of either input leave match_pair's maps unchanged (>= 99 % of vertices);
- clean_mesh undoes planted duplicates, loose vertices, degenerate and repeated faces and islands, with
  index maps that agree with the construction, and is idempotent.

Examples are derandomized so CI is reproducible; the draws still cover the strategies' ranges.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from core import Settings, compute_spectrum, match_pair
from core.maps import fm_from_p2p, invert_p2p, p2p_from_fm
from core.mesh import clean_mesh, p2p_from_user, p2p_to_user
from core.synthetic import make_pair, make_shape

FEW = settings(max_examples=12, deadline=None, derandomize=True)
SOME = settings(max_examples=20, deadline=None, derandomize=True)
PAIR_SETTINGS = Settings(fit_k=20, zoomout_k_final=30, zoomout_samples=0)
K = 30

seeds = st.integers(0, 2**32 - 1)
rotations = st.lists(st.floats(-np.pi, np.pi), min_size=3, max_size=3).map(
    lambda v: Rotation.from_rotvec(v).as_matrix()
)
log_scales = st.floats(-2.0, 2.0)
offsets = st.lists(st.floats(-10.0, 10.0), min_size=3, max_size=3).map(np.array)


@pytest.fixture(scope="module")
def base():
    """A 500-vertex creature and its K eigenpairs."""
    shape = make_shape(500, seed=21, deform=0.4)
    return shape.vertices, shape.faces, compute_spectrum(shape.vertices, shape.faces, K)


@pytest.fixture(scope="module")
def other_spectrum():
    """K eigenpairs of another creature (500 vertices, posed)."""
    shape = make_shape(500, seed=22, deform=0.6)
    return compute_spectrum(shape.vertices, shape.faces, K)


def random_signs(k, seed):
    return np.where(np.random.default_rng(seed).random(k) < 0.5, -1.0, 1.0)


def neighbours_or_equal(p2p, truth, faces):
    """(n,) bool: p2p[q] is truth[q] or joined to it by an edge of faces."""
    n = faces.max() + 1
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    keys = set((edges[:, 0] * n + edges[:, 1]).tolist())
    return np.array([p == t or p * n + t in keys for p, t in zip(p2p.tolist(), truth.tolist(), strict=True)])


# ---------------------------------------------------------------- vertex maps <-> functional maps


@FEW
@given(seed=seeds, k=st.sampled_from([6, 12, K]))
def test_signed_permuted_basis_round_trips_exactly(base, seed, k):
    """Shape 2 is shape 1 with its vertices permuted and the signs of its basis flipped: the vertex map
    2 -> 1 is the permutation, the functional map 1 -> 2 the diagonal of the signs."""
    _, _, spec = base
    rng = np.random.default_rng(seed)
    perm = rng.permutation(spec.n_vertices)
    signs = random_signs(k, seed)
    evecs_1 = spec.evecs[:, :k]
    evecs_2, mass_2 = evecs_1[perm] * signs, spec.mass[perm]
    fm_12 = fm_from_p2p(perm, evecs_1, evecs_2, mass_2)
    np.testing.assert_allclose(fm_12, np.diag(signs), atol=1e-10)
    np.testing.assert_array_equal(p2p_from_fm(fm_12, evecs_1, evecs_2), perm)
    np.testing.assert_array_equal(p2p_from_fm(fm_12, evecs_1, evecs_2, adjoint=True), perm)
    # and the other way: the transposed map recovers the inverse permutation
    np.testing.assert_array_equal(p2p_from_fm(fm_12.T, evecs_2, evecs_1), np.argsort(perm))


@FEW
@given(p2p_seed=seeds, signs_1=seeds, signs_2=seeds, adjoint=st.booleans())
def test_eigenvector_sign_flips_leave_recovered_maps_unchanged(
    base, other_spectrum, p2p_seed, signs_1, signs_2, adjoint
):
    """Any vertex map 2 -> 1, pushed to a functional map and back, is the same for every choice of signs."""
    _, _, spec_1 = base
    spec_2 = other_spectrum
    p2p_21 = np.random.default_rng(p2p_seed).integers(0, spec_1.n_vertices, spec_2.n_vertices)
    s1, s2 = random_signs(K, signs_1), random_signs(K, signs_2)
    fm_12 = fm_from_p2p(p2p_21, spec_1.evecs, spec_2.evecs, spec_2.mass)
    flipped = fm_from_p2p(p2p_21, spec_1.evecs * s1, spec_2.evecs * s2, spec_2.mass)
    np.testing.assert_array_equal(flipped, s2[:, None] * fm_12 * s1[None, :])
    np.testing.assert_array_equal(
        p2p_from_fm(flipped, spec_1.evecs * s1, spec_2.evecs * s2, adjoint=adjoint),
        p2p_from_fm(fm_12, spec_1.evecs, spec_2.evecs, adjoint=adjoint),
    )


@settings(max_examples=8, deadline=None, derandomize=True)
@given(seed=seeds, rotation=rotations, log_scale=log_scales, offset=offsets)
def test_isometric_copy_with_its_own_spectrum_round_trips(base, seed, rotation, log_scale, offset):
    """The copy is the creature permuted, rotated, scaled and moved; its spectrum is computed anew. The true
    map copy -> original, through a functional map and back, comes back but for float32 near-ties between
    adjacent vertices (core/nn.py)."""
    vertices, faces, spec_1 = base
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(vertices))  # vertex q of the copy is vertex perm[q] of the original
    scale = 10.0**log_scale
    copy_v = scale * (vertices[perm] @ rotation.T + offset)
    copy_f = np.argsort(perm)[faces]
    spec_2 = compute_spectrum(copy_v, copy_f, K, cache=False)
    fm_12 = fm_from_p2p(perm, spec_1.evecs, spec_2.evecs, spec_2.mass)
    assert np.abs(np.abs(np.diag(fm_12)) - 1).max() < 1e-3  # distinct eigenvalues: a signed identity
    back = p2p_from_fm(fm_12, spec_1.evecs, spec_2.evecs)
    assert np.mean(back == perm) >= 0.995
    assert neighbours_or_equal(back, perm, faces).all()


# ---------------------------------------------------------------- invert_p2p


@SOME
@given(n=st.integers(1, 400), seed=seeds)
def test_invert_p2p_is_exact_on_permutations(n, seed):
    perm = np.random.default_rng(seed).permutation(n)
    inverse, hit = invert_p2p(perm, n)
    assert hit.all()
    np.testing.assert_array_equal(inverse[perm], np.arange(n))
    np.testing.assert_array_equal(perm[inverse], np.arange(n))


@SOME
@given(n_i=st.integers(1, 200), n_j=st.integers(1, 200), seed=seeds, fill=st.sampled_from(["random", "nearest"]))
def test_invert_p2p_gives_each_hit_vertex_its_smallest_preimage(n_i, n_j, seed, fill):
    rng = np.random.default_rng(seed)
    p2p_ji = rng.integers(0, n_i, n_j)
    p2p_ij, hit = invert_p2p(p2p_ji, n_i, fill=fill, vertices_i=rng.normal(size=(n_i, 3)), seed=seed)
    assert p2p_ij.shape == (n_i,) and p2p_ij.min() >= 0 and p2p_ij.max() < n_j
    np.testing.assert_array_equal(hit, np.isin(np.arange(n_i), p2p_ji))
    for q in np.flatnonzero(hit):
        assert p2p_ij[q] == np.flatnonzero(p2p_ji == q).min()


# ---------------------------------------------------------------- match_pair under rigid motion and scaling


@pytest.fixture(scope="module")
def pair_baseline():
    a, b, _, _ = make_pair(500, 550, seed=5, deform=0.4)
    shapes = [(a.vertices, a.faces), (b.vertices, b.faces)]
    return shapes, match_pair(*shapes, settings=PAIR_SETTINGS)


@settings(max_examples=6, deadline=None, derandomize=True)
@given(moved=st.sampled_from([(0,), (1,), (0, 1)]), rotation=rotations, log_scale=log_scales, offset=offsets)
def test_rigid_motion_and_uniform_scaling_leave_match_pair_maps_unchanged(
    pair_baseline, moved, rotation, log_scale, offset
):
    shapes, baseline = pair_baseline
    scale = 10.0**log_scale
    inputs = [
        (scale * (V @ rotation.T + offset), F) if i in moved else (V, F) for i, (V, F) in enumerate(shapes)
    ]
    maps = match_pair(*inputs, settings=PAIR_SETTINGS)
    for name in ("initial_ab", "initial_ba", "refined_ab", "refined_ba"):
        assert np.mean(getattr(maps, name) == getattr(baseline, name)) >= 0.99, name


# ---------------------------------------------------------------- clean_mesh


def grid(n, spacing):
    x, y = np.meshgrid(np.arange(n) * spacing, np.arange(n) * spacing, indexing="ij")
    ids = np.arange(n * n).reshape(n, n)
    a, b, c, d = ids[:-1, :-1].ravel(), ids[1:, :-1].ravel(), ids[1:, 1:].ravel(), ids[:-1, 1:].ravel()
    return np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], 1), np.concatenate([np.stack([a, b, c], 1),
                                                                                 np.stack([a, c, d], 1)])


def messy_copy(vertices, faces, rng, n_dup, n_loose, n_degenerate, n_repeat, island):
    """The mesh with planted defects, its vertices and faces shuffled.

    Returns messy vertices (M, 3), faces (G, 3) and base_of (M,): the base vertex each messy vertex copies,
    -1 for a loose or island vertex (known from the construction).
    """
    n = len(vertices)
    sources = rng.choice(n, n_dup, replace=False)
    new_v, base_of, new_f = [vertices, vertices[sources]], [np.arange(n), sources], faces.copy()
    for k, v in enumerate(sources):
        rows = np.flatnonzero((faces == v).any(axis=1))
        rows = rows[rng.random(len(rows)) < rng.random()]  # some, none or all faces around v use the copy
        new_f[rows] = np.where(new_f[rows] == v, n + k, new_f[rows])
    new_v.append(rng.normal(scale=3.0, size=(n_loose, 3)))
    base_of.append(np.full(n_loose, -1))
    picks = rng.choice(len(faces), n_degenerate + n_repeat, replace=False)
    extra = [faces[picks[:n_degenerate]][:, [0, 0, 1]], faces[picks[n_degenerate:]][:, rng.permutation(3)]]
    if island:
        plate_v, plate_f = grid(5, spacing=0.05)
        extra.append(plate_f + sum(len(v) for v in new_v))
        new_v.append(plate_v + [30.0, 0, 0])
        base_of.append(np.full(len(plate_v), -1))
    messy_v, messy_f, base_of = np.vstack(new_v), np.vstack([new_f, *extra]), np.concatenate(base_of)
    order = rng.permutation(len(messy_v))  # messy vertex q is built vertex order[q]
    return messy_v[order], np.argsort(order)[messy_f][rng.permutation(len(messy_f))], base_of[order]


@pytest.fixture(scope="module")
def creature():
    shape = make_shape(500, seed=31)
    return shape.vertices, shape.faces


@SOME
@given(
    seed=seeds,
    n_dup=st.integers(0, 40),
    n_loose=st.integers(0, 10),
    n_degenerate=st.integers(0, 5),
    n_repeat=st.integers(0, 5),
    island=st.booleans(),
)
def test_clean_mesh_undoes_planted_defects_with_exact_index_maps(
    creature, seed, n_dup, n_loose, n_degenerate, n_repeat, island
):
    vertices, faces = creature
    rng = np.random.default_rng(seed)
    messy_v, messy_f, base_of = messy_copy(vertices, faces, rng, n_dup, n_loose, n_degenerate, n_repeat, island)
    clean = clean_mesh(messy_v, messy_f, name="messy")
    n = len(vertices)

    # the clean mesh is the creature, relabelled: every clean vertex copies a distinct creature vertex
    base_of_clean = base_of[clean.to_user]
    np.testing.assert_array_equal(np.sort(base_of_clean), np.arange(n))
    np.testing.assert_array_equal(clean.vertices, vertices[base_of_clean])
    as_base = np.sort(base_of_clean[clean.faces], axis=1)
    np.testing.assert_array_equal(np.unique(as_base, axis=0), np.unique(np.sort(faces, axis=1), axis=0))
    assert len(clean.faces) == len(faces)
    # each clean face is its user face, corner by corner
    np.testing.assert_array_equal(clean.vertices[clean.faces], messy_v[messy_f[clean.face_to_user]])
    np.testing.assert_array_equal(clean.face_from_user[clean.face_to_user], np.arange(len(clean.faces)))

    # from_user: an exact copy where the user vertex copies a creature vertex, else the nearest clean vertex
    np.testing.assert_array_equal(clean.represented, base_of >= 0)
    np.testing.assert_array_equal(base_of_clean[clean.from_user[base_of >= 0]], base_of[base_of >= 0])
    np.testing.assert_array_equal(clean.from_user[clean.to_user], np.arange(n))
    for u in np.flatnonzero(base_of < 0):
        dist = np.linalg.norm(clean.vertices - messy_v[u], axis=1)
        assert dist[clean.from_user[u]] == dist.min()

    # vertex maps survive the trip through the user's ids
    truth = rng.permutation(n)
    np.testing.assert_array_equal(p2p_from_user(p2p_to_user(truth, clean, clean), clean, clean), truth)
    assert (any("connected components" in note for note in clean.notes)) == island
    assert (any("welded" in note for note in clean.notes)) == (n_dup > 0)

    # cleaning a clean mesh changes nothing
    again = clean_mesh(clean.vertices, clean.faces, name="messy")
    assert again.unchanged and again.notes == []
    np.testing.assert_array_equal(again.vertices, clean.vertices)
    np.testing.assert_array_equal(again.faces, clean.faces)
