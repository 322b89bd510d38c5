"""The extension registers its operators, panels and properties, with the paper's defaults in the panel."""

import pytest

pytestmark = pytest.mark.bpy

OPERATORS = (
    "set_roi_from_selection",
    "set_roi_from_vertex_group",
    "select_roi",
    "clear_roi",
    "roi_add",
    "roi_remove",
    "roi_rename",
    "target_add_selected",
    "target_remove",
    "target_clear",
    "refine_and_transfer",
    "clear_results",
    "transfer_attribute",
    "export_maps",
    "load_maps",
    "show_colormap",
    "contact_sheet",
)


def test_operators_panels_and_properties_are_registered(bpy):
    for name in OPERATORS:
        assert hasattr(bpy.ops.roifmap, name), name
        assert bpy.ops.roifmap.__getattr__(name).get_rna_type().identifier.startswith("ROIFMAP_OT_")
    for cls in (
        "ROIFMAP_PT_main",
        "ROIFMAP_PT_parameters",
        "ROIFMAP_PT_outputs",
        "ROIFMAP_PT_qa",
        "ROIFMAP_UL_targets",
        "ROIFMAP_UL_rois",
    ):
        assert hasattr(bpy.types, cls), cls
    assert bpy.types.ROIFMAP_PT_main.bl_space_type == "VIEW_3D"
    assert bpy.types.ROIFMAP_PT_main.bl_region_type == "UI"
    assert hasattr(bpy.context.scene, "roifmap")
    assert hasattr(bpy.context.window_manager, "roifmap_state")
    prefs = bpy.context.preferences.addons["bl_ext.pytest_repo.roifmap"].preferences
    assert prefs.use_disk_cache and prefs.use_worker


def test_panel_defaults_are_the_papers(bpy):
    # the paper's Table/§ values (dossier §18), written out here rather than read from core.Settings
    props = bpy.context.scene.roifmap
    assert (props.cclb_k, props.cclb_m, props.lmh_k, props.lmh_m) == (0, 0, 20, 10)  # 0: automatic
    assert props.partial_iters == 5
    assert props.roi_transfer == "pointwise"
    assert props.write_mode == "REPLACE"
    assert not props.overwrite
    names = [
        props.out_roi_group,
        props.out_roi_weight,
        props.out_color,
        props.out_roi_color,
        props.out_match,
        props.out_confidence,
    ]
    assert all(n.startswith("roifmap_") for n in names)
    assert len(set(names)) == len(names)


class FakeLayout:
    """Records what a panel draws and checks every property and operator it names exists (bpy draws no UI
    headless)."""

    def __init__(self, bpy, log):
        self.bpy, self.log = bpy, log

    def prop(self, data, name, **_kw):
        assert name in data.bl_rna.properties, f"{type(data).__name__} has no property {name!r}"
        self.log.append(("prop", name))

    def prop_menu_enum(self, data, name, **kw):
        self.prop(data, name)
        self.log.append(("label", kw.get("text", "")))

    def operator(self, idname, **_kw):
        category, name = idname.split(".")
        assert hasattr(getattr(self.bpy.ops, category), name), idname
        self.log.append(("operator", idname))
        return type("OperatorProperties", (), {})()

    def template_list(self, list_type, _list_id, data, prop, active_data, active_prop, **_kw):
        assert hasattr(self.bpy.types, list_type)
        assert prop in data.bl_rna.properties and active_prop in active_data.bl_rna.properties
        self.log.append(("list", prop))

    def progress(self, **kw):
        self.log.append(("progress", kw["factor"]))

    def label(self, **kw):
        self.log.append(("label", kw.get("text", "")))

    def _nested(self, *_args, **_kw):
        return self

    row = column = box = split = _nested


def _draw_all(bpy, addon):
    import importlib

    ui = importlib.import_module(f"{addon.__name__}.roifmap_addon.ui")
    log = []
    props = bpy.context.scene.roifmap
    for cls in ui.CLASSES:
        if hasattr(cls, "draw_item"):
            for item in props.targets:
                cls.draw_item(None, bpy.context, FakeLayout(bpy, log), props, item, 0, props, "targets_index", 0)
        else:
            cls.draw(type("PanelStandIn", (), {"layout": FakeLayout(bpy, log)})(), bpy.context)
    return log


def test_every_panel_draws_existing_properties_and_operators(bpy, addon, scene, roi_faces):
    log = _draw_all(bpy, addon)
    assert ("operator", "roifmap.refine_and_transfer") in log
    assert ("operator", "roifmap.clear_results") in log
    assert ("operator", "roifmap.show_colormap") in log
    assert ("list", "targets") in log
    assert log.count(("prop", "object")) == 2  # one row per target
    assert ("label", f"{len(roi_faces)} ROI faces on reference") in log
    drawn = {name for kind, name in log if kind == "prop"}
    assert {"reference", "partial", "cclb_k", "lmh_k", "cclb_m", "lmh_m", "lmh_mu", "lmh_eta"} <= drawn
    assert log.count(("prop", "partial")) == 2  # each target's kind, in its row
    assert log.count(("label", "Detect")) == 2  # the default, nothing detected before a run
    assert {"roi_transfer", "write_mode", "out_roi_group", "out_confidence"} <= drawn
    assert {"partial_refine"} <= drawn  # a target set to Detect may be partial
    props = bpy.context.scene.roifmap
    for target in props.targets:
        target.partial = "FULL"
    drawn = {name for kind, name in _draw_all(bpy, addon) if kind == "prop"}
    assert not {"partial_refine", "partial_iters"} & drawn  # partial options only when a target may be partial
    props.targets[1].partial, props.partial_refine = "PARTIAL", "spectral"
    try:
        drawn = {name for kind, name in _draw_all(bpy, addon) if kind == "prop"}
        assert {"partial_refine", "partial_iters"} <= drawn
        assert props.settings().partial_init == "fspm"  # "Spectral" is the paper's chain as a whole
    finally:
        props.partial_refine = "extrinsic"


def test_the_panel_shows_a_progress_bar_while_running(bpy, addon, scene):
    state = bpy.context.window_manager.roifmap_state
    state.running, state.progress, state.message = True, 0.4, "pairwise maps"
    log = _draw_all(bpy, addon)
    assert ("progress", pytest.approx(0.4)) in log
    assert ("operator", "roifmap.refine_and_transfer") not in log
    state.running = False


# the paper's symbol of each Advanced parameter, which its tooltip gives while the panel shows plain words
PAPER_SYMBOLS = {
    "cclb_k": "K",
    "cclb_m": "M",
    "lmh_k": "K'",
    "lmh_m": "M'",
    "lmh_mode": "μ, η",
    "lmh_mu": "μ",
    "lmh_eta": "η",
    "partial_iters": "n_ZM",
}


def test_advanced_parameters_read_in_plain_words_with_the_papers_symbol_in_the_tooltip(bpy, addon):
    rna = bpy.context.scene.roifmap.bl_rna.properties
    drawn = {"fit_k", "zoomout_k_final", "roi_transfer", *PAPER_SYMBOLS}
    for name in drawn:
        label, tooltip = rna[name].name, rna[name].description
        words = label.split()
        assert len(label) >= 6 and all(w.isascii() and w.isalpha() for w in words), f"{name}: {label!r}"
        assert len(tooltip) > len(label), f"{name} has no tooltip beyond its label"
        if name in PAPER_SYMBOLS:
            assert tooltip.endswith(f"Paper: {PAPER_SYMBOLS[name]}") or f"Paper: {PAPER_SYMBOLS[name]} " in tooltip, (
                name,
                tooltip,
            )
    labels = [rna[name].name for name in drawn]
    assert len(set(labels)) == len(labels)


def test_the_panel_has_clear_roi_and_the_vertex_group_threshold(bpy, addon, scene):
    log = _draw_all(bpy, addon)
    assert ("operator", "roifmap.clear_roi") in log
    assert ("prop", "roi_vertex_group_threshold") in log
    assert bpy.context.scene.roifmap.roi_vertex_group_threshold == 0.5  # api.set_roi_from_vertex_group's default


def _panel_text(bpy, addon) -> str:
    """The labels the panels draw, joined, with the wrapping undone."""
    return " ".join(text for kind, text in _draw_all(bpy, addon) if kind == "label")


def test_the_panel_shows_the_warnings_of_the_last_run(bpy, addon, scene):
    state = bpy.context.window_manager.roifmap_state
    reference, targets = scene
    reference.vertex_groups.new(name="left")
    props = bpy.context.scene.roifmap
    props.transfer_source = "left"
    # no run yet: the transfer fails on every target, which the Info log and now the panel say
    with pytest.raises(RuntimeError):
        bpy.ops.roifmap.transfer_attribute()
    assert not state.last_ok
    assert [w.text for w in state.last_warnings] == [
        f"{t.name}: no roifmap run with reference reference; run Refine and transfer first" for t in targets
    ]
    text = _panel_text(bpy, addon)
    assert state.last_report in text
    assert all(w.text in text for w in state.last_warnings)

    # a refused run replaces the last report: the panel never shows an older run's outcome as the latest
    props.reference.data.attributes.remove(props.reference.data.attributes["roifmap_roi_faces"])
    with pytest.raises(RuntimeError, match="has no ROI"):
        bpy.ops.roifmap.refine_and_transfer()
    assert not state.last_ok and not len(state.last_warnings)
    assert state.last_report.startswith("reference has no ROI")
    assert state.last_report in _panel_text(bpy, addon)


def test_the_panel_lists_a_few_warnings_and_points_to_the_info_log_for_more(bpy, addon, scene):
    state = bpy.context.window_manager.roifmap_state
    state.last_report, state.last_ok = "roifmap (reference): written: reference", True
    state.last_warnings.clear()
    for k in range(20):
        state.last_warnings.add().text = f"warning {k}"
    text = _panel_text(bpy, addon)
    assert "warning 0" in text and "warning 19" not in text
    assert "more warnings in the Info log" in text
    state.last_report = ""
    state.last_warnings.clear()
