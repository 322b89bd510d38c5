"""Consistent latent bases of a functional-map network and vertex maps from them (dossier §14, §15, §17).

A network is ``fms = {(i, j): fm_ij}`` over shapes 0..n-1: ``fm_ij`` (K_j, K_i) takes coefficients on shape i
to shape j (dossier §0.1). Every network uses one basis size K: each map's top-left (K, K) block is used.
The consistent latent basis (CLB, Wang-Huang-Guibas 2013) is the set of ``Y_i`` (K, m) minimising
``sum_ij w_ij |fm_ij Y_i - Y_j|_F^2`` under ``sum_i Y_i^T Y_i = n I``; the canonical CLB (CCLB, Huang et al.
2019) rotates it so that the collection's average Laplacian is diagonal in latent space. Edge weights are
either 1 ("adjacency") or the icsm weights of Consistent ZoomOut, computed from 3-cycle costs with the
composition order i -> j -> k -> i = ``fm_ki fm_jk fm_ij`` (pyFM multiplies the reverse order, a bug).
Vertex maps come from nearest neighbours between latent embeddings ``Phi_i Y_i`` (seed Eq. 7).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg as sla
from scipy.optimize import linprog
from scipy.sparse.csgraph import connected_components

from .recovery import SearchIndex, nearest_vertices

DENSE_MAX_SIZE = 3000  # nK up to which W is diagonalised densely (robust with the degenerate null space)
SPARSE_MAX_FRACTION = 20  # above DENSE_MAX_SIZE, eigsh only when it is asked for at most nK / 20 pairs
# nK up to which W_evals run on past the latent subspace to max(2m, K + 1); above, they stop one after it. Past
# the gap the eigenvalues of a large network form a near-continuum (each eigenvalue of the network graph's
# Laplacian K times over, split by the maps' noise) that Lanczos resolves slowly: on 500 synthetic shapes
# (bench/cclb_scale.py) 2m = 72 pairs took 125 s at K = 40 and 2m = 180 took 13 min at K = 100, m + 1 = 91
# pairs 19 s; at nK = 4000 (100 shapes, K = 40) 27 s against 0.5 s
TAIL_MAX_SIZE = 3000
ICSM_ZERO = 1e-4  # LP cycle slacks below this (Frobenius units) count as zero, as in pyFM
CANONICALIZE = ("truncate_first", "canonicalize_first")


class NetworkError(ValueError):
    """Invalid functional-map network, weights or latent basis; the message names the edge or shape."""


@dataclass(frozen=True)
class CCLB:
    """Canonical consistent latent basis of a network of n shapes.

    Y            : list of n arrays (K, m): latent basis of each shape, sum_i Y_i^T Y_i = n I
    nu           : (m,) ascending latent (limit-shape) eigenvalues, sum_i Y_i^T Lam_i Y_i = n diag(nu)
    weights      : {(i, j): w_ij} edge weights used in W
    cycle_costs  : {(i, j, k): cost} of every directed 3-cycle i -> j -> k -> i (see :func:`cycle_cost`);
                   filled for weights="icsm" only
    W_evals      : smallest eigenvalues of W, ascending: max(2m, K+1) of them (at most nK) up to nK =
                   TAIL_MAX_SIZE, above it one more than the latent vectors solved for (m + 1, or K + 1 with
                   canonicalize_first): a clear gap after m means the latent subspace is well defined; a
                   consistent network has K zeros
    column_norms : (n, m) |Y_i e_c|: about 1 when healthy; a column concentrated on a few shapes is suspect
    """

    Y: list
    nu: np.ndarray
    weights: dict
    cycle_costs: dict
    W_evals: np.ndarray
    column_norms: np.ndarray

    @property
    def n_shapes(self) -> int:
        return len(self.Y)

    def unbalanced_columns(self, ratio: float = 2.0) -> np.ndarray:
        """(c,) int ids of the latent vectors whose per-shape norms differ by more than ``ratio`` (§17)."""
        low = self.column_norms.min(axis=0)
        high = self.column_norms.max(axis=0)
        return np.flatnonzero(high > ratio * low)

    def functional_map(self, i: int, j: int) -> np.ndarray:
        """fm_ij (K, K) ~= Y_j Y_i^T, the map i -> j factored through the latent space (dossier §15)."""
        return self.Y[j] @ self.Y[i].T


def _network_k(fms: dict, k: int | None) -> int:
    if not fms:
        raise NetworkError("the functional-map network has no edges")
    if k is None:
        shapes = {np.shape(fm) for fm in fms.values()}
        if len(shapes) != 1 or len(next(iter(shapes))) != 2 or len(set(next(iter(shapes)))) != 1:
            raise NetworkError(f"give k: the maps do not share one square shape (found {sorted(shapes)})")
        return next(iter(shapes))[0]
    if not isinstance(k, (int, np.integer)) or k < 1:
        raise NetworkError(f"k must be a positive integer, got {k!r}")
    return int(k)


def _check_maps(fms: dict, k: int | None = None, n: int | None = None) -> tuple[dict, int]:
    """Validated copy {(i, j): (k, k) float64} of the network (top-left blocks) and k."""
    k = _network_k(fms, k)
    out = {}
    for edge, fm in fms.items():
        if not (isinstance(edge, tuple) and len(edge) == 2 and all(isinstance(v, (int, np.integer)) for v in edge)):
            raise NetworkError(f"network keys must be (i, j) pairs of shape ids, got {edge!r}")
        i, j = int(edge[0]), int(edge[1])
        if i == j or min(i, j) < 0 or (n is not None and max(i, j) >= n):
            bound = "non-negative" if n is None else f"in [0, {n})"
            raise NetworkError(f"edge {edge}: shape ids must be distinct and {bound}")
        fm = np.asarray(fm, dtype=np.float64)
        if fm.ndim != 2 or fm.shape[0] < k or fm.shape[1] < k:
            raise NetworkError(f"map on edge ({i}, {j}): expected at least ({k}, {k}), got shape {fm.shape}")
        block = fm[:k, :k]
        if not np.all(np.isfinite(block)):
            raise NetworkError(f"map on edge ({i}, {j}) has non-finite entries")
        out[(i, j)] = block
    return {e: out[e] for e in sorted(out)}, k


def _check_connected(edges, n: int) -> None:
    """Every shape 0..n-1 is on an edge and the network (as an undirected graph) is connected."""
    touched = np.zeros(n, dtype=bool)
    for i, j in edges:
        touched[[i, j]] = True
    if not touched.all():
        raise NetworkError(f"shapes {np.flatnonzero(~touched).tolist()} have no (positively weighted) edge")
    rows = np.array([e[0] for e in edges])
    cols = np.array([e[1] for e in edges])
    graph = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    n_parts, labels = connected_components(graph, directed=True, connection="weak")
    if n_parts > 1:
        cut = np.flatnonzero(labels != labels[0]).tolist()
        raise NetworkError(f"the network is not connected: shapes {cut} cannot be reached from shape 0")


def directed_triangles(edges) -> list[tuple[int, int, int]]:
    """Every directed 3-cycle i -> j -> k -> i of a set of directed edges, once, smallest shape first.

    edges : iterable of (i, j). Returns sorted (i, j, k) with (i, j), (j, k), (k, i) all edges and i < j, k;
    a triangle whose edges go both ways gives two cycles, (i, j, k) and (i, k, j).
    """
    succ: dict[int, set] = {}
    for a, b in edges:
        succ.setdefault(int(a), set()).add(int(b))
    cycles = [
        (i, j, k)
        for i, out_i in succ.items()
        for j in out_i
        if j > i
        for k in succ.get(j, ())
        if k > i and i in succ.get(k, ())
    ]
    return sorted(cycles)


def _cycle_cost(fm: dict, cycle) -> float:
    i, j, k = cycle
    c_ij, c_jk, c_ki = fm[(i, j)], fm[(j, k)], fm[(k, i)]
    eye = np.eye(c_ij.shape[1])
    # the composition i -> j -> k -> i applies fm_ij first; the rotations start the cycle at j and at k
    products = (c_ki @ c_jk @ c_ij, c_ij @ c_ki @ c_jk, c_jk @ c_ij @ c_ki)
    return max(float(np.linalg.norm(p - eye)) for p in products)


def cycle_cost(fms: dict, cycle, *, k: int | None = None) -> float:
    """Cost of the 3-cycle i -> j -> k -> i: max over its three rotations of |product - I|_F (dossier §14.4).

    cycle : (i, j, k); the product starting at i is fm_ki fm_jk fm_ij (K, K). k : basis size (default: the
    maps' common size).
    """
    i, j, kk = cycle
    sub = {e: fms[e] for e in ((i, j), (j, kk), (kk, i)) if e in fms}
    if len(sub) < 3:
        missing = [e for e in ((i, j), (j, kk), (kk, i)) if e not in fms]
        raise NetworkError(f"cycle {tuple(cycle)}: the network has no edge {missing}")
    fm, _ = _check_maps(sub, k)
    return _cycle_cost(fm, cycle)


def icsm_weights(fms: dict, *, k: int | None = None) -> tuple[dict, dict]:
    """icsm edge weights of Consistent ZoomOut (dossier §14.4) and the 3-cycle costs they come from.

    Each directed 3-cycle t gets its cost c_t (:func:`cycle_cost`); each edge e the LP price
    1 / sum_{t contains e} c_t. The LP min sum_e price_e x_e s.t. sum_{e in t} x_e >= c_t, x >= 0 is solved by
    HiGHS; edges in no 3-cycle (or only in cost-0 cycles, where any x > 0 is infinitely dear) get x = 0.
    x is divided by its median over edges in cycles (by the mean if the median is ~0); w = exp(-x^2 / 2).
    When the mean is ~0 too the network is consistent and every w is 1.
    Returns ({(i, j): w_ij}, {(i, j, k): c_ijk}).
    """
    fm, _ = _check_maps(fms, k)
    edges = list(fm)
    cycles = directed_triangles(edges)
    costs = {t: _cycle_cost(fm, t) for t in cycles}
    x = np.zeros(len(edges))
    if cycles:
        index = {e: n for n, e in enumerate(edges)}
        cols = np.array([[index[(i, j)], index[(j, kk)], index[(kk, i)]] for i, j, kk in cycles])
        c = np.array([costs[t] for t in cycles])
        member = sp.csr_matrix(
            (np.ones(cols.size), (np.repeat(np.arange(len(cycles)), 3), cols.ravel())), shape=(len(cycles), len(edges))
        )
        load = member.T @ c
        priced = load > 0
        price = np.where(priced, 1.0 / np.where(priced, load, 1.0), 0.0)
        bounds = [(0.0, None) if p else (0.0, 0.0) for p in priced]
        res = linprog(price, A_ub=-member, b_ub=-c, bounds=bounds, method="highs-ds")
        if res.status != 0:
            raise NetworkError(f"icsm weights: the cycle linear program failed ({res.message})")
        in_cycle = np.unique(cols)
        x[in_cycle] = _normalise_slack(res.x[in_cycle])
    weights = dict(zip(edges, np.exp(-0.5 * x * x).tolist(), strict=True))
    return weights, costs


def _normalise_slack(x: np.ndarray) -> np.ndarray:
    """LP slacks (e,) of the edges in cycles over their median (mean if the median is ~0); ~0 stays 0."""
    x = np.maximum(x, 0.0)
    median, mean = np.median(x), np.mean(x)
    scale = median if median > ICSM_ZERO else mean
    return x / scale if scale > ICSM_ZERO else np.zeros_like(x)


def _check_weights(weights: dict, edges) -> dict:
    extra = set(weights) - set(edges)
    if extra:
        raise NetworkError(f"weights given for edges not in the network: {sorted(extra)}")
    out = {}
    for e in edges:
        if e not in weights:
            raise NetworkError(f"no weight for edge {e}")
        w = float(weights[e])
        if not (np.isfinite(w) and w >= 0):
            raise NetworkError(f"weight of edge {e} must be finite and >= 0, got {weights[e]!r}")
        out[e] = w
    return out


def clb_quad_form(fms: dict, weights: dict, n: int, k: int | None = None) -> sp.csr_matrix:
    """W (nK, nK) sparse symmetric PSD with tr(Y^T W Y) = sum_ij w_ij |fm_ij Y_i - Y_j|_F^2 (seed Eq. 6).

    Y stacks Y_0..Y_{n-1} (K, m) by block rows. Blocks (dossier §14.1):
    W_ii = sum_{(i,j)} w_ij fm_ij^T fm_ij + sum_{(j,i)} w_ji I and W_ij = -w_ij fm_ij^T - w_ji fm_ji.
    weights : {(i, j): w_ij >= 0} for every edge; n : number of shapes; k : basis size (default: the maps' size).
    """
    fm, k = _check_maps(fms, k, n)
    w = _check_weights(weights, fm)
    _check_connected([e for e in fm if w[e] > 0], n)
    # summed block by block, each (K, K) block stored once: a COO list of every edge's four blocks (24 bytes an
    # entry until tocsr sums them) peaked at 4.5 GB for 500 shapes at K = 100, against 0.8 GB
    eye = np.eye(k)
    blocks: dict[tuple[int, int], np.ndarray] = {}

    def add(bi: int, bj: int, block: np.ndarray) -> None:
        if (bi, bj) in blocks:
            blocks[(bi, bj)] += block
        else:
            blocks[(bi, bj)] = block

    for (i, j), c_ij in fm.items():
        add(i, i, w[(i, j)] * (c_ij.T @ c_ij))
        add(j, j, w[(i, j)] * eye)
        add(i, j, -w[(i, j)] * c_ij.T)
        add(j, i, -w[(i, j)] * c_ij)
    # exactly symmetric: (W + W^T) / 2 block by block
    for bi, bj in blocks:
        if bi <= bj:
            sym = (blocks[(bi, bj)] + blocks[(bj, bi)].T) * 0.5
            blocks[(bi, bj)], blocks[(bj, bi)] = sym, sym.T
    keys = sorted(blocks)
    indptr = np.searchsorted([bi for bi, _ in keys], np.arange(n + 1))
    data = np.stack([blocks.pop(key) for key in keys])
    return sp.bsr_matrix((data, [bj for _, bj in keys], indptr), shape=(n * k, n * k)).tocsr()


def _smallest_eigenpairs(W: sp.csr_matrix, count: int) -> tuple[np.ndarray, np.ndarray]:
    """The `count` smallest eigenpairs of the sparse PSD W, ascending, with unit-norm vectors."""
    size = W.shape[0]
    # shift-invert Lanczos wins only for a few pairs (nK = 4000: 60 pairs 5x faster, 300 pairs 3x slower)
    if size <= DENSE_MAX_SIZE or count > size // SPARSE_MAX_FRACTION:
        # divide and conquer on the whole spectrum: the subset driver (MRRR) slows down several-fold on the
        # cluster of near-zero eigenvalues a nearly consistent network has
        evals, evecs = scipy.linalg.eigh(W.toarray(), driver="evd")
        return evals[:count], evecs[:, :count]
    # shift-invert just below 0: W is singular (the constant latent vector), W - sigma I is not
    sigma = -1e-6 * max(1.0, float(W.diagonal().mean()))
    evals, evecs = sla.eigsh(W.tocsc(), k=count, sigma=sigma, which="LM")
    order = np.argsort(evals)
    return evals[order], evecs[:, order]


def _fix_signs(Y: list) -> list:
    """Flip latent columns so that the largest entry of Y_0 in each is positive (deterministic output)."""
    ref = Y[0]
    signs = np.sign(ref[np.argmax(np.abs(ref), axis=0), np.arange(ref.shape[1])])
    signs[signs == 0] = 1.0
    return [y * signs for y in Y]


def canonical_basis(Y: list, evals: list, m: int | None = None) -> tuple[list, np.ndarray]:
    """Rotate a CLB to its canonical form (dossier §14.3): diagonalise E/n, E = sum_i Y_i^T Lam_i Y_i.

    Y : n arrays (K, p) with sum_i Y_i^T Y_i = n I; evals : n arrays (>= K,), Lam_i = diag(evals_i[:K]).
    m : keep the m lowest latent frequencies (default p). Returns (Y_i U[:, :m] for each shape, nu (m,)).
    Solved with eigh of the symmetric E/n (orthonormal U even for repeated nu, unlike scipy.linalg.eig).
    Column signs follow :func:`_fix_signs`, so the result does not depend on the rotation of the input CLB.
    """
    n = len(Y)
    if len(evals) != n:
        raise NetworkError(f"{len(evals)} eigenvalue arrays for {n} latent bases")
    k, p = np.shape(Y[0])
    m = p if m is None else m
    if not 1 <= m <= p:
        raise NetworkError(f"m = {m} latent vectors asked from a CLB of {p}")
    E = np.zeros((p, p))
    for i, (y, lam) in enumerate(zip(Y, evals, strict=True)):
        lam = np.asarray(lam, dtype=np.float64).ravel()
        if np.shape(y) != (k, p) or len(lam) < k:
            raise NetworkError(f"shape {i}: latent basis {np.shape(y)} (expected {(k, p)}), {len(lam)} eigenvalues")
        E += y.T @ (lam[:k, None] * y)
    nu, U = scipy.linalg.eigh(0.5 * (E + E.T) / n)
    return _fix_signs([y @ U[:, :m] for y in Y]), nu[:m]


def consistent_latent_basis(
    fms: dict,
    evals: list,
    m: int,
    *,
    weights="icsm",
    canonicalize: str = "truncate_first",
    k: int | None = None,
) -> CCLB:
    """CCLB of a functional-map network (dossier §14).

    fms : {(i, j): fm_ij (K_j, K_i)} on shapes 0..n-1, connected; evals : n arrays (>= K,), the eigenvalues
    of each shape's basis (Laplacian, or LMH for the localized network); m : latent size (m <= K).
    weights : "icsm", "adjacency" or {(i, j): w_ij}. canonicalize : "truncate_first" (pyFM: the m most
    consistent vectors, then rotated by frequency) or "canonicalize_first" (all K rotated, the m lowest
    frequencies kept). k : basis size K (default: the maps' common size).
    """
    n = len(evals)
    fm, k = _check_maps(fms, k, n)
    if not isinstance(m, (int, np.integer)) or not 1 <= m <= k:
        raise NetworkError(f"latent size m must be an integer in [1, K = {k}], got {m!r}")
    if canonicalize not in CANONICALIZE:
        raise NetworkError(f"canonicalize must be one of {CANONICALIZE}, got {canonicalize!r}")
    cycle_costs: dict = {}
    if isinstance(weights, str):
        if weights == "icsm":
            weights, cycle_costs = icsm_weights(fm, k=k)
        elif weights == "adjacency":
            weights = dict.fromkeys(fm, 1.0)
        else:
            raise NetworkError(f"weights must be 'icsm', 'adjacency' or a dict, got {weights!r}")
    elif isinstance(weights, dict):
        weights = _check_weights(weights, fm)
    else:
        raise NetworkError(f"weights must be 'icsm', 'adjacency' or a dict, got {type(weights).__name__}")
    W = clb_quad_form(fm, weights, n, k)
    n_clb = m if canonicalize == "truncate_first" else k
    count = max(2 * m, k + 1) if n * k <= TAIL_MAX_SIZE else n_clb + 1
    w_evals, vecs = _smallest_eigenpairs(W, min(n * k, count))
    clb = vecs[:, :n_clb] * np.sqrt(n)  # unit eigenvectors -> sum_i Y_i^T Y_i = n I
    Y, nu = canonical_basis([clb[i * k : (i + 1) * k] for i in range(n)], evals, m)
    norms = np.array([np.linalg.norm(y, axis=0) for y in Y])
    return CCLB(Y, nu, dict(weights), cycle_costs, w_evals, norms)


def latent_embedding(
    evecs: np.ndarray,
    Y: np.ndarray,
    local_evecs: np.ndarray | None = None,
    Z: np.ndarray | None = None,
    *,
    beta: float = 1.0,
) -> np.ndarray:
    """Latent embedding of one shape's vertices (seed Eq. 7): [Phi_i Y_i, beta Psi_i Z_i] (N_i, m + m').

    evecs : (N_i, >= K) Phi_i; Y : (K, m); local_evecs : (N_i, >= K') Psi_i and Z : (K', m'), both or neither
    (then the result is Phi_i Y_i (N_i, m)); beta weights the localized block.
    """
    global_part = _embed(evecs, Y, "evecs", "Y")
    if local_evecs is None and Z is None:
        return global_part
    if local_evecs is None or Z is None:
        raise NetworkError("latent embedding: give both local_evecs and Z, or neither")
    local_part = _embed(local_evecs, Z, "local_evecs", "Z")
    if len(local_part) != len(global_part):
        raise NetworkError(f"local_evecs has {len(local_part)} rows but evecs has {len(global_part)} (one shape)")
    return np.hstack([global_part, beta * local_part])


def _embed(basis: np.ndarray, latent: np.ndarray, basis_name: str, latent_name: str) -> np.ndarray:
    if basis.ndim != 2 or latent.ndim != 2 or basis.shape[1] < latent.shape[0]:
        raise NetworkError(
            f"latent embedding: {basis_name} {basis.shape} and {latent_name} {np.shape(latent)} must be 2-D, with "
            f"at least as many columns in {basis_name} as rows in {latent_name}"
        )
    return basis[:, : latent.shape[0]] @ latent


def latent_p2p(emb_i: np.ndarray, emb_j: np.ndarray, search_j: SearchIndex | None = None, *,
               sharp: bool = False) -> np.ndarray:
    """Vertex map i -> j from latent embeddings (dossier §15): p2p_ij (N_i,) int64 with values in [0, N_j).

    emb_i : (N_i, d), emb_j : (N_j, d); each vertex of i gets the vertex of j with the nearest embedding;
    search_j : j's search index (core.recovery; None: the exhaustive search); sharp : the embeddings hold
    localized harmonics (the roi stage; core.recovery.nearest_vertices).
    """
    if emb_i.ndim != 2 or emb_j.ndim != 2 or emb_i.shape[1] != emb_j.shape[1]:
        raise NetworkError(f"latent_p2p: emb_i {emb_i.shape} and emb_j {emb_j.shape} must be 2-D of equal width")
    return nearest_vertices(emb_j, emb_i, search_j, sharp=sharp)
