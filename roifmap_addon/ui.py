"""The roifmap sidebar panel (3D viewport, N-panel tab "roifmap"): ROI, targets, parameters, outputs, run, QA."""

from __future__ import annotations

import json
import textwrap

import bpy

from . import api, mesh_io, writing

MAX_WARNINGS = 8  # the panel shows the first few warnings of the last run; the Info log has them all


STATUS_ICONS = {"written": "CHECKMARK", "suspect": "ERROR", "failed": "CANCEL", "stale": "TIME"}


def _record(obj) -> dict | None:
    try:
        return writing.read_run_record(obj)
    except ValueError:
        return None


def target_status(context, obj) -> str:
    """The last run's status of `obj` ("written", "suspect", "failed"), else that of the run record on it, else "";
    "stale" instead of written or suspect when its mesh changed since that run (api.is_stale)."""
    raw = context.window_manager.roifmap_state.last_statuses
    try:
        status = json.loads(raw).get(obj.name, "") if raw else ""
    except ValueError:
        status = ""
    record = _record(obj)
    if not status and record is not None:
        status = record.get("status", "written")
    if status in ("written", "suspect") and record is not None and api.is_stale(obj):
        return "stale"
    return status


def target_kind(item, reference) -> str:
    """How the target list names a target's kind: "Full", "Partial", or "Detect" with what its last run against
    `reference` detected, e.g. "Detect (partial)"."""
    label = item.bl_rna.properties["partial"].enum_items[item.partial].name
    record = _record(item.object) if item.partial == "DETECT" and item.object is not None else None
    if record is None or reference is None or record.get("reference") != reference.name:
        return label
    detection = record.get("partial_detection") or {}
    if "partial" not in detection:
        return label
    return f"{label} ({'partial' if detection['partial'] else 'full'})"


class ROIFMAP_UL_targets(bpy.types.UIList):
    """The targets, each with its kind (a menu: Detect, Full, Partial; Detect names what the last run found) and
    the last run's status."""

    def draw_item(self, context, layout, _data, item, _icon, _active_data, _active_propname, _index):
        if item.object is None:
            layout.label(text="(removed)", icon="ERROR")
            return
        status = target_status(context, item.object)
        layout.prop(item, "object", text="", emboss=False, icon="MESH_DATA")
        layout.prop_menu_enum(item, "partial", text=target_kind(item, context.scene.roifmap.reference))
        layout.label(text=status, icon=STATUS_ICONS.get(status, "BLANK1"))


class ROIFMAP_UL_rois(bpy.types.UIList):
    """The named ROIs of the reference: the first writes the usual outputs, the others '<output>.<name>'."""

    def draw_item(self, _context, layout, _data, item, _icon, _active_data, _active_propname, index):
        layout.label(text=item.name, icon="FACESEL")
        layout.label(text="usual outputs" if index == 0 else f".{item.name}")


def _draw_rois(layout, ref) -> None:
    """The reference's ROI list with its buttons (a ROI stored before ROIs had names is one line until the list
    changes: drawing may not write to the mesh)."""
    row = layout.row()
    if len(ref.data.roifmap_rois):
        row.template_list("ROIFMAP_UL_rois", "", ref.data, "roifmap_rois", ref.data, "roifmap_rois_index", rows=2)
    else:
        row.label(text=api.DEFAULT_ROI if mesh_io.read_roi(ref) is not None else "No ROI yet", icon="FACESEL")
    col = row.column(align=True)
    col.operator("roifmap.roi_add", text="", icon="ADD")
    col.operator("roifmap.roi_remove", text="", icon="REMOVE")
    col.operator("roifmap.roi_rename", text="", icon="GREASEPENCIL")


def _wrap(context, text: str) -> list[str]:
    """`text` in lines that fit the sidebar's width (labels do not wrap themselves; 60 characters headless)."""
    region = getattr(context, "region", None)
    width = 60
    if region is not None and region.width > 0:
        width = max(20, int(region.width / (7 * context.preferences.system.ui_scale)))
    return textwrap.wrap(text, width, break_long_words=False, break_on_hyphens=False) or [""]


def _draw_messages(layout, context, state) -> None:
    """The last run's summary and its warnings (failed targets first), wrapped."""
    box = layout.box()
    for k, line in enumerate(_wrap(context, state.last_report)):
        box.label(text=line, icon=("INFO" if state.last_ok else "ERROR") if k == 0 else "BLANK1")
    for message in list(state.last_warnings)[:MAX_WARNINGS]:
        for k, line in enumerate(_wrap(context, message.text)):
            box.label(text=line, icon="ERROR" if k == 0 else "BLANK1")
    if len(state.last_warnings) > MAX_WARNINGS:
        box.label(text=f"{len(state.last_warnings) - MAX_WARNINGS} more warnings in the Info log", icon="BLANK1")


class _Panel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "roifmap"


class ROIFMAP_PT_main(_Panel, bpy.types.Panel):
    bl_label = "ROI Functional Maps"

    def draw(self, context):
        layout = self.layout
        props = context.scene.roifmap
        state = context.window_manager.roifmap_state
        layout.prop(props, "reference")
        ref = props.reference
        box = layout.box()
        box.label(text="Regions of interest", icon="FACESEL")
        if ref is not None:
            _draw_rois(box, ref)
            roi = api.active_roi(ref)
            try:
                count = len(api.roi_faces(ref, roi))
            except api.RoifmapError:
                count = 0
            if roi is None:
                box.label(text=f"{count} ROI faces on {ref.name}" if count else "No ROI stored yet")
            else:
                box.label(text=f"{count} faces in ROI '{roi}' on {ref.name}" if count else f"No faces in '{roi}' yet")
            if ref.mode == "EDIT":
                box.label(text=f"{int(mesh_io.selected_faces(ref).sum())} faces selected")
        box.operator("roifmap.set_roi_from_selection", text="Set from Selected Faces")
        row = box.row(align=True)
        row.operator("roifmap.select_roi", text="Select ROI")
        row.operator("roifmap.clear_roi", text="Clear ROI", icon="X")
        row = box.row(align=True)
        row.prop(props, "roi_vertex_group", text="")
        row.prop(props, "roi_vertex_group_threshold", text="")
        row.operator("roifmap.set_roi_from_vertex_group", text="From Group")

        layout.label(text="Targets")
        row = layout.row()
        row.template_list("ROIFMAP_UL_targets", "", props, "targets", props, "targets_index", rows=3)
        col = row.column(align=True)
        col.operator("roifmap.target_add_selected", text="", icon="ADD")
        col.operator("roifmap.target_remove", text="", icon="REMOVE")
        col.operator("roifmap.target_clear", text="", icon="X")

        if state.running:
            if hasattr(layout, "progress"):
                layout.progress(factor=state.progress, type="BAR", text=state.message or "running")
            else:
                layout.label(text=f"{100 * state.progress:.0f}% {state.message}")
            layout.label(text="Esc cancels", icon="CANCEL")
        else:
            layout.operator("roifmap.refine_and_transfer", icon="PLAY")
        if state.last_report:
            _draw_messages(layout, context, state)
        layout.operator("roifmap.clear_results", icon="TRASH")


class ROIFMAP_PT_parameters(_Panel, bpy.types.Panel):
    bl_label = "Advanced"
    bl_parent_id = "ROIFMAP_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        # plain words here; each tooltip gives the paper's symbol
        props = context.scene.roifmap
        col = self.layout.column()
        col.label(text="Pairwise maps")
        col.prop(props, "fit_k")
        col.prop(props, "zoomout_k_final")
        if props.may_be_partial():
            col.prop(props, "partial_refine")
            if props.partial_refine == "spectral":
                col.prop(props, "partial_iters")
        col.label(text="Groupwise refinement")
        col.prop(props, "cclb_k")
        col.prop(props, "cclb_m")
        col.label(text="Region of interest")
        col.prop(props, "roi_transfer")
        col.prop(props, "lmh_k")
        col.prop(props, "lmh_m")
        col.prop(props, "lmh_mode")
        mu = col.row()
        mu.enabled = props.lmh_mode != "auto"  # "auto" searches mu per shape
        mu.prop(props, "lmh_mu")
        col.prop(props, "lmh_eta")


class ROIFMAP_PT_outputs(_Panel, bpy.types.Panel):
    bl_label = "Outputs"
    bl_parent_id = "ROIFMAP_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        props = context.scene.roifmap
        col = self.layout.column()
        for name in ("out_roi_group", "out_roi_weight", "out_color", "out_roi_color", "out_match", "out_confidence"):
            col.prop(props, name)
        col.prop(props, "out_stage")
        col.prop(props, "write_mode", expand=True)
        col.prop(props, "overwrite")


class ROIFMAP_PT_transfer(_Panel, bpy.types.Panel):
    bl_label = "Transfer More"
    bl_parent_id = "ROIFMAP_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        props = context.scene.roifmap
        col = self.layout.column()
        col.prop(props, "transfer_source")
        col.prop(props, "transfer_output")
        col.prop(props, "transfer_mode", expand=True)
        if props.transfer_mode == "MIX":
            col.prop(props, "transfer_factor")
        col.prop(props, "transfer_interpolate")
        col.prop(props, "transfer_maps", expand=True)
        if props.transfer_maps == "FILE":
            maps = api.loaded_maps()
            col.label(text=maps.summary().removeprefix("roifmap: ") if maps else "No maps file loaded", icon="FILE")
        col.operator("roifmap.transfer_attribute")
        row = col.row(align=True)
        row.operator("roifmap.load_maps", icon="IMPORT")
        row.operator("roifmap.export_maps", icon="EXPORT")


class ROIFMAP_PT_qa(_Panel, bpy.types.Panel):
    bl_label = "Visual QA"
    bl_parent_id = "ROIFMAP_PT_main"

    def draw(self, context):
        # a button stays pressed while its colours are shown; pressing it again puts the previous view back
        props = context.scene.roifmap
        shown = context.window_manager.roifmap_state.shown_color
        if shown and not api.showing([props.reference, *props.target_objects()], shown):
            shown = ""  # the view was changed since by hand: pressing shows the colours again
        row = self.layout.row(align=True)
        for which, name, text in (
            ("COLORMAP", props.out_color, "Show Colormap"),
            ("ROI", props.out_roi_color, "Show ROI"),
        ):
            button = row.operator("roifmap.show_colormap", text=text, depress=bool(shown) and shown == name)
            button.which = which
        self.layout.operator("roifmap.contact_sheet", icon="RENDER_STILL")


class ROIFMAP_PT_landmarks(_Panel, bpy.types.Panel):
    """The landmark pairs of the highlighted target: put the Reference and that target in Edit Mode together, select
    one vertex on each, Add Landmark Pair."""

    bl_label = "Landmarks"
    bl_parent_id = "ROIFMAP_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        props = context.scene.roifmap
        layout = self.layout
        layout.operator("roifmap.landmark_add", icon="ADD")
        target = props.targets[min(props.targets_index, len(props.targets) - 1)].object if len(props.targets) else None
        if target is None or target.type != "MESH":
            layout.label(text="Highlight a target to list its pairs")
            return
        pairs = api.landmark_pairs(target)
        reference = props.reference
        picked_on = api.landmark_reference(target)
        if not pairs:
            layout.label(text=f"No landmark pairs on {target.name}")
            return
        if reference is not None and picked_on is not None and picked_on != reference.data.name:
            layout.label(text=f"Picked on the mesh '{picked_on}': not used with this Reference", icon="ERROR")
        layout.label(text=f"{target.name}: {len(pairs)} pairs (Reference vertex, target vertex)")
        col = layout.column(align=True)
        for k, (r, t) in enumerate(pairs):
            row = col.row(align=True)
            row.label(text=f"{k + 1}:  {r}  \u2194  {t}")
            row.operator("roifmap.landmark_select", text="", icon="RESTRICT_SELECT_OFF").index = k
            row.operator("roifmap.landmark_remove", text="", icon="X").index = k
        layout.operator("roifmap.landmark_clear", icon="TRASH")


CLASSES = (
    ROIFMAP_UL_rois,
    ROIFMAP_UL_targets,
    ROIFMAP_PT_main,
    ROIFMAP_PT_landmarks,
    ROIFMAP_PT_parameters,
    ROIFMAP_PT_outputs,
    ROIFMAP_PT_transfer,
    ROIFMAP_PT_qa,
)


register, unregister = bpy.utils.register_classes_factory(CLASSES)
