"""Groupwise refinement with an ROI focus (core.refine_collection, paper Alg. 2).

Checked against ground truth of generated collections and against exact invariants: a perfectly consistent
network gives the true maps at every stage, the ROI transfer is exact on it, map lengths and directions
follow the API rule, progress and cancellation behave, and bad input is refused with a clear message.
"""

import numpy as np
import pytest

import core
from core.collection import Cancelled, RoiError, network_edges, refine_collection
from core.evaluate import cycle_error, mean_geodesic_error
from core.settings import Settings
from core.synthetic import ball_roi_faces, make_collection, make_shape

# small bases keep the file fast; the structure of the computation is the same as with the defaults
FAST = Settings(fit_k=30, zoomout_k_final=50, cclb_k=30, cclb_m=20, lmh_k=10, lmh_m=6, zoomout_samples=0,
                partial_k_full=40, partial_part_eigs=60)


def roi_of(shape, fraction=0.08, limb="arm_l"):
    return ball_roi_faces(shape.vertices, shape.faces, shape.landmarks[limb], fraction)


@pytest.fixture(scope="module")
def collection():
    return make_collection(4, 1200, seed=3, deform=0.4)


@pytest.fixture(scope="module")
def result(collection):
    shapes = [(s.vertices, s.faces) for s in collection.shapes]
    calls = []
    res = refine_collection(shapes, roi_of(collection.shapes[0]), settings=FAST,
                            progress=lambda f, m: calls.append((f, m)))
    return res, calls


def test_network_is_star_plus_chain_in_both_directions():
    edges = network_edges(5)
    assert len(edges) == 2 * 4 + 2 * 3 and len(set(edges)) == len(edges)
    for i in range(1, 5):
        assert (0, i) in edges and (i, 0) in edges
    for i in range(1, 4):
        assert (i, i + 1) in edges and (i + 1, i) in edges
    assert (1, 3) not in edges


def test_maps_have_the_documented_lengths_and_ranges_at_every_stage(collection, result):
    res, _ = result
    sizes = [len(s.vertices) for s in collection.shapes]
    assert res.n_shapes == 4 and sorted(res.edges) == network_edges(4)
    for stage in core.collection.STAGES:
        for i in range(4):
            for j in range(4):
                if stage in ("initial", "pairwise") and i != j and 0 not in (i, j) and (i, j) not in res.edges:
                    with pytest.raises(ValueError, match="groupwise"):
                        res.vertex_map(i, j, stage)
                    continue
                p2p = res.vertex_map(i, j, stage)
                assert p2p.shape == (sizes[i],) and p2p.dtype == np.int64
                assert p2p.min() >= 0 and p2p.max() < sizes[j]
    np.testing.assert_array_equal(res.vertex_map(2, 2), np.arange(sizes[2]))


def test_roi_stage_is_most_accurate_on_the_roi_and_refinement_helps(collection, result):
    res, _ = result
    errors = {stage: [] for stage in core.collection.STAGES}
    for i in range(1, 4):
        truth = collection.truth(i, 0)
        ref = collection.shapes[0]
        roi_rows = res.roi_mask(i)
        assert roi_rows.any()
        for stage in errors:
            errors[stage].append(
                mean_geodesic_error(ref.vertices, ref.faces, res.vertex_map(i, 0, stage), truth, mask=roi_rows)
            )
    mean = {stage: float(np.mean(v)) for stage, v in errors.items()}
    assert mean["pairwise"] < mean["initial"]
    assert mean["roi"] < mean["groupwise"], mean
    assert mean["roi"] < 0.05, mean


def test_transferred_roi_matches_the_true_roi(collection, result):
    res, _ = result
    roi_0 = res.roi_mask(0)
    assert roi_0.sum() > 0
    for i in range(1, 4):
        true_roi = roi_0[collection.truth(i, 0)]
        mask = res.roi_mask(i)
        iou = (mask & true_roi).sum() / (mask | true_roi).sum()
        assert iou > 0.7, (i, iou)
        u = res.roi_function(i)
        assert u.min() >= 0 and u.max() <= 1
        # the low-pass transfer is high inside the true ROI and low far from it
        assert u[true_roi].mean() > 0.5 > u[~true_roi].mean()


def test_diagnostics_report_lmh_weights_roi_area_and_timings(collection, result):
    res, _ = result
    diag = res.diagnostics
    assert set(diag["timings"]) >= {"spectra", "pairwise", "roi_transfer", "lmh", "cclb"}
    ref = collection.shapes[0]
    roi = roi_of(ref)
    area = core.mesh.face_areas(ref.vertices, ref.faces)
    assert diag["shapes"][0]["roi_area"] == pytest.approx(area[roi].sum(), rel=0.05)
    for info in diag["shapes"]:
        assert info["lmh"]["mean_roi_mass"] >= FAST.lmh_mass_target - 1e-9
        assert info["lmh"]["ortho_residual"] <= 1e-3
        assert info["lmh"]["mu"] > 0
    norms = np.asarray(diag["global_cclb"]["column_norm_max"])
    assert norms.shape == (FAST.cclb_m,)


def test_progress_is_monotone_within_unit_interval_and_ends_at_one(result):
    _, calls = result
    fractions = [f for f, _ in calls]
    assert fractions[-1] == 1.0 and all(0 <= f <= 1 for f in fractions)
    assert all(b >= a for a, b in zip(fractions, fractions[1:], strict=False))
    assert all(isinstance(m, str) and m for _, m in calls)


def test_cancel_from_the_progress_callback_stops_the_run(collection):
    shapes = [(s.vertices, s.faces) for s in collection.shapes[:3]]
    seen = []

    def cancel_at_pairwise(fraction, message):
        seen.append(message)
        if message.startswith("pairwise"):
            raise Cancelled

    with pytest.raises(Cancelled):
        refine_collection(shapes, roi_of(collection.shapes[0]), settings=FAST, progress=cancel_at_pairwise)
    assert seen[-1].startswith("pairwise")


def test_a_tasks_ticks_report_as_its_progress_in_process_and_nowhere_else():
    """core.executor.tick inside a task run by InProcess reports "label: message" at the task's count; without a
    report, or outside any task, it does nothing."""
    from core.executor import InProcess, Task, tick

    def work(x):
        tick("half")
        tick("done")
        return 2 * x

    calls = []
    tasks = [Task(work, (1,), "a", "task a"), Task(work, (2,), "b", "task b")]
    assert InProcess().run(tasks, lambda done, total, label: calls.append((done, total, label))) == [2, 4]
    assert calls == [(0, 2, "task a"), (0, 2, "task a: half"), (0, 2, "task a: done"),
                     (1, 2, "task b"), (1, 2, "task b: half"), (1, 2, "task b: done")]
    tick("outside any task")
    assert InProcess().run(tasks) == [2, 4] and len(calls) == 6


def test_cancel_at_a_step_inside_a_pair_stops_the_run_there(collection):
    """The pairwise stage reports each ZoomOut size of a pair (core.executor.tick), and a Cancelled raised there
    stops the run before the pair's task ends."""
    shapes = [(s.vertices, s.faces) for s in collection.shapes[:3]]
    seen = []

    def cancel_in_zoomout(fraction, message):
        seen.append(message)
        if "ZoomOut size" in message:
            raise Cancelled

    with pytest.raises(Cancelled):
        refine_collection(shapes, roi_of(collection.shapes[0]), settings=FAST, progress=cancel_in_zoomout)
    assert seen[-1].startswith("pairwise maps") and seen[-1].endswith(f"ZoomOut size {FAST.fit_k + FAST.zoomout_step}")
    assert any(m.endswith("functional map fitted") for m in seen)


@pytest.fixture(scope="module")
def permuted_copies():
    """A reference and three vertex-permuted, rigidly moved copies: exact truth by construction."""
    base = make_shape(900, seed=5)
    rng = np.random.default_rng(0)
    shapes, perms = [(base.vertices, base.faces)], [np.arange(len(base.vertices))]
    for _ in range(3):
        perm = rng.permutation(len(base.vertices))  # new vertex q is old vertex perm[q]
        inverse = np.argsort(perm)
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        shapes.append((base.vertices[perm] @ q.T + rng.normal(size=3), inverse[base.faces]))
        perms.append(perm)
    return base, shapes, perms


def test_consistent_network_gives_the_true_maps_at_every_stage(permuted_copies):
    base, shapes, perms = permuted_copies
    n = len(shapes)
    # truth i -> j: vertex q of i is old vertex perms[i][q], which is vertex inverse_j[old] of j
    inverses = [np.argsort(p) for p in perms]
    truth = {(i, j): inverses[j][perms[i]] for i in range(n) for j in range(n) if i != j}
    given = {e: truth[e] for e in network_edges(n)}
    res = refine_collection(shapes, roi_of(base), initial_maps=given, settings=FAST)
    for stage in ("pairwise", "groupwise", "roi"):
        for (i, j), p2p in truth.items():
            if stage == "pairwise" and 0 not in (i, j) and (i, j) not in given:
                continue
            assert (res.vertex_map(i, j, stage) == p2p).mean() > 0.99, (stage, i, j)
    maps = {e: res.vertex_map(*e, "roi") for e in truth}
    # % of the bbox diagonal: the odd near-tie between two vertices' latent embeddings costs a few 1e-3
    assert cycle_error(maps, [0, 1, 2, 0], *shapes[0]) < 1e-2
    for i in range(1, n):
        np.testing.assert_array_equal(res.roi_mask(i), res.roi_mask(0)[perms[i]])


def test_a_chain_network_composes_towards_the_reference(permuted_copies):
    base, shapes, perms = permuted_copies
    inverses = [np.argsort(p) for p in perms]
    given = {(i, j): inverses[j][perms[i]] for i, j in [(0, 1), (1, 0), (1, 2), (2, 1), (2, 3), (3, 2)]}
    res = refine_collection(shapes, roi_of(base), initial_maps=given, settings=FAST)
    truth_30 = inverses[0][perms[3]]
    for stage in core.collection.STAGES:
        assert (res.vertex_map(3, 0, stage) == truth_30).mean() > 0.99, stage


def test_bad_roi_and_bad_initial_maps_are_refused_with_the_shape_named(permuted_copies):
    base, shapes, perms = permuted_copies
    with pytest.raises(RoiError, match="reference.*empty"):
        refine_collection(shapes, [], settings=FAST)
    with pytest.raises(RoiError, match=r"reference.*\[0, "):
        refine_collection(shapes, [len(base.faces)], settings=FAST)
    good = {(1, 0): np.zeros(len(base.vertices), dtype=np.int64)}
    with pytest.raises(ValueError, match="does not connect shape 2, shape 3"):
        refine_collection(shapes, roi_of(base), initial_maps=good, settings=FAST)
    with pytest.raises(ValueError, match=r"initial_maps\[\(1, 0\)\].*\(900,\) integers"):
        refine_collection(shapes, roi_of(base), initial_maps={(1, 0): np.zeros(5, dtype=np.int64)}, settings=FAST)
    with pytest.raises(ValueError, match="at least two"):
        refine_collection(shapes[:1], roi_of(base), settings=FAST)
    with pytest.raises(ValueError, match="names"):
        refine_collection(shapes, roi_of(base), settings=FAST, names=["only one"])


def test_partial_collection_reports_coverage_and_maps_every_shape():
    coll = make_collection(3, 900, seed=4, deform=0.3, partial=True)
    shapes = [(s.vertices, s.faces) for s in coll.shapes]
    res = refine_collection(shapes, roi_of(coll.shapes[0], 0.1, "head"), partial=True, settings=FAST)
    n_0 = len(coll.shapes[0].vertices)
    assert res.covered(0) is None
    for i in (1, 2):
        covered = res.covered(i)
        assert covered.shape == (n_0,) and covered.dtype == bool
        truly_covered = coll.truth(0, i) >= 0  # the reference point's counterpart was not cut away
        # most of what the map calls covered is covered (the small generated cuts are hard: errors ~0.1-0.2),
        # and most of what is covered is found
        assert (covered & truly_covered).sum() > 0.7 * covered.sum()
        assert (covered & truly_covered).sum() > 0.7 * truly_covered.sum()
        for stage in core.collection.STAGES:
            p2p = res.vertex_map(0, i, stage)
            assert p2p.shape == (n_0,) and p2p.max() < len(coll.shapes[i].vertices)


def _noisy_truth(collection, edges, share, seed):
    """Ground-truth maps on the edges with a share of each map's vertices sent to random vertices."""
    rng = np.random.default_rng(seed)
    out = {}
    for i, j in edges:
        p2p = collection.truth(i, j).copy()
        wrong = rng.random(len(p2p)) < share
        p2p[wrong] = rng.integers(0, len(collection.shapes[j].vertices), size=int(wrong.sum()))
        out[(i, j)] = p2p
    return out


def test_sampled_zoomout_of_given_maps_and_a_groupwise_only_run(collection):
    """Given noisy maps refined by ZoomOut on vertex samples (their dense maps recovered only when asked):
    every stage beats the input against the truth, and a run stopped after the groupwise stage gives the
    same groupwise maps as the full run while refusing what it did not compute."""
    shapes = [(s.vertices, s.faces) for s in collection.shapes]
    edges = network_edges(4)
    given = _noisy_truth(collection, edges, share=0.3, seed=1)
    settings = Settings(fit_k=30, zoomout_k_init=15, zoomout_k_final=50, cclb_k=30, cclb_m=20, lmh_k=10, lmh_m=6,
                        zoomout_samples=500)
    roi = roi_of(collection.shapes[0])
    full = refine_collection(shapes, roi, initial_maps=given, settings=settings)
    alone = refine_collection(shapes, roi, initial_maps=given, settings=settings, last_stage="groupwise")
    ref = collection.shapes[0]
    for stage in ("pairwise", "groupwise", "roi"):
        for i in range(1, 4):
            truth = collection.truth(i, 0)
            before = mean_geodesic_error(ref.vertices, ref.faces, given[(i, 0)], truth)
            after = mean_geodesic_error(ref.vertices, ref.faces, full.vertex_map(i, 0, stage), truth)
            assert after < 0.5 * before, (stage, i, before, after)
    for i, j in [(1, 0), (0, 2), (1, 3), (3, 2)]:
        np.testing.assert_array_equal(alone.vertex_map(i, j, "groupwise"), full.vertex_map(i, j, "groupwise"))
    np.testing.assert_array_equal(alone.vertex_map(1, 0, "pairwise"), full.vertex_map(1, 0, "pairwise"))
    with pytest.raises(ValueError, match="'roi' was not computed.*last_stage='groupwise'"):
        alone.vertex_map(1, 0, "roi")
    with pytest.raises(ValueError, match="ROI was not carried to shape 1"):
        alone.roi_mask(1)
    np.testing.assert_array_equal(alone.roi_mask(0), full.roi_mask(0))
    assert "lmh" not in alone.diagnostics["timings"] and alone.diagnostics["local_cclb"] is None
    with pytest.raises(ValueError, match="last_stage must be one of"):
        refine_collection(shapes, roi, initial_maps=given, settings=settings, last_stage="everything")


def test_localized_maps_pull_back_through_the_support_of_the_harmonics():
    """The rows kept for the localized functional maps hold the requested share of the harmonics' mass,
    and no smaller set of vertices does."""
    from core.roi import support as _support

    rng = np.random.default_rng(2)
    psi = rng.normal(size=(500, 6)) * np.exp(-np.linspace(0, 8, 500))[:, None]
    mass = rng.uniform(0.5, 1.5, size=500)
    weight = mass * (psi**2).sum(axis=1)
    for share in (0.9, 0.999):
        rows = _support(psi, mass, share)
        assert weight[rows].sum() >= share * weight.sum()
        assert np.sort(weight)[::-1][: len(rows) - 1].sum() < share * weight.sum()
        assert np.all(np.diff(rows) > 0)


def test_partial_instances_are_matched_directly_only_when_nested():
    """Of two scans, the smaller is matched as a part of the other only if it lies inside it: a nested pair
    becomes an edge, a pair cut on opposite sides is joined through the reference, with a warning."""
    from core.synthetic import cut_by_plane

    base = make_shape(1200, seed=5)
    x = base.vertices[:, 0]
    cuts = [([1.0, 0, 0], np.quantile(x, 0.85)), ([1.0, 0, 0], np.quantile(x, 0.6)),
            ([-1.0, 0, 0], -np.quantile(x, 0.4))]
    shapes = [(base.vertices, base.faces)] + [cut_by_plane(base.vertices, base.faces, n, o)[:2] for n, o in cuts]
    res = refine_collection(shapes, roi_of(base, 0.05, "head"), partial=True, settings=FAST)
    assert {(1, 2), (2, 1)} <= set(res.edges)  # shape 2 (x <= 60 % quantile) lies inside shape 1
    assert not {(2, 3), (3, 2)} & set(res.edges)
    assert any("shape 2 <-> shape 3 not matched directly" in w or "shape 3 <-> shape 2 not matched directly" in w
               for w in res.diagnostics["warnings"])
    for stage in ("groupwise", "roi"):
        p2p = res.vertex_map(3, 2, stage)
        assert p2p.shape == (len(shapes[3][0]),) and p2p.max() < len(shapes[2][0])


def test_a_parts_localized_harmonics_complement_the_references_band():
    """A part's first K eigenvalues reach higher frequencies than the reference's (they grow like 1 / area):
    its localized harmonics complement only its global harmonics below the reference's K-th eigenvalue,
    about area-ratio x K of them (Weyl), and a full shape keeps all K."""
    from core.network import Member as _Shape
    from core.roi import band_size as _band_size
    from core.spectra import compute_spectrum
    from core.synthetic import cut_by_plane

    base = make_shape(1500, seed=2)
    part_v, part_f, _ = cut_by_plane(base.vertices, base.faces, [1.0, 0, 0], np.median(base.vertices[:, 0]))
    spec_0 = compute_spectrum(base.vertices, base.faces, 40)
    spec_p = compute_spectrum(part_v, part_f, 40)
    ratio = spec_p.scale**2 / spec_0.scale**2
    reference = _Shape("reference", base.vertices, base.faces, None, spec_0, 1.0)
    part = _Shape("part", part_v, part_f, None, spec_p, ratio)
    assert _band_size(reference, reference, 40) == 40
    k_part = _band_size(part, reference, 40)
    assert abs(k_part - ratio * 40) <= 0.25 * ratio * 40, (k_part, ratio)
    assert spec_p.evals[k_part - 1] / ratio <= spec_0.evals[39] < spec_p.evals[k_part] / ratio


def test_partial_collection_refines_the_users_part_to_reference_maps():
    """Given noisy scan -> reference maps (the other direction from their inversion), the default extrinsic
    refinement and the paper's Bidirectional Partial ZoomOut both run, and the extrinsic one lowers the error."""
    coll = make_collection(3, 1200, seed=4, deform=0.3, partial=True)
    shapes = [(s.vertices, s.faces) for s in coll.shapes]
    given = _noisy_truth(coll, [(1, 0), (2, 0)], share=0.3, seed=2)
    ref = coll.shapes[0]
    roi = roi_of(ref, 0.1, "head")
    for refine in ("extrinsic", "spectral"):
        settings = Settings(fit_k=30, zoomout_k_final=50, cclb_k=30, cclb_m=20, lmh_k=10, lmh_m=6,
                            partial_k_full=40, partial_part_eigs=60, partial_refine=refine)
        res = refine_collection(shapes, roi, partial=True, initial_maps=given, settings=settings)
        for i in (1, 2):
            before = mean_geodesic_error(ref.vertices, ref.faces, given[(i, 0)], coll.truth(i, 0))
            after = mean_geodesic_error(ref.vertices, ref.faces, res.vertex_map(i, 0, "pairwise"), coll.truth(i, 0))
            assert res.vertex_map(0, i, "pairwise").shape == (len(ref.vertices),)
            if refine == "extrinsic":
                assert after < 0.5 * before, (i, before, after)
