"""The roifmap sidebar panel (3D viewport, N-panel tab "roifmap"): ROI, targets, parameters, outputs, run, QA."""

from __future__ import annotations

import bpy

from . import mesh_io


class ROIFMAP_UL_targets(bpy.types.UIList):
    def draw_item(self, _context, layout, _data, item, _icon, _active_data, _active_propname, _index):
        if item.object is None:
            layout.label(text="(removed)", icon="ERROR")
            return
        record = item.object.get(mesh_io.RUN_KEY)
        layout.prop(item, "object", text="", emboss=False, icon="MESH_DATA")
        layout.label(text="", icon="CHECKMARK" if record else "BLANK1")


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
        box.label(text="Region of interest", icon="FACESEL")
        if ref is not None:
            flags = mesh_io.read_roi(ref)
            count = 0 if flags is None else int(flags.sum())
            box.label(text=f"{count} ROI faces on {ref.name}" if count else "No ROI stored yet")
            if ref.mode == "EDIT":
                box.label(text=f"{int(mesh_io.selected_faces(ref).sum())} faces selected")
        row = box.row(align=True)
        row.operator("roifmap.set_roi_from_selection", text="Set from Selected Faces")
        row.operator("roifmap.select_roi", text="Select ROI")
        row = box.row(align=True)
        row.prop(props, "roi_vertex_group", text="")
        row.operator("roifmap.set_roi_from_vertex_group", text="From Group")

        layout.label(text="Targets")
        row = layout.row()
        row.template_list("ROIFMAP_UL_targets", "", props, "targets", props, "targets_index", rows=3)
        col = row.column(align=True)
        col.operator("roifmap.target_add_selected", text="", icon="ADD")
        col.operator("roifmap.target_remove", text="", icon="REMOVE")
        col.operator("roifmap.target_clear", text="", icon="X")
        layout.prop(props, "partial")

        if state.running:
            if hasattr(layout, "progress"):
                layout.progress(factor=state.progress, type="BAR", text=state.message or "running")
            else:
                layout.label(text=f"{100 * state.progress:.0f}% {state.message}")
            layout.label(text="Esc cancels", icon="CANCEL")
        else:
            layout.operator("roifmap.refine_and_transfer", icon="PLAY")
        if state.last_report:
            layout.label(text=state.last_report, icon="INFO")
        layout.operator("roifmap.clear_results", icon="TRASH")


class ROIFMAP_PT_parameters(_Panel, bpy.types.Panel):
    bl_label = "Advanced"
    bl_parent_id = "ROIFMAP_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        props = context.scene.roifmap
        col = self.layout.column()
        col.prop(props, "roi_transfer")
        row = col.row(align=True)
        row.prop(props, "cclb_k")
        row.prop(props, "cclb_m")
        row = col.row(align=True)
        row.prop(props, "lmh_k")
        row.prop(props, "lmh_m")
        col.prop(props, "lmh_mode")
        row = col.row(align=True)
        mu = row.row(align=True)
        mu.enabled = props.lmh_mode != "auto"  # "auto" searches mu per shape
        mu.prop(props, "lmh_mu")
        row.prop(props, "lmh_eta")
        if props.partial:
            col.prop(props, "partial_refine")
            if props.partial_refine == "spectral":
                col.prop(props, "partial_iters")
        row = col.row(align=True)
        row.prop(props, "fit_k")
        row.prop(props, "zoomout_k_final")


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
        col.operator("roifmap.transfer_attribute")


class ROIFMAP_PT_qa(_Panel, bpy.types.Panel):
    bl_label = "Visual QA"
    bl_parent_id = "ROIFMAP_PT_main"

    def draw(self, _context):
        row = self.layout.row(align=True)
        row.operator("roifmap.show_colormap", text="Show Colormap").which = "COLORMAP"
        row.operator("roifmap.show_colormap", text="Show ROI").which = "ROI"
        self.layout.operator("roifmap.contact_sheet", icon="RENDER_STILL")


CLASSES = (
    ROIFMAP_UL_targets,
    ROIFMAP_PT_main,
    ROIFMAP_PT_parameters,
    ROIFMAP_PT_outputs,
    ROIFMAP_PT_transfer,
    ROIFMAP_PT_qa,
)


register, unregister = bpy.utils.register_classes_factory(CLASSES)
