"""core.partial.detect_partial: telling a partial scan from a full copy of the reference by the meshes alone.

Truth: generated collections (core.synthetic) know which instances were cut (kept_ids shorter than the uncut
instance); their uncut instances are remeshed (their own sampling), posed, moved and, in full collections, scaled
by 1/4 to 4. The Suzanne halves are checked against the real bpy module in tests/addon/test_addon_detect.py.
"""

import numpy as np
import pytest

from core.mesh import face_areas
from core.partial import DETECT_BOUNDARY_EXCESS, boundary_figures, detect_partial
from core.synthetic import cut_by_plane, make_collection


def _mesh(shape):
    return shape.vertices, shape.faces


@pytest.mark.parametrize("seed", range(6))
def test_cut_instances_are_partial_and_their_uncut_copies_full(seed):
    col = make_collection(5, 1000, seed=seed, partial=True)
    reference = boundary_figures(*_mesh(col.shapes[0]))
    for i in range(1, 5):
        assert len(col.kept_ids[i]) < len(col.uncut[i].vertices)  # every instance of a partial collection is cut
        cut = detect_partial(_mesh(col.shapes[i]), reference, name=f"scan_{i}")
        assert cut.partial, cut.reason
        assert cut.reason.startswith(f"scan_{i}: looks like a partial scan")
        whole = detect_partial(_mesh(col.uncut[i]), _mesh(col.shapes[0]))
        assert not whole.partial, whole.reason
        assert abs(whole.excess) < 1e-9  # closed: no boundary at all


@pytest.mark.parametrize("seed", range(3))
def test_full_copies_in_another_unit_stay_full(seed):
    col = make_collection(5, 1000, seed=seed, rigid=True)
    scales = [s.scale for s in col.shapes[1:]]
    assert max(scales) / min(scales) > 1.5  # the copies are in different units
    for shape in col.shapes[1:]:
        assert not detect_partial(_mesh(shape), _mesh(col.shapes[0])).partial


def _cut_in_parameter(shape, normal, offset):
    """(vertices, faces) of `shape` without the part whose sphere point lies beyond the plane: the same region of
    the subject on every instance, whatever its sampling and pose."""
    _, faces, kept = cut_by_plane(shape.sphere_points, shape.faces, np.asarray(normal, float), offset)
    return shape.vertices[kept], faces


def test_a_reference_with_its_own_boundary_is_compared_with_copies_sharing_it():
    col = make_collection(4, 1000, seed=7, partial=True)
    open_neck = ([0.0, 0.0, 1.0], 0.6)  # every shape, the reference too, misses the same cap
    reference = _cut_in_parameter(col.uncut[0], *open_neck)
    assert boundary_figures(*reference).ratio > 1.0  # a long boundary of its own
    for i in range(1, 4):
        same = detect_partial(_cut_in_parameter(col.uncut[i], *open_neck), reference)
        assert not same.partial, same.reason
        assert abs(same.excess) < 0.1 * same.reference_ratio
        v, f = _cut_in_parameter(col.uncut[i], *open_neck)
        _, f_cut, kept = cut_by_plane(v, f, np.array([1.0, 0.0, 0.0]), np.quantile(v[:, 0], 0.75))
        assert detect_partial((v[kept], f_cut), reference).partial


@pytest.mark.parametrize("factor", [2.5, 1000.0])
def test_the_decision_and_its_figures_do_not_depend_on_the_unit(factor):
    col = make_collection(3, 1000, seed=2, partial=True)
    reference = _mesh(col.shapes[0])
    for i in (1, 2):
        v, f = _mesh(col.shapes[i])
        plain = detect_partial((v, f), reference)
        scaled = detect_partial((factor * v + [5.0, -2.0, 1.0], f), reference)
        assert scaled.partial and plain.partial
        assert scaled.boundary_ratio == pytest.approx(plain.boundary_ratio, rel=1e-9)
        whole = col.uncut[i]
        assert not detect_partial((factor * whole.vertices, whole.faces), reference).partial


def _fill_holes(vertices, faces):
    """(vertices, faces) with every boundary loop closed by a fan around the loop's centroid (a hole-filled scan)."""
    half = {(int(a), int(b)) for a, b in np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])}
    border = {a: b for a, b in half if (b, a) not in half}
    vertices, faces = list(vertices), [list(t) for t in faces]
    while border:
        start = next(iter(border))
        loop = [start]
        while border[loop[-1]] != start:
            loop.append(border[loop[-1]])
        for a in loop:
            del border[a]
        vertices.append(np.mean([vertices[a] for a in loop], axis=0))
        centre = len(vertices) - 1
        faces += [[loop[(k + 1) % len(loop)], loop[k], centre] for k in range(len(loop))]
    return np.array(vertices), np.array(faces)


def test_a_known_unit_lets_the_area_tell_a_hole_filled_scan():
    col = make_collection(3, 1000, seed=8, partial=True)
    ref = _mesh(col.shapes[0])
    v, f = _fill_holes(*_mesh(col.shapes[1]))
    share = face_areas(v, f).sum() / face_areas(*ref).sum()
    assert share < 0.85  # the cut took away more than the filling put back
    assert boundary_figures(v, f).boundary == 0.0
    assert not detect_partial((v, f), ref).partial  # closed, in an unknown unit: it looks full
    filled = detect_partial((2.5 * v, f), ref, scale=2.5)
    assert filled.partial and filled.area_share == pytest.approx(share, rel=1e-9), filled.reason
    whole = col.uncut[1]
    assert not detect_partial((2.5 * whole.vertices, whole.faces), ref, scale=2.5).partial
    assert not detect_partial((v, f), ref, scale=1000.0).partial  # a millionth of the area: the unit is wrong


def test_the_threshold_lies_between_what_cuts_and_remeshing_add():
    """The margin on both sides of DETECT_BOUNDARY_EXCESS on the generated collections."""
    col = make_collection(5, 1000, seed=9, partial=True)
    reference = _mesh(col.shapes[0])
    cut = [detect_partial(_mesh(s), reference).excess for s in col.shapes[1:]]
    whole = [detect_partial(_mesh(s), reference).excess for s in col.uncut[1:]]
    assert min(cut) > 1.5 * DETECT_BOUNDARY_EXCESS and max(np.abs(whole)) < 0.1 * DETECT_BOUNDARY_EXCESS
