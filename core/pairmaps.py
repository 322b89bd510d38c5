"""PairMaps, what matching two shapes returns, and the two steps around a match that full shapes (core.pairwise)
and partial scans (core.partial) share: prepare_shape (the clean mesh and its eigenpairs) before, maps_to_user
(the maps on the user's vertices) after. Both matchers import it, so neither imports the other's helpers.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from .mesh import CleanMesh, MeshError, MeshReport, clean_mesh, p2p_to_user
from .settings import Settings
from .spectra import Spectrum, compute_spectrum


@dataclass
class PairMaps:
    """Vertex maps between shapes a and b (int arrays; ``x_ab[q]`` = vertex of b matched to vertex q of a).

    initial_ab (N_a,), initial_ba (N_b,): from the fitted functional map;
    refined_ab (N_a,), refined_ba (N_b,): after refinement;
    fm_ab (k_b, k_a): the fitted functional map a -> b (functions on a to functions on b);
    reports: what inspect_mesh found on a and b; timings: seconds per stage; warnings: messages.
    Partial pairs (a the part, b the full shape) also fill ``covered_b`` (N_b,) bool, the vertices of b
    with a counterpart on a, and ``diagnostics`` (rank r, slope, area ratio, the initialiser used, ...).
    """

    initial_ab: np.ndarray
    initial_ba: np.ndarray
    refined_ab: np.ndarray
    refined_ba: np.ndarray
    fm_ab: np.ndarray
    reports: tuple[MeshReport, MeshReport]
    timings: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    covered_b: np.ndarray | None = None
    diagnostics: dict = field(default_factory=dict)


def prepare_shape(shape, name: str, settings: Settings, n_eigs: int | None = None) -> tuple[CleanMesh, Spectrum]:
    """The clean mesh (core.mesh.clean_mesh, with its index maps to the user's vertices) and n_eigs eigenpairs
    (default settings.n_eigs) of one (vertices, faces) input; MeshError names the shape."""
    n_eigs = n_eigs or settings.n_eigs
    try:
        vertices, faces = shape
    except (TypeError, ValueError) as exc:
        raise MeshError(f"{name}: expected a (vertices, faces) pair") from exc
    clean = clean_mesh(vertices, faces, name, n_eigs)
    spec = compute_spectrum(
        clean.vertices, clean.faces, n_eigs, laplacian_kind=settings.laplacian, sigma=settings.eigsh_sigma, name=name,
        budget=settings.spectrum_budget,
    )
    return clean, spec


def maps_to_user(maps: PairMaps, clean_a: CleanMesh, clean_b: CleanMesh) -> PairMaps:
    """PairMaps computed on two clean meshes, on the user's vertices instead (fm_ab stays in the clean meshes'
    bases); the cleaning notes lead its warnings."""
    return dataclasses.replace(
        maps,
        initial_ab=p2p_to_user(maps.initial_ab, clean_a, clean_b),
        initial_ba=p2p_to_user(maps.initial_ba, clean_b, clean_a),
        refined_ab=p2p_to_user(maps.refined_ab, clean_a, clean_b),
        refined_ba=p2p_to_user(maps.refined_ba, clean_b, clean_a),
        covered_b=None if maps.covered_b is None else maps.covered_b[clean_b.from_user] & clean_b.represented,
        warnings=clean_a.notes + clean_b.notes + maps.warnings,
    )
