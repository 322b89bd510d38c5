"""The groupwise and roi stages of a partial collection: every scan placed onto the reference at once.

Each part i is placed as P_i = A_i + Phi_i D_i: the rigid motion that best carries it onto its pairwise images
(A_i) plus a smooth displacement spanned by its first eigenfunctions (the deformation space of the extrinsic
pairwise refinement, core.align.deform_part). The D_i of all parts are solved together, alternating closest
points on the reference with one linear least-squares problem of
  sum_i   sum_v w_i(v) m_i(v) |P_i(v) - y_i(v)|^2       (y_i(v): P_i(v) projected on the tangent plane of its
                                                          closest reference vertex; trimmed)
+ lambda  sum_(a,b) sum_(v, w) m_a(v) w_a(v) |P_a(v) - P_b(w)|^2    (overlap matches v of part a, w of part b)
where the overlap matches come from the parts' own geometry (a rigid ICP of one part onto the other where their
placements meet), not from the reference. A region that one scan sees only at its cut, where closest points let
its placement slide along the surface, is held where the scans that see it whole put it. Every map of the stage
then reads this common embedding: part i -> reference is the nearest covered reference vertex of P_i, part ->
part the nearest placed vertex; a part vertex whose pairwise image its placement lands on (within
Settings.partial_trust_tol edges) keeps that image, so near-exact pairwise maps stay exact. The roi stage
continues from the groupwise placement, weighing data and overlaps by 1 + Settings.sync_roi_weight * u_i on the
ROI carried to each part (u_i), normalised to mean 1 over the part: the placement spends its smooth degrees of
freedom on the ROI first. (Restarted from the groupwise stage's own start it lost to it on two of three partial
collections: two local minima of one closest-point problem, of which the continued one is the lower.)

Why not the latent recovery of core.groupwise for parts: a part's Neumann eigenbasis does not resolve the
reference's functions near its cut, and on the PFARM subjects the consistent refinement only reproduced the
extrinsic pairwise maps (ROI 0.0383 -> 0.0385, 13-2). A full instance of a partial collection keeps its pairwise
map (its embedding is its images on the reference).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .align import icp_rigid, rigid_fit
from .shot import vertex_areas, vertex_normals

TRUST_FIELD_K = 20  # part eigenfunctions spanning the smooth deformation that tests a pairwise image
SYNC_ITERATIONS = 10  # closest-point / joint least-squares rounds
OVERLAP_REACH = 3.0  # placements within this many reference edge lengths meet (where an overlap is looked for)
# the overlap's figures are in the reference's mean edge length (its spacing), not the scans' own: a scan of
# 16x the vertices (subdivided PFARM cuts) then meets the others where it did, on as much surface
OVERLAP_TOL = 0.5  # an overlap match lies within this many spacings (or the other scan's edges, if longer)
MIN_OVERLAP = 25  # less matched surface than this many squared reference spacings: no overlap term for that pair
OVERLAP_ICP_POINTS = 2000  # vertices of the overlap the rigid ICP between two scans runs on, at most
TRIM = 2.5  # closest points farther than TRIM x their median are dropped (a part only overlaps where it has one)
MIN_COS = 0.3  # and those whose normals disagree


@dataclass(frozen=True)
class Placed:
    """One shape of the joint placement: ``aligned`` (n, 3) its vertices after the rigid motion (reference frame and
    units), ``basis`` (n, k) its displacement functions, ``mass`` (n,), ``normals`` (n, 3) rotated, ``vertices``
    (n, 3) in the reference's units (the overlap ICP works on them), ``area`` (n,) its vertex areas there, ``edge``
    its mean edge length there."""

    aligned: np.ndarray
    basis: np.ndarray
    mass: np.ndarray
    normals: np.ndarray
    vertices: np.ndarray
    area: np.ndarray
    edge: float


def mean_edge(vertices: np.ndarray, faces: np.ndarray) -> float:
    return float(np.linalg.norm(vertices[faces[:, [1, 2, 0]]] - vertices[faces], axis=2).mean())


def placed_part(part, reference, p2p: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """(N_part, 3) the part's vertices carried onto its pairwise images p2p (vertex ids on the reference) by a
    smooth deformation, in the reference's frame and units. scale: the part's units per reference unit (its pair's
    estimated scale); the part is brought to the reference's units first.

    The deformation is the rigid motion best carrying the part onto its images plus the mass-weighted
    least-squares displacement spanned by the part's first TRUST_FIELD_K eigenfunctions (as in the extrinsic
    refinement, core.align.deform_part); it uses the maps only, no descriptor or truth.
    """
    X, images = part.vertices / scale, reference.vertices[p2p]
    rotation, translation = orthogonal_fit(X, images)
    aligned = X @ rotation.T + translation
    phi, mass = part.spectrum.evecs[:, :TRUST_FIELD_K], part.spectrum.mass
    return aligned + phi @ (phi.T @ (mass[:, None] * (images - aligned)))


def trusted_vertices(placed: np.ndarray, images: np.ndarray, tol: float, spacing: float) -> np.ndarray:
    """(N_part,) bool: the part's vertices whose pairwise image (images, (N_part, 3) its positions) their placement
    (placed, (N_part, 3)) lands on within ``tol`` x ``spacing`` (the reference's mean edge length): the stage keeps
    that image there; tol 0 keeps none."""
    if tol <= 0:
        return np.zeros(len(placed), dtype=bool)
    return np.linalg.norm(placed - images, axis=1) <= tol * spacing


def prepare_placement(part, images: np.ndarray, image_normals: np.ndarray, scale: float, k: int) -> Placed:
    """The rigid part of part's placement onto its pairwise images (N_part, 3) (the rotation, or the reflection for
    a mirrored scan) and its first k eigenfunctions as displacement basis. part: a core.network.Member; image_normals
    (N_part, 3): the reference's normals at the images; scale: part units per reference unit."""
    X = part.vertices / scale
    rotation, translation = orthogonal_fit(X, images)
    normals = vertex_normals(part.vertices, part.faces) @ rotation.T
    # faces wound the other way (a mirrored scan whose winding was kept or turned round with it, a mesh inside out)
    # give normals facing in: the closest points compare them with the reference's at the images
    if np.median(np.einsum("ij,ij->i", normals, image_normals)) < 0:
        normals = -normals
    return Placed(X @ rotation.T + translation, part.spectrum.evecs[:, :k], part.spectrum.mass, normals, X,
                  vertex_areas(X, part.faces), mean_edge(X, part.faces))


def orthogonal_fit(X: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Q (3, 3) orthogonal, t (3,)): the rotation or the reflection, whichever carries X (n, 3) nearer to Y (n, 3)
    in least squares. A scan matched as the mirror image of the reference (core.partial_landmarks) has an
    orientation-reversing map, which no rotation follows."""
    mirror = np.diag([-1.0, 1.0, 1.0])
    reflected, shift = rigid_fit(X @ mirror, Y)
    fits = (rigid_fit(X, Y), (reflected @ mirror, shift))
    return min(fits, key=lambda fit: float(((X @ fit[0].T + fit[1] - Y) ** 2).sum()))


def _fit(placed: Placed, targets: np.ndarray) -> np.ndarray:
    """(k, 3) the mass-weighted least-squares displacement carrying placed.aligned onto targets (n, 3): the basis
    is mass-orthonormal, so a projection."""
    return placed.basis.T @ (placed.mass[:, None] * (targets - placed.aligned))


def overlap_matches(start_a: np.ndarray, start_b: np.ndarray, a: Placed, b: Placed, spacing: float
                    ) -> tuple[np.ndarray, np.ndarray] | None:
    """(rows of part a, their matches on part b) on the parts' overlap, or None (no overlap).

    start_a (n_a, 3), start_b (n_b, 3): the parts' placements on the reference; spacing: the reference's mean edge
    length. Where the placements meet (within OVERLAP_REACH spacings), part a is carried onto part b by a rigid
    ICP of their own vertices; then each vertex of a landing within OVERLAP_TOL spacings (or of b's mean edges,
    where b is coarser) of a vertex of b is matched to it. Two scans of one subject in one session coincide there;
    scans in other poses match where they are locally rigid. Where a's surface within reach, or matched, covers less
    than MIN_OVERLAP squared spacings: no overlap.
    """
    min_area = MIN_OVERLAP * spacing * spacing
    dist, near_b = cKDTree(start_b).query(start_a, workers=-1)
    near = np.flatnonzero(dist <= OVERLAP_REACH * spacing)
    if a.area[near].sum() < min_area:
        return None
    tree_b = cKDTree(b.vertices)
    # a rigid motion needs few points: the ICP's cost stays bounded on scans of 200k vertices
    icp = near[np.linspace(0, len(near) - 1, min(len(near), OVERLAP_ICP_POINTS)).astype(np.int64)]
    rotation, translation = rigid_fit(a.vertices[icp], b.vertices[near_b[icp]])
    rotation, translation = icp_rigid(a.vertices[icp], tree_b, b.vertices, rotation, translation)
    # every vertex of a, not only where the placements meet: where one of them slid, they do not
    dist, match = tree_b.query(a.vertices @ rotation.T + translation, workers=-1)
    rows = np.flatnonzero(dist <= OVERLAP_TOL * max(spacing, b.edge))
    return (rows, match[rows]) if a.area[rows].sum() >= min_area else None


def joint_placement(shapes: list[Placed], starts: list[np.ndarray], reference_vertices: np.ndarray,
                    reference_normals: np.ndarray, overlaps: dict, *, coupling: float, weights: list | None = None,
                    n_iter: int = SYNC_ITERATIONS, progress=None) -> list[np.ndarray]:
    """The parts' placements P_i = aligned_i + basis_i D_i (n_i, 3), solved together (module docstring).

    shapes : the parts (Placed); starts : their first placements (n_i, 3); overlaps : {(a, b): (rows of a, rows
    of b)} positions in ``shapes``; coupling : lambda; weights : optional per part (n_i,) factors of its data and
    overlap terms (the roi stage's ROI emphasis); progress : optional callable(fraction) after each round.
    """
    tree = cKDTree(reference_vertices)
    offsets = np.cumsum([0] + [s.basis.shape[1] for s in shapes])
    blocks = [slice(offsets[a], offsets[a + 1]) for a in range(len(shapes))]
    factor = weights or [np.ones(len(s.mass)) for s in shapes]
    placements = list(starts)
    for round_ in range(n_iter):
        H = np.zeros((offsets[-1], offsets[-1]))
        g = np.zeros((offsets[-1], 3))
        for a, (s, P) in enumerate(zip(shapes, placements, strict=True)):
            dist, near = tree.query(P, workers=-1)
            keep = (dist <= TRIM * np.median(dist)) & (np.einsum("ij,ij->i", s.normals, reference_normals[near])
                                                       > MIN_COS)
            w = keep * s.mass * factor[a]
            # the closest vertex's tangent plane, not the vertex: a placement pulled to vertices is off by up to
            # half an edge, and its nearest vertex with it (generated partial collection, ROI error 0.0050 -> 0.0040)
            normal = reference_normals[near]
            target = P + normal * np.einsum("ij,ij->i", normal, reference_vertices[near] - P)[:, None]
            H[blocks[a], blocks[a]] += s.basis.T @ (w[:, None] * s.basis)
            g[blocks[a]] += s.basis.T @ (w[:, None] * (target - s.aligned))
        for (a, b), (rows_a, rows_b) in overlaps.items():
            # both scans' weights: the pair's order is arbitrary
            w = coupling * shapes[a].mass[rows_a] * 0.5 * (factor[a][rows_a] + factor[b][rows_b])
            phi_a, phi_b = shapes[a].basis[rows_a], shapes[b].basis[rows_b]
            gap = shapes[b].aligned[rows_b] - shapes[a].aligned[rows_a]
            H[blocks[a], blocks[a]] += phi_a.T @ (w[:, None] * phi_a)
            H[blocks[b], blocks[b]] += phi_b.T @ (w[:, None] * phi_b)
            cross = phi_a.T @ (w[:, None] * phi_b)
            H[blocks[a], blocks[b]] -= cross
            H[blocks[b], blocks[a]] -= cross.T
            g[blocks[a]] += phi_a.T @ (w[:, None] * gap)
            g[blocks[b]] -= phi_b.T @ (w[:, None] * gap)
        D = np.linalg.solve(H + 1e-9 * np.eye(len(H)), g)
        placements = [s.aligned + s.basis @ D[block] for s, block in zip(shapes, blocks, strict=True)]
        if progress is not None:
            progress((round_ + 1) / n_iter)
    return placements


@dataclass(frozen=True)
class Synchronized:
    """Result of :func:`synchronized_stages`.

    embeddings : {stage: per shape (N_i, 3) float32, its placement on the reference (the reference: its vertices;
    a full instance: its pairwise images)}; trusted : {stage: per shape (N_i,) bool, the part vertices keeping
    their pairwise image, or None}; overlaps : [(a, b, matched vertices of a)] positions.
    """

    embeddings: dict
    trusted: dict
    overlaps: list


def synchronized_stages(members, refined, parts, scales: dict, settings, last_stage: str,
                        roi_functions: list | None = None, report=None) -> Synchronized:
    """The groupwise stage and, with last_stage "roi", the roi stage of a partial collection (module docstring).

    members : core.network.Member per position (0 the reference); refined : the pairwise EdgeMaps; parts : per
    position, whether it is a partial scan matched to the reference (the others keep their pairwise maps);
    scales : {position: part units per reference unit}; roi_functions : per position the ROI carried to it (the
    roi stage's emphasis); report : optional callable(fraction in [0, 1], message).
    """
    reference = members[0]
    V0 = reference.vertices
    spacing = mean_edge(V0, reference.faces)
    normals_0 = vertex_normals(V0, reference.faces)
    held = [i for i in range(1, len(members)) if parts[i]]
    images = {i: V0[refined[(i, 0)]] for i in range(1, len(members))}
    k = max(settings.partial_deform_sizes)
    shapes = [prepare_placement(members[i], images[i], normals_0[refined[(i, 0)]], scales.get(i, 1.0), k)
              for i in held]
    starts = [s.aligned + s.basis @ _fit(s, images[i]) for s, i in zip(shapes, held, strict=True)]
    overlaps = {}
    for a in range(len(held)):
        for b in range(a + 1, len(held)):
            found = overlap_matches(starts[a], starts[b], shapes[a], shapes[b], spacing)
            if found is not None:
                overlaps[(a, b)] = found
    stages = ["groupwise"] + (["roi"] if last_stage == "roi" else [])
    embeddings, trusted = {}, {}
    # each stage starts where the previous one ended: the roi stage refines the groupwise placement
    placements = dict(zip(held, starts, strict=True))
    for n_stage, stage in enumerate(stages):
        weights = None
        if stage == "roi":
            # a focus within each scan: normalised to mean 1 over its area, so that the balance between a scan's
            # closest points and its agreement with the others stays the groupwise stage's
            weights = []
            for i in held:
                w = 1.0 + settings.sync_roi_weight * roi_functions[i]
                weights.append(w / float(members[i].spectrum.mass @ w))
        placements = dict(zip(held, joint_placement(
            shapes, [placements[i] for i in held], V0, normals_0, overlaps, coupling=settings.sync_coupling,
            weights=weights,
            progress=None if report is None else
            lambda f, n=n_stage, s=stage: report((n + f) / len(stages), f"{s} stage: scans placed together")),
            strict=True))
        embeddings[stage] = [V0.astype(np.float32)] + [placements.get(i, images[i]).astype(np.float32)
                                                       for i in range(1, len(members))]
        trusted[stage] = [trusted_vertices(placements[i], images[i], settings.partial_trust_tol, spacing)
                          if i in placements else None for i in range(len(members))]
    return Synchronized(embeddings, trusted, [(held[a], held[b], len(rows)) for (a, b), (rows, _) in overlaps.items()])


__all__ = ["Placed", "Synchronized", "joint_placement", "orthogonal_fit", "overlap_matches", "placed_part",
           "prepare_placement", "synchronized_stages", "trusted_vertices"]
