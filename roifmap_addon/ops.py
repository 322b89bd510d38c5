"""Operators of roifmap: thin wrappers that read the scene's settings and call api.

"Refine and transfer" is modal in the UI: invoke() starts the core in a worker process (api.WorkerRun) and a
0.1 s timer; every TIMER event polls the worker without blocking, shows progress in the status bar and the
panel, and Esc asks the worker to stop (nothing is written). When the worker is done the outputs are written
in one step, which is one undo step. execute() is the same run, blocking, in this process: Blender calls it
in background mode (INVOKE falls back to execute there) and for scripts.
"""

from __future__ import annotations

import json
import time

import bpy
from bpy.props import EnumProperty, IntProperty, StringProperty

from .. import core
from . import api

TIMER_S = 0.1


def _props(context):
    return context.scene.roifmap


def _prefs():
    addon = bpy.context.preferences.addons.get(api.ROOT_PACKAGE)
    return getattr(addon, "preferences", None)


def _remember(summary: str, ok: bool, warnings=()) -> None:
    """Keep the outcome of the last run or transfer for the panel (the Info log has each line too)."""
    state = bpy.context.window_manager.roifmap_state
    state.last_report, state.last_ok = summary, ok
    state.last_warnings.clear()
    for warning in warnings:
        state.last_warnings.add().text = warning


def _refused(op, message: str, level: str = "ERROR") -> set[str]:
    """Report a run that wrote nothing (refused, cancelled, failed), in the Info log and the panel."""
    op.report({level}, message)
    _remember(message, False)
    return {"CANCELLED"}


def _report_run(op, report: api.RunReport) -> set[str]:
    """Send a RunReport to the info bar and the panel: one line per failed, then per suspect target, warnings, and
    the summary; the target list shows each target's status."""
    warnings = [f"{name}: {reason}" for name, reason in report.failed.items()]
    warnings += [f"{name} (suspect): {reason}" for name, reason in report.suspect.items()]
    warnings += report.warnings + [w for t in report.targets for w in t.warnings]
    for warning in warnings:
        op.report({"WARNING"}, warning)
    wrote = bool(report.written or report.suspect)
    op.report({"INFO"} if wrote else {"ERROR"}, report.summary())
    _remember(report.summary(), wrote, warnings)
    bpy.context.window_manager.roifmap_state.last_statuses = json.dumps({t.name: t.status for t in report.targets})
    return {"FINISHED"} if wrote else {"CANCELLED"}


def _reference(op, context):
    """The scene's reference, or the active mesh (which becomes the reference)."""
    props = _props(context)
    obj = props.reference
    if obj is None and context.active_object is not None and context.active_object.type == "MESH":
        obj = props.reference = context.active_object
    if obj is None:
        op.report({"ERROR"}, "Choose a reference mesh (or make it the active object)")
    return obj


def _store_roi(op, context, store, obj=None) -> set[str]:
    """Run ``store(obj) -> face count`` on `obj` (default: the reference) and report its outcome (the ROI
    operators' common body)."""
    obj = obj or _reference(op, context)
    if obj is None:
        return {"CANCELLED"}
    try:
        count = store(obj)
    except api.RoifmapError as exc:
        op.report({"ERROR"}, str(exc))
        return {"CANCELLED"}
    op.report({"INFO"}, f"ROI of {obj.name}: {count} faces")
    return {"FINISHED"}


class ROIFMAP_OT_set_roi_from_selection(bpy.types.Operator):
    """Store the faces selected in Edit Mode as the ROI (kept through mode changes, undo and saving); the mesh in
    Edit Mode becomes the Reference"""

    bl_idname = "roifmap.set_roi_from_selection"
    bl_label = "Set ROI from Selected Faces"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        # the mesh being edited is the one whose faces the user selected: it becomes the Reference, and says so
        props = _props(context)
        edited = context.edit_object if context.mode == "EDIT_MESH" else None

        def store(obj):
            return api.set_roi_from_selection(obj, api.active_roi(obj))

        if edited is None or props.reference == edited:
            return _store_roi(self, context, store)
        result = _store_roi(self, context, store, edited)
        if result == {"FINISHED"}:
            previous = props.reference
            props.reference = edited
            note = f" instead of {previous.name}" if previous is not None else ""
            for k in reversed([k for k, t in enumerate(props.targets) if t.object == edited]):
                props.targets.remove(k)
                note += ", and left the targets"
            props.targets_index = max(0, min(props.targets_index, len(props.targets) - 1))
            self.report({"INFO"}, f"{edited.name} is now the Reference{note} (it is the mesh in Edit Mode)")
        return result


class ROIFMAP_OT_set_roi_from_vertex_group(bpy.types.Operator):
    """Store as ROI the faces of the reference whose vertices all have at least the threshold's weight in the chosen
    vertex group"""

    bl_idname = "roifmap.set_roi_from_vertex_group"
    bl_label = "Set ROI from Vertex Group"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        props = _props(context)
        group, threshold = props.roi_vertex_group, props.roi_vertex_group_threshold
        return _store_roi(
            self, context, lambda obj: api.set_roi_from_vertex_group(obj, group, threshold, api.active_roi(obj))
        )


class ROIFMAP_OT_select_roi(bpy.types.Operator):
    """Select the stored ROI faces of the reference (enters Edit Mode when the reference is active)"""

    bl_idname = "roifmap.select_roi"
    bl_label = "Select ROI"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        obj = _reference(self, context)
        if obj is None:
            return {"CANCELLED"}
        try:
            count = api.select_roi(obj, api.active_roi(obj))
        except api.RoifmapError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        if context.mode == "OBJECT" and context.view_layer.objects.active == obj:
            bpy.ops.object.mode_set(mode="EDIT")
            context.tool_settings.mesh_select_mode = (False, False, True)
        self.report({"INFO"}, f"Selected the {count} ROI faces of {obj.name}")
        return {"FINISHED"}


class ROIFMAP_OT_clear_roi(bpy.types.Operator):
    """Remove the stored faces of the highlighted ROI of the reference (it stays in the list: − removes it)"""

    bl_idname = "roifmap.clear_roi"
    bl_label = "Clear ROI"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        obj = _reference(self, context)
        if obj is None:
            return {"CANCELLED"}
        roi = api.active_roi(obj)
        done = api.clear_roi(obj, roi)
        if roi is None:
            self.report({"INFO"}, f"{obj.name}: ROI removed" if done else f"{obj.name} had no ROI")
        else:
            self.report({"INFO"}, f"{obj.name}: faces of ROI '{roi}' removed" if done else f"'{roi}' had no faces")
        return {"FINISHED"}


def _roi_call(op, context, call) -> set[str]:
    """Run ``call(reference) -> message`` on the reference's ROI list and report it (the list operators' body)."""
    obj = _reference(op, context)
    if obj is None:
        return {"CANCELLED"}
    try:
        message = call(obj)
    except api.RoifmapError as exc:
        op.report({"ERROR"}, str(exc))
        return {"CANCELLED"}
    op.report({"INFO"}, message)
    return {"FINISHED"}


def _has_rois(context) -> bool:
    ref = _props(context).reference
    return ref is not None and ref.type == "MESH" and bool(api.roi_names(ref))


def _current_roi(obj) -> str:
    """The highlighted ROI of the reference, or its first."""
    return api.active_roi(obj) or api.roi_names(obj)[0]


class ROIFMAP_OT_roi_add(bpy.types.Operator):
    """Add a named ROI to the reference's list (then set its faces from the selection or a vertex group); every ROI
    is transferred in the same run, the ones after the first as roifmap_roi.<name> and roifmap_roi_weight.<name>"""

    bl_idname = "roifmap.roi_add"
    bl_label = "Add ROI"
    bl_options = {"REGISTER", "UNDO"}

    name: StringProperty(name="Name", description="The ROI's name (empty: ROI, ROI_2, ...)", maxlen=0)

    def execute(self, context):
        outputs = _props(context).outputs()

        def add(obj):
            return f"{obj.name}: added ROI '{api.add_roi(obj, self.name or None, outputs)}'"

        return _roi_call(self, context, add)


class ROIFMAP_OT_roi_remove(bpy.types.Operator):
    """Remove the highlighted ROI from the reference's list, with its stored faces (outputs of earlier runs stay
    until Clear Results); when it is the first, the next one takes the usual output names"""

    bl_idname = "roifmap.roi_remove"
    bl_label = "Remove ROI"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return _has_rois(context)

    def execute(self, context):
        def remove(obj):
            roi = _current_roi(obj)
            api.remove_roi(obj, roi)
            return f"{obj.name}: removed ROI '{roi}'"

        return _roi_call(self, context, remove)


class ROIFMAP_OT_roi_rename(bpy.types.Operator):
    """Rename the highlighted ROI of the reference (its outputs are named after it: at most 63 bytes each)"""

    bl_idname = "roifmap.roi_rename"
    bl_label = "Rename ROI"
    bl_options = {"REGISTER", "UNDO"}

    # no maxlen: a name too long for Blender's 63 bytes is refused with a message, not cut short
    new_name: StringProperty(name="New name", maxlen=0)

    @classmethod
    def poll(cls, context):
        return _has_rois(context)

    def invoke(self, context, event):
        ref = _props(context).reference
        self.new_name = _current_roi(ref)
        return context.window_manager.invoke_props_dialog(self)

    def execute(self, context):
        outputs = _props(context).outputs()

        def rename(obj):
            roi = _current_roi(obj)
            api.rename_roi(obj, roi, self.new_name, outputs)
            return f"{obj.name}: ROI '{roi}' renamed '{self.new_name}'"

        return _roi_call(self, context, rename)


class ROIFMAP_OT_target_add_selected(bpy.types.Operator):
    """Add the selected meshes (not the reference) to the targets"""

    bl_idname = "roifmap.target_add_selected"
    bl_label = "Add Selected"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        props = _props(context)
        selected = list(context.selected_objects)
        if not selected:
            self.report({"ERROR"}, "Nothing selected: select the target meshes in the viewport")
            return {"CANCELLED"}
        present = set(props.target_objects())
        added, skipped = [], []
        for obj in sorted(selected, key=lambda o: o.name):
            if obj.type != "MESH":
                skipped.append(f"{obj.name} (not a mesh)")
            elif obj == props.reference:
                skipped.append(f"{obj.name} (the reference)")
            elif obj not in present:
                props.targets.add().object = obj
                added.append(obj.name)
        if skipped:
            self.report({"WARNING"}, "Skipped: " + ", ".join(skipped))
        if not added:
            self.report({"ERROR"} if skipped else {"INFO"}, "No target added")
            return {"CANCELLED"} if skipped else {"FINISHED"}
        props.targets_index = len(props.targets) - 1
        self.report({"INFO"}, "Added targets: " + ", ".join(added))
        return {"FINISHED"}


class ROIFMAP_OT_target_remove(bpy.types.Operator):
    """Remove the highlighted target from the list"""

    bl_idname = "roifmap.target_remove"
    bl_label = "Remove Target"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return len(_props(context).targets) > 0

    def execute(self, context):
        props = _props(context)
        props.targets.remove(min(props.targets_index, len(props.targets) - 1))
        props.targets_index = max(0, min(props.targets_index, len(props.targets) - 1))
        return {"FINISHED"}


class ROIFMAP_OT_target_clear(bpy.types.Operator):
    """Empty the target list"""

    bl_idname = "roifmap.target_clear"
    bl_label = "Clear Targets"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        _props(context).targets.clear()
        return {"FINISHED"}


def _show_progress(context, run: api.WorkerRun) -> None:
    state = context.window_manager.roifmap_state
    state.progress, state.message = run.progress, run.message
    text = f"roifmap: {run.message} ({100 * run.progress:.0f}%), Esc to cancel"
    context.workspace.status_text_set(text)
    scale = 9999 if bpy.app.version >= (5, 0, 0) else 99
    context.window_manager.progress_update(int(run.progress * scale))
    for area in context.screen.areas if context.screen else ():
        if area.type == "VIEW_3D":
            area.tag_redraw()


def _stop(op, context) -> None:
    """Remove the timer, the status text and the progress display of a modal run."""
    wm = context.window_manager
    if getattr(op, "_timer", None) is not None:
        wm.event_timer_remove(op._timer)
        op._timer = None
    context.workspace.status_text_set(None)
    wm.progress_end()
    wm.roifmap_state.running = False


def _blocking_progress(fraction: float, message: str) -> None:
    bpy.context.window_manager.roifmap_state.progress = fraction
    if bpy.app.background:
        print(f"roifmap: {100 * fraction:5.1f}% {message}", flush=True)


class ROIFMAP_OT_refine_and_transfer(bpy.types.Operator):
    """Refine the correspondences around the reference's ROI and write the ROI, a colormap, the matched vertex
    and a confidence on every target (Esc cancels and writes nothing)"""

    bl_idname = "roifmap.refine_and_transfer"
    bl_label = "Refine and Transfer"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        props = _props(context)
        if context.window_manager.roifmap_state.running:
            cls.poll_message_set("A roifmap run is in progress (Esc cancels it)")
            return False
        if props.reference is None:
            cls.poll_message_set("Choose a reference mesh")
            return False
        if not len(props.targets):
            cls.poll_message_set("Add target meshes")
            return False
        return True

    def execute(self, context):
        props = _props(context)
        try:
            report = api.refine_and_transfer(
                props.reference,
                props.target_objects(),
                settings=props.settings(),
                partial=props.target_partial(),
                outputs=props.outputs(),
                progress=_blocking_progress,
            )
        except core.Cancelled:
            return _refused(self, "roifmap: cancelled, nothing was written", "WARNING")
        except api.RoifmapError as exc:
            return _refused(self, str(exc))
        return _report_run(self, report)

    def invoke(self, context, event):
        prefs = _prefs()
        if prefs is not None and not prefs.use_worker:
            return self.execute(context)
        result = self.start(context)
        if result == {"RUNNING_MODAL"}:
            context.window_manager.modal_handler_add(self)
        return result

    def start(self, context) -> set[str]:
        """Check the input, start the worker and the timer (split from invoke so tests can drive it)."""
        props = _props(context)
        try:
            job = api.prepare(
                props.reference,
                props.target_objects(),
                settings=props.settings(),
                partial=props.target_partial(),
                outputs=props.outputs(),
            )
        except api.RoifmapError as exc:
            return _refused(self, str(exc))
        for name, reason in job.failed.items():
            self.report({"WARNING"}, f"{name}: left out, {reason}")
        try:
            self._run = api.WorkerRun(job)
        except OSError as exc:
            return _refused(self, f"roifmap: could not start the worker process ({exc})")
        wm = context.window_manager
        self._timer = wm.event_timer_add(TIMER_S, window=context.window)
        wm.roifmap_state.running = True
        wm.progress_begin(0, 9999 if bpy.app.version >= (5, 0, 0) else 99)
        _show_progress(context, self._run)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type == "ESC" and event.value == "PRESS":
            self._run.cancel()
            _show_progress(context, self._run)
            return {"RUNNING_MODAL"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        status = self._run.poll()
        _show_progress(context, self._run)
        if status is None:
            return {"PASS_THROUGH"}
        _stop(self, context)
        run, self._run = self._run, None
        try:
            if status == "cancelled":
                return _refused(self, "roifmap: cancelled, nothing was written", "WARNING")
            if status == "error":
                return _refused(self, f"roifmap: {run.error}")
            report = api.apply(run.job, run.result(), seconds=time.perf_counter() - run.started)
            return _report_run(self, report)
        finally:
            run.close()

    def cancel(self, context):
        """Blender stops the modal run (file loaded, window closed): stop the worker, write nothing."""
        _stop(self, context)
        if getattr(self, "_run", None) is not None:
            self._run.cancel()
            self._run.close()
            self._run = None


class ROIFMAP_OT_clear_results(bpy.types.Operator):
    """Remove what roifmap created on the reference and the targets; your own vertex groups and attributes stay,
    and those that Overwrite user data replaced are put back as they were"""

    bl_idname = "roifmap.clear_results"
    bl_label = "Clear Results"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        props = _props(context)
        cleared = api.clear_results([props.reference, *props.target_objects()])
        count = sum(len(v["removed"]) for v in cleared.values())
        message = f"roifmap: removed {count} outputs from {len(cleared)} objects"
        restored = [f"{name} on {obj}" for obj, v in cleared.items() for name in v["restored"]]
        if restored:
            message += "; put back your own data that Overwrite had replaced: " + ", ".join(restored)
        self.report({"INFO"}, message)
        return {"FINISHED"}


class ROIFMAP_OT_transfer_attribute(bpy.types.Operator):
    """Carry a vertex group, point attribute or face data of the reference to the targets through the maps of
    their last run or of a loaded maps file, interpolated through the point maps"""

    bl_idname = "roifmap.transfer_attribute"
    bl_label = "Transfer to Targets"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        props = _props(context)
        if not props.transfer_source:
            self.report({"ERROR"}, "Choose a vertex group, point attribute or face data of the reference")
            return {"CANCELLED"}
        maps = None
        if props.transfer_maps == "FILE":
            maps = api.loaded_maps()
            if maps is None:
                return _refused(self, "No maps file loaded: press Load Maps, or transfer with the maps of the last run")
        try:
            report = api.transfer_attribute(
                props.reference,
                props.target_objects(),
                props.transfer_source,
                output=props.transfer_output or None,
                mode=props.transfer_mode,
                factor=props.transfer_factor,
                interpolate=props.transfer_interpolate,
                overwrite=props.overwrite,
                maps=maps,
            )
        except api.RoifmapError as exc:
            return _refused(self, str(exc))
        return _report_run(self, report)


class ROIFMAP_OT_export_maps(bpy.types.Operator):
    """Write the maps of the last run to a maps.npz file, in the format of the command line (python -m core)"""

    bl_idname = "roifmap.export_maps"
    bl_label = "Export Maps"

    filepath: StringProperty(name="File", subtype="FILE_PATH", default="//maps.npz")
    filter_glob: StringProperty(default="*.npz", options={"HIDDEN"})

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        try:
            path = api.export_maps(self.filepath)
        except api.RoifmapError as exc:
            return _refused(self, str(exc))
        self.report({"INFO"}, f"roifmap: maps written to {path}")
        return {"FINISHED"}


class ROIFMAP_OT_load_maps(bpy.types.Operator):
    """Load a maps.npz file (exported here or written by python -m core) for the reference and the targets, in
    their order, to drive Transfer More"""

    bl_idname = "roifmap.load_maps"
    bl_label = "Load Maps"

    filepath: StringProperty(name="File", subtype="FILE_PATH", default="//maps.npz")
    filter_glob: StringProperty(default="*.npz", options={"HIDDEN"})

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        props = _props(context)
        try:
            maps = api.load_maps(self.filepath, props.reference, props.target_objects())
        except api.RoifmapError as exc:
            return _refused(self, str(exc))
        props.transfer_maps = "FILE"
        for warning in maps.warnings:
            self.report({"WARNING"}, warning)
        self.report({"INFO"}, maps.summary())
        _remember(maps.summary(), True, maps.warnings)
        return {"FINISHED"}


class ROIFMAP_OT_show_colormap(bpy.types.Operator):
    """Show roifmap's colour output on the reference and the targets in every 3D view (Solid, Attribute colour);
    press again to go back to the shading and active colour attributes from before"""

    bl_idname = "roifmap.show_colormap"
    bl_label = "Show Colormap"
    bl_options = {"REGISTER", "UNDO"}

    which: EnumProperty(
        name="Show",
        items=(
            ("COLORMAP", "Colormap", "The reference's coordinates as colours"),
            ("ROI", "ROI", "The transferred ROI"),
        ),
        default="COLORMAP",
    )

    def execute(self, context):
        props = _props(context)
        state = context.window_manager.roifmap_state
        outputs = props.outputs()
        name = outputs.color if self.which == "COLORMAP" else outputs.roi_color
        objects = [props.reference, *props.target_objects()]
        shown = state.shown_color and api.showing(objects, state.shown_color)
        if shown and state.shown_color == name:  # pressed again: back to what was shown before
            views = api.restore_view(json.loads(state.shown_restore))
            state.shown_color = state.shown_restore = ""
            self.report({"INFO"}, f"roifmap: {views} 3D views back to their shading before '{name}'")
            return {"FINISHED"}
        if not shown:  # from the colormap to the ROI and back, what is put back stays the user's own view
            state.shown_restore = json.dumps(api.view_state(objects))
        views = api.show_colormap(objects, name)
        state.shown_color = name
        self.report({"INFO"}, f"roifmap: showing '{name}' in {views} 3D views (press again to go back)")
        return {"FINISHED"}


class ROIFMAP_OT_contact_sheet(bpy.types.Operator):
    """Render the reference and the targets side by side, coloured by the transferred ROI, to a PNG"""

    bl_idname = "roifmap.contact_sheet"
    bl_label = "Contact Sheet"

    filepath: StringProperty(name="File", subtype="FILE_PATH", default="//roifmap_contact_sheet.png")

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        props = _props(context)
        try:
            path = api.contact_sheet([props.reference, *props.target_objects()], self.filepath)
        except api.RoifmapError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"roifmap: contact sheet written to {path}")
        return {"FINISHED"}


# ---------------------------------------------------------------------------------------------- landmark pairs


def _highlighted_target(context):
    """The mesh of the target list's highlighted row, or None."""
    props = _props(context)
    if not len(props.targets):
        return None
    return props.targets[max(0, min(props.targets_index, len(props.targets) - 1))].object


def _landmark_call(op, context, call, message) -> set[str]:
    """Run ``call(reference, target)`` on the Reference and the highlighted target and report ``message(result)``."""
    reference, target = _props(context).reference, _highlighted_target(context)
    if reference is None or target is None:
        op.report({"ERROR"}, "Choose a Reference and highlight a target in the list")
        return {"CANCELLED"}
    try:
        result = call(reference, target)
    except api.RoifmapError as exc:
        op.report({"ERROR"}, str(exc))
        return {"CANCELLED"}
    op.report({"INFO"}, message(result, target))
    return {"FINISHED"}


class ROIFMAP_OT_landmark_add(bpy.types.Operator):
    """Pair the one vertex selected on the Reference with the one selected on a target (both in Edit Mode together:
    select them, Tab); the pair steers that target's match"""

    bl_idname = "roifmap.landmark_add"
    bl_label = "Add Landmark Pair"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        props = _props(context)
        if props.reference is None:
            self.report({"ERROR"}, "Choose a Reference first")
            return {"CANCELLED"}
        try:
            target, index = api.add_landmark_pair_from_selection(props.reference, props.target_objects(),
                                                                 context.objects_in_mode)
        except api.RoifmapError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        props.targets_index = props.target_objects().index(target)  # the panel lists the pairs of this target
        self.report({"INFO"}, f"{target.name}: landmark pair {index + 1} added")
        return {"FINISHED"}


class ROIFMAP_OT_landmark_select(bpy.types.Operator):
    """Select the two vertices of this landmark pair, on the Reference and on the highlighted target"""

    bl_idname = "roifmap.landmark_select"
    bl_label = "Select Landmark"
    bl_options = {"REGISTER", "UNDO"}

    index: IntProperty(name="Pair", min=0)

    def execute(self, context):
        return _landmark_call(self, context, lambda ref, target: api.select_landmark(ref, target, self.index),
                              lambda _, target: f"{target.name}: landmark pair {self.index + 1} selected")


class ROIFMAP_OT_landmark_remove(bpy.types.Operator):
    """Remove this landmark pair of the highlighted target"""

    bl_idname = "roifmap.landmark_remove"
    bl_label = "Remove Landmark Pair"
    bl_options = {"REGISTER", "UNDO"}

    index: IntProperty(name="Pair", min=0)

    def execute(self, context):
        return _landmark_call(self, context, lambda _, target: api.remove_landmark_pair(target, self.index),
                              lambda _, target: f"{target.name}: landmark pair {self.index + 1} removed")


class ROIFMAP_OT_landmark_clear(bpy.types.Operator):
    """Remove every landmark pair of the highlighted target"""

    bl_idname = "roifmap.landmark_clear"
    bl_label = "Clear Landmarks"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        return _landmark_call(self, context, lambda _, target: api.clear_landmarks(target),
                              lambda count, target: f"{target.name}: {count} landmark pairs removed")


LANDMARK_CLASSES = (
    ROIFMAP_OT_landmark_add,
    ROIFMAP_OT_landmark_select,
    ROIFMAP_OT_landmark_remove,
    ROIFMAP_OT_landmark_clear,
)


CLASSES = (
    ROIFMAP_OT_set_roi_from_selection,
    ROIFMAP_OT_set_roi_from_vertex_group,
    ROIFMAP_OT_select_roi,
    ROIFMAP_OT_clear_roi,
    ROIFMAP_OT_roi_add,
    ROIFMAP_OT_roi_remove,
    ROIFMAP_OT_roi_rename,
    ROIFMAP_OT_target_add_selected,
    ROIFMAP_OT_target_remove,
    ROIFMAP_OT_target_clear,
    ROIFMAP_OT_refine_and_transfer,
    ROIFMAP_OT_clear_results,
    ROIFMAP_OT_transfer_attribute,
    ROIFMAP_OT_export_maps,
    ROIFMAP_OT_load_maps,
    ROIFMAP_OT_show_colormap,
    ROIFMAP_OT_contact_sheet,
    *LANDMARK_CLASSES,
)


register, unregister = bpy.utils.register_classes_factory(CLASSES)
