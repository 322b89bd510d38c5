"""SHOT descriptors (Tombari, Salti, Di Stefano 2010) on triangle meshes, vectorised (dossier §3.2).

SHOT is the descriptor FSPM (partial-to-full matching, dossier §5) starts from: for each vertex p, a local
reference frame (LRF) from the neighbours within a ball of radius R, a grid of 32 volumes in that frame
(8 azimuth sectors x 2 elevation halves x 2 radial shells split at R/2), and in each volume a histogram of
cos(theta) = n_i . z over `n_bins` bins, every vote split between neighbouring bins of all four
coordinates (quadrilinear interpolation). 16 bins give the seed paper's 512 dimensions.

Two departures from point-cloud SHOT make it a surface descriptor, so that two samplings of one surface
give nearly the same histogram (point SHOT counts points, so a denser region weighs more):
- every neighbour weighs by its vertex area (one third of the incident face areas) in the LRF covariance,
  in the sign votes and in the histogram;
- the sign of z follows the area-weighted mean of the neighbours' normals (an oriented mesh knows its
  outside) instead of the majority of the points, which is undecided on flat and saddle regions.

Layout of a descriptor row: index ((azimuth * 2 + elevation) * 2 + shell) * n_bins + cos_bin, with
azimuth 0..7 counter-clockwise from -pi about z, elevation 0 the z > 0 half, shell 0 the inner one and
cos_bin 0 at cos = -1. Rows have unit Euclidean norm; a vertex with fewer than `min_neighbors` neighbours
(other than itself) gets a zero row.

Cost follows the ball's neighbour count, which grows with the mesh's density (a scan of 85k vertices holds
~7000 per ball). A mesh denser than ``max_neighbors`` per ball is described from a :class:`Support`: one vertex
per cell of a grid sized to that density, carrying its cell's area, so that the histograms integrate the
same surface; :func:`describe` then computes descriptors at those support vertices only (bounded by the
density and the area, not by the vertex count) and every vertex reads its cell's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from .mesh import MeshError, face_areas, validate_mesh
from .nn import nearest_neighbors
from .sampling import grid_samples

N_AZIMUTH = 8
N_ELEVATION = 2
N_SHELLS = 2
N_VOLUMES = N_AZIMUTH * N_ELEVATION * N_SHELLS
_PAIR_BUDGET = 1 << 18  # neighbour pairs per chunk of query vertices (~40 float64 arrays of this length)


def vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N,) lumped vertex areas: one third of the areas of the incident faces (they sum to the area)."""
    return np.bincount(faces.ravel(), weights=np.repeat(face_areas(vertices, faces) / 3.0, 3), minlength=len(vertices))


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N, 3) unit normals, the area-weighted mean of the incident face normals (zero on isolated vertices)."""
    cross = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    normals = np.zeros_like(vertices)
    for corner in range(3):
        np.add.at(normals, faces[:, corner], cross)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)


def _check_normals(normals, n: int, name: str) -> np.ndarray:
    try:
        normals = np.asarray(normals, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise MeshError(f"{name}: normals must be a real (N, 3) array ({exc})") from exc
    if normals.shape != (n, 3):
        raise MeshError(f"{name}: normals must have shape ({n}, 3), got {normals.shape}")
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    if not np.all(np.isfinite(length)) or not np.all(length > 0):
        raise MeshError(f"{name}: normals must be finite and nonzero")
    return normals / length


def _positive(value, what: str, name: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = np.nan
    if not (np.isfinite(number) and number > 0):
        raise MeshError(f"{name}: SHOT {what} must be a positive number, got {value!r}")
    return number


def _check_counts(n_bins, min_neighbors, name: str) -> None:
    if not isinstance(n_bins, (int, np.integer)) or n_bins < 2:
        raise MeshError(f"{name}: SHOT n_bins must be an integer >= 2, got {n_bins!r}")
    if not isinstance(min_neighbors, (int, np.integer)) or min_neighbors < 0:
        raise MeshError(f"{name}: SHOT min_neighbors must be a non-negative integer, got {min_neighbors!r}")


class Support(NamedTuple):
    """The neighbours SHOT's balls gather: every vertex, or one vertex per cell of a grid on a dense mesh.

    ids (S,): the support vertices; area (S,): the surface each carries (its cell's vertex areas: they sum to the
    mesh's area); owner (N,): index into ids of every vertex's support vertex (its cell's)."""

    ids: np.ndarray
    area: np.ndarray
    owner: np.ndarray


def surface_support(vertices: np.ndarray, area: np.ndarray, radius: float, max_neighbors: int | None) -> Support:
    """The Support of a mesh (vertices (N, 3), vertex areas (N,)) for balls of ``radius``: every vertex while the
    mean ball holds at most ``max_neighbors`` of them (N pi r^2 / area; None or 0: always), else a
    :func:`grid_support` of that density (max_neighbors per mean ball)."""
    ball = math.pi * radius * radius
    if not max_neighbors or len(vertices) * ball / float(area.sum()) <= max_neighbors:
        ids = np.arange(len(vertices))
        return Support(ids, area, ids)
    return grid_support(vertices, area, max_neighbors * float(area.sum()) / ball)


def grid_support(vertices: np.ndarray, area: np.ndarray, wanted: float) -> Support:
    """About ``wanted`` support vertices of a mesh (vertices (N, 3), vertex areas (N,)): the first vertex of each
    occupied cell of a cubic grid (core.sampling.grid_samples), carrying its cell's area. The grid is the world's
    axes: descriptors from it are rigid-invariant only up to the cells' size."""
    ids, owner = grid_samples(vertices, float(area.sum()), wanted)
    return Support(ids, np.bincount(owner, weights=area, minlength=len(ids)), owner)


@dataclass(frozen=True)
class SurfaceShot:
    """SHOT of a mesh at its support vertices (:func:`describe`).

    support : the Support they were computed at and from; values : (S, 32 n_bins) the descriptors of
    support.ids; every vertex's descriptor is its support vertex's (``dense()``)."""

    support: Support
    values: np.ndarray

    @property
    def ids(self) -> np.ndarray:
        return self.support.ids

    @property
    def every_vertex(self) -> bool:
        """The support is every vertex (values row v is vertex v's own descriptor)."""
        return len(self.support.ids) == len(self.support.owner)

    def dense(self) -> np.ndarray:
        """(N, 32 n_bins): every vertex's descriptor (a copy per vertex only where the support is a sample)."""
        return self.values if self.every_vertex else self.values[self.support.owner]


def descriptor_map(part: SurfaceShot, full: SurfaceShot) -> np.ndarray:
    """(N_part,) for every vertex of one mesh, the vertex of the other whose descriptor is nearest its own
    (Euclidean; each side's support vertices stand for their cells)."""
    return full.ids[nearest_neighbors(full.values, part.values)][part.support.owner]


class _Pairs(NamedTuple):
    """The M (query, neighbour) pairs of a chunk of n_rows query vertices, the query itself left out."""

    rows: np.ndarray  # (M,) int64 query of each pair, in [0, n_rows)
    delta: np.ndarray  # (M, 3) neighbour minus query
    dist: np.ndarray  # (M,) |delta| > 0
    area: np.ndarray  # (M,) vertex area of the neighbour
    normal: np.ndarray  # (M, 3) unit normal of the neighbour
    n_rows: int


def _local_frames(pairs: _Pairs, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y, z axes (n_rows, 3) each of the LRF of every query vertex of the chunk."""
    rows, delta, area_j, n_rows = pairs.rows, pairs.delta, pairs.area, pairs.n_rows
    weight = (radius - pairs.dist) * area_j
    cov = np.empty((n_rows, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            cov[:, a, b] = cov[:, b, a] = np.bincount(rows, weight * delta[:, a] * delta[:, b], minlength=n_rows)
    # eigh sorts eigenvalues ascending: the last eigenvector spans most, the first is the normal direction
    _, vecs = np.linalg.eigh(cov)
    x, z = vecs[:, :, 2], vecs[:, :, 0]
    proj = np.einsum("ij,ij->i", delta, np.take(x, rows, axis=0))
    # majority rule, with area instead of point counts: x points to the side holding more surface
    balance = np.bincount(rows, np.where(proj >= 0, area_j, -area_j), minlength=n_rows)
    x = np.where(balance[:, None] >= 0, x, -x)
    along_z = np.einsum("ij,ij->i", pairs.normal, np.take(z, rows, axis=0))
    towards = np.bincount(rows, area_j * along_z, minlength=n_rows)
    z = np.where(towards[:, None] >= 0, z, -z)
    return x, np.cross(z, x), z


def _linear_split(coord: np.ndarray, n: int, *, periodic: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lower bin, upper bin and weight of the upper bin for coordinates in bin-centre units (centres 0..n-1).

    Periodic coordinates wrap from bin n-1 to bin 0; others are clamped, so a vote beyond the first or
    last centre lands wholly in that bin.
    """
    if periodic:
        low = np.floor(coord)
        frac = coord - low
        low = low.astype(np.int64) % n
        return low, (low + 1) % n, frac
    coord = np.clip(coord, 0.0, n - 1)
    low = np.minimum(np.floor(coord).astype(np.int64), n - 2)
    return low, low + 1, coord - low


def _histograms(
    pairs: _Pairs, frames: tuple[np.ndarray, np.ndarray, np.ndarray], radius: float, n_bins: int
) -> np.ndarray:
    """(n_rows, N_VOLUMES * n_bins) area-weighted, quadrilinearly interpolated cosine histograms."""
    rows, delta, dist, n_rows = pairs.rows, pairs.delta, pairs.dist, pairs.n_rows
    x, y, z = (np.take(axis, rows, axis=0) for axis in frames)
    local_x = np.einsum("ij,ij->i", delta, x)
    local_y = np.einsum("ij,ij->i", delta, y)
    cos_elev = np.clip(np.einsum("ij,ij->i", delta, z) / dist, -1.0, 1.0)
    cos_normal = np.clip(np.einsum("ij,ij->i", pairs.normal, z), -1.0, 1.0)
    # bin centres: azimuth at the middle of each 45 degree sector, elevation at 45 and 135 degrees from z,
    # shells at R/4 and 3R/4, cosine bins at the middle of n_bins equal slices of [-1, 1]
    azimuth = np.arctan2(local_y, local_x) + np.pi
    splits = (
        _linear_split(azimuth * (N_AZIMUTH / (2 * np.pi)) - 0.5, N_AZIMUTH, periodic=True),
        _linear_split(np.arccos(cos_elev) * (2 / np.pi) - 0.5, N_ELEVATION, periodic=False),
        _linear_split(dist * (2 / radius) - 0.5, N_SHELLS, periodic=False),
        _linear_split((1.0 + cos_normal) * (n_bins / 2) - 0.5, n_bins, periodic=False),
    )
    strides = (N_ELEVATION * N_SHELLS * n_bins, N_SHELLS * n_bins, n_bins)
    dim = N_VOLUMES * n_bins
    # the 8 spatial corners of each vote, built one coordinate at a time; the cosine split is the last step
    index, weight = [rows * dim], [pairs.area]
    for (low, high, frac), stride in zip(splits[:3], strides, strict=True):
        low, high = low * stride, high * stride
        index = [i + low for i in index] + [i + high for i in index]
        weight = [w - w * frac for w in weight] + [w * frac for w in weight]
    low, high, frac = splits[3]
    hist = np.zeros(n_rows * dim)
    for i, w in zip(index, weight, strict=True):
        w_high = w * frac
        hist += np.bincount(i + low, weights=w - w_high, minlength=n_rows * dim)
        hist += np.bincount(i + high, weights=w_high, minlength=n_rows * dim)
    return hist.reshape(n_rows, dim)


def shot(
    vertices,
    faces,
    *,
    radius_rel: float = 0.12,
    radius: float | None = None,
    n_bins: int = 16,
    min_neighbors: int = 10,
    normals=None,
    query=None,
    max_neighbors: int | None = None,
    name: str = "shape",
) -> np.ndarray:
    """SHOT descriptor of every vertex, (N, 32 * n_bins) float64, rows of unit norm (or zero).

    vertices : (N, 3), faces : (F, 3) int, a triangle mesh (validated; bad input raises MeshError)
    radius_rel : support radius as a fraction of sqrt(surface area), so the descriptor is scale invariant
    radius : absolute support radius in the mesh's units; overrides radius_rel. A partial shape and the
             full shape it is matched to need the same absolute radius (sqrt of the part's own area is
             smaller), e.g. radius_rel * sqrt(area of the full shape) for both.
    n_bins : cosine bins per volume (16: the seed paper's 512 dimensions; 11: the standard 352)
    min_neighbors : vertices with fewer neighbours in the ball (itself excluded) get a zero row
    normals : (N, 3) vertex normals; default: area-weighted face normals. The sign of the LRF's z axis and
              every cosine depend on them, so they must be consistently oriented.
    query : optional (Q,) vertex ids: describe only those (their neighbours are still every vertex), returning
            (Q, 32 * n_bins) rows equal to those rows of the full result (a scale search describes samples only)
    max_neighbors : a mesh whose mean ball holds more vertices is seen through its :func:`surface_support`
                    (None: every vertex, however dense)
    """
    prepared = _prepare(vertices, faces, radius_rel, radius, n_bins, min_neighbors, normals, name)
    vertices, normals, area, radius = prepared
    ids = np.arange(len(vertices)) if query is None else np.asarray(query, dtype=np.int64).reshape(-1)
    if len(ids) and (ids.min() < 0 or ids.max() >= len(vertices)):
        raise MeshError(f"{name}: SHOT query ids must lie in [0, {len(vertices)})")
    support = surface_support(vertices, area, radius, max_neighbors)
    return _describe(vertices, normals, support, ids, radius, n_bins, min_neighbors)


def describe(
    vertices,
    faces,
    *,
    radius: float,
    n_bins: int = 16,
    min_neighbors: int = 10,
    max_neighbors: int | None = None,
    name: str = "shape",
) -> SurfaceShot:
    """SHOT at the support vertices of a mesh (every vertex unless it is denser than ``max_neighbors`` per ball,
    see :func:`surface_support`), seen from that support: cost ~ (support size) x max_neighbors, not N^2.
    Arguments as :func:`shot`."""
    vertices, normals, area, radius = _prepare(vertices, faces, 1.0, radius, n_bins, min_neighbors, None, name)
    support = surface_support(vertices, area, radius, max_neighbors)
    return SurfaceShot(support, _describe(vertices, normals, support, support.ids, radius, n_bins, min_neighbors))


def _prepare(vertices, faces, radius_rel, radius, n_bins, min_neighbors, normals, name):
    """Validated (vertices (N, 3), unit normals (N, 3), vertex areas (N,), absolute radius)."""
    vertices, faces = validate_mesh(vertices, faces, name)
    radius_rel = _positive(radius_rel, "radius_rel", name)
    if radius is not None:
        radius = _positive(radius, "radius", name)
    _check_counts(n_bins, min_neighbors, name)
    n = len(vertices)
    normals = vertex_normals(vertices, faces) if normals is None else _check_normals(normals, n, name)
    area = vertex_areas(vertices, faces)
    total_area = float(area.sum())
    if not total_area > 0:
        raise MeshError(f"{name}: the surface has zero area, SHOT has no support radius")
    if radius is None:
        radius = radius_rel * np.sqrt(total_area)
    return vertices, normals, area, float(radius)


def _describe(vertices, normals, support: Support, ids, radius: float, n_bins: int, min_neighbors: int) -> np.ndarray:
    """(Q, 32 n_bins) SHOT of the vertices ``ids`` (Q,), their balls gathering the support vertices."""
    points = vertices[support.ids]
    support_normals = normals[support.ids]
    tree = cKDTree(points)
    # chunks of consecutive query vertices holding at most _PAIR_BUDGET pairs (or one vertex)
    counts = tree.query_ball_point(vertices[ids], radius, return_length=True, workers=-1)
    cumulative = np.concatenate([[0], np.cumsum(counts)])
    n_query = len(ids)
    out = np.zeros((n_query, N_VOLUMES * n_bins))
    start = 0
    while start < n_query:
        stop = max(start + 1, int(np.searchsorted(cumulative, cumulative[start] + _PAIR_BUDGET, side="right")) - 1)
        found = cKDTree(vertices[ids[start:stop]]).sparse_distance_matrix(tree, radius, output_type="ndarray")
        # the vertex itself (and any duplicate of it) has no direction: it votes nowhere
        found = found[found["v"] > 0]
        rows, cols = found["i"].astype(np.int64), found["j"].astype(np.int64)
        # np.take gathers rows several times faster than fancy indexing on numpy 1.26
        delta = np.take(points, cols, axis=0) - np.take(vertices, ids[start + rows], axis=0)
        pairs = _Pairs(rows, delta, found["v"], np.take(support.area, cols), np.take(support_normals, cols, axis=0),
                       stop - start)
        hist = _histograms(pairs, _local_frames(pairs, radius), radius, n_bins)
        norm = np.linalg.norm(hist, axis=1)
        keep = (np.bincount(rows, minlength=pairs.n_rows) >= min_neighbors) & (norm > 0)
        out[start:stop][keep] = hist[keep] / norm[keep, None]
        start = stop
    return out
