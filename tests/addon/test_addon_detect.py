"""Per-target partiality with every setting at its default (issue 13 items 1 and 6), against the real bpy module.

Suzanne subdivided once is the reference, its +x ear the ROI. One run, no partial argument and no settings, on three
targets: the +x half (cut by the plane x = -0.05, so the ear is kept), the -x half (its mirror: x < 0.05, without
the ear) and a full copy twisted about the vertical axis. Every copy keeps the reference's vertex ids (the halves a
subset), so the true ROI of a copy is the reference's ROI carried through the kept ids; precision and recall are by
vertex against it. The run must tell the halves from the full copy itself and say so.
"""

import json
import time
from importlib import import_module

import numpy as np
import pytest
from addon_helpers import SMALL, add_polygons, group_weights, mesh_arrays, part_of, point_attribute, suzanne_with_ear

pytestmark = pytest.mark.bpy

CUT = 0.05  # the +x half keeps x > -CUT, the -x half x < CUT
EAR_X = 0.95  # ROI faces: centre beyond this x (Suzanne's +x ear)
TWIST = 0.25  # the full copy turns by TWIST * z radians about the z axis


def _twisted(vertices):
    """(N, 3): `vertices` turned about the z axis by TWIST * z (a smooth, nearly isometric pose change)."""
    angle = TWIST * vertices[:, 2]
    c, s = np.cos(angle), np.sin(angle)
    x, y = vertices[:, 0], vertices[:, 1]
    return np.column_stack([c * x - s * y, s * x + c * y, vertices[:, 2]])


class _Recorder:
    """Stands in for a UI layout (bpy draws no UI headless): keeps the texts drawn and the properties shown."""

    def __init__(self):
        self.labels, self.props = [], []

    def prop(self, data, name, **_kw):
        assert name in data.bl_rna.properties, name
        self.props.append(name)

    def prop_menu_enum(self, data, name, text="", **_kw):
        assert name in data.bl_rna.properties, name
        self.props.append(name)
        self.labels.append(text)

    def label(self, text="", **_kw):
        self.labels.append(text)

    def _nested(self, *_args, **_kw):
        return self

    row = column = split = _nested


@pytest.fixture(scope="module")
def default_run(addon, api, tmp_path_factory):
    """One run with every default on the reference and the three targets; what the tests check, read at once
    (other tests reset the scene)."""
    import bpy

    bpy.ops.wm.read_homefile(use_empty=True)
    ref, vertices, polygons, roi_vertices = suzanne_with_ear(bpy, EAR_X)

    ear_v, ear_p, ear_kept = part_of(vertices, polygons, vertices[:, 0] > -CUT)
    other_v, other_p, other_kept = part_of(vertices, polygons, vertices[:, 0] < CUT)
    ear_half = add_polygons(bpy, "ear_half", ear_v, ear_p)
    other_half = add_polygons(bpy, "other_half", other_v, other_p)
    full = add_polygons(bpy, "twisted", _twisted(vertices), polygons)
    bpy.ops.object.select_all(action="DESELECT")
    props = bpy.context.scene.roifmap
    props.reference = ref
    for obj in (ear_half, other_half, full):
        props.targets.add().object = obj
    bpy.context.view_layer.update()

    targets = [ear_half, other_half, full]
    start = time.perf_counter()
    report = api.refine_and_transfer(ref, targets)
    seconds = time.perf_counter() - start
    run = api.last_result()
    with np.load(api.export_maps(str(tmp_path_factory.mktemp("maps")))) as maps:
        exported = set(maps.files)
    ui = import_module(f"{addon.__name__}.roifmap_addon.ui")
    out = {"report": report, "seconds": seconds, "exported": exported}
    truths = {"ear_half": roi_vertices[ear_kept], "other_half": roi_vertices[other_kept], "twisted": roi_vertices}
    for i, obj in enumerate(targets, start=1):
        record = json.loads(obj["roifmap_run"]) if "roifmap_run" in obj else None
        stage = record.get("stage_used") if record else None
        layout = _Recorder()
        ui.ROIFMAP_UL_targets.draw_item(None, bpy.context, layout, props, props.targets[i - 1], 0, props,
                                        "targets_index", i - 1)
        out[obj.name] = {
            "roi": group_weights(obj, "roifmap_roi") > 0 if "roifmap_roi" in obj.vertex_groups else None,
            "truth": truths[obj.name],
            "record": record,
            "match_follows_stage": stage in ("roi", "pairwise") and np.array_equal(
                point_attribute(obj, "roifmap_match"), run.vertex_map(i, 0, stage)),
            "labels": layout.labels,
            "props": layout.props,
        }
    print(f"default run: {seconds:.1f} s;", report.summary())
    return out


def _scores(entry) -> tuple[float, float]:
    predicted, truth = entry["roi"], entry["truth"]
    hit = float((predicted & truth).sum())
    return hit / max(predicted.sum(), 1), hit / max(truth.sum(), 1)


def test_with_every_default_the_ear_half_gets_the_ear(default_run):
    entry = default_run["ear_half"]
    assert entry["truth"].sum() >= 30  # the ear is on the kept half
    precision, recall = _scores(entry)
    print(f"ear half: precision {precision:.3f} recall {recall:.3f}")
    assert recall >= 0.8 and precision >= 0.9, (precision, recall)


def test_with_every_default_the_half_without_the_ear_gets_no_roi_vertex(default_run):
    entry = default_run["other_half"]
    assert not entry["truth"].any()  # its own ear is the mirror of the ROI, not the ROI
    print(f"half without the ear: {int(entry['roi'].sum())} ROI vertices")
    assert entry["roi"].sum() == 0


def test_with_every_default_the_full_copy_keeps_its_precision(default_run):
    precision, recall = _scores(default_run["twisted"])
    print(f"full copy: precision {precision:.3f} recall {recall:.3f}")
    assert precision >= 0.9, (precision, recall)


def test_each_targets_kind_is_detected_recorded_and_shown(default_run):
    report = {t.name: t for t in default_run["report"].targets}
    for name, partial in (("ear_half", True), ("other_half", True), ("twisted", False)):
        record = default_run[name]["record"]
        assert record["partial"] is partial, (name, record.get("partial_detection"))
        assert record["partial_source"] == "detected"
        assert record["stage_used"] == "roi"  # "auto": the roi stage for either kind
        assert default_run[name]["match_follows_stage"]
        assert report[name].partial is partial and report[name].partial_source == "detected"
        assert "partial" in default_run[name]["props"]  # the target list shows the setting, to override it
        assert f"Detect ({'partial' if partial else 'full'})" in default_run[name]["labels"]
        assert report[name].status == "written"
    assert default_run["report"].ok
    # each target's point map is exported under the stage its outputs follow
    assert {"pointface_roi_1_0", "pointface_roi_2_0", "pointface_roi_3_0"} <= default_run["exported"]
    assert not {"pointface_pairwise_1_0", "pointface_pairwise_3_0"} & default_run["exported"]


def _small_scene(bpy, api):
    """A reference (Suzanne as added, 507 vertices: quick runs; the faces of its +x ear the ROI), its +x half and a
    twisted full copy, in Object Mode."""
    ref, vertices, polygons, _ = suzanne_with_ear(bpy, 0.8, levels=0)
    half_v, half_p, _ = part_of(vertices, polygons, vertices[:, 0] > -CUT)
    half = add_polygons(bpy, "half", half_v, half_p)
    full = add_polygons(bpy, "copy", _twisted(vertices), polygons)
    return ref, half, full


def test_the_kind_is_detected_in_any_unit_and_at_any_resolution(bpy, api):
    """Halves (with or without the ear, at object scale 2.5, in mm) are partial; full copies (twisted, scaled,
    subdivided once more: another resolution of the same surface) are full."""
    ref, half, full = _small_scene(bpy, api)
    vertices, polygons = mesh_arrays(ref)
    other_v, other_p, _ = part_of(vertices, polygons, vertices[:, 0] < CUT)
    add_polygons(bpy, "other", other_v, other_p)
    scaled = add_polygons(bpy, "half_x2.5", *mesh_arrays(half))  # object scale: the run reads world space
    scaled.scale = (2.5, 2.5, 2.5)
    half_v, half_p = mesh_arrays(half)
    add_polygons(bpy, "half_mm", 1000.0 * half_v + [300.0, -200.0, 50.0], half_p)
    big = add_polygons(bpy, "copy_x2.5", *mesh_arrays(full))
    big.scale = (2.5, 2.5, 2.5)
    fine = add_polygons(bpy, "copy_fine", vertices, polygons)
    modifier = fine.modifiers.new("subdivision", "SUBSURF")
    modifier.levels = 1
    bpy.context.view_layer.objects.active = fine
    bpy.ops.object.modifier_apply(modifier=modifier.name)
    bpy.context.view_layer.update()
    truth = {"half": True, "other": True, "half_x2.5": True, "half_mm": True, "copy": False, "copy_x2.5": False,
             "copy_fine": False}
    targets = [bpy.data.objects[name] for name in truth]
    job = api.prepare(ref, targets, settings=SMALL)
    detected = dict(zip(job.names[1:], job.partial[1:], strict=True))
    assert detected == truth, {name: job.partial_detection[name]["reason"] for name in truth}
    assert set(job.partial_source[1:]) == {"detected"}
    ratios = [job.partial_detection[name]["boundary_ratio"] for name in ("half", "half_x2.5", "half_mm")]
    assert max(ratios) - min(ratios) < 1e-3 * ratios[0]  # scale-free


def test_the_worker_process_records_each_targets_kind(bpy, api):
    ref, half, full = _small_scene(bpy, api)
    job = api.prepare(ref, [half, full], settings=SMALL)
    run = api.WorkerRun(job)
    try:
        deadline = time.monotonic() + 300
        while run.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        assert run.poll() == "done", run.error
        report = api.apply(job, run.result())
    finally:
        run.close()
    assert report.ok
    for obj, partial in ((half, True), (full, False)):
        record = json.loads(obj["roifmap_run"])
        assert (record["stage_used"], record["point_stage"]) == ("roi", "roi")  # "auto", either kind
        assert record["partial"] is partial
    assert report.targets[1].confidence is not None and report.targets[2].confidence is None  # partial only


def test_a_target_forced_full_that_looks_partial_is_warned_with_the_fix(bpy, api):
    ref, half, full = _small_scene(bpy, api)
    report = api.refine_and_transfer(ref, [half, full], settings=SMALL, partial={"half": False, "copy": "detect"})
    entries = {t.name: t for t in report.targets}
    assert entries["half"].partial is False and entries["half"].partial_source == "set"
    assert entries["copy"].partial is False and entries["copy"].partial_source == "detected"
    lines = [w for w in report.warnings + entries["half"].warnings if "half" in w and "looks like a partial" in w]
    assert lines and "set it to Partial or Detect" in lines[0], report.warnings + entries["half"].warnings
    assert not any("copy" in w and "looks like a partial" in w for w in report.warnings + entries["copy"].warnings)
    assert json.loads(half["roifmap_run"])["partial_source"] == "set"


def test_partial_takes_one_bool_a_list_or_names_and_refuses_other_values(bpy, api):
    ref, half, full = _small_scene(bpy, api)
    job = api.prepare(ref, [half, full], settings=SMALL, partial=True)
    assert job.partial == [False, True, True] and job.partial_source == ["reference", "set", "set"]
    job = api.prepare(ref, [half, full], settings=SMALL, partial=[None, False])
    assert job.partial == [False, True, False] and job.partial_source == ["reference", "detected", "set"]
    job = api.prepare(ref, [half, full], settings=SMALL, partial={"copy": True})  # unnamed: detected
    assert job.partial == [False, True, True] and job.partial_source == ["reference", "detected", "set"]
    with pytest.raises(api.RoifmapError, match="one value per target"):
        api.prepare(ref, [half, full], settings=SMALL, partial=[True])
    with pytest.raises(api.RoifmapError, match="not a target"):
        api.prepare(ref, [half, full], settings=SMALL, partial={"nobody": True})
    with pytest.raises(api.RoifmapError, match="half"):
        api.prepare(ref, [half, full], settings=SMALL, partial={"half": "maybe"})


def test_the_target_lists_setting_reaches_the_run(bpy, api):
    ref, half, full = _small_scene(bpy, api)
    props = bpy.context.scene.roifmap
    props.reference = ref
    for obj in (half, full):
        props.targets.add().object = obj
    assert [t.partial for t in props.targets] == ["DETECT", "DETECT"]
    props.targets[0].partial, props.targets[1].partial = "FULL", "PARTIAL"
    for key, value in SMALL.items():
        setattr(props, key, value)
    assert bpy.ops.roifmap.refine_and_transfer() == {"FINISHED"}
    assert json.loads(half["roifmap_run"])["partial"] is False
    assert json.loads(full["roifmap_run"])["partial"] is True
    assert any("half" in w.text and "set it to Partial or Detect" in w.text
               for w in bpy.context.window_manager.roifmap_state.last_warnings)


def test_a_target_whose_mesh_changed_since_the_run_is_stale(bpy, api, addon):
    ui = import_module(f"{addon.__name__}.roifmap_addon.ui")
    ref, half, full = _small_scene(bpy, api)
    report = api.refine_and_transfer(ref, [half, full], settings=SMALL, partial={"half": True, "copy": False})
    assert report.ok
    state = bpy.context.window_manager.roifmap_state
    state.last_statuses = json.dumps({t.name: t.status for t in report.targets})
    assert ui.target_status(bpy.context, half) == "written"
    assert ui.target_status(bpy.context, full) == "written"
    full.data.vertices[7].co.x += 0.01  # moved: the outputs no longer describe this geometry
    assert ui.target_status(bpy.context, full) == "stale"
    full.data.vertices[7].co.x -= 0.01  # put back: the run's outputs fit again
    assert ui.target_status(bpy.context, full) == "written"
    me = half.data  # one vertex more: the outputs miss it
    me.vertices.add(1)
    me.update()
    assert ui.target_status(bpy.context, half) == "stale"
    half.location.x += 3.0  # moving the object leaves its mesh as it was
    full.location.x += 3.0
    assert ui.target_status(bpy.context, full) == "written"
    state.last_statuses = ""  # a reopened file: the run record says it
    assert ui.target_status(bpy.context, half) == "stale"
    assert ui.target_status(bpy.context, full) == "written"
