"""Laplacian eigenpairs (dossier §2): robust-laplacian operator, lumped mass, shift-invert eigsh.

Shapes are rescaled to unit area before the solve, so eigenvalues, descriptors and every later
threshold are unit-free; ``Spectrum.scale`` (sqrt of the original area) converts back.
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
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from .diskcache import DEFAULT_MAX_BYTES, DiskCache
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
            # COLAMD, not MMD_AT_PLUS_A: the latter has less fill but its ordering takes minutes at 20k vertices
            lu = sla.splu(sp.csc_matrix(L - s * sp.diags(mass)), permc_spec="COLAMD")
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


_CACHE: OrderedDict[str, Spectrum] = OrderedDict()
_CACHE_SIZE = 32
_VERSION = "spectra-1"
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


def _key(vertices: np.ndarray, faces: np.ndarray | None, kind: str, sigma: float) -> str:
    h = hashlib.sha1(_VERSION.encode())
    h.update(np.ascontiguousarray(vertices).tobytes())
    if faces is not None and kind == "mesh":
        h.update(np.ascontiguousarray(faces).tobytes())
    h.update(f"{kind}|{sigma!r}".encode())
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
) -> Spectrum:
    """K smallest eigenpairs of the robust Laplacian of the unit-area copy of a mesh.

    vertices : (N, 3), faces : (F, 3); k : number of eigenpairs (k < N).
    sigma is the shift of shift-invert in unit-area units (slightly negative: L is singular).
    A cached spectrum with at least k pairs for the same geometry and operator is returned truncated.
    """
    V, F = validate_mesh(vertices, faces, name)
    if not 1 <= k < len(V):
        raise MeshError(f"{name}: cannot compute {k} eigenpairs on a mesh of {len(V)} vertices (need k < N)")
    key = _key(V, F, laplacian_kind, sigma)
    hit = _CACHE.get(key) if cache else None
    if hit is None and cache:
        hit = _disk_load(key)
        if hit is not None:
            _remember(key, hit)
    if hit is not None and hit.k >= k:
        _CACHE.move_to_end(key)
        return hit.truncated(k)
    L, mass = laplacian(V, F, laplacian_kind)
    area = float(mass.sum())
    if not area > 0 or not np.all(mass > 0):
        raise MeshError(f"{name}: {int(np.sum(mass <= 0))} vertices have zero area (unreferenced or degenerate)")
    # scaling lengths by 1/sqrt(area): L is scale-invariant in 2D, mass scales by 1/area
    mass = mass / area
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
