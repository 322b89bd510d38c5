"""Generated shape collections with exact ground truth, for tests and the built-in demo (no real data).

Every shape is the same asymmetric genus-0 "creature": an ellipsoidal body with six capsule-shaped limbs
(head, tail, two arms, two legs) of different lengths and thicknesses at directions at least 65 degrees
apart, none mirroring another, so no intrinsic symmetry can fool a spectral matcher. The surface is
star-shaped, a radius r(u) over the unit sphere. An instance is

    sphere point u  ->  rest surface x(u) = r(u) u  ->  pose (limbs bent)  ->  rotation, scale, translation

meshed from its own seeded sampling: random area-uniform samples, thinned and Lloyd-relaxed in 3D,
triangulated by their spherical convex hull and Delaunay-flipped in 3D, so two instances never share
connectivity. Ground truth is the shared parameter (:func:`parameter_truth`); truth maps follow the
dossier's convention: ``truth_ab[q]`` is the vertex of b matched to vertex q of a. Each shape names the
tip vertex of every limb (``landmarks``), so a region of interest can be given by a rule such as "the
geodesic ball around the tip of 'arm_l'".
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import ConvexHull, cKDTree
from scipy.spatial.transform import Rotation

from .mesh import face_areas


class SyntheticError(ValueError):
    """Invalid request to the synthetic-shape generator; the message names the shape and the problem."""


@dataclass(frozen=True)
class Protrusion:
    """One limb of the creature: a capsule (a cylinder with round ends) from the body centre outwards."""

    name: str
    direction: tuple[float, float, float]
    reach: float  # distance of the tip from the body centre (rest pose)
    radius: float


BODY_AXES = (1.2, 0.75, 0.65)  # semi-axes of the ellipsoidal body: x forward, y left, z up

# Directions at least 65 degrees apart; no two limbs share both length and thickness.
PROTRUSIONS = (
    Protrusion("head", (1.0, 0.0, 0.45), 1.85, 0.36),
    Protrusion("tail", (-1.0, -0.15, 0.35), 2.6, 0.17),
    Protrusion("arm_l", (0.3, 0.95, 0.05), 1.9, 0.2),
    Protrusion("arm_r", (0.3, -0.95, 0.0), 1.6, 0.26),
    Protrusion("leg_l", (-0.55, 0.55, -0.7), 1.95, 0.23),
    Protrusion("leg_r", (0.3, -0.15, -1.0), 1.7, 0.3),
)
PEAK_STRAIN = 0.2  # largest bending strain (curvature x radius) of a limb at deform = 1

_DIRECTIONS = np.array([p.direction for p in PROTRUSIONS])
_DIRECTIONS /= np.linalg.norm(_DIRECTIONS, axis=1, keepdims=True)
_RADII = np.array([p.radius for p in PROTRUSIONS])
_SEGMENTS = np.array([p.reach - p.radius for p in PROTRUSIONS])  # capsule axis: 0 .. segment along direction
_AXES = np.array(BODY_AXES)
_MIN_VERTICES = 500  # fewer cannot resolve the thin tail with well-shaped triangles


@dataclass(frozen=True)
class SyntheticShape:
    """One generated instance.

    vertices      : (N, 3) float64, posed, rotated, scaled and translated
    faces         : (F, 3) int64, outward-oriented triangles
    sphere_points : (N, 3) float64 unit vectors, the parameter of each vertex (shared by all instances)
    landmarks     : protrusion name -> vertex id of its tip (the vertex whose rest position is nearest to
                    the rest surface point in the protrusion's direction); a cut shape lists the tips it kept
    rotation      : (3, 3), scale : float, translation : (3,)
                    vertices = scale * posed @ rotation.T + translation
    """

    vertices: np.ndarray
    faces: np.ndarray
    sphere_points: np.ndarray
    landmarks: dict[str, int]
    rotation: np.ndarray
    scale: float
    translation: np.ndarray

    def unmoved_vertices(self) -> np.ndarray:
        """(N, 3) vertices with the rotation, scale and translation undone (the pose stays)."""
        return (self.vertices - self.translation) @ self.rotation / self.scale


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _body_radius(sphere_points: np.ndarray) -> np.ndarray:
    return 1.0 / np.sqrt(((sphere_points / _AXES) ** 2).sum(axis=1))


def _eighth_power(r: np.ndarray) -> np.ndarray:
    r2 = r * r
    r4 = r2 * r2
    return r4 * r4


def creature_surface(sphere_points: np.ndarray) -> np.ndarray:
    """Rest-pose surface point x(u) = r(u) u of unit vectors u : (N, 3) -> (N, 3).

    r is a smooth maximum (power mean of order 8) of the body's radius and each capsule's exit distance
    along u, which rounds the joins into fillets. Each capsule contains the centre: the union is star-shaped.
    """
    c = sphere_points @ _DIRECTIONS.T  # (N, P) cosines to the capsule axes
    s2 = np.maximum(1.0 - c * c, 0.0)
    s = np.sqrt(s2)
    cap = _SEGMENTS * c + np.sqrt(np.maximum(_RADII**2 - _SEGMENTS**2 * s2, 0.0))
    side = np.where(c > 0, _RADII / np.maximum(s, 1e-12), _RADII)
    capsule = np.where(_RADII * c >= _SEGMENTS * s, cap, side)
    r8 = _eighth_power(_body_radius(sphere_points)) + _eighth_power(capsule).sum(axis=1)
    return sphere_points * np.sqrt(np.sqrt(np.sqrt(r8)))[:, None]


def triangulate_sphere(sphere_points: np.ndarray) -> np.ndarray:
    """Outward-oriented Delaunay triangulation (F, 3) int64 of distinct unit vectors (N, 3)."""
    faces = ConvexHull(sphere_points).simplices.astype(np.int64)
    p = sphere_points[faces]
    inward = np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])) < 0
    faces[inward] = faces[inward][:, ::-1]
    return faces


def _opposite_angle(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """(E,) angle at r of the triangles (p, q, r)."""
    a, b = p - r, q - r
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.einsum("ij,ij->i", a, b))


def delaunay_flips(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Flip edges of a closed manifold mesh until it is Delaunay in 3D (opposite angles sum <= pi).

    The sphere triangulation is Delaunay on the sphere, not on the surface, whose parametrisation is very
    anisotropic along the limbs; flipping in 3D removes the slivers that leaves. A flip is made only if it
    keeps the mesh manifold and its two new triangles face the way the old pair did. Flips that share no
    face, no end of a removed edge and no new edge are applied together, the worst first.
    vertices : (N, 3), faces : (F, 3) int64 -> (F, 3) int64
    """
    n = len(vertices)
    faces = faces.copy()
    for _ in range(100):
        a = faces.ravel()
        b = np.roll(faces, -1, axis=1).ravel()
        c = np.roll(faces, -2, axis=1).ravel()
        key = np.minimum(a, b) * n + np.maximum(a, b)
        order = np.argsort(key, kind="stable")
        h1, h2 = order[0::2], order[1::2]  # the two half-edges of each edge (closed manifold)
        excess = (
            _opposite_angle(vertices[a[h1]], vertices[b[h1]], vertices[c[h1]])
            + _opposite_angle(vertices[a[h1]], vertices[b[h1]], vertices[c[h2]])
            - np.pi
        )
        cand = np.flatnonzero(excess > 1e-9)
        ea, eb, ec, ed = a[h1[cand]], b[h1[cand]], c[h1[cand]], c[h2[cand]]
        sorted_keys = key[order]
        new_key = np.minimum(ec, ed) * n + np.maximum(ec, ed)
        where = np.minimum(np.searchsorted(sorted_keys, new_key), len(sorted_keys) - 1)
        ok = sorted_keys[where] != new_key  # the new edge must not exist yet
        # the new triangles (a, d, c) and (d, b, c) must face the same way as the old pair
        old_normal = np.cross(vertices[eb] - vertices[ea], vertices[ec] - vertices[ea]) + np.cross(
            vertices[ea] - vertices[eb], vertices[ed] - vertices[eb]
        )
        n1 = np.cross(vertices[ed] - vertices[ea], vertices[ec] - vertices[ea])
        n2 = np.cross(vertices[eb] - vertices[ed], vertices[ec] - vertices[ed])
        ok &= (np.einsum("ij,ij->i", n1, old_normal) > 0) & (np.einsum("ij,ij->i", n2, old_normal) > 0)
        ok &= np.einsum("ij,ij->i", n1, n2) > 0
        if not ok.any():
            break
        ea, eb, ec, ed, cand = ea[ok], eb[ok], ec[ok], ed[ok], cand[ok]
        f1, f2 = h1[cand] // 3, h2[cand] // 3
        # Flips made together must not share a face, a removed edge's end (two flips at one vertex can
        # leave it with two faces) or a new edge: keep the locally worst, then break ties by index.
        gain = excess[cand]
        worst_face = np.full(len(faces), -1.0)
        np.maximum.at(worst_face, f1, gain)
        np.maximum.at(worst_face, f2, gain)
        worst_end = np.full(n, -1.0)
        np.maximum.at(worst_end, ea, gain)
        np.maximum.at(worst_end, eb, gain)
        sel = np.flatnonzero(
            (worst_face[f1] == gain) & (worst_face[f2] == gain) & (worst_end[ea] == gain) & (worst_end[eb] == gain)
        )
        for owner in (f1, f2, ea, eb, new_key[ok]):
            sel = sel[np.unique(owner[sel], return_index=True)[1]]
        sel = sel[~np.isin(f1[sel], f2[sel]) & ~np.isin(ea[sel], eb[sel])]
        faces[f1[sel]] = np.stack([ea[sel], ed[sel], ec[sel]], axis=1)
        faces[f2[sel]] = np.stack([ed[sel], eb[sel], ec[sel]], axis=1)
    return faces


def _face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) face normals of length twice the face area."""
    p = vertices[faces]
    return np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])


def _closest_sphere_points(targets: np.ndarray, start: np.ndarray, n_steps: int = 2) -> np.ndarray:
    """Sphere points (N, 3) whose rest-surface points are nearest to `targets` (N, 3), by Gauss-Newton
    from the sphere points `start` (N, 3); a step that does not get closer is halved (up to 3 times).

    Plain radial projection will not do: along a thin limb the rays meet the surface at a grazing angle,
    so a small offset from the surface becomes a slide along the limb of about ten times that size.
    """
    u = start.copy()
    x = creature_surface(u)
    eps = 1e-6
    for _ in range(n_steps):
        e1 = _unit(np.cross(u, np.where(np.abs(u[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])))
        e2 = np.cross(u, e1)
        j1 = (creature_surface(_unit(u + eps * e1)) - x) / eps
        j2 = (creature_surface(_unit(u + eps * e2)) - x) / eps
        r = targets - x
        a11, a12, a22 = (j1 * j1).sum(1), (j1 * j2).sum(1), (j2 * j2).sum(1)
        b1, b2 = (j1 * r).sum(1), (j2 * r).sum(1)
        det = a11 * a22 - a12 * a12
        step = ((a22 * b1 - a12 * b2) / det)[:, None] * e1 + ((a11 * b2 - a12 * b1) / det)[:, None] * e2
        todo = np.arange(len(u))
        gap = np.linalg.norm(r, axis=1)
        for _halving in range(4):
            trial = _unit(u[todo] + step[todo])
            x_trial = creature_surface(trial)
            better = np.linalg.norm(targets[todo] - x_trial, axis=1) < gap[todo]
            u[todo[better]], x[todo[better]] = trial[better], x_trial[better]
            todo = todo[~better]
            step[todo] *= 0.5
    return u


def _lloyd_step(vertices: np.ndarray, sphere_points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Sphere points (N, 3) of the surface points nearest to the area-weighted centroids of each
    vertex's incident triangles; vertices (N, 3) are the rest-surface points of sphere_points."""
    n = len(sphere_points)
    area = 0.5 * np.linalg.norm(_face_normals(vertices, faces), axis=1)
    ids = faces.ravel()
    weighted = vertices[faces].mean(axis=1) * area[:, None]
    centroid = np.stack([np.bincount(ids, np.repeat(weighted[:, k], 3), n) for k in range(3)], axis=1)
    centroid /= np.bincount(ids, np.repeat(area, 3), n)[:, None]
    return _closest_sphere_points(centroid, sphere_points)


def _fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) evenly spread unit vectors (golden-angle spiral)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (1.0 + 5.0**0.5) * i
    rho = np.sqrt(1.0 - z * z)
    return np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=1)


@lru_cache(maxsize=1)
def _coarse_mesh() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sphere points (M, 3), faces (G, 3) and 3D face areas (G,) of a fixed mesh of the rest surface."""
    points = _fibonacci_sphere(20000)
    faces = triangulate_sphere(points)
    return points, faces, face_areas(creature_surface(points), faces)


def _area_samples(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) sphere points of random samples of the rest surface's area measure, drawn triangle by
    triangle from a fixed coarse mesh."""
    coarse, coarse_faces, area = _coarse_mesh()
    pick = coarse_faces[rng.choice(len(coarse_faces), n, p=area / area.sum())]
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)  # uniform barycentric coordinates
    weights = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], axis=1)
    return _unit(np.einsum("ij,ijk->ik", weights, coarse[pick]))


def _thin_out(sphere_points: np.ndarray, n: int) -> np.ndarray:
    """The n of the given sphere points (M >= n, 3) left after dropping, in batches, the most crowded
    ones (nearest neighbour in 3D closest; the second neighbour breaks ties within a pair), never both
    of a pair at once: removes the clumps of random samples, which Lloyd steps only slowly pull apart."""
    points = sphere_points
    while len(points) > n:
        x = creature_surface(points)
        dist, near = cKDTree(x).query(x, k=3)
        crowding = dist[:, 1] + 1e-3 * dist[:, 2]
        by_crowding = np.argsort(crowding, kind="stable")
        candidate = np.zeros(len(points), dtype=bool)
        candidate[by_crowding[: min(len(points) // 3, 2 * (len(points) - n)) or 1]] = True
        partner, own = near[:, 1], np.arange(len(points))
        partner_first = (crowding[partner] < crowding) | ((crowding[partner] == crowding) & (partner < own))
        drop = candidate & ~(candidate[partner] & partner_first)
        drop_ids = by_crowding[drop[by_crowding]][: len(points) - n]
        points = np.delete(points, drop_ids, axis=0)
    return points


def _remesh(n_vertices: int, rng: np.random.Generator, n_relax: int) -> tuple[np.ndarray, np.ndarray]:
    """Sphere points (n, 3) evenly spread on the creature, and their 3D-Delaunay faces (F, 3) int64.

    Random samples of the area measure (right global density) are thinned out (no clumps), then
    Lloyd-relaxed in 3D (even spacing). After each step the connectivity is re-flipped to 3D Delaunay,
    after a rebuild from the sphere's convex hull if the step folded a triangle over.
    """
    points = _thin_out(_area_samples(2 * n_vertices, rng), n_vertices)
    x = creature_surface(points)
    faces = delaunay_flips(x, triangulate_sphere(points))
    for _ in range(n_relax):
        points = _lloyd_step(x, points, faces)
        before = _face_normals(x, faces)
        x = creature_surface(points)
        if (np.einsum("ij,ij->i", _face_normals(x, faces), before) <= 0).any():
            faces = triangulate_sphere(points)
        faces = delaunay_flips(x, faces)
    return points, faces


@dataclass(frozen=True)
class _BendFrames:
    """Where and how far each limb bends, all (P,): the bend acts beyond the base plane {x . d = base}
    along the first `length` of the limb, inside the cone whose fade-out ring spans cosines
    (cos_inner, cos_outer); at deform = 1 it turns by up to `max_angle` (PEAK_STRAIN reached)."""

    base: np.ndarray
    length: np.ndarray
    max_angle: np.ndarray
    cos_inner: np.ndarray
    cos_outer: np.ndarray


@lru_cache(maxsize=1)
def _bend_frames() -> _BendFrames:
    """The ring sits just outside the join of limb and body, and the base plane just above the ring's
    highest rest-surface point, so every point the fade touches is below the plane, where the bend is
    the identity: the fade never stretches anything."""
    u = _fibonacci_sphere(40000)
    x = creature_surface(u)
    join = np.arcsin(_RADII / _body_radius(_DIRECTIONS))
    inner = 1.4 * join + 0.08
    outer = inner + 0.15
    angle = np.arccos(np.clip(u @ _DIRECTIONS.T, -1.0, 1.0))
    ring = (angle >= inner) & (angle <= outer)
    base = np.array([(x[ring[:, k]] @ _DIRECTIONS[k]).max() + 0.02 for k in range(len(PROTRUSIONS))])
    length = 0.8 * (_SEGMENTS + _RADII - base)
    # the ramp's curvature peaks at 1.5 angle / length
    max_angle = PEAK_STRAIN * length / (1.5 * _RADII)
    return _BendFrames(base, length, max_angle, np.cos(inner), np.cos(outer))


def _smoothstep(t: np.ndarray) -> np.ndarray:
    """Cubic ramp from 0 to 1 on [0, 1]; its slope peaks at 1.5."""
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _bend(x: np.ndarray, k: int, amount: float, side: np.ndarray) -> np.ndarray:
    """Bend limb k towards unit vector `side` (perpendicular to its direction), amount in [0, 1].

    Beyond the base plane the limb's axis becomes a planar curve of the same length whose turning angle
    rises smoothly from 0 to amount * max_angle, and each cross-section is carried rigidly along it: the
    axis keeps its length and the strain is curvature x lateral offset, at most amount * PEAK_STRAIN.
    x : (N, 3) rest-surface points -> (N, 3)
    """
    frames = _bend_frames()
    d = _DIRECTIONS[k]
    base, length = frames.base[k], frames.length[k]
    s = x @ d
    y = x @ side
    grid = np.linspace(0.0, length, 257)
    turn = amount * frames.max_angle[k] * _smoothstep(grid / length)
    # the bent axis c(t) = integral of cos(turn) d + sin(turn) side, trapezoid rule on the grid
    step = np.diff(grid)
    axial = np.concatenate([[0.0], np.cumsum(0.5 * step * (np.cos(turn[1:]) + np.cos(turn[:-1])))])
    lateral = np.concatenate([[0.0], np.cumsum(0.5 * step * (np.sin(turn[1:]) + np.sin(turn[:-1])))])
    t = s - base
    on_curve = np.clip(t, 0.0, length)
    phi = np.interp(on_curve, grid, turn)
    beyond = t - on_curve  # below the plane (negative, phi = 0) or past the curved part
    new_s = base + np.interp(on_curve, grid, axial) + beyond * np.cos(phi) - y * np.sin(phi)
    new_y = np.interp(on_curve, grid, lateral) + beyond * np.sin(phi) + y * np.cos(phi)
    bent = x + np.outer(new_s - s, d) + np.outer(new_y - y, side)
    fade = _smoothstep((_unit(x) @ d - frames.cos_outer[k]) / (frames.cos_inner[k] - frames.cos_outer[k]))
    return x + fade[:, None] * (bent - x)


def pose(rest: np.ndarray, deform: float, rng: np.random.Generator) -> np.ndarray:
    """Near-isometric pose change: every limb bent towards a random side by deform * U(0.6, 1) of its
    largest bend, so the bending strain stays below deform * PEAK_STRAIN.

    rest : (N, 3) rest-surface points, deform in [0, 1] -> (N, 3)
    """
    posed = rest.copy()
    for k in range(len(PROTRUSIONS)):
        side = _unit(np.cross(_DIRECTIONS[k], rng.normal(size=3)))
        # each bend moves only its own limb, so the moves add up independently of the order
        posed += _bend(rest, k, deform * rng.uniform(0.6, 1.0), side) - rest
    return posed


def parameter_truth(sphere_a: np.ndarray, sphere_b: np.ndarray) -> np.ndarray:
    """Ground-truth vertex map a -> b through the shared parameter: `truth_ab[q]` is the vertex of b whose
    rest-surface point x(u) is nearest to that of vertex q of a.

    Nearest on the rest surface rather than on the sphere, because the parametrisation is strongly
    anisotropic along the limbs (a sphere neighbour can be several edges away there).
    sphere_a : (N_a, 3), sphere_b : (N_b, 3) unit vectors -> (N_a,) int64 in [0, N_b)
    """
    return cKDTree(creature_surface(sphere_b)).query(creature_surface(sphere_a))[1].astype(np.int64)


def _tip_landmarks(sphere_points: np.ndarray) -> dict[str, int]:
    tips = parameter_truth(_DIRECTIONS, sphere_points)
    return {p.name: int(v) for p, v in zip(PROTRUSIONS, tips, strict=True)}


def make_shape(
    n_vertices: int,
    *,
    seed: int = 0,
    deform: float = 0.0,
    rigid: bool = False,
    scale: float = 1.0,
    n_relax: int = 4,
) -> SyntheticShape:
    """One creature meshed with `n_vertices` vertices from its own seeded sampling of the sphere.

    deform  : in [0, 1], size of the near-isometric pose change (0 = rest pose)
    rigid   : apply a random rotation and a random translation (of the order of the body size)
    scale   : uniform scale, applied before the translation
    n_relax : Lloyd steps of the sampling (more: more even triangles, slower)
    The sampling, the pose and the rigid motion use independent streams of `seed`, so changing `deform`
    or `rigid` alone keeps the sphere points and the connectivity.
    """
    if not isinstance(n_vertices, (int, np.integer)) or n_vertices < _MIN_VERTICES:
        raise SyntheticError(f"synthetic shape: n_vertices must be an integer >= {_MIN_VERTICES}, got {n_vertices}")
    if not 0.0 <= deform <= 1.0:
        raise SyntheticError(f"synthetic shape: deform must lie in [0, 1], got {deform}")
    if not (np.isfinite(scale) and scale > 0):
        raise SyntheticError(f"synthetic shape: scale must be a positive number, got {scale}")
    rng_sample, rng_pose, rng_rigid = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3))
    sphere_points, faces = _remesh(int(n_vertices), rng_sample, n_relax)
    rest = creature_surface(sphere_points)
    posed = pose(rest, deform, rng_pose) if deform > 0 else rest
    if rigid:
        # a normalised Gaussian quaternion is a uniformly random rotation
        rotation = Rotation.from_quat(rng_rigid.normal(size=4)).as_matrix()
        translation = rng_rigid.normal(scale=2.0, size=3)
    else:
        rotation, translation = np.eye(3), np.zeros(3)
    return SyntheticShape(
        vertices=np.ascontiguousarray(scale * posed @ rotation.T + translation),
        faces=faces,
        sphere_points=sphere_points,
        landmarks=_tip_landmarks(sphere_points),
        rotation=rotation,
        scale=float(scale),
        translation=translation,
    )


def _random_scale(rng: np.random.Generator) -> float:
    """Log-uniform in [1/4, 4], so unit mistakes show up as failures."""
    return float(np.exp(rng.uniform(np.log(0.25), np.log(4.0))))


def make_pair(
    n_a: int = 2000, n_b: int = 2500, *, seed: int = 0, deform: float = 0.5, rigid: bool = True
) -> tuple[SyntheticShape, SyntheticShape, np.ndarray, np.ndarray]:
    """Shape a in the rest pose and shape b posed, remeshed and (if `rigid`) rotated, moved and scaled.

    Returns (shape_a, shape_b, truth_ab (N_a,) int in [0, N_b), truth_ba (N_b,) int in [0, N_a)).
    """
    seed_a, seed_b, seed_scale = np.random.SeedSequence(seed).generate_state(3)
    shape_a = make_shape(n_a, seed=int(seed_a))
    scale = _random_scale(np.random.default_rng(seed_scale)) if rigid else 1.0
    shape_b = make_shape(n_b, seed=int(seed_b), deform=deform, rigid=rigid, scale=scale)
    return (
        shape_a,
        shape_b,
        parameter_truth(shape_a.sphere_points, shape_b.sphere_points),
        parameter_truth(shape_b.sphere_points, shape_a.sphere_points),
    )


def _largest_piece(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """The faces (G, 3) of the largest edge-connected piece of an edge-manifold mesh `faces` (F, 3), after
    removing the faces at pinched vertices (two pieces meeting at one vertex) until there are none, so the
    result is a manifold with boundary."""
    while len(faces):
        edge = np.sort(np.stack([faces, np.roll(faces, -1, axis=1)], axis=2).reshape(-1, 2), axis=1)
        key = edge[:, 0] * n_vertices + edge[:, 1]
        order = np.argsort(key, kind="stable")
        paired = np.zeros(len(key), dtype=bool)
        same = key[order[1:]] == key[order[:-1]]
        paired[order[1:][same]] = paired[order[:-1][same]] = True
        face_of = np.repeat(np.arange(len(faces)), 3)
        left, right = face_of[order[:-1][same]], face_of[order[1:][same]]
        graph = sp.coo_matrix((np.ones(len(left)), (left, right)), shape=(len(faces), len(faces)))
        _, label = connected_components(graph, directed=False)
        in_piece = label[face_of] == np.bincount(label).argmax()
        # within the piece a vertex on more than two boundary edges is pinched
        boundary = edge[~paired & in_piece]
        pinched = np.bincount(boundary.ravel(), minlength=n_vertices) > 2
        faces = faces[label == np.bincount(label).argmax()]
        if not pinched.any():
            return faces
        faces = faces[~pinched[faces].any(axis=1)]
    return faces


def cut_by_plane(
    vertices: np.ndarray, faces: np.ndarray, normal: np.ndarray, offset: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keep the faces lying wholly in the half-space x . n <= offset (n = normal / |normal|), then the
    largest connected piece of them (a manifold with boundary), without its unused vertices.

    vertices : (N, 3), faces : (F, 3) int, a closed or bounded manifold; normal : (3,);
    offset : signed distance of the plane from the origin along the unit normal
    Returns (vertices (M, 3), faces (G, 3) int64 indexing the new vertices, kept_ids (M,) int64): new
    vertex m is input vertex kept_ids[m] (kept_ids is increasing).
    """
    normal = np.asarray(normal, dtype=np.float64)
    if normal.shape != (3,) or not np.linalg.norm(normal) > 0:
        raise SyntheticError(f"cut_by_plane: normal must be a nonzero 3-vector, got {normal.tolist()}")
    faces = np.asarray(faces, dtype=np.int64)
    below = vertices @ (normal / np.linalg.norm(normal)) <= offset
    kept_faces = _largest_piece(faces[below[faces].all(axis=1)], len(vertices))
    if len(kept_faces) == 0:
        raise SyntheticError(f"cut_by_plane: no face lies wholly below the plane (offset {offset})")
    kept_ids = np.unique(kept_faces)
    new_id = np.full(len(vertices), -1, dtype=np.int64)
    new_id[kept_ids] = np.arange(len(kept_ids))
    return np.ascontiguousarray(vertices[kept_ids]), new_id[kept_faces], kept_ids


def _cut_shape(shape: SyntheticShape, normal: np.ndarray, offset: float) -> tuple[SyntheticShape, np.ndarray]:
    """`shape` cut by a plane (see cut_by_plane), and kept_ids (M,): vertex of `shape` each new vertex was."""
    vertices, faces, kept_ids = cut_by_plane(shape.vertices, shape.faces, normal, offset)
    new_id = {int(old): m for m, old in enumerate(kept_ids)}
    cut = SyntheticShape(
        vertices=vertices,
        faces=faces,
        sphere_points=shape.sphere_points[kept_ids],
        landmarks={name: new_id[v] for name, v in shape.landmarks.items() if v in new_id},
        rotation=shape.rotation,
        scale=shape.scale,
        translation=shape.translation,
    )
    return cut, kept_ids


@dataclass(frozen=True)
class SyntheticCollection:
    """A reference and its instances, with ground truth between any two of them.

    shapes   : shape 0 is the reference (rest pose, unmoved, uncut); instances are posed, remeshed, moved
               and scaled, and with `partial` cut by planes
    uncut    : every shape before cutting (uncut[i] is shapes[i] when nothing was cut)
    kept_ids : (N_i,) int64 per shape: vertex of uncut[i] that vertex of shapes[i] is
    """

    shapes: list[SyntheticShape]
    uncut: list[SyntheticShape]
    kept_ids: list[np.ndarray]

    def truth(self, i: int, j: int) -> np.ndarray:
        """(N_i,) int64 ground truth i -> j: vertex of shapes[j] matched to each vertex of shapes[i],
        or -1 where the matching point of uncut[j] was cut away."""
        full = parameter_truth(self.shapes[i].sphere_points, self.uncut[j].sphere_points)
        new_id = np.full(len(self.uncut[j].vertices), -1, dtype=np.int64)
        new_id[self.kept_ids[j]] = np.arange(len(self.kept_ids[j]))
        return new_id[full]


def make_collection(
    n_shapes: int,
    n_vertices: int = 2000,
    *,
    seed: int = 0,
    partial: bool = False,
    deform: float = 0.5,
    rigid: bool = True,
) -> SyntheticCollection:
    """A reference (shape 0, `n_vertices`, rest pose) and n_shapes - 1 instances.

    Each instance has about n_vertices * U(0.8, 1.2) vertices (at least 500), its own sampling, a random pose
    of size `deform`, and with `rigid` a random rotation, translation and (full collections only: partial
    scans keep the reference's units) a log-uniform scale in [1/4, 4]. With `partial`, each instance is cut
    by one or two random planes, each removing 10-30 % of its vertices (then the largest connected piece is
    kept).
    """
    if not isinstance(n_shapes, (int, np.integer)) or n_shapes < 1:
        raise SyntheticError(f"synthetic collection: n_shapes must be a positive integer, got {n_shapes}")
    seeds = np.random.SeedSequence(seed).generate_state(n_shapes)
    shapes, uncut, kept = [], [], []
    for i, shape_seed in enumerate(seeds):
        rng = np.random.default_rng([int(shape_seed), 1])
        if i == 0:
            shape = make_shape(n_vertices, seed=int(shape_seed))
        else:
            n = max(_MIN_VERTICES, int(round(n_vertices * rng.uniform(0.8, 1.2))))
            # scans of one subject share its units: partial matching compares absolute sizes
            scale = _random_scale(rng) if rigid and not partial else 1.0
            shape = make_shape(n, seed=int(shape_seed), deform=deform, rigid=rigid, scale=scale)
        ids = np.arange(len(shape.vertices), dtype=np.int64)
        cut = shape
        if partial and i > 0:
            for _ in range(rng.integers(1, 3)):
                normal = _unit(rng.normal(size=3))
                offset = np.quantile(cut.vertices @ normal, rng.uniform(0.7, 0.9))
                cut, step_ids = _cut_shape(cut, normal, offset)
                ids = ids[step_ids]
        shapes.append(cut)
        uncut.append(shape)
        kept.append(ids)
    return SyntheticCollection(shapes, uncut, kept)


def ball_roi_faces(vertices: np.ndarray, faces: np.ndarray, center_vertex: int, area_fraction: float) -> np.ndarray:
    """Face ids of the smallest edge-graph geodesic ball around ``center_vertex`` holding ``area_fraction`` of
    the area (a face is in the ball when its farthest vertex is): the documented ROI rule of the demo and tests.

    vertices (N, 3), faces (F, 3); returns (f,) int64 sorted face ids.
    """
    if not 0 < area_fraction <= 1:
        raise SyntheticError(f"ball_roi_faces: area_fraction must lie in (0, 1], got {area_fraction}")
    V, F = np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    edges = np.vstack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    lengths = np.linalg.norm(V[edges[:, 0]] - V[edges[:, 1]], axis=1)
    graph = sp.coo_matrix((lengths, (edges[:, 0], edges[:, 1])), shape=(len(V), len(V))).tocsr()
    dist = dijkstra(graph, directed=False, indices=int(center_vertex))
    face_dist = dist[F].max(axis=1)
    order = np.argsort(face_dist, kind="stable")
    area = face_areas(V, F)[order]
    n_faces = int(np.searchsorted(np.cumsum(area), area_fraction * area.sum())) + 1
    return np.sort(order[: min(n_faces, len(F))]).astype(np.int64)


def midpoint_subdivide(vertices, faces):
    """(vertices (N + E, 3), faces (4 F, 3)): every edge split at its midpoint (new vertex N + e for the e-th
    unique edge), every triangle into four with its winding kept; vertices[:N] are the input's."""
    faces = np.asarray(faces, dtype=np.int64)
    n = len(vertices)
    halfedges = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    edges, edge_of = np.unique(np.sort(halfedges, axis=1), axis=0, return_inverse=True)
    mid = (n + edge_of.reshape(-1, 3)).astype(np.int64)  # the midpoints of edges (0 1), (1 2), (2 0)
    a, b, c = faces.T
    m01, m12, m20 = mid.T
    new_faces = np.concatenate([np.stack(f, axis=1) for f in ((a, m01, m20), (m01, b, m12), (m20, m12, c),
                                                                (m01, m12, m20))])
    new_vertices = np.vstack([vertices, 0.5 * (vertices[edges[:, 0]] + vertices[edges[:, 1]])])
    return new_vertices, new_faces
