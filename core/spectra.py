"""Laplacian eigenpairs (dossier §2): robust-laplacian operator, lumped mass, shift-invert eigsh.

Shapes are rescaled to unit area before the solve, so eigenvalues, descriptors and every later
threshold are unit-free; ``Spectrum.scale`` (sqrt of the original area) converts back.
A mesh of more vertices than a budget (``Settings.spectrum_budget``) is solved on a coarse space instead of by
Lanczos on the whole mesh: a smoothed aggregation of graph-Voronoi cells (the full mesh's own operators restricted
to it by Galerkin projection), whose eigenvectors are prolonged to the mesh and refined by one block
inverse-iteration step with the full mesh's factorization and a Rayleigh-Ritz step on the full operators. On a
200k-vertex mesh this is 2.2x faster than Lanczos with eigenvalues within 1e-3 of it (bench/spectra_large.py).
Results are cached by content, so a repeated request for the same geometry costs nothing; with
``set_disk_cache(folder)`` they also persist across processes (a worker process of the Blender add-on).
"""

from __future__ import annotations

import hashlib
import warnings
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import robust_laplacian
import scipy.linalg as sla_dense
import scipy.sparse as sp
import scipy.sparse.linalg as sla
from scipy.sparse import csgraph

from .diskcache import DEFAULT_MAX_BYTES, DiskCache
from .executor import tick
from .mesh import MeshError, validate_mesh

LAPLACIANS = ("mesh", "point_cloud")


@dataclass(frozen=True)
class Spectrum:
    """Eigenpairs of ``L phi = lam A phi`` on the unit-area copy of a shape.

    evals     : (K,) ascending, evals[0] = 0
    evecs     : (N, K) A-orthonormal: evecs.T @ (mass[:, None] * evecs) = I
    mass      : (N,) lumped vertex areas of the unit-area shape (they sum to 1)
    stiffness : (N, N) sparse PSD weak Laplacian of the unit-area shape
    scale     : sqrt(area) of the input: unit-area lengths times scale = user units
    """

    evals: np.ndarray
    evecs: np.ndarray
    mass: np.ndarray
    stiffness: sp.csr_matrix
    scale: float
    laplacian: str

    @property
    def n_vertices(self) -> int:
        return self.evecs.shape[0]

    @property
    def k(self) -> int:
        return len(self.evals)

    def truncated(self, k: int) -> Spectrum:
        """The first k eigenpairs (k <= self.k)."""
        if k > self.k:
            raise ValueError(f"asked for {k} eigenpairs, only {self.k} computed")
        return Spectrum(self.evals[:k], self.evecs[:, :k], self.mass, self.stiffness, self.scale, self.laplacian)

    def project(self, f: np.ndarray) -> np.ndarray:
        """Coefficients ``Phi^T A f`` of functions f (N,) or (N, p): (K,) or (K, p)."""
        if f.ndim == 1:
            return self.evecs.T @ (self.mass * f)
        return self.evecs.T @ (self.mass[:, None] * f)


def laplacian(vertices: np.ndarray, faces: np.ndarray | None, kind: str = "mesh") -> tuple[sp.csr_matrix, np.ndarray]:
    """Robust weak Laplacian L (N, N) PSD and lumped mass (N,) of a mesh or of its vertices as a point cloud."""
    if kind == "mesh":
        L, M = robust_laplacian.mesh_laplacian(np.ascontiguousarray(vertices), np.ascontiguousarray(faces))
    elif kind == "point_cloud":
        L, M = robust_laplacian.point_cloud_laplacian(np.ascontiguousarray(vertices))
    else:
        raise ValueError(f"laplacian must be one of {LAPLACIANS}, got {kind!r}")
    return sp.csr_matrix(L), np.asarray(M.diagonal(), dtype=np.float64)


def _fix_signs(evecs: np.ndarray) -> np.ndarray:
    """Deterministic sign: the entry of largest magnitude of each column is positive (reproducibility only)."""
    idx = np.argmax(np.abs(evecs), axis=0)
    signs = np.sign(evecs[idx, np.arange(evecs.shape[1])])
    signs[signs == 0] = 1
    return evecs * signs


def _factor(A: sp.spmatrix) -> sla.SuperLU:
    """LU of a symmetric sparse matrix: SuperLU's symmetric mode on an ordering of A + A^T, half the fill of
    COLAMD and a 2-3x faster solve on mesh Laplacians (200k vertices: 17.6M entries against 35M)."""
    return sla.splu(sp.csc_matrix(A), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                    options={"SymmetricMode": True})


# coarse space: about one aggregate per this many budget vertices, and eigenpairs this many times k (the gap
# lambda_k / lambda_m sets how much the one inverse-iteration step gains on the top pairs)
COARSE_PER_BUDGET = 4
COARSE_PAIRS = 1.3
# right-hand sides SuperLU solves at a time: its working set then stays in cache (a 200k-vertex mesh's LU: 17.6 ms a
# right-hand side in blocks of 10, 24.5 in blocks of 40, 30.7 one at a time)
SOLVE_BLOCK = 10


def solve_in_blocks(lu: sla.SuperLU, rhs: np.ndarray, report: str | None = None) -> np.ndarray:
    """(n, r) lu^-1 rhs for rhs (n, r), SOLVE_BLOCK right-hand sides at a time; ``report`` (a format of the solved
    and the total count) is ticked after each block."""
    out = np.empty(rhs.shape, dtype=np.float64)
    for start in range(0, rhs.shape[1], SOLVE_BLOCK):
        out[:, start : start + SOLVE_BLOCK] = lu.solve(np.asfortranarray(rhs[:, start : start + SOLVE_BLOCK]))
        if report is not None:
            tick(report.format(min(rhs.shape[1], start + SOLVE_BLOCK), rhs.shape[1]))
    return out


def coarse_space(L: sp.csr_matrix, vertices: np.ndarray, faces: np.ndarray, n_coarse: int) -> sp.csr_matrix:
    """(N, c) prolongation P of a coarse space of about n_coarse functions that holds the constants.

    Seeds are one vertex per cell of a grid of cell area 1 / n_coarse (unit-area vertices (N, 3)), each vertex
    joins the seed nearest along the mesh's edges (graph Voronoi, so an aggregate never bridges two nearby sheets),
    and the piecewise-constant aggregates are smoothed by one damped Jacobi step, P = (I - w D^-1 L) P_0 (smoothed
    aggregation, as in algebraic multigrid): the coarse space then approximates smooth functions in energy.
    """
    n = len(vertices)
    cells = np.floor(vertices * np.sqrt(n_coarse)).astype(np.int64)
    _, seeds = np.unique(cells, axis=0, return_index=True)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    lengths = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    graph = sp.csr_matrix((lengths, (edges[:, 0], edges[:, 1])), shape=(n, n))
    graph = graph.maximum(graph.T)
    # every piece of the mesh gets a seed, so that its constant stays in the coarse space
    _, piece = csgraph.connected_components(graph, directed=False)
    seeds = np.union1d(seeds, np.unique(piece, return_index=True)[1])
    _, _, nearest = csgraph.dijkstra(graph, indices=seeds, min_only=True, return_predecessors=True)
    position = np.full(n, -1)
    position[seeds] = np.arange(len(seeds))
    p0 = sp.csr_matrix((np.ones(n), (np.arange(n), position[nearest])), shape=(n, len(seeds)))
    d_inv = 1.0 / L.diagonal()
    x = np.random.default_rng(0).standard_normal(n)
    for _ in range(15):  # the spectral radius of D^-1 L, by power iteration
        x = d_inv * (L @ x)
        rho = float(np.linalg.norm(x))
        x /= rho
    return sp.csr_matrix(p0 - (4.0 / (3.0 * rho)) * (sp.diags(d_inv) @ (L @ p0)))


def _solve_eigs_coarse(L: sp.csr_matrix, mass: np.ndarray, vertices: np.ndarray, faces: np.ndarray, k: int,
                       sigma: float, n_coarse: int) -> tuple[np.ndarray, np.ndarray]:
    """k eigenpairs of L phi = lam A phi (unit-area mesh) from the coarse space of :func:`coarse_space`: its
    Galerkin eigenpairs (P^T L P, P^T A P), prolonged, one block inverse-iteration step with the full mesh's LU,
    and Rayleigh-Ritz on L and A; phi A-orthonormal."""
    P = coarse_space(L, vertices, faces, n_coarse)
    tick(f"coarse space of {P.shape[1]} functions")
    L_c = sp.csc_matrix(P.T @ L @ P)
    M_c = sp.csc_matrix(P.T @ sp.diags(mass) @ P)
    m = min(int(COARSE_PAIRS * k) + 10, P.shape[1] - 1)
    lu_c = _factor(L_c - sigma * M_c)
    op = sla.LinearOperator(L_c.shape, matvec=lu_c.solve, dtype=np.float64)
    v0 = np.random.default_rng(0).standard_normal(P.shape[1])
    evals_c, Y = sla.eigsh(L_c, k=m, M=M_c, sigma=sigma, which="LM", OPinv=op, tol=1e-8, v0=v0)
    tick(f"{m} coarse eigenpairs")
    # (L - sigma A)^-1 A X, each column rescaled by its coarse (lam - sigma) so that none dominates the Gram
    lu = _factor(L - sigma * sp.diags(mass))
    tick("factorized on the full mesh")
    # reported block by block: at 200k vertices the m solves take a few seconds
    X = solve_in_blocks(lu, mass[:, None] * (P @ Y), "refined {} of {} on the full mesh")
    X *= evals_c - sigma
    evals, Z = sla_dense.eigh(X.T @ (L @ X), X.T @ (mass[:, None] * X), subset_by_index=[0, k - 1])
    return evals, X @ Z


def _solve_eigs(L: sp.csr_matrix, mass: np.ndarray, k: int, sigma: float, name: str) -> tuple[np.ndarray, np.ndarray]:
    """k eigenpairs of L phi = lam A phi nearest sigma, A = diag(mass), phi A-orthonormal.

    Solved in the standard form D^-1/2 L D^-1/2 psi = lam psi (D = A, phi = D^-1/2 psi): with a diagonal
    mass this saves ARPACK its B-inner products, about 10 % at 30k vertices.
    """
    root = np.sqrt(mass)
    scaled = sp.diags(1.0 / root) @ L @ sp.diags(1.0 / root)
    # a fixed start vector: ARPACK's own depends on the process's call history, which made runs differ
    v0 = np.random.default_rng(0).standard_normal(len(mass))
    last_error: Exception | None = None
    for s in (sigma, 10 * sigma, 0.1 * sigma):
        try:
            # _factor's symmetric mode: against COLAMD 0.55-0.6 x the fill, eigsh 1.4 x faster at 20k-40k vertices
            # (1.15 x at 5k), the eigenpairs equal to 1e-13
            lu = _factor(L - s * sp.diags(mass))
            op = sla.LinearOperator(L.shape, matvec=lambda x, lu=lu: root * lu.solve(root * x), dtype=np.float64)
            evals, psi = sla.eigsh(scaled, k=k, sigma=s, which="LM", OPinv=op, tol=1e-10, v0=v0)
            return evals, psi / root[:, None]
        except (RuntimeError, sla.ArpackError) as exc:
            last_error = exc
    warnings.warn(f"{name}: shift-invert eigsh failed ({last_error}); falling back to LOBPCG", stacklevel=3)
    rng = np.random.default_rng(0)
    x0 = rng.standard_normal((L.shape[0], k))
    evals, evecs = sla.lobpcg(L, x0, B=sp.diags(mass), largest=False, tol=1e-8, maxiter=2000)
    return evals, evecs


# vertices above which a mesh is solved on a coarse space (Settings.spectrum_budget's default)
DEFAULT_BUDGET = 40_000
_CACHE: OrderedDict[str, Spectrum] = OrderedDict()
_CACHE_SIZE = 32
# bumped when the solver changes; the caches of results in a spectral basis (pairwise edges, the groupwise
# stage) key on it too, so that none mixes two solvers' eigenvectors (near-repeated eigenvalues may rotate)
SPECTRUM_VERSION = "spectra-2"
_DISK_CACHE: DiskCache | None = None


def set_disk_cache(folder, max_bytes: int = DEFAULT_MAX_BYTES) -> None:
    """Also keep spectra as .npz files in ``folder`` (created if needed), at most ``max_bytes`` in all (least
    recently used pruned first); None turns the disk cache off."""
    global _DISK_CACHE
    _DISK_CACHE = None if folder is None else DiskCache(folder, max_bytes)


def _disk_load(key: str) -> Spectrum | None:
    data = None if _DISK_CACHE is None else _DISK_CACHE.load(key)
    if data is None:
        return None
    try:
        L = sp.csr_matrix((data["L_data"], data["L_indices"], data["L_indptr"]), shape=tuple(data["L_shape"]))
        return Spectrum(data["evals"], data["evecs"], data["mass"], L, float(data["scale"]), str(data["laplacian"]))
    except (KeyError, ValueError):
        return None  # an entry of another version: recompute


def _disk_store(key: str, spec: Spectrum) -> None:
    if _DISK_CACHE is None:
        return
    L = spec.stiffness
    _DISK_CACHE.store(key, {"evals": spec.evals, "evecs": spec.evecs, "mass": spec.mass, "scale": spec.scale,
                            "laplacian": spec.laplacian, "L_data": L.data, "L_indices": L.indices,
                            "L_indptr": L.indptr, "L_shape": np.array(L.shape)})


def _key(vertices: np.ndarray, faces: np.ndarray | None, kind: str, sigma: float, coarse: int) -> str:
    h = hashlib.sha1(SPECTRUM_VERSION.encode())
    h.update(np.ascontiguousarray(vertices).tobytes())
    if faces is not None and kind == "mesh":
        h.update(np.ascontiguousarray(faces).tobytes())
    h.update(f"{kind}|{sigma!r}".encode())
    if coarse:  # the exact solve keeps the keys it always had
        h.update(f"|coarse {coarse}".encode())
    return h.hexdigest()


def compute_spectrum(
    vertices,
    faces,
    k: int,
    *,
    laplacian_kind: str = "mesh",
    sigma: float = -1e-3,
    name: str = "shape",
    cache: bool = True,
    budget: int = DEFAULT_BUDGET,
) -> Spectrum:
    """K smallest eigenpairs of the robust Laplacian of the unit-area copy of a mesh.

    vertices : (N, 3), faces : (F, 3); k : number of eigenpairs (k < N).
    sigma is the shift of shift-invert in unit-area units (< 0, slightly: L is singular).
    budget : a mesh Laplacian of more vertices than this is solved on a coarse space of budget / 4 aggregates
    refined on the full mesh (module docstring; eigenvalues within 1e-3 of the exact ones); 0: always exact.
    A cached spectrum with at least k pairs for the same geometry and operator is returned truncated.
    """
    V, F = validate_mesh(vertices, faces, name)
    if not (np.isfinite(sigma) and sigma < 0):
        # the LUs of L - sigma A run without pivoting (_factor), sound only while that matrix is positive definite
        raise ValueError(f"{name}: the shift sigma must be negative (L is singular), got {sigma}")
    if not 1 <= k < len(V):
        raise MeshError(f"{name}: cannot compute {k} eigenpairs on a mesh of {len(V)} vertices (need k < N)")
    coarse = budget // COARSE_PER_BUDGET if laplacian_kind == "mesh" and 0 < budget < len(V) else 0
    if coarse and COARSE_PAIRS * k + 10 >= coarse:
        coarse = 0  # the coarse space would not hold the pairs asked for: solve exactly
    key = _key(V, F, laplacian_kind, sigma, coarse)
    hit = _CACHE.get(key) if cache else None
    if hit is None and cache:
        hit = _disk_load(key)
        if hit is not None:
            _remember(key, hit)
    if hit is not None and hit.k >= k:
        _CACHE.move_to_end(key)
        return hit.truncated(k)
    L, mass = laplacian(V, F, laplacian_kind)
    tick("Laplacian built")
    area = float(mass.sum())
    if not area > 0 or not np.all(mass > 0):
        raise MeshError(f"{name}: {int(np.sum(mass <= 0))} vertices have zero area (unreferenced or degenerate)")
    # scaling lengths by 1/sqrt(area): L is scale-invariant in 2D, mass scales by 1/area
    mass = mass / area
    if coarse:
        evals, evecs = _solve_eigs_coarse(L, mass, V / np.sqrt(area), F, k, sigma, coarse)
    else:
        evals, evecs = _solve_eigs(L, mass, k, sigma, name)
    order = np.argsort(evals)
    evals = np.clip(evals[order], 0.0, None)
    evals[0] = 0.0
    evecs = _fix_signs(evecs[:, order])
    spec = Spectrum(evals, np.ascontiguousarray(evecs), mass, L, float(np.sqrt(area)), laplacian_kind)
    if cache:
        _remember(key, spec)
        _disk_store(key, spec)
    return spec


def _remember(key: str, spec: Spectrum) -> None:
    _CACHE[key] = spec
    _CACHE.move_to_end(key)
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)


def clear_cache() -> None:
    """Forget every cached spectrum."""
    _CACHE.clear()
