"""Mesh input: validation, a report of defects, and the unit-area scaling the core works in.

Every array that enters the core passes through :func:`validate_mesh`, so the rest of the chain can
assume finite float64 coordinates and in-range int64 triangles. The core computes in unit area
(eigenvalues scale as 1/area, dossier §0.4) and reports distances back in the user's units through
``MeshReport.scale``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components


class MeshError(ValueError):
    """Invalid mesh input; the message names the shape and the problem."""


@dataclass(frozen=True)
class MeshReport:
    """What :func:`inspect_mesh` found on one shape (indices are the user's vertex/face ids)."""

    name: str
    n_vertices: int
    n_faces: int
    area: float
    scale: float  # sqrt(area): multiply unit-area distances by this to get user units
    unreferenced_vertices: np.ndarray  # (u,) int
    duplicate_vertices: np.ndarray  # (d, 2) int: pairs (kept, duplicate) with equal coordinates
    zero_area_faces: np.ndarray  # (z,) int
    n_components: int
    component_of_vertex: np.ndarray  # (N,) int, -1 for unreferenced vertices

    @property
    def warnings(self) -> list[str]:
        out = []
        if len(self.unreferenced_vertices):
            out.append(f"{self.name}: {len(self.unreferenced_vertices)} unreferenced vertices")
        if len(self.duplicate_vertices):
            out.append(f"{self.name}: {len(self.duplicate_vertices)} duplicate vertices")
        if len(self.zero_area_faces):
            out.append(f"{self.name}: {len(self.zero_area_faces)} zero-area faces")
        if self.n_components > 1:
            out.append(f"{self.name}: {self.n_components} connected components")
        return out


def validate_mesh(vertices, faces, name: str = "shape") -> tuple[np.ndarray, np.ndarray]:
    """Check and convert a triangle mesh.

    vertices : (N, 3) finite real coordinates
    faces    : (F, 3) integer vertex ids in [0, N)
    Returns contiguous float64 vertices (N, 3) and int64 faces (F, 3); raises MeshError otherwise.
    """
    try:
        v = np.asarray(vertices)
        f = np.asarray(faces)
    except (TypeError, ValueError) as exc:
        raise MeshError(f"{name}: vertices and faces must be arrays ({exc})") from exc
    if v.ndim != 2 or v.shape[1] != 3:
        raise MeshError(f"{name}: vertices must have shape (N, 3), got {v.shape}")
    if len(v) < 3:
        raise MeshError(f"{name}: a mesh needs at least 3 vertices, got {len(v)}")
    if not np.issubdtype(v.dtype, np.number) or np.iscomplexobj(v):
        raise MeshError(f"{name}: vertex coordinates must be real numbers, got dtype {v.dtype}")
    v = np.ascontiguousarray(v, dtype=np.float64)
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        ids = np.flatnonzero(bad)
        raise MeshError(f"{name}: {len(ids)} vertices have NaN or infinite coordinates (first: {ids[:5].tolist()})")
    if f.ndim != 2 or f.shape[1] != 3:
        raise MeshError(f"{name}: faces must be triangles with shape (F, 3), got {f.shape}")
    if len(f) == 0:
        raise MeshError(f"{name}: the mesh has no faces")
    if not np.issubdtype(f.dtype, np.integer):
        if not np.issubdtype(f.dtype, np.floating) or not np.all(np.isfinite(f)) or np.any(f != np.round(f)):
            raise MeshError(f"{name}: face indices must be integers, got dtype {f.dtype}")
    f = np.ascontiguousarray(f, dtype=np.int64)
    out = (f < 0) | (f >= len(v))
    if out.any():
        rows = np.flatnonzero(out.any(axis=1))
        raise MeshError(
            f"{name}: {len(rows)} faces index vertices outside [0, {len(v)}) (first face: {rows[0]}, "
            f"ids {f[rows[0]].tolist()})"
        )
    return v, f


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) triangle areas."""
    e1 = vertices[faces[:, 1]] - vertices[faces[:, 0]]
    e2 = vertices[faces[:, 2]] - vertices[faces[:, 0]]
    return 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)


def inspect_mesh(vertices: np.ndarray, faces: np.ndarray, name: str = "shape") -> MeshReport:
    """Report unreferenced and duplicate vertices, zero-area faces and connected components.

    Expects arrays already passed through :func:`validate_mesh`.
    """
    n = len(vertices)
    fa = face_areas(vertices, faces)
    area = float(fa.sum())
    if not area > 0:
        raise MeshError(f"{name}: the surface has zero area")
    referenced = np.zeros(n, bool)
    referenced[faces.ravel()] = True
    _, first, inverse = np.unique(vertices, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    dup = np.flatnonzero(first[inverse] != np.arange(n))
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    graph = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    labels = labels.astype(np.int64)
    labels[~referenced] = -1
    used = np.unique(labels[referenced])
    remap = np.full(labels.max() + 2, -1)
    remap[used] = np.arange(len(used))
    labels = np.where(labels >= 0, remap[labels], -1)
    tiny = 1e-12 * area
    return MeshReport(
        name=name,
        n_vertices=n,
        n_faces=len(faces),
        area=area,
        scale=float(np.sqrt(area)),
        unreferenced_vertices=np.flatnonzero(~referenced),
        duplicate_vertices=np.stack([first[inverse[dup]], dup], axis=1) if len(dup) else np.zeros((0, 2), np.int64),
        zero_area_faces=np.flatnonzero(fa <= tiny),
        n_components=len(used),
        component_of_vertex=labels,
    )


def require_clean(report: MeshReport) -> None:
    """Refuse what the spectral chain cannot use yet: unreferenced vertices have no area (singular mass)."""
    if len(report.unreferenced_vertices):
        ids = report.unreferenced_vertices[:5].tolist()
        raise MeshError(
            f"{report.name}: {len(report.unreferenced_vertices)} vertices belong to no face (first: {ids}); "
            "remove them before matching"
        )
