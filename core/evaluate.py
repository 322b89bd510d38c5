"""Scoring vertex maps: geodesic distances on triangle meshes, mean geodesic error, cycle error (dossier §16).

Distances never go through a dense N x N matrix: :class:`GeodesicSolver` computes one distance row per
source vertex (potpourri3d's heat method by default, Dijkstra on the edge graph as an alternative) and
keeps a bounded cache of rows, so scoring many maps against the same truth on the same mesh solves each
source once. :func:`geodesic_solver` returns one solver per mesh content, so callers may pass plain
arrays every time.

Errors are reported in the mesh's own units divided by a normalisation scale (:func:`normalization_scale`):
``"sqrt_area"`` (ZoomOut and most functional-map papers), ``"bbox_percent"`` (the seed paper, % of the
axis-aligned bounding-box diagonal) or ``None`` (raw).
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict

import numpy as np
import potpourri3d as pp3d
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra

from .mesh import MeshError, face_areas, validate_mesh

METHODS = ("heat", "graph", "graph_refined")
NORMALIZATIONS = ("sqrt_area", "bbox_percent", None)

_CHUNK_BYTES = 32 * 2**20  # distance rows computed at once (float64), bounds Dijkstra's temporary
_SOLVER_CACHE_SIZE = 4
_solver_cache: OrderedDict[bytes, GeodesicSolver] = OrderedDict()


def _index_array(ids, n: int, name: str) -> np.ndarray:
    """(m,) int64 copy of 1-D integer ids, each in [0, n); MeshError otherwise."""
    arr = np.asarray(ids)
    if arr.ndim != 1:
        raise MeshError(f"{name}: expected a 1-D array of vertex ids, got shape {arr.shape}")
    if arr.dtype.kind not in "iu" and arr.size:
        raise MeshError(f"{name}: vertex ids must have an integer dtype, got {arr.dtype}")
    arr = arr.astype(np.int64)
    bad = (arr < 0) | (arr >= n)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise MeshError(f"{name}: {int(bad.sum())} ids outside [0, {n}) (first at position {k}: {int(arr[k])})")
    return arr


def _bool_mask(mask, n: int, name: str) -> np.ndarray:
    """(n,) bool mask; MeshError on another dtype or length."""
    arr = np.asarray(mask)
    if arr.dtype != bool:
        raise MeshError(f"{name}: expected a bool mask, got dtype {arr.dtype}")
    if arr.shape != (n,):
        raise MeshError(f"{name}: expected shape ({n},), got {arr.shape}")
    return arr


def _edge_graph(vertices: np.ndarray, faces: np.ndarray, refined: bool) -> sp.csr_matrix:
    """(N, N) symmetric sparse graph of Euclidean edge lengths.

    ``refined`` adds, across every interior edge (i, j) with opposite vertices k and l, the edge k-l
    with the length of the straight segment in the two triangles unfolded flat, when that segment
    crosses (i, j). Such a segment is a path on the surface, so the graph distance stays an upper
    bound on the geodesic, but its zig-zag overestimate shrinks.
    """
    n = len(vertices)
    # half-edge h = (faces[f, c], faces[f, c+1]) has the opposite vertex faces[f, c+2]
    a = faces.ravel()
    b = faces[:, [1, 2, 0]].ravel()
    opp = faces[:, [2, 0, 1]].ravel()
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    key = lo * n + hi
    ends = [(lo, hi)]
    lengths = [np.linalg.norm(vertices[hi] - vertices[lo], axis=1)]
    if refined:
        order = np.argsort(key, kind="stable")
        key_s = key[order]
        _, start, count = np.unique(key_s, return_index=True, return_counts=True)
        pair = start[count == 2]  # manifold interior edges: two half-edges
        h1, h2 = order[pair], order[pair + 1]
        vi, vj, vk, vl = lo[h1], hi[h1], opp[h1], opp[h2]
        e = vertices[vj] - vertices[vi]
        e_len = np.linalg.norm(e, axis=1)
        ok = e_len > 0
        vi, vj, vk, vl, e, e_len = vi[ok], vj[ok], vk[ok], vl[ok], e[ok], e_len[ok]
        u = e / e_len[:, None]

        def planar(v):
            d = vertices[v] - vertices[vi]
            x = np.einsum("ij,ij->i", d, u)
            return x, np.sqrt(np.maximum(np.einsum("ij,ij->i", d, d) - x * x, 0.0))

        xk, yk = planar(vk)
        xl, yl = planar(vl)
        height = yk + yl
        valid = height > 0
        cross = xk + (xl - xk) * np.divide(yk, height, out=np.zeros_like(yk), where=valid)
        valid &= (cross > 0) & (cross < e_len) & (vk != vl)
        ends.append((np.minimum(vk, vl)[valid], np.maximum(vk, vl)[valid]))
        lengths.append(np.hypot(xk - xl, height)[valid])
    rows = np.concatenate([r for r, _ in ends])
    cols = np.concatenate([c for _, c in ends])
    w = np.concatenate(lengths)
    # coo would sum duplicate entries; keep the shortest of each edge instead
    order = np.lexsort((w, rows * n + cols))
    rows, cols, w = rows[order], cols[order], w[order]
    _, first = np.unique(rows * n + cols, return_index=True)
    rows, cols, w = rows[first], cols[first], w[first]
    # a zero-length edge would vanish from the sparse graph; keep it connected with a tiny weight
    w = np.maximum(w, np.finfo(float).tiny)
    graph = sp.coo_matrix((w, (rows, cols)), shape=(n, n)).tocsr()
    return graph.maximum(graph.T).tocsr()


class GeodesicSolver:
    """Geodesic distances from source vertices on one triangle mesh, in the mesh's units.

    vertices : (N, 3) float, faces : (F, 3) int.
    method : ``"heat"`` (potpourri3d heat method, robust intrinsic Laplacian, about 1.7 ms per source
        at N = 5k), ``"graph"`` (Dijkstra on the edge graph; overestimates by a few %) or
        ``"graph_refined"`` (the edge graph plus unfolded edges across each pair of triangles, see
        :func:`_edge_graph`; still an upper bound, closer).
    cache_bytes : memory for the least-recently-used distance rows (float32, 4 N bytes each).
    Distances are always computed *from* the sources; the heat method is only approximately symmetric.
    Vertices on another connected component than the source are at distance inf.
    """

    def __init__(self, vertices, faces, *, method: str = "heat", cache_bytes: int = 128 * 2**20):
        if method not in METHODS:
            raise MeshError(f"geodesic method must be one of {METHODS}, got {method!r}")
        v, f = validate_mesh(vertices, faces, name="geodesic mesh")
        self.method = method
        self.n_vertices = len(v)
        if method == "heat":
            self._heat = pp3d.MeshHeatMethodDistanceSolver(v, f)
            # the heat method returns finite values on other connected components; Dijkstra gives inf
            adjacency = sp.coo_matrix((np.ones(f.size), (f.ravel(), f[:, [1, 2, 0]].ravel())), shape=(len(v), len(v)))
            n_components, self._component = connected_components(adjacency, directed=False)
            self._several_components = n_components > 1
        else:
            self._graph = _edge_graph(v, f, refined=method == "graph_refined")
        self._max_rows = max(1, int(cache_bytes) // (4 * self.n_vertices))
        self._chunk = max(1, _CHUNK_BYTES // (8 * self.n_vertices))
        self._rows: OrderedDict[int, np.ndarray] = OrderedDict()

    def _solve(self, sources: np.ndarray) -> np.ndarray:
        """(k, N) float32 distances from each of the k sources, not cached."""
        if self.method == "heat":
            rows = np.stack([self._heat.compute_distance(int(s)) for s in sources])
            if self._several_components:
                rows[self._component[sources][:, None] != self._component[None, :]] = np.inf
        else:
            rows = dijkstra(self._graph, directed=False, indices=sources)
        return rows.astype(np.float32)

    def _cached(self, sources: np.ndarray) -> np.ndarray:
        """(k, N) float32 rows for k distinct sources, computing only those not in the cache."""
        out = np.empty((len(sources), self.n_vertices), np.float32)
        missing = []
        for r, s in enumerate(sources.tolist()):
            row = self._rows.get(s)
            if row is None:
                missing.append(r)
            else:
                out[r] = row
                self._rows.move_to_end(s)
        if missing:
            out[missing] = self._solve(sources[missing])
            for r in missing:
                self._rows[int(sources[r])] = out[r].copy()
                if len(self._rows) > self._max_rows:
                    self._rows.popitem(last=False)
        return out

    def distances_from(self, sources) -> np.ndarray:
        """sources : (k,) int -> (k, N) float64 distance rows (dense: keep k small)."""
        src = _index_array(sources, self.n_vertices, "sources")
        uniq, inv = np.unique(src, return_inverse=True)
        return self._cached(uniq)[inv.ravel()].astype(np.float64)

    def pairs(self, sources, targets) -> np.ndarray:
        """sources, targets : (m,) int -> (m,) float64, the distance from sources[k] to targets[k].

        One solve per distinct source not already cached; memory stays O(chunk x N).
        """
        src = _index_array(sources, self.n_vertices, "sources")
        tgt = _index_array(targets, self.n_vertices, "targets")
        if len(src) != len(tgt):
            raise MeshError(f"sources and targets must have the same length, got {len(src)} and {len(tgt)}")
        uniq, inv = np.unique(src, return_inverse=True)
        inv = inv.ravel()
        by_source = np.argsort(inv, kind="stable")
        bounds = np.searchsorted(inv[by_source], np.arange(0, len(uniq) + self._chunk, self._chunk))
        out = np.empty(len(src))
        for c, lo in enumerate(range(0, len(uniq), self._chunk)):
            rows = self._cached(uniq[lo : lo + self._chunk])
            sel = by_source[bounds[c] : bounds[c + 1]]
            out[sel] = rows[inv[sel] - lo, tgt[sel]]
        return out


def _mesh_key(vertices, faces, method: str) -> bytes:
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    h = hashlib.blake2b(digest_size=20)
    for part in (method.encode(), str(v.shape).encode(), v.tobytes(), str(f.shape).encode(), f.tobytes()):
        h.update(part)
    return h.digest()


def geodesic_solver(vertices, faces, *, method: str = "heat") -> GeodesicSolver:
    """The :class:`GeodesicSolver` of this mesh content and method, shared through a small LRU cache."""
    v, f = validate_mesh(vertices, faces, name="geodesic mesh")
    key = _mesh_key(v, f, method)
    solver = _solver_cache.get(key)
    if solver is None:
        solver = GeodesicSolver(v, f, method=method)
        _solver_cache[key] = solver
        if len(_solver_cache) > _SOLVER_CACHE_SIZE:
            _solver_cache.popitem(last=False)
    else:
        _solver_cache.move_to_end(key)
    return solver


def geodesic_pairs(vertices, faces, sources, targets, *, method: str = "heat") -> np.ndarray:
    """(m,) geodesic distances between sources[k] and targets[k] ((m,) int each), in mesh units."""
    return geodesic_solver(vertices, faces, method=method).pairs(sources, targets)


def normalization_scale(vertices, faces, normalize: str | None) -> float:
    """Length that errors are divided by: sqrt(surface area), bbox diagonal / 100, or 1 (``None``).

    The axis-aligned bounding box is not rotation invariant, so ``"bbox_percent"`` scores change
    slightly when a shape is rotated; ``"sqrt_area"`` scores do not.
    """
    if normalize not in NORMALIZATIONS:
        raise MeshError(f"normalize must be one of {NORMALIZATIONS}, got {normalize!r}")
    if normalize is None:
        return 1.0
    v, f = validate_mesh(vertices, faces, name="normalization mesh")
    if normalize == "sqrt_area":
        return float(np.sqrt(face_areas(v, f).sum()))
    return float(np.linalg.norm(v.max(axis=0) - v.min(axis=0))) / 100.0


def pointwise_geodesic_error(
    vertices_b, faces_b, predicted_b, true_b, *, normalize: str | None = "sqrt_area", method: str = "heat"
) -> np.ndarray:
    """(m,) normalised geodesic distances on b between predicted_b[k] and true_b[k] ((m,) int each).

    Distances are solved from the truth side, which stays the same when several maps are scored
    against one ground truth, so the solver's row cache serves them all.
    """
    scale = normalization_scale(vertices_b, faces_b, normalize)
    return geodesic_pairs(vertices_b, faces_b, true_b, predicted_b, method=method) / scale


def mean_geodesic_error(
    vertices_b,
    faces_b,
    p2p_ab,
    truth_ab,
    *,
    rows_a=None,
    mask=None,
    normalize: str | None = "sqrt_area",
    method: str = "heat",
) -> float:
    """Mean normalised geodesic error on b of the vertex map p2p_ab against ground truth.

    p2p_ab : (N_a,) int, vertex of b matched to each vertex of a.
    truth_ab : (N_a,) int, the true vertex of b for every vertex of a; or, with ``rows_a``, (m,) int
        the true vertex of b for vertex rows_a[k] of a (the ``.vts`` format: ``rows_a = A.vts - 1``,
        ``truth_ab = B.vts - 1``).
    rows_a : (m,) int or None, vertices of a that the truth covers.
    mask : (N_a,) bool or None, keep only vertices of a inside the mask (e.g. a ROI).
    """
    n_b = len(validate_mesh(vertices_b, faces_b, name="shape b")[0])
    p2p = _index_array(p2p_ab, n_b, "p2p_ab")
    n_a = len(p2p)
    if rows_a is None:
        rows = np.arange(n_a)
    else:
        rows = _index_array(rows_a, n_a, "rows_a")
    truth = _index_array(truth_ab, n_b, "truth_ab")
    if len(truth) != len(rows):
        expected = f"len(rows_a) = {len(rows)}" if rows_a is not None else f"len(p2p_ab) = {n_a}"
        raise MeshError(f"truth_ab: expected {expected} entries, got {len(truth)}")
    if mask is not None:
        keep = _bool_mask(mask, n_a, "mask")[rows]
        rows, truth = rows[keep], truth[keep]
    if len(rows) == 0:
        raise MeshError("mean_geodesic_error: no vertex of a left to evaluate (empty truth or mask)")
    err = pointwise_geodesic_error(vertices_b, faces_b, p2p[rows], truth, normalize=normalize, method=method)
    return float(err.mean())


def _compose_cycle(maps: dict, cycle, n_0: int) -> np.ndarray:
    """(n_0,) int: image of each vertex of cycle[0] after following maps[(a, b)] along the cycle."""
    steps = list(zip(cycle[:-1], cycle[1:], strict=True))
    if not steps or cycle[0] != cycle[-1]:
        raise MeshError(f"cycle must start and end on the same shape and take a step, got {list(cycle)}")
    for step in steps:
        if step not in maps:
            raise MeshError(f"cycle {list(cycle)}: no vertex map for the step {step}")
    arrays = [np.asarray(maps[step]) for step in steps]
    # the number of vertices of each shape on the cycle is the length of the map leaving it
    sizes = [len(m) if m.ndim == 1 else -1 for m in arrays] + [n_0]
    if sizes[0] != n_0:
        raise MeshError(f"maps[{steps[0]}]: expected shape ({n_0},) (vertices of {cycle[0]!r}), got {arrays[0].shape}")
    image = np.arange(n_0)
    for step, m, size_b in zip(steps, arrays, sizes[1:], strict=True):
        if size_b < 0:
            raise MeshError(f"maps[{step}]: expected a 1-D array of vertex ids, got shape {m.shape}")
        image = _index_array(m, size_b, f"maps[{step}]")[image]
    return image


def cycle_error(
    maps: dict,
    cycle,
    vertices_0,
    faces_0,
    *,
    mask=None,
    normalize: str | None = "bbox_percent",
    method: str = "heat",
) -> float:
    """Mean normalised geodesic distance on s_0 between each vertex and its image around the cycle.

    maps : {(a, b): (N_a,) int}, the vertex map from shape a to shape b (values are vertices of b).
    cycle : [s_0, s_1, ..., s_0], the shapes visited; vertices_0, faces_0 : the mesh of s_0.
    mask : (N_0,) bool or None, average over the masked vertices of s_0 only (e.g. a ROI).
    """
    v0, f0 = validate_mesh(vertices_0, faces_0, name="cycle start shape")
    n_0 = len(v0)
    image = _compose_cycle(maps, list(cycle), n_0)
    start = np.arange(n_0)
    if mask is not None:
        keep = _bool_mask(mask, n_0, "mask")
        if not keep.any():
            raise MeshError("cycle_error: the mask selects no vertex")
        start, image = start[keep], image[keep]
    scale = normalization_scale(v0, f0, normalize)
    return float(geodesic_pairs(v0, f0, start, image, method=method).mean() / scale)
