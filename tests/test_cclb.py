"""CLB / CCLB of a functional-map network, icsm weights and latent vertex maps (core/cclb.py, dossier §14, §15).

Networks are the seed's star plus chain, both directions (dossier §1). Ground truth comes from construction:
consistent networks fm_ij = R_j R_i^T (true latent maps R_i), copies of one mesh with permuted vertices and
sign-flipped eigenvectors (true vertex maps are the permutations), and a posed family with noisy maps.
"""

import types

import numpy as np
import pytest
import scipy.linalg
from scipy.spatial import cKDTree

from core import cclb
from core.maps import fm_from_p2p, p2p_from_fm
from core.spectra import compute_spectrum
from core.synthetic import make_shape

K = 40


def star_chain(n: int) -> list[tuple[int, int]]:
    star = [(0, i) for i in range(1, n)] + [(i, 0) for i in range(1, n)]
    chain = [(i, i + 1) for i in range(1, n - 1)] + [(i + 1, i) for i in range(1, n - 1)]
    return star + chain


def orthogonal(rng, k: int) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(k, k)))
    return q * np.sign(np.diag(r))


def latent_network(n: int, k: int, noise: float, seed: int = 0):
    """fm_ij = R_j R_i^T (+ noise): the true latent maps R_i, the maps and per-shape eigenvalues."""
    rng = np.random.default_rng(seed)
    R = [orthogonal(rng, k) for _ in range(n)]
    fms = {(i, j): R[j] @ R[i].T + noise * rng.normal(size=(k, k)) for i, j in star_chain(n)}
    evals = [np.concatenate([[0.0], np.sort(rng.uniform(1.0, 60.0, k - 1))]) for _ in range(n)]
    return R, fms, evals


def energy(fms: dict, weights: dict, Y: list) -> float:
    return sum(w * np.linalg.norm(fms[e] @ Y[e[0]] - Y[e[1]]) ** 2 for e, w in weights.items())


def check_constraints(res: cclb.CCLB, evals: list) -> None:
    n = res.n_shapes
    m = len(res.nu)
    gram = sum(y.T @ y for y in res.Y)
    freq = sum(y.T @ (lam[: len(y), None] * y) for y, lam in zip(res.Y, evals, strict=True))
    np.testing.assert_allclose(gram, n * np.eye(m), atol=1e-10)
    np.testing.assert_allclose(freq, n * np.diag(res.nu), atol=1e-8 * max(1.0, res.nu.max()))
    assert np.all(np.diff(res.nu) >= -1e-12)
    np.testing.assert_allclose(res.column_norms, [np.sqrt((y * y).sum(axis=0)) for y in res.Y], rtol=1e-12)


# ---------------------------------------------------------------------------------------- quadratic form


def test_quad_form_is_the_network_energy_and_psd():
    _, fms, _ = latent_network(5, 8, noise=0.3, seed=1)
    rng = np.random.default_rng(2)
    weights = {e: float(w) for e, w in zip(fms, rng.uniform(0.1, 2.0, len(fms)), strict=True)}
    W = cclb.clb_quad_form(fms, weights, 5, 8).toarray()
    assert W.shape == (40, 40)
    np.testing.assert_array_equal(W, W.T)
    assert np.linalg.eigvalsh(W).min() > -1e-10
    Y = [rng.normal(size=(8, 3)) for _ in range(5)]
    stacked = np.vstack(Y)
    assert np.trace(stacked.T @ W @ stacked) == pytest.approx(energy(fms, weights, Y), rel=1e-12)


def test_quad_form_vanishes_on_true_latent_maps():
    R, fms, _ = latent_network(5, 10, noise=0.0)
    W = cclb.clb_quad_form(fms, dict.fromkeys(fms, 1.0), 5).toarray()
    np.testing.assert_allclose(W @ np.vstack(R), 0.0, atol=1e-12)
    evals = np.linalg.eigvalsh(W)
    assert np.all(np.abs(evals[:10]) < 1e-12) and evals[10] > 0.1  # null space = the K latent directions


def test_quad_form_uses_top_left_block():
    _, fms, _ = latent_network(4, 12, noise=0.2)
    small = {e: fm[:7, :7] for e, fm in fms.items()}
    w = dict.fromkeys(fms, 1.0)
    np.testing.assert_array_equal(cclb.clb_quad_form(fms, w, 4, 7).toarray(), cclb.clb_quad_form(small, w, 4).toarray())


# ---------------------------------------------------------------------------------------- CLB / CCLB


@pytest.mark.parametrize("solver", ["dense", "eigsh"])
@pytest.mark.parametrize("weights", ["adjacency", "icsm"])
def test_truncate_first_is_the_optimal_subspace(monkeypatch, solver, weights):
    if solver == "eigsh":  # the path of large networks, forced on a small one
        monkeypatch.setattr(cclb, "DENSE_MAX_SIZE", 0)
        monkeypatch.setattr(cclb, "SPARSE_MAX_FRACTION", 2)
    n, k, m = 6, 10, 4
    _, fms, evals = latent_network(n, k, noise=0.3, seed=3)
    res = cclb.consistent_latent_basis(fms, evals, m, weights=weights)
    check_constraints(res, evals)
    W = cclb.clb_quad_form(fms, res.weights, n, k).toarray()
    spectrum = np.linalg.eigvalsh(W)
    stacked = np.vstack(res.Y)
    # min tr(Y^T W Y) s.t. Y^T Y = nI is n times the sum of the m smallest eigenvalues
    assert np.trace(stacked.T @ W @ stacked) == pytest.approx(n * spectrum[:m].sum(), rel=1e-8)
    assert len(res.W_evals) == max(2 * m, k + 1)
    np.testing.assert_allclose(res.W_evals, spectrum[: len(res.W_evals)], atol=1e-9)


@pytest.mark.parametrize("canonicalize", cclb.CANONICALIZE)
def test_large_network_path_matches_the_dense_solver(monkeypatch, canonicalize):
    # above TAIL_MAX_SIZE W_evals stop one past the latent vectors solved for; forced here, through eigsh
    n, k, m = 8, 10, 6
    _, fms, evals = latent_network(n, k, noise=0.3, seed=8)
    dense = cclb.consistent_latent_basis(fms, evals, m, weights="adjacency", canonicalize=canonicalize)
    monkeypatch.setattr(cclb, "TAIL_MAX_SIZE", 0)
    monkeypatch.setattr(cclb, "DENSE_MAX_SIZE", 0)
    monkeypatch.setattr(cclb, "SPARSE_MAX_FRACTION", 2)
    res = cclb.consistent_latent_basis(fms, evals, m, weights="adjacency", canonicalize=canonicalize)
    n_clb = m if canonicalize == "truncate_first" else k
    assert len(dense.W_evals) == max(2 * m, k + 1) and len(res.W_evals) == n_clb + 1
    np.testing.assert_allclose(res.W_evals, dense.W_evals[: n_clb + 1], atol=1e-9)
    np.testing.assert_allclose(res.nu, dense.nu, rtol=1e-9)
    np.testing.assert_allclose(np.vstack(res.Y), np.vstack(dense.Y), atol=1e-8)


def test_canonicalize_first_keeps_lowest_frequencies_of_full_clb():
    n, k, m = 5, 10, 4
    _, fms, evals = latent_network(n, k, noise=0.3, seed=4)
    res = cclb.consistent_latent_basis(fms, evals, m, weights="adjacency", canonicalize="canonicalize_first")
    check_constraints(res, evals)
    W = cclb.clb_quad_form(fms, res.weights, n, k).toarray()
    _, vecs = np.linalg.eigh(W)
    full = vecs[:, :k] * np.sqrt(n)  # the K-dimensional CLB, in any rotation
    E = sum(full[i * k : (i + 1) * k].T @ (evals[i][:, None] * full[i * k : (i + 1) * k]) for i in range(n))
    np.testing.assert_allclose(res.nu, np.linalg.eigvalsh(E / n)[:m], rtol=1e-9)
    stacked = np.vstack(res.Y)  # inside the K-dimensional CLB subspace
    np.testing.assert_allclose(full @ (full.T @ stacked) / n, stacked, atol=1e-9)


def test_canonical_step_is_rotation_invariant():
    n, k, p = 5, 9, 6
    rng = np.random.default_rng(5)
    basis = np.linalg.qr(rng.normal(size=(n * k, p)))[0] * np.sqrt(n)
    evals = [np.concatenate([[0.0], np.sort(rng.uniform(1, 50, k - 1))]) for _ in range(n)]
    split = [basis[i * k : (i + 1) * k] for i in range(n)]
    rotated = basis @ orthogonal(rng, p)
    Y_a, nu_a = cclb.canonical_basis(split, evals)
    Y_b, nu_b = cclb.canonical_basis([rotated[i * k : (i + 1) * k] for i in range(n)], evals)
    np.testing.assert_allclose(nu_a, nu_b, rtol=1e-10)
    a, b = np.vstack(Y_a), np.vstack(Y_b)
    signs = np.sign(np.sum(a * b, axis=0))
    np.testing.assert_allclose(a, b * signs, atol=1e-9)


def test_canonical_step_keeps_orthonormality_with_repeated_eigenvalues():
    # equal spectra on every shape make E = c n I: scipy.linalg.eig would return a non-orthogonal U here
    n, k, p = 4, 6, 6
    rng = np.random.default_rng(6)
    basis = np.linalg.qr(rng.normal(size=(n * k, p)))[0] * np.sqrt(n)
    evals = [np.full(k, 3.0) for _ in range(n)]
    Y, nu = cclb.canonical_basis([basis[i * k : (i + 1) * k] for i in range(n)], evals, 4)
    np.testing.assert_allclose(nu, 3.0, rtol=1e-12)
    np.testing.assert_allclose(sum(y.T @ y for y in Y), n * np.eye(4), atol=1e-12)


def test_latent_factorisation_recovers_consistent_maps():
    R, fms, evals = latent_network(5, 8, noise=0.0, seed=7)
    res = cclb.consistent_latent_basis(fms, evals, 8, weights="adjacency")
    for (i, j), fm in fms.items():
        np.testing.assert_allclose(res.functional_map(i, j), fm, atol=1e-10)
    np.testing.assert_allclose(res.column_norms, 1.0, atol=1e-10)  # orthogonal maps: every Y_i is orthogonal
    assert res.unbalanced_columns().size == 0


def test_unbalanced_columns_flags_concentrated_vectors():
    res = cclb.CCLB([np.eye(2)] * 2, np.zeros(2), {}, {}, np.zeros(3), np.array([[1.0, 0.4], [1.1, 1.6]]))
    np.testing.assert_array_equal(res.unbalanced_columns(), [1])


# ---------------------------------------------------------------------------------------- icsm weights


def test_directed_triangles():
    edges = [(0, 1), (1, 2), (2, 0), (2, 1), (1, 0), (0, 2), (2, 3), (3, 0), (3, 4)]
    assert cclb.directed_triangles(edges) == [(0, 1, 2), (0, 2, 1), (0, 2, 3)]
    assert cclb.directed_triangles(star_chain(5)) == [(0, 1, 2), (0, 2, 1), (0, 2, 3), (0, 3, 2), (0, 3, 4), (0, 4, 3)]


def test_icsm_consistent_network_regression_for_pyfm_order():
    _, fms, _ = latent_network(5, 12, noise=0.0, seed=8)
    weights, costs = cclb.icsm_weights(fms)
    assert len(costs) == 6 and max(costs.values()) < 1e-10
    for i, j, k in costs:
        assert cclb.cycle_cost(fms, (i, j, k)) < 1e-10
        # pyFM's FMN.get_cycle_weight multiplies fm_ij fm_jk fm_ki: far from I on the same consistent maps
        assert np.linalg.norm(fms[(i, j)] @ fms[(j, k)] @ fms[(k, i)] - np.eye(12)) > 1.0
    assert weights == dict.fromkeys(fms, 1.0)


def test_icsm_cycle_cost_is_max_over_rotations():
    _, fms, _ = latent_network(3, 5, noise=0.4, seed=9)
    a, b, c = fms[(0, 1)], fms[(1, 2)], fms[(2, 0)]
    products = (c @ b @ a, a @ c @ b, b @ a @ c)
    assert cclb.cycle_cost(fms, (0, 1, 2)) == pytest.approx(max(np.linalg.norm(p - np.eye(5)) for p in products))
    with pytest.raises(ValueError, match=r"no edge \[\(2, 0\)\]"):
        cclb.cycle_cost({(0, 1): a, (1, 2): b}, (0, 1, 2))


def test_icsm_weights_normalisation_rule():
    n = 6
    _, fms, _ = latent_network(n, 8, noise=0.2, seed=10)
    rng = np.random.default_rng(11)
    fms[(n - 1, n)] = orthogonal(rng, 8)  # a pendant shape: its edges are in no 3-cycle
    fms[(n, n - 1)] = orthogonal(rng, 8)
    weights, costs = cclb.icsm_weights(fms)
    assert weights[(n - 1, n)] == 1.0 and weights[(n, n - 1)] == 1.0
    in_cycle = sorted({e for i, j, k in costs for e in ((i, j), (j, k), (k, i))})
    x = np.sqrt(-2.0 * np.log([weights[e] for e in in_cycle]))
    assert np.all((x >= 0) & np.isfinite(x))
    # x is divided by its median over edges in cycles, or by its mean when the median is ~0
    assert np.median(x) == pytest.approx(1.0) or (np.median(x) < 1e-3 and np.mean(x) == pytest.approx(1.0))


def test_icsm_slack_normalisation():
    np.testing.assert_allclose(cclb._normalise_slack(np.array([0.0, 2.0, 4.0, 6.0, 0.5])), [0, 1, 2, 3, 0.25])
    np.testing.assert_allclose(cclb._normalise_slack(np.array([0.0, 0.0, 0.0, 3.0])), [0, 0, 0, 4])  # mean 0.75
    np.testing.assert_array_equal(cclb._normalise_slack(np.array([0.0, 1e-9, 3e-12])), 0.0)  # consistent


def test_icsm_matches_pyfm_on_symmetric_maps():
    # symmetric maps make pyFM's reversed product the transpose of ours, so its cycle costs are right
    fmn = pytest.importorskip("pyFM.FMN.FMN")
    n, k = 5, 10
    _, fms, _ = latent_network(n, k, noise=0.15, seed=12)
    sym = {e: 0.5 * (fm + fm.T) for e, fm in fms.items()}
    net = fmn.FMN([types.SimpleNamespace(eigenvalues=None, eigenvectors=None)] * n, maps_dict=sym)
    net.M = k
    net.extract_3_cycles()
    net.compute_Amat()
    x_pyfm = net.optimize_icsm()
    weights, costs = cclb.icsm_weights(sym)
    # pyFM lists the cycle 0 -> 2 -> 1 -> 0 as (2, 1, 0)
    theirs = {tuple(np.roll(c, -int(np.argmin(c)))): w for c, w in zip(net.cycles, net.cycle_weight, strict=True)}
    assert theirs.keys() == costs.keys()
    for t, c in costs.items():
        assert c == pytest.approx(theirs[t], rel=1e-12)
    # same LP optimum: our x (undo exp(-x^2/2) and the normalisation) has pyFM's objective value
    edges = sorted(sym)
    x_ours = np.sqrt(-2.0 * np.log([weights[e] for e in edges]))
    scale = np.median(x_pyfm[net.A_sub])
    scale = scale if scale > 1e-4 else np.mean(x_pyfm[net.A_sub])
    assert net.edge_weights @ (x_ours * scale) == pytest.approx(net.edge_weights @ x_pyfm, rel=1e-8)


# ---------------------------------------------------------------------------------------- mesh networks


@pytest.fixture(scope="module")
def copies():
    """Five copies of one mesh: permuted vertices (shape 0 unpermuted), random eigenvector signs."""
    shape = make_shape(1500, seed=21)
    spec = compute_spectrum(shape.vertices, shape.faces, K)
    rng = np.random.default_rng(22)
    n_vertices = len(shape.vertices)
    perms = [np.arange(n_vertices)] + [rng.permutation(n_vertices) for _ in range(4)]
    inverse = [np.argsort(p) for p in perms]
    evecs = [spec.evecs[p] * rng.choice([-1.0, 1.0], size=K) for p in perms]
    mass = [spec.mass[p] for p in perms]
    # vertex q of copy i is vertex perm_i[q] of the mesh: truth i -> j is inverse_j[perm_i]
    truth = {(i, j): inverse[j][perms[i]] for i in range(5) for j in range(5) if i != j}
    fms = {(i, j): fm_from_p2p(truth[(j, i)], evecs[i], evecs[j], mass[j]) for i, j in star_chain(5)}
    return types.SimpleNamespace(evecs=evecs, evals=[spec.evals] * 5, truth=truth, fms=fms)


@pytest.mark.parametrize("weights", ["adjacency", "icsm"])
@pytest.mark.parametrize("order", cclb.CANONICALIZE)
def test_consistent_mesh_network_gives_exact_vertex_maps(copies, weights, order):
    res = cclb.consistent_latent_basis(copies.fms, copies.evals, 30, weights=weights, canonicalize=order)
    check_constraints(res, copies.evals)
    assert np.all(np.abs(res.W_evals[:K]) < 1e-10) and res.W_evals[K] > 1e-2
    if weights == "icsm":
        assert max(res.cycle_costs.values()) < 1e-10 and set(res.weights.values()) == {1.0}
    emb = [cclb.latent_embedding(e, y) for e, y in zip(copies.evecs, res.Y, strict=True)]
    for i in range(5):
        for j in range(5):
            if i != j:
                np.testing.assert_array_equal(cclb.latent_p2p(emb[i], emb[j]), copies.truth[(i, j)])


def _noisy_map(rng, neighbours: np.ndarray) -> np.ndarray:
    """Identity with 15 % of vertices moved among their 30 nearest neighbours and 3 % sent anywhere (§23)."""
    n = len(neighbours)
    p2p = np.arange(n)
    moved = rng.random(n) < 0.15
    p2p[moved] = neighbours[moved, rng.integers(1, 30, moved.sum())]
    wild = rng.random(n) < 0.03
    p2p[wild] = rng.integers(0, n, wild.sum())
    return p2p


@pytest.fixture(scope="module")
def noisy_network():
    """Five poses of one mesh (identity truth), noisy vertex maps on the star + chain and their maps."""
    n = 5
    poses = [make_shape(1500, seed=31, deform=d) for d in np.linspace(0.0, 0.6, n)]  # one connectivity
    specs = [compute_spectrum(s.vertices, s.faces, K) for s in poses]
    rest = poses[0].vertices
    neighbours = cKDTree(rest).query(rest, k=30)[1]
    rng = np.random.default_rng(32)
    noisy = {e: _noisy_map(rng, neighbours) for e in star_chain(n)}  # vertex maps i -> j
    fms = {(i, j): fm_from_p2p(noisy[(j, i)], specs[i].evecs, specs[j].evecs, specs[j].mass) for i, j in noisy}
    pairwise = {(i, j): p2p_from_fm(fms[(j, i)], specs[j].evecs, specs[i].evecs) for i, j in noisy}
    return types.SimpleNamespace(n=n, specs=specs, rest=rest, noisy=noisy, fms=fms, pairwise=pairwise)


def triangle_error(maps: dict, rest: np.ndarray, n: int) -> float:
    """Mean Euclidean distance on the rest pose after 0 -> b -> c -> 0, over both directions of each triangle."""
    cycles = [(i, i + 1) for i in range(1, n - 1)] + [(i + 1, i) for i in range(1, n - 1)]
    images = [maps[(c, 0)][maps[(b, c)][maps[(0, b)]]] for b, c in cycles]
    return float(np.mean([np.linalg.norm(rest[img] - rest, axis=1).mean() for img in images]))


@pytest.mark.parametrize("weights", ["adjacency", "icsm"])
def test_noisy_network_cycle_error_decreases(noisy_network, weights):
    net = noisy_network
    res = cclb.consistent_latent_basis(net.fms, [s.evals for s in net.specs], 30, weights=weights)
    check_constraints(res, [s.evals for s in net.specs])
    emb = [cclb.latent_embedding(s.evecs, y) for s, y in zip(net.specs, res.Y, strict=True)]
    latent = {(i, j): cclb.latent_p2p(emb[i], emb[j]) for i, j in net.noisy}
    error_pairwise = triangle_error(net.pairwise, net.rest, net.n)
    assert error_pairwise < 0.1 * triangle_error(net.noisy, net.rest, net.n)
    assert triangle_error(latent, net.rest, net.n) < 0.7 * error_pairwise


# ---------------------------------------------------------------------------------------- pyFM reference


def test_clb_and_p2p_match_pyfm_with_adjacency_weights():
    fmn = pytest.importorskip("pyFM.FMN.FMN")
    n, k, m = 5, 12, 6
    _, fms, evals = latent_network(n, k, noise=0.1, seed=41)
    rng = np.random.default_rng(42)
    meshes = [
        types.SimpleNamespace(eigenvalues=evals[i], eigenvectors=rng.normal(size=(60 + 15 * i, k))) for i in range(n)
    ]
    net = fmn.FMN(meshes, maps_dict=fms)  # pyFM keys functional maps like us: (i, j) maps i -> j
    net.set_weights(weight_type="adjacency")
    net.compute_W(M=k)
    net.compute_CLB()
    net.compute_CCLB(m, verbose=False)
    net.compute_p2p()
    res = cclb.consistent_latent_basis(fms, evals, m, weights="adjacency")
    ours, theirs = np.vstack(res.Y), net.CLB[:, :, :m].reshape(n * k, m)
    np.testing.assert_allclose(ours @ ours.T, theirs @ theirs.T, atol=1e-8)  # the same latent subspace
    np.testing.assert_allclose(res.nu, net.cclb_eigenvalues, rtol=1e-8)
    emb = [cclb.latent_embedding(mesh.eigenvectors, y) for mesh, y in zip(meshes, res.Y, strict=True)]
    for i, j in fms:  # pyFM's p2p[(i, j)] is the vertex map j -> i
        np.testing.assert_array_equal(cclb.latent_p2p(emb[j], emb[i]), net.p2p[(i, j)])


# ---------------------------------------------------------------------------------------- embeddings, direction


def test_latent_p2p_direction_and_lengths():
    rng = np.random.default_rng(51)
    emb_j = rng.normal(size=(500, 12))
    truth_ij = rng.integers(0, 500, size=300)
    emb_i = emb_j[truth_ij] + 1e-6 * rng.normal(size=(300, 12))
    p2p_ij = cclb.latent_p2p(emb_i, emb_j)
    assert p2p_ij.shape == (300,) and np.issubdtype(p2p_ij.dtype, np.integer)
    np.testing.assert_array_equal(p2p_ij, truth_ij)
    assert cclb.latent_p2p(emb_j, emb_i).shape == (500,) and cclb.latent_p2p(emb_j, emb_i).max() < 300
    with pytest.raises(ValueError, match="equal width"):
        cclb.latent_p2p(emb_i, emb_j[:, :5])


def test_latent_embedding_blocks():
    rng = np.random.default_rng(52)
    phi, psi = rng.normal(size=(70, 12)), rng.normal(size=(70, 8))
    Y, Z = rng.normal(size=(10, 4)), rng.normal(size=(6, 3))
    np.testing.assert_allclose(cclb.latent_embedding(phi, Y), phi[:, :10] @ Y)
    out = cclb.latent_embedding(phi, Y, psi, Z, beta=0.5)
    assert out.shape == (70, 7)
    np.testing.assert_allclose(out[:, 4:], 0.5 * psi[:, :6] @ Z)
    with pytest.raises(ValueError, match="both"):
        cclb.latent_embedding(phi, Y, psi)
    with pytest.raises(ValueError, match="rows"):
        cclb.latent_embedding(phi, Y, psi[:50], Z)
    with pytest.raises(ValueError, match="columns"):
        cclb.latent_embedding(phi[:, :8], Y)


# ---------------------------------------------------------------------------------------- validation


def test_invalid_networks_are_rejected():
    _, fms, evals = latent_network(4, 6, noise=0.1)
    with pytest.raises(ValueError, match=r"shapes \[4\] have no"):
        cclb.consistent_latent_basis(fms, evals + [evals[0]], 3)
    bad = dict(fms)
    bad[(0, 1)] = np.zeros((6, 5))
    with pytest.raises(ValueError, match=r"map on edge \(0, 1\): expected at least \(6, 6\)"):
        cclb.consistent_latent_basis(bad, evals, 3, k=6)
    with pytest.raises(ValueError, match="one square shape"):
        cclb.consistent_latent_basis(bad, evals, 3)
    split = {(0, 1): fms[(0, 1)], (1, 0): fms[(1, 0)], (2, 3): fms[(2, 3)], (3, 2): fms[(3, 2)]}
    with pytest.raises(ValueError, match=r"not connected: shapes \[2, 3\]"):
        cclb.consistent_latent_basis(split, evals, 3, weights="adjacency")
    with pytest.raises(ValueError, match=r"\[0, 4\)"):
        cclb.consistent_latent_basis({**fms, (0, 7): fms[(0, 1)]}, evals, 3)
    with pytest.raises(ValueError, match=r"no weight for edge \(0, 1\)"):
        cclb.consistent_latent_basis(fms, evals, 3, weights={})
    with pytest.raises(ValueError, match="latent size"):
        cclb.consistent_latent_basis(fms, evals, 7)
    with pytest.raises(ValueError, match="canonicalize"):
        cclb.consistent_latent_basis(fms, evals, 3, canonicalize="eig")
    with pytest.raises(ValueError, match="eigenvalues"):
        cclb.consistent_latent_basis(fms, [e[:4] for e in evals], 3)


def test_weight_dict_is_used_and_zero_weights_can_disconnect():
    _, fms, evals = latent_network(4, 6, noise=0.2, seed=61)
    weights = dict.fromkeys(fms, 1.0)
    weights[(0, 1)] = 0.25
    res = cclb.consistent_latent_basis(fms, evals, 3, weights=weights)
    assert res.weights == weights and res.cycle_costs == {}
    W = cclb.clb_quad_form(fms, weights, 4).toarray()
    assert np.trace(np.vstack(res.Y).T @ W @ np.vstack(res.Y)) == pytest.approx(
        4 * scipy.linalg.eigvalsh(W)[:3].sum(), rel=1e-8
    )
    cut = {e: (0.0 if 3 in e else 1.0) for e in fms}
    with pytest.raises(ValueError, match=r"shapes \[3\] have no"):
        cclb.consistent_latent_basis(fms, evals, 3, weights=cut)
