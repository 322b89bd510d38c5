"""Tests of core.evaluate: geodesic distances against arc length on spheres, error and cycle invariants."""

import numpy as np
import pytest
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from core import evaluate
from core.evaluate import (
    GeodesicSolver,
    cycle_error,
    geodesic_pairs,
    geodesic_solver,
    mean_geodesic_error,
    pointwise_geodesic_error,
)
from core.mesh import MeshError


def fibonacci_sphere(n):
    """Unit sphere: convex hull of n Fibonacci points, faces oriented outwards."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    r = np.sqrt(1 - z * z)
    phi = np.pi * (1 + 5**0.5) * i
    v = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    f = ConvexHull(v).simplices
    normal = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    inward = (normal * v[f].mean(axis=1)).sum(axis=1) < 0
    f[inward] = f[inward][:, ::-1]
    return v, f


def uv_sphere(n_lat, n_lon):
    """Unit sphere on a latitude-longitude grid: vertex 1 + ring * n_lon + k sits at longitude 2 pi k / n_lon.

    Rotating by 2 pi s / n_lon about z maps vertices onto vertices, which gives exact vertex maps with
    known geodesic displacement. Returns vertices, faces, latitude of each vertex, the shift map.
    """
    lat = np.linspace(-np.pi / 2, np.pi / 2, n_lat + 2)[1:-1]
    lon = 2 * np.pi * np.arange(n_lon) / n_lon
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    ring = np.stack([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)], axis=-1).reshape(-1, 3)
    v = np.concatenate([[[0.0, 0.0, -1.0]], ring, [[0.0, 0.0, 1.0]]])
    south, north = 0, len(v) - 1
    idx = 1 + np.arange(n_lat * n_lon).reshape(n_lat, n_lon)
    nxt = np.roll(idx, -1, axis=1)
    quads_a, quads_b, quads_c, quads_d = idx[:-1], nxt[:-1], nxt[1:], idx[1:]
    faces = [
        np.stack([quads_a, quads_b, quads_c], -1).reshape(-1, 3),
        np.stack([quads_a, quads_c, quads_d], -1).reshape(-1, 3),
        np.stack([np.full(n_lon, south), nxt[0], idx[0]], -1),
        np.stack([np.full(n_lon, north), idx[-1], nxt[-1]], -1),
    ]
    latitude = np.concatenate([[-np.pi / 2], la.ravel(), [np.pi / 2]])

    def shift(s):
        """(N,) int: the vertex at the same latitude, s longitude steps further (poles stay)."""
        out = np.arange(len(v))
        out[1:-1] = (np.roll(idx, -s, axis=1)).ravel()
        return out

    return v, np.concatenate(faces), latitude, shift


def torus(n_u=40, n_v=20, big=1.0, small=0.35):
    u, w = np.meshgrid(2 * np.pi * np.arange(n_u) / n_u, 2 * np.pi * np.arange(n_v) / n_v, indexing="ij")
    v = np.stack(
        [(big + small * np.cos(w)) * np.cos(u), (big + small * np.cos(w)) * np.sin(u), small * np.sin(w)], -1
    ).reshape(-1, 3)
    idx = np.arange(n_u * n_v).reshape(n_u, n_v)
    a, b = idx, np.roll(idx, -1, axis=0)
    c, d = np.roll(b, -1, axis=1), np.roll(a, -1, axis=1)
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return v, f


def arc(v, s, t):
    return np.arccos(np.clip((v[s] * v[t]).sum(axis=1), -1.0, 1.0))


def noisy_map(v, f, rng, frac=0.5):
    """(N,) int: identity with a random fraction of vertices sent to a random neighbour's neighbour."""
    n = len(v)
    p2p = np.arange(n)
    nbr = {i: set() for i in range(n)}
    for a, b in np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]):
        nbr[a].add(b)
        nbr[b].add(a)
    for q in rng.choice(n, int(frac * n), replace=False):
        first = rng.choice(sorted(nbr[q]))
        p2p[q] = rng.choice(sorted(nbr[first] - {q}))
    return p2p


@pytest.fixture(scope="module")
def sphere():
    return fibonacci_sphere(1500)


@pytest.fixture(scope="module")
def sphere_pairs(sphere):
    v, _ = sphere
    rng = np.random.default_rng(0)
    s, t = rng.integers(0, len(v), 200), rng.integers(0, len(v), 200)
    keep = (arc(v, s, t) > 0.2) & (arc(v, s, t) < 2.8)  # away from the source and the antipode
    return s[keep], t[keep]


def test_heat_distances_match_arc_length_on_sphere(sphere, sphere_pairs):
    v, f = sphere
    s, t = sphere_pairs
    ratio = geodesic_pairs(v, f, s, t) / arc(v, s, t)
    assert abs(ratio.mean() - 1) < 0.03
    assert np.abs(ratio - 1).max() < 0.06


def test_graph_distances_overestimate_within_ten_percent(sphere, sphere_pairs):
    v, f = sphere
    s, t = sphere_pairs
    exact = arc(v, s, t)
    graph = geodesic_pairs(v, f, s, t, method="graph")
    refined = geodesic_pairs(v, f, s, t, method="graph_refined")
    # polyhedral paths are slightly shorter than arcs only through the chord effect (~h^2 / 24)
    assert np.all(graph >= 0.995 * exact)
    assert 1.0 < (graph / exact).mean() < 1.10
    assert np.all(refined <= graph + 1e-12)
    assert np.all(refined >= 0.995 * exact)
    assert abs((refined / exact).mean() - 1) < 0.5 * abs((graph / exact).mean() - 1)


@pytest.mark.parametrize("method", evaluate.METHODS)
def test_distance_is_zero_at_the_source(sphere, method):
    v, f = sphere
    src = np.array([0, 17, 900])
    rows = GeodesicSolver(v, f, method=method).distances_from(src)
    assert rows.shape == (3, len(v))
    np.testing.assert_array_equal(rows[np.arange(3), src], 0.0)
    assert np.all(rows >= 0)


@pytest.mark.parametrize("method", evaluate.METHODS)
def test_other_components_are_at_infinite_distance(method):
    v, f = fibonacci_sphere(200)
    two_v, two_f = np.concatenate([v, v + [5.0, 0.0, 0.0]]), np.concatenate([f, f + len(v)])
    rows = GeodesicSolver(two_v, two_f, method=method).distances_from([0, 250])
    assert np.all(np.isfinite(rows[0, :200])) and np.all(np.isinf(rows[0, 200:]))
    assert np.all(np.isinf(rows[1, :200])) and np.all(np.isfinite(rows[1, 200:]))


@pytest.mark.parametrize("method", ["heat", "graph"])
def test_pairs_with_repeated_sources_and_tiny_cache_match_single_rows(method):
    v, f = torus(20, 10)
    rng = np.random.default_rng(1)
    s, t = rng.integers(0, 12, 60), rng.integers(0, len(v), 60)
    single = np.array(
        [GeodesicSolver(v, f, method=method).distances_from([a])[0, b] for a, b in zip(s, t, strict=True)]
    )
    tiny = GeodesicSolver(v, f, method=method, cache_bytes=1)
    np.testing.assert_allclose(tiny.pairs(s, t), single, rtol=1e-6)
    np.testing.assert_allclose(tiny.pairs(s[::-1], t[::-1]), single[::-1], rtol=1e-6)


def test_solver_is_shared_by_mesh_content():
    v, f = torus(12, 8)
    solver = geodesic_solver(v, f)
    assert geodesic_solver(v.copy(), f.copy()) is solver
    assert geodesic_solver(v, f, method="graph") is not solver
    moved = v.copy()
    moved[0] += 0.01
    assert geodesic_solver(moved, f) is not solver


@pytest.mark.parametrize("normalize", ["sqrt_area", "bbox_percent", None])
def test_identity_map_has_zero_error(normalize):
    v, f = torus()
    ident = np.arange(len(v))
    assert mean_geodesic_error(v, f, ident, ident, normalize=normalize) == 0.0


def test_error_of_a_longitude_shift_matches_arc_length():
    v, f, lat, shift = uv_sphere(20, 40)
    quarter = shift(10)
    # a quarter turn about z moves a point at latitude phi by this arc
    exact = np.arccos(np.sin(lat) ** 2)
    ident = np.arange(len(v))
    # on this regular grid the heat method reads about 3 % short
    err = mean_geodesic_error(v, f, quarter, ident, normalize=None)
    assert err == pytest.approx(exact.mean(), rel=0.04)
    # sqrt of the unit sphere's area 4 pi; the inscribed polyhedron's is a little smaller
    scaled = mean_geodesic_error(v, f, quarter, ident)
    assert scaled == pytest.approx(exact.mean() / np.sqrt(4 * np.pi), rel=0.04)
    bbox = mean_geodesic_error(v, f, quarter, ident, normalize="bbox_percent")
    assert bbox == pytest.approx(100 * exact.mean() / (2 * np.sqrt(3)), rel=0.04)


def test_error_is_invariant_to_rigid_motion_and_scale():
    v, f = torus()
    p2p = noisy_map(v, f, np.random.default_rng(2))
    ident = np.arange(len(v))
    rot = Rotation.from_euler("xyz", [0.3, -1.1, 2.0]).as_matrix()
    moved = 3.7 * v @ rot.T + np.array([5.0, -2.0, 0.5])
    shifted = 3.7 * v + np.array([5.0, -2.0, 0.5])
    base = mean_geodesic_error(v, f, p2p, ident)
    assert base > 0
    assert mean_geodesic_error(moved, f, p2p, ident) == pytest.approx(base, rel=1e-6)
    # the axis-aligned bounding box turns with the shape, so only translation and scale leave it alone
    base_bbox = mean_geodesic_error(v, f, p2p, ident, normalize="bbox_percent")
    assert mean_geodesic_error(shifted, f, p2p, ident, normalize="bbox_percent") == pytest.approx(base_bbox, rel=1e-6)
    raw = mean_geodesic_error(v, f, p2p, ident, normalize=None)
    assert mean_geodesic_error(moved, f, p2p, ident, normalize=None) == pytest.approx(3.7 * raw, rel=1e-6)


def test_mask_restricts_the_average():
    v, f = torus()
    n = len(v)
    ident = np.arange(n)
    wrong = noisy_map(v, f, np.random.default_rng(3), frac=1.0)
    mask = np.zeros(n, bool)
    mask[: n // 3] = True
    right_inside = np.where(mask, ident, wrong)
    assert mean_geodesic_error(v, f, right_inside, ident, mask=mask) == 0.0
    assert mean_geodesic_error(v, f, right_inside, ident) > 0
    wrong_inside = np.where(mask, wrong, ident)
    total = mean_geodesic_error(v, f, wrong_inside, ident)
    masked = mean_geodesic_error(v, f, wrong_inside, ident, mask=mask)
    assert masked == pytest.approx(total * n / mask.sum(), rel=1e-9)


def test_truth_given_as_corresponding_rows():
    """The .vts format: row k of A matches row k of B; a is b with its vertices permuted."""
    v_b, f_b = torus()
    n = len(v_b)
    rng = np.random.default_rng(4)
    perm_ab = rng.permutation(n)  # vertex q of a is vertex perm_ab[q] of b
    rows_a = rng.choice(n, n // 2, replace=False)
    rows_b = perm_ab[rows_a]
    p2p_ab = perm_ab.copy()
    off_rows = np.setdiff1d(np.arange(n), rows_a)
    p2p_ab[off_rows] = rng.integers(0, n, len(off_rows))
    assert mean_geodesic_error(v_b, f_b, p2p_ab, rows_b, rows_a=rows_a) == 0.0
    assert mean_geodesic_error(v_b, f_b, p2p_ab, perm_ab) > 0
    # a mask on a keeps the rows whose vertex of a lies inside it
    p2p_ab[rows_a[:10]] = (perm_ab[rows_a[:10]] + 7) % n
    mask = np.zeros(n, bool)
    mask[rows_a[10:]] = True
    assert mean_geodesic_error(v_b, f_b, p2p_ab, rows_b, rows_a=rows_a, mask=mask) == 0.0
    assert mean_geodesic_error(v_b, f_b, p2p_ab, rows_b, rows_a=rows_a) > 0


def test_pointwise_error_is_per_row():
    v, f, lat, shift = uv_sphere(20, 40)
    pred = shift(10)  # a quarter turn
    err = pointwise_geodesic_error(v, f, pred, np.arange(len(v)), normalize=None)
    exact = np.arccos(np.sin(lat) ** 2)
    assert err.shape == (len(v),)
    assert err[0] == 0 and err[-1] == 0  # the poles stay put
    np.testing.assert_allclose(err, exact, rtol=0.05)


def test_identity_cycle_has_zero_error():
    v, f = torus()
    n = len(v)
    maps = {(a, b): np.arange(n) for a in range(3) for b in range(3) if a != b}
    assert cycle_error(maps, [0, 1, 2, 0], v, f) == 0.0
    assert cycle_error(maps, [0, 1, 0], v, f, normalize="sqrt_area") == 0.0


def test_cycle_composes_maps_in_order():
    """Shape 1 has more vertices than shape 0, so composing in the wrong order cannot return to 0."""
    v, f = torus()
    n0 = len(v)
    n1 = n0 + 7
    rng = np.random.default_rng(5)
    map_01 = rng.choice(n1, n0, replace=False)
    map_10 = rng.integers(0, n0, n1)
    map_10[map_01] = np.arange(n0)
    assert cycle_error({(0, 1): map_01, (1, 0): map_10}, [0, 1, 0], v, f) == 0.0
    swapped = {(0, 1): map_10, (1, 0): map_01}
    with pytest.raises(MeshError, match=r"maps\[\(0, 1\)\]"):
        cycle_error(swapped, [0, 1, 0], v, f)


def test_cycle_error_of_rotations_matches_arc_length():
    v, f, lat, shift = uv_sphere(20, 40)
    # rotations by 7, 9 and -6 longitude steps of 40: a quarter turn around the cycle
    maps = {(0, 1): shift(7), (1, 2): shift(9), (2, 0): shift(-6)}
    exact = np.arccos(np.sin(lat) ** 2)
    err = cycle_error(maps, [0, 1, 2, 0], v, f)
    assert err == pytest.approx(100 * exact.mean() / (2 * np.sqrt(3)), rel=0.05)
    north = lat > 0
    assert cycle_error(maps, [0, 1, 2, 0], v, f, mask=north) == pytest.approx(
        100 * exact[north].mean() / (2 * np.sqrt(3)), rel=0.05
    )


def test_bad_input_raises_mesh_error():
    v, f = torus(12, 8)
    n = len(v)
    ident = np.arange(n)
    cases = [
        (lambda: geodesic_pairs(v, f, [0, 1], [2]), "same length"),
        (lambda: geodesic_pairs(v, f, [0, n], [1, 2]), "outside"),
        (lambda: geodesic_pairs(v, f, [-1], [2]), "outside"),
        (lambda: geodesic_pairs(v, f, np.array([0.0, 1.0]), [1, 2]), "integer dtype"),
        (lambda: geodesic_pairs(v, f, [[0, 1]], [[1, 2]]), "1-D"),
        (lambda: geodesic_pairs(v, f, [0], [1], method="exact"), "method"),
        (lambda: geodesic_pairs(v[:, :2], f, [0], [1]), r"\(N, 3\)"),
        (lambda: geodesic_pairs(v, f + n, [0], [1]), "outside"),
        (lambda: mean_geodesic_error(v, f, ident[:-1], ident), "truth_ab"),
        (lambda: mean_geodesic_error(v, f, ident, ident, normalize="area"), "normalize"),
        (lambda: mean_geodesic_error(v, f, ident, ident, mask=np.ones(n)), "bool"),
        (lambda: mean_geodesic_error(v, f, ident, ident, mask=np.ones(n - 1, bool)), "shape"),
        (lambda: mean_geodesic_error(v, f, ident, ident, mask=np.zeros(n, bool)), "no vertex"),
        (lambda: mean_geodesic_error(v, f, ident, ident[:5], rows_a=ident[:6]), "rows_a"),
        (lambda: mean_geodesic_error(v, f, ident, ident[:2], rows_a=[0, n]), "rows_a"),
        (lambda: cycle_error({(0, 1): ident}, [0, 1, 0], v, f), r"\(1, 0\)"),
        (lambda: cycle_error({(0, 1): ident, (1, 0): ident}, [0, 1], v, f), "start and end"),
        (lambda: cycle_error({(0, 1): ident[:-1], (1, 0): ident}, [0, 1, 0], v, f), "expected shape"),
        (lambda: cycle_error({(0, 1): ident, (1, 0): ident + 1}, [0, 1, 0], v, f), "outside"),
        (
            lambda: cycle_error({(0, 1): ident, (1, 0): ident}, [0, 1, 0], v, f, mask=np.zeros(n, bool)),
            "no vertex",
        ),
    ]
    for call, message in cases:
        with pytest.raises(MeshError, match=message):
            call()
    assert issubclass(MeshError, ValueError)
