"""Mesh input: validation, a report of defects, cleaning, and the unit-area scaling the core works in.

Every array that enters the core passes through :func:`validate_mesh`, so the rest of the chain can
assume finite float64 coordinates and in-range int64 triangles. :func:`clean_mesh` turns a messy but
valid mesh (duplicate or unreferenced vertices, degenerate or repeated faces, several components) into
one the spectral chain can use, with index maps back to the user's vertices. The core computes in unit
area (eigenvalues scale as 1/area, dossier §0.4) and reports distances back in the user's units through
``MeshReport.scale``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from .nn import nearest_neighbors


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


def vertex_components(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(N,) int64 connected-component label of each vertex, 0 .. c-1 in order of first vertex, -1 where no face
    uses the vertex. faces : (F, 3) ids in [0, N)."""
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    graph = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n_vertices, n_vertices))
    _, labels = connected_components(graph, directed=False)
    referenced = np.zeros(n_vertices, bool)
    referenced[faces.ravel()] = True
    # isolated vertices are components of their own for csgraph: renumber the referenced ones 0 .. c-1
    used, first = np.unique(labels[referenced], return_index=True)
    remap = np.full(labels.max() + 1, -1, dtype=np.int64)
    remap[used[np.argsort(first)]] = np.arange(len(used))
    return np.where(referenced, remap[labels], -1)


def inspect_mesh(vertices: np.ndarray, faces: np.ndarray, name: str = "shape") -> MeshReport:
    """Report unreferenced and duplicate vertices, zero-area faces and connected components.

    Expects arrays already passed through :func:`validate_mesh`.
    """
    n = len(vertices)
    with np.errstate(over="ignore", invalid="ignore"):  # huge coordinates: refused just below
        fa = face_areas(vertices, faces)
    area = float(fa.sum())
    if not np.isfinite(area):
        raise MeshError(f"{name}: the surface area overflows (coordinates too large, up to {np.abs(vertices).max():g})")
    if not area > 0:
        raise MeshError(f"{name}: the surface has zero area")
    labels = vertex_components(faces, n)
    referenced = labels >= 0
    _, first, inverse = np.unique(vertices, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    dup = np.flatnonzero(first[inverse] != np.arange(n))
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
        n_components=int(labels.max()) + 1,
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


@dataclass(frozen=True)
class CleanMesh:
    """The mesh :func:`clean_mesh` hands to the spectral chain, and its index maps to the user's mesh.

    vertices (n, 3) float64, faces (f, 3) int64: the clean mesh (one component, no duplicate or
      unreferenced vertex, no degenerate, zero-area or repeated face; kept vertices and faces in user order).
    to_user (n,): the user vertex id of each clean vertex.
    from_user (N_user,): the clean vertex standing for each user vertex: itself, the kept copy of a
      duplicate, or, for a vertex the clean mesh lacks (unreferenced, used only by dropped faces, on a
      dropped component), the clean vertex nearest to it in space.
    represented (N_user,) bool: from_user[u] lies exactly at user vertex u (u itself or a welded copy); False
      where from_user is only the nearest clean vertex, i.e. results there are an extrapolation.
    face_to_user (f,): the user face id of each clean face; face_from_user (F_user,): the clean face of each
      user face, -1 for a dropped one.
    notes: what was cleaned or found, each naming the shape. report: inspect_mesh of the user's mesh.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    to_user: np.ndarray
    from_user: np.ndarray
    represented: np.ndarray
    face_to_user: np.ndarray
    face_from_user: np.ndarray
    notes: list[str]
    report: MeshReport

    @property
    def unchanged(self) -> bool:
        """True when the clean mesh is the user's mesh (identity index maps): nothing dropped, hence nothing welded."""
        return len(self.to_user) == len(self.from_user) and len(self.face_to_user) == len(self.face_from_user)

    def faces_from_user_ids(self, user_faces) -> np.ndarray:
        """(m,) clean face ids of the given user face ids, in order, leaving out the dropped faces."""
        ids = np.asarray(user_faces, dtype=np.int64).ravel()
        if len(ids) and (ids.min() < 0 or ids.max() >= len(self.face_from_user)):
            raise MeshError(f"{self.name}: face ids must lie in [0, {len(self.face_from_user)})")
        clean = self.face_from_user[ids]
        return clean[clean >= 0]


def clean_mesh(vertices, faces, name: str = "shape", n_eigs: int | None = None) -> CleanMesh:
    """Clean a triangle mesh for the spectral chain, keeping index maps back to the user's vertices.

    vertices (N, 3), faces (F, 3) as for :func:`validate_mesh` (whose refusals apply: NaN or infinite
    coordinates, ids outside the vertex array, no faces). n_eigs: eigenpairs the chain will compute, to
    refuse a mesh with too few vertices here, with a message that says how many are needed.

    In order: vertices with exactly equal coordinates are welded (the lowest id used by a face is kept);
    faces with a repeated vertex, zero area (<= 1e-12 of the total) or the vertex set of an earlier face are
    dropped; of several connected components the one of largest area is kept, since each extra island adds
    a zero eigenvalue and the chain then matches islands to arbitrary parts of the other shape (dossier §2);
    vertices no kept face uses are dropped. Non-manifold edges are kept (the robust Laplacian handles them)
    and reported. Refused with MeshError: zero or overflowing total area, a single face left, fewer than
    n_eigs + 1 vertices left. Returns a CleanMesh; results on the clean mesh reach the user's vertices
    through ``from_user`` (see :func:`p2p_to_user`).
    """
    V, F = validate_mesh(vertices, faces, name)
    report = inspect_mesh(V, F, name)
    n_user, user_ids = len(V), np.arange(len(V))
    referenced = report.component_of_vertex >= 0

    # welding: every vertex points to one copy of its position, preferring a copy some face uses
    group = user_ids.copy()
    group[report.duplicate_vertices[:, 1]] = report.duplicate_vertices[:, 0]
    best = np.full(n_user, 2 * n_user)
    np.minimum.at(best, group, np.where(referenced, user_ids, user_ids + n_user))
    weld = best[group] % n_user
    welded = weld[F]

    notes = []
    n_welded = int(np.sum(weld != user_ids))
    if n_welded:
        notes.append(f"{name}: welded {n_welded} duplicate vertices (exactly equal coordinates)")
    degenerate = (welded[:, 0] == welded[:, 1]) | (welded[:, 1] == welded[:, 2]) | (welded[:, 2] == welded[:, 0])
    zero_area = np.zeros(len(F), bool)
    zero_area[report.zero_area_faces] = True
    zero_area &= ~degenerate
    _, first_of_set = np.unique(np.sort(welded, axis=1), axis=0, return_index=True)
    repeated = np.ones(len(F), bool)
    repeated[first_of_set] = False
    repeated &= ~(degenerate | zero_area)
    for mask, what in (
        (degenerate, "degenerate faces (a vertex used twice)"),
        (zero_area, "zero-area faces"),
        (repeated, "faces repeating the vertices of another face"),
    ):
        if mask.any():
            notes.append(f"{name}: dropped {int(mask.sum())} {what}")
    keep_face = ~(degenerate | zero_area | repeated)
    n_unreferenced = int(np.sum(~referenced & (weld == user_ids)))  # a welded one is counted as welded
    if n_unreferenced:
        notes.append(f"{name}: dropped {n_unreferenced} vertices that belong to no face")

    labels = vertex_components(welded[keep_face], n_user)
    if labels.max() > 0:
        keep_face &= _largest_component(V, welded, keep_face, labels, name, notes)
    kept_faces = np.flatnonzero(keep_face)
    kept_vertices = np.zeros(n_user, bool)
    kept_vertices[welded[kept_faces].ravel()] = True
    # vertices of dropped components are in the components' note
    orphans = int(np.sum(referenced & (weld == user_ids) & (labels < 0)))
    if orphans:
        notes.append(f"{name}: dropped {orphans} vertices used only by dropped faces")

    to_user = np.flatnonzero(kept_vertices)
    clean_id = np.full(n_user, -1, dtype=np.int64)
    clean_id[to_user] = np.arange(len(to_user))
    clean_V, clean_F = V[to_user], clean_id[welded[kept_faces]]
    if len(clean_F) < 2:
        raise MeshError(f"{name}: the mesh has a single face{_after(notes)}; matching needs a surface of many faces")
    if n_eigs is not None and n_eigs >= len(clean_V):
        raise MeshError(
            f"{name}: {len(clean_V)} vertices{_after(notes)} is too few for {n_eigs} eigenpairs; "
            f"the spectral chain needs at least {n_eigs + 1} vertices"
        )

    from_user = clean_id[weld]
    represented = from_user >= 0
    if not represented.all():
        from_user[~represented] = nearest_neighbors(clean_V, V[~represented])
    face_from_user = np.full(len(F), -1, dtype=np.int64)
    face_from_user[kept_faces] = np.arange(len(kept_faces))
    n_non_manifold = count_non_manifold_edges(clean_F, len(clean_V))
    if n_non_manifold:
        notes.append(
            f"{name}: {n_non_manifold} non-manifold edges (shared by more than two faces); kept, the robust "
            "Laplacian handles them"
        )
    return CleanMesh(
        name=name,
        vertices=np.ascontiguousarray(clean_V),
        faces=np.ascontiguousarray(clean_F),
        to_user=to_user,
        from_user=from_user,
        represented=represented,
        face_to_user=kept_faces,
        face_from_user=face_from_user,
        notes=notes,
        report=report,
    )


def _after(notes: list[str]) -> str:
    return " after cleaning" if notes else ""


def _largest_component(
    vertices: np.ndarray, faces: np.ndarray, keep_face: np.ndarray, labels: np.ndarray, name: str, notes: list[str]
) -> np.ndarray:
    """(F,) bool: the kept faces on the component of largest area; appends a note naming every component."""
    face_label = np.where(keep_face, labels[faces[:, 0]], -1)
    n_components = int(labels.max()) + 1
    areas = np.bincount(face_label[keep_face], face_areas(vertices, faces[keep_face]), minlength=n_components)
    counts = np.bincount(labels[labels >= 0], minlength=n_components)
    order = np.argsort(-areas, kind="stable")
    largest = int(order[0])
    listing = ", ".join(f"{counts[c]} vertices / {100 * areas[c] / areas.sum():.1f}% of the area" for c in order)
    notes.append(
        f"{name}: {n_components} connected components ({listing}); kept the largest (listed first), the "
        "vertices of the others take the results of their nearest kept vertex"
    )
    return face_label == largest


def count_non_manifold_edges(faces: np.ndarray, n_vertices: int) -> int:
    """Number of edges shared by more than two faces. faces : (F, 3) ids in [0, N)."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges[:, 0] * n_vertices + edges[:, 1], return_counts=True)
    return int(np.sum(counts > 2))


def p2p_to_user(p2p_ij: np.ndarray, mesh_i: CleanMesh, mesh_j: CleanMesh) -> np.ndarray:
    """A vertex map i -> j between clean meshes, (n_i,) ids on clean j, as (N_user_i,) user vertex ids on j."""
    if len(p2p_ij) != len(mesh_i.to_user):
        raise ValueError(f"p2p has {len(p2p_ij)} entries but the clean {mesh_i.name} has {len(mesh_i.to_user)}")
    return mesh_j.to_user[np.asarray(p2p_ij)[mesh_i.from_user]]


def p2p_from_user(p2p_user_ij: np.ndarray, mesh_i: CleanMesh, mesh_j: CleanMesh) -> np.ndarray:
    """A vertex map i -> j given on user vertices, (N_user_i,) user ids on j, as (n_i,) ids on clean j."""
    if len(p2p_user_ij) != len(mesh_i.from_user):
        raise ValueError(f"p2p has {len(p2p_user_ij)} entries but {mesh_i.name} has {len(mesh_i.from_user)} vertices")
    return mesh_j.from_user[np.asarray(p2p_user_ij)[mesh_i.to_user]]
