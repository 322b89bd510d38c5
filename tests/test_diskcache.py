"""Results kept on disk by content (core.diskcache): bounded, least recently used pruned first; the pairwise
stage's edges reused by a run with another ROI, with the maps of a fresh run."""

import numpy as np
import pytest

from core import Settings, refine_collection
from core.diskcache import DiskCache, content_key
from core.spectra import clear_cache, compute_spectrum, set_disk_cache
from core.synthetic import ball_roi_faces, make_collection

FAST = Settings(fit_k=20, zoomout_k_final=30, lmh_k=8, lmh_m=4, zoomout_samples=0)


def test_the_least_recently_used_entries_go_first_when_the_budget_is_full(tmp_path):
    entry = {"x": np.zeros(1000)}  # ~8 kB on disk
    cache = DiskCache(tmp_path, max_bytes=20_000)
    cache.store("a", entry)
    cache.store("b", entry)
    assert cache.load("a") is not None  # a is now the most recently used
    cache.store("c", entry)
    assert sorted(f.stem for f in tmp_path.glob("*.npz")) == ["a", "c"]
    assert cache.load("b") is None
    (tmp_path / "a.npz").write_bytes(b"half a file")
    assert cache.load("a") is None


def test_content_keys_change_with_every_part():
    base = (np.arange(4.0), "name", 3)
    keys = {content_key(*base), content_key(np.arange(4.0) + 1e-12, "name", 3), content_key(np.arange(4), "name", 3),
            content_key(np.arange(4.0).reshape(2, 2), "name", 3), content_key(np.arange(4.0), "other", 3),
            content_key(np.arange(4.0), "name", 4)}
    assert len(keys) == 6 and content_key(*base) == content_key(np.arange(4.0), "name", 3)


def test_the_spectra_disk_cache_keeps_to_its_budget(tmp_path):
    shapes = make_collection(2, 600, seed=3).shapes
    set_disk_cache(tmp_path, max_bytes=1)  # room for the newest entry only
    try:
        clear_cache()
        for s in shapes:
            compute_spectrum(s.vertices, s.faces, 20)
        assert len(list(tmp_path.glob("*.npz"))) == 1
    finally:
        set_disk_cache(None)
        clear_cache()


@pytest.fixture(scope="module")
def collection():
    coll = make_collection(3, 700, seed=5, deform=0.3)
    ref = coll.shapes[0]
    rois = [ball_roi_faces(ref.vertices, ref.faces, ref.landmarks[part], 0.12) for part in ("head", "arm_l")]
    return [(s.vertices, s.faces) for s in coll.shapes], rois


def _maps(result, n):
    return {(i, j, stage): result.vertex_map(i, j, stage) for stage in ("pairwise", "groupwise", "roi")
            for k in range(1, n) for i, j in ((k, 0), (0, k))}


def test_a_run_with_another_roi_reads_every_edge_and_gives_the_maps_of_a_fresh_run(collection, tmp_path):
    shapes, (roi_a, roi_b) = collection
    first = refine_collection(shapes, roi_a, settings=FAST, cache=tmp_path)
    assert {e["status"] for e in first.diagnostics["pairwise_edges"]} == {"computed"}
    again = refine_collection(shapes, roi_b, settings=FAST, cache=tmp_path)
    edges = again.diagnostics["pairwise_edges"]
    assert len(edges) == len(first.diagnostics["pairwise_edges"]) and {e["status"] for e in edges} == {"cached"}
    assert (first.diagnostics["groupwise_stage"], again.diagnostics["groupwise_stage"]) == ("computed", "cached")
    fresh = refine_collection(shapes, roi_b, settings=FAST)
    assert fresh.diagnostics["groupwise_stage"] == "computed"
    assert again.diagnostics["global_cclb"] == fresh.diagnostics["global_cclb"]
    cached_maps, fresh_maps = _maps(again, len(shapes)), _maps(fresh, len(shapes))
    assert all(np.array_equal(cached_maps[key], fresh_maps[key]) for key in fresh_maps)
    assert not np.array_equal(again.roi_mask(1), first.roi_mask(1))  # the other ROI did change the run


def test_a_changed_mesh_or_pairwise_setting_misses_the_cache(collection, tmp_path):
    shapes, (roi, _) = collection
    refine_collection(shapes, roi, settings=FAST, cache=tmp_path)
    later_only = Settings(**{**FAST.as_dict(), "fspm": FAST.fspm, "lmh_m": 3, "latent_beta": 2.0})
    later = refine_collection(shapes, roi, settings=later_only, cache=tmp_path).diagnostics
    assert {e["status"] for e in later["pairwise_edges"]} == {"cached"} and later["groupwise_stage"] == "cached"
    groupwise_only = Settings(**{**FAST.as_dict(), "fspm": FAST.fspm, "cclb_m": 12})
    changed = refine_collection(shapes, roi, settings=groupwise_only, cache=tmp_path).diagnostics
    assert {e["status"] for e in changed["pairwise_edges"]} == {"cached"} and changed["groupwise_stage"] == "computed"
    other_k = Settings(**{**FAST.as_dict(), "fspm": FAST.fspm, "zoomout_k_final": 28})
    statuses = refine_collection(shapes, roi, settings=other_k, cache=tmp_path).diagnostics["pairwise_edges"]
    assert {e["status"] for e in statuses} == {"computed"}
    moved = [shapes[0], shapes[1], (shapes[2][0] * 1.0001, shapes[2][1])]
    statuses = {tuple(e["shapes"]): e["status"]
                for e in refine_collection(moved, roi, settings=FAST, cache=tmp_path).diagnostics["pairwise_edges"]}
    assert statuses[(1, 0)] == "cached" and statuses[(2, 0)] == statuses[(2, 1)] == "computed"
    assert refine_collection(moved, roi, settings=FAST, cache=tmp_path).diagnostics["groupwise_stage"] == "cached"
