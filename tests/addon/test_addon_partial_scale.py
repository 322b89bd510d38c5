"""Partial scans in other units and doubtful matches (issue 13 item 2), against the real bpy module.

Suzanne subdivided is the reference, its +x ear the ROI. The targets are copies of its +x half (cut by the plane
x = -0.05, so the ear is kept): one as it is, one at object scale 2.5, one with its coordinates times 1000 (a scan in
mm against a reference in m), and a torus, another object. The copies keep the reference's vertices, so the true ROI
of a copy is the reference's ROI carried through the kept vertex ids; precision is by vertex against it.
"""

import json

import numpy as np
import pytest
from addon_helpers import SMALL, add_mesh, add_polygons, group_weights, part_of, suzanne_with_ear

pytestmark = pytest.mark.bpy

CUT_X = -0.05  # the plane keeping the +x half
EAR_X = 0.95  # ROI faces: centre beyond this x (Suzanne's +x ear)


@pytest.fixture(scope="module")
def suzanne_run(addon, api):
    """One run on the reference and the four targets, Partial scans on; what the tests check, read at once (other
    tests reset the scene): the report, each target's ROI group and its true ROI, and the run records."""
    import bpy

    bpy.ops.wm.read_homefile(use_empty=True)
    ref, vertices, polygons, roi_vertices = suzanne_with_ear(bpy, EAR_X)

    half_v, half_p, kept = part_of(vertices, polygons, vertices[:, 0] > CUT_X)
    half = add_polygons(bpy, "half", half_v, half_p)
    scaled = add_polygons(bpy, "half_x2.5", half_v, half_p)
    scaled.scale = (2.5, 2.5, 2.5)  # object scale: the run reads world coordinates
    mm = add_polygons(bpy, "half_mm", 1000.0 * half_v + np.array([300.0, -200.0, 50.0]), half_p)
    bpy.ops.mesh.primitive_torus_add(major_radius=1.0, minor_radius=0.35)
    torus = bpy.context.active_object
    torus.name = "torus"
    bpy.ops.object.select_all(action="DESELECT")
    bpy.context.view_layer.update()

    targets = [half, scaled, mm, torus]
    report = api.refine_and_transfer(ref, targets, settings=SMALL, partial=True)
    true_roi = roi_vertices[kept]
    out = {"report": report, "true_roi": true_roi, "n_ref_roi": int(roi_vertices.sum())}
    for obj in targets:
        groups = obj.vertex_groups
        out[obj.name] = {
            "roi": group_weights(obj, "roifmap_roi") > 0 if "roifmap_roi" in groups else None,
            "record": json.loads(obj["roifmap_run"]) if "roifmap_run" in obj else None,
        }
    return out


def _precision(predicted, truth) -> float:
    return float((predicted & truth).sum() / max(predicted.sum(), 1))


def test_scans_in_other_units_reach_the_unscaled_scans_ear_precision(suzanne_run):
    truth = suzanne_run["true_roi"]
    assert truth.sum() >= 30  # the ear is on the kept half
    precision = {name: _precision(suzanne_run[name]["roi"], truth) for name in ("half", "half_x2.5", "half_mm")}
    recall = {name: float((suzanne_run[name]["roi"] & truth).sum() / truth.sum()) for name in precision}
    print("ear precision", precision, "recall", recall)
    for name in ("half_x2.5", "half_mm"):
        assert precision[name] >= 0.9, (name, precision)
        assert precision[name] >= precision["half"] - 0.03, (name, precision)
        assert recall[name] >= 0.8, (name, recall)


def test_a_scan_of_another_object_fails_and_no_scan_of_the_reference_is_doubted(suzanne_run):
    report = suzanne_run["report"]
    status = {t.name: t for t in report.targets}
    assert status["torus"].status == "failed"
    assert "could not be matched" in status["torus"].reason
    assert suzanne_run["torus"]["record"] is None and suzanne_run["torus"]["roi"] is None  # nothing written
    for name in ("half", "half_x2.5", "half_mm"):
        assert status[name].status == "written", (name, status[name].reason)
        assert status[name].confidence >= 0.6
        record = suzanne_run[name]["record"]
        assert record["status"] == "written" and record["confidence"] == status[name].confidence
    assert "torus" in report.failed and not report.suspect
    assert "failed: torus" in report.summary()


def test_a_doubtful_match_is_reported_suspect_with_its_reason(bpy, api, addon):
    """A partial scan whose match the core's confidence doubts (the thresholds raised above every confidence) is
    written but marked suspect in the report, the run record and the target list's status."""
    from core.synthetic import ball_roi_faces, make_collection

    col = make_collection(2, 800, seed=5, partial=True)
    objs = [add_mesh(bpy, f"s{i}", s.vertices, s.faces) for i, s in enumerate(col.shapes)]
    ref = col.shapes[0]
    flags = np.zeros(len(ref.faces), dtype=np.int32)
    flags[ball_roi_faces(ref.vertices, ref.faces, ref.landmarks["head"], 0.15)] = 1
    objs[0].data.attributes.new("roifmap_roi_faces", "INT", "FACE").data.foreach_set("value", flags)
    props = bpy.context.scene.roifmap
    props.reference = objs[0]
    props.targets.add().object = objs[1]
    props.targets[0].partial = "PARTIAL"
    settings = {**SMALL, "partial_suspect_confidence": 1.01, "partial_fail_confidence": 0.0}
    report = api.refine_and_transfer(objs[0], objs[1:], settings=settings, partial=True)
    entry = next(t for t in report.targets if t.name == "s1")
    assert entry.status == "suspect" and "doubtful match" in entry.reason
    assert "s1" in report.suspect and "s1" not in report.written and not report.failed
    assert "roifmap_roi" in objs[1].vertex_groups  # written all the same
    record = json.loads(objs[1]["roifmap_run"])
    assert record["status"] == "suspect" and record["status_reason"] == entry.reason
    assert "suspect: s1" in report.summary()
    from importlib import import_module

    ui = import_module(f"{addon.__name__}.roifmap_addon.ui")
    bpy.context.window_manager.roifmap_state.last_statuses = ""  # no operator run: the run record says it
    assert ui.target_status(bpy.context, objs[1]) == "suspect"
