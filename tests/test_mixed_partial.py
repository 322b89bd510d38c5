"""refine_collection(partial=[...]): per-shape partiality. A full instance and a cut scan in one collection get
the pairwise maps each gets in a collection of its own kind, and the groupwise stages keep them usable."""

import numpy as np
import pytest

from core import Settings, refine_collection
from core.evaluate import mean_geodesic_error
from core.synthetic import ball_roi_faces, make_collection, parameter_truth

FAST = Settings(fit_k=30, zoomout_k_final=40, lmh_k=10, lmh_m=6)


@pytest.fixture(scope="module")
def mixed():
    """(reference, the full instance (uncut), the cut scan, ROI faces, truths to the reference), all in the
    reference's units."""
    coll = make_collection(3, 1200, seed=11, partial=True)
    ref, full, cut = coll.shapes[0], coll.uncut[1], coll.shapes[2]
    roi = ball_roi_faces(ref.vertices, ref.faces, ref.landmarks["head"], 0.12)
    truths = {1: parameter_truth(full.sphere_points, ref.sphere_points), 2: coll.truth(2, 0)}
    return [(s.vertices, s.faces) for s in (ref, full, cut)], roi, truths


def test_each_instance_gets_the_pairwise_maps_of_its_own_kind_of_collection(mixed):
    shapes, roi, truths = mixed
    result = refine_collection(shapes, roi, settings=FAST, partial=[False, False, True])
    alone_full = refine_collection(shapes[:2], roi, settings=FAST, last_stage="pairwise")
    alone_cut = refine_collection([shapes[0], shapes[2]], roi, settings=FAST, partial=True, last_stage="pairwise")
    np.testing.assert_array_equal(result.vertex_map(1, 0, "pairwise"), alone_full.vertex_map(1, 0, "pairwise"))
    np.testing.assert_array_equal(result.vertex_map(2, 0, "pairwise"), alone_cut.vertex_map(1, 0, "pairwise"))
    assert result.covered(1) is None and result.covered(2) is not None
    V0, F0 = shapes[0]
    for i in (1, 2):
        rows = np.flatnonzero(truths[i] >= 0)
        pairwise = mean_geodesic_error(V0, F0, result.vertex_map(i, 0, "pairwise")[rows], truths[i][rows])
        for stage in ("groupwise", "roi"):
            error = mean_geodesic_error(V0, F0, result.vertex_map(i, 0, stage)[rows], truths[i][rows])
            assert error <= 1.5 * pairwise + 0.005, (i, stage, error, pairwise)


def test_bad_partial_flags_are_refused(mixed):
    shapes, roi, _ = mixed
    with pytest.raises(ValueError, match="one per shape"):
        refine_collection(shapes, roi, settings=FAST, partial=[False, True])
    with pytest.raises(ValueError, match="reference"):
        refine_collection(shapes, roi, settings=FAST, partial=[True, False, True])
