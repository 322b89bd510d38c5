"""Blender properties of roifmap: the scene's run setup, the window manager's job state, the preferences.

``Scene.roifmap`` (saved with the file, undoable): reference, targets (each Full, Partial or Detect), parameters
(defaults read from core.Settings, the paper's values; plain words in the panel, the paper's symbols in the
tooltips), output names and write mode. ``WindowManager.roifmap_state`` (not saved, not undone): progress of the
running job, the last run's summary and warnings, and what Show Colormap replaced. The ROIs themselves live on
the reference mesh: ``Mesh.roifmap_rois`` lists their names (the panel's list; ``Mesh.roifmap_rois_index`` the
highlighted one), their faces are face attributes (roi.py, mesh_io.roi_attribute), so undo and saving keep them with
the mesh.
"""

from __future__ import annotations

import bpy
from bpy.props import (
    BoolProperty,
    CollectionProperty,
    EnumProperty,
    FloatProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

from .. import core
from . import api

_DEFAULTS = core.Settings()
_OUT = api.OutputOptions()


def _is_mesh(_self, obj) -> bool:
    return obj.type == "MESH"


def _reference_names(self, _context, edit_text):
    """Vertex groups and point attributes of the reference, for the name fields that pick one."""
    ref = self.reference
    if ref is None or ref.type != "MESH":
        return []
    names = [g.name for g in ref.vertex_groups]
    names += [a.name for a in ref.data.attributes if a.domain in ("POINT", "FACE") and not a.name.startswith(".")]
    names += [n for n in ("material_index", "face_sets") if n not in names]
    return [n for n in names if edit_text.lower() in n.lower()]


def _reference_groups(self, _context, edit_text):
    ref = self.reference
    if ref is None or ref.type != "MESH":
        return []
    return [g.name for g in ref.vertex_groups if edit_text.lower() in g.name.lower()]


class ROIFMAP_PG_roi(bpy.types.PropertyGroup):
    """One named ROI of a mesh (its name is the item's name; rename it with api.rename_roi, which moves its faces
    and checks the name)."""


class ROIFMAP_PG_target(bpy.types.PropertyGroup):
    object: PointerProperty(name="Object", type=bpy.types.Object, poll=_is_mesh)
    partial: EnumProperty(
        name="Kind",
        items=(
            ("DETECT", "Detect", "Tell from the mesh: a target with much more boundary than the reference (a cut, "
             "holes) is matched as a partial scan, in any length unit"),
            ("FULL", "Full", "A whole copy of the reference's subject (posed, remeshed, in any unit)"),
            ("PARTIAL", "Partial", "A partial scan of the reference's subject, in any length unit (its scale is "
             "estimated; a scan that cannot be matched is reported failed, a doubtful one suspect)"),
        ),
        default="DETECT",
        description="Whether this target is matched as a full shape or as a partial scan",
    )

    def partial_choice(self) -> bool | None:
        """api.refine_and_transfer's partial value for this target: True, False, or None (detect)."""
        return None if self.partial == "DETECT" else self.partial == "PARTIAL"


class ROIFMAP_PG_scene(bpy.types.PropertyGroup):
    reference: PointerProperty(
        name="Reference", type=bpy.types.Object, poll=_is_mesh, description="The mesh whose ROI is transferred"
    )
    targets: CollectionProperty(type=ROIFMAP_PG_target)
    targets_index: IntProperty(default=0)
    roi_vertex_group: StringProperty(
        name="Vertex group", description="Vertex group of the reference to make the ROI from", search=_reference_groups
    )
    roi_vertex_group_threshold: FloatProperty(
        name="Threshold",
        min=0.0,
        max=1.0,
        default=0.5,
        subtype="FACTOR",
        description="A face joins the ROI when every one of its vertices has at least this weight in the group",
    )
    # parameters (paper defaults: core.Settings). Plain words in the panel, the paper's symbol in the tooltip
    roi_transfer: EnumProperty(
        name="ROI transfer",
        items=(
            ("pointwise", "Pointwise", "Carry the reference ROI along the vertex maps"),
            ("functional", "Functional", "Carry the ROI indicator through the functional maps (smooth)"),
        ),
        default=_DEFAULTS.roi_transfer,
        description="How the reference's ROI is carried to each shape before its local harmonics are built",
    )
    cclb_k: IntProperty(
        name="Global basis size",
        min=0,
        max=200,
        default=_DEFAULTS.cclb_k,
        description="Final number of global harmonics in the groupwise refinement (0: the size of the refined "
        "pairwise maps). Paper: K",
    )
    cclb_m: IntProperty(
        name="Shared global vectors",
        min=0,
        max=200,
        default=_DEFAULTS.cclb_m,
        description="Vectors of the consistent latent basis shared by all shapes, at the final size (0: 90 % of "
        "the global basis size). Paper: M",
    )
    lmh_k: IntProperty(
        name="Local harmonics",
        min=2,
        max=100,
        default=_DEFAULTS.lmh_k,
        description="Localized harmonics per shape: functions concentrated on its ROI that complement the global "
        "ones. Paper: K'",
    )
    lmh_m: IntProperty(
        name="Shared local vectors",
        min=1,
        max=100,
        default=_DEFAULTS.lmh_m,
        description="Local latent vectors shared by all shapes, built from their localized harmonics. Paper: M'",
    )
    lmh_mode: EnumProperty(
        name="Local weights",
        items=(
            ("auto", "Auto", "Per shape, the smallest locality weight keeping the harmonics inside the ROI"),
            ("relative", "Relative", "μ and η are multiples of the K-th eigenvalue of the unit-area shape"),
            ("absolute", "Absolute", "μ and η in the scene's units (1/area), as in the paper's Table 1"),
        ),
        default=_DEFAULTS.lmh_mode,
        description="How the locality and orthogonality weights of the localized harmonics are set. Paper: μ, η",
    )
    lmh_mu: FloatProperty(
        name="Locality",
        min=0.0,
        default=_DEFAULTS.lmh_mu,
        description="Locality weight: how strongly the localized harmonics are kept inside the ROI. Paper: μ",
    )
    lmh_eta: FloatProperty(
        name="Orthogonality",
        min=0.0,
        default=_DEFAULTS.lmh_eta,
        description="Orthogonality weight: how strongly the localized harmonics are kept orthogonal to the global "
        "ones. Paper: η",
    )
    partial_refine: EnumProperty(
        name="Partial refinement",
        items=(
            ("extrinsic", "Extrinsic", "SHOT matches, rigid alignment, smooth deformation, geodesic checks"),
            ("spectral", "Spectral", "FSPM and Bidirectional Partial ZoomOut, the paper's chain (near-isometric)"),
        ),
        default=_DEFAULTS.partial_refine,
    )
    partial_iters: IntProperty(
        name="Partial refinement steps",
        min=1,
        max=50,
        default=_DEFAULTS.partial_iters,
        description="Steps of Bidirectional Partial ZoomOut on partial scans. Paper: n_ZM (Algorithm 1)",
    )
    fit_k: IntProperty(
        name="Initial map size",
        min=4,
        max=200,
        default=_DEFAULTS.fit_k,
        description="Harmonics of the functional map first fitted between two shapes (the paper fits 60)",
    )
    zoomout_k_final: IntProperty(
        name="Refined map size",
        min=4,
        max=300,
        default=_DEFAULTS.zoomout_k_final,
        description="Harmonics of the pairwise maps after refinement: ZoomOut's final size",
    )
    # outputs
    out_roi_group: StringProperty(name="ROI group", default=_OUT.roi_group)
    out_roi_weight: StringProperty(name="ROI weight", default=_OUT.roi_weight)
    out_color: StringProperty(name="Colormap", default=_OUT.color)
    out_roi_color: StringProperty(name="ROI colour", default=_OUT.roi_color)
    out_match: StringProperty(name="Match", default=_OUT.match)
    out_confidence: StringProperty(name="Confidence", default=_OUT.confidence)
    write_mode: EnumProperty(
        name="Write mode",
        items=(
            ("REPLACE", "Replace", "Replace roifmap's previous ROI group and weight"),
            ("ADD", "Add", "Add to roifmap's previous ROI (clipped to 1)"),
            ("MAX", "Max", "Keep the larger of old and new"),
        ),
        default="REPLACE",
    )
    out_stage: EnumProperty(
        name="Maps from",
        items=(
            ("auto", "Auto", "The ROI stage, the most accurate on the ROI for full shapes and partial scans"),
            ("roi", "ROI (groupwise + local)", "The paper's method: most accurate on the ROI of full shapes"),
            ("groupwise", "Groupwise", "Consistent latent basis of the global harmonics only"),
            ("pairwise", "Pairwise", "Each scan matched to the reference alone"),
        ),
        default=_OUT.stage,
    )
    overwrite: BoolProperty(
        name="Overwrite user data",
        default=False,
        description="Also write over your own vertex groups and attributes of the same names. Your originals are "
        "put aside first (hidden), and Clear Results puts them back as they were",
    )
    # Transfer More
    transfer_source: StringProperty(
        name="Source",
        description="Vertex group, point attribute or face data (material_index, face_sets, an integer face "
        "attribute) of the reference",
        search=_reference_names,
    )
    transfer_output: StringProperty(name="Output", description="Name on the targets (default: roifmap_<source>)")
    transfer_mode: EnumProperty(
        name="Mix mode",
        items=(
            ("REPLACE", "Replace", "Replace the output's previous values"),
            ("ADD", "Add", "Add to the previous values (clipped to 1)"),
            ("MAX", "Max", "Keep the larger of old and new"),
            ("MIX", "Mix", "Blend old and new by the mix factor"),
        ),
        default="REPLACE",
        description="How point data combine with roifmap's previous values of the output (face data are replaced)",
    )
    transfer_factor: FloatProperty(
        name="Mix factor", min=0.0, max=1.0, default=1.0, subtype="FACTOR",
        description="Mix: old + factor x (new - old)",
    )
    transfer_interpolate: BoolProperty(
        name="Interpolate",
        default=True,
        description="Interpolate point data through the precise point maps (off: copy the matched vertex's value)",
    )
    transfer_maps: EnumProperty(
        name="Maps",
        items=(
            ("RUN", "Last run", "The maps each target's latest run stored on it"),
            ("FILE", "Loaded file", "The maps of the maps.npz file loaded with Load Maps"),
        ),
        default="RUN",
    )

    def target_objects(self) -> list:
        return [t.object for t in self.targets]

    def target_partial(self) -> list:
        """Each target's kind, in the order of target_objects(): api.refine_and_transfer's per-target partial."""
        return [t.partial_choice() for t in self.targets]

    def may_be_partial(self) -> bool:
        """Whether a run may match some target as a partial scan (one not set to Full)."""
        return any(t.partial != "FULL" for t in self.targets)

    def settings(self):
        """core.Settings from the panel (api.RoifmapError if the combination is invalid)."""
        values = {
            name: getattr(self, name)
            for name in (
                "roi_transfer",
                "cclb_k",
                "cclb_m",
                "lmh_k",
                "lmh_m",
                "lmh_mode",
                "lmh_mu",
                "lmh_eta",
                "partial_refine",
                "partial_iters",
                "fit_k",
                "zoomout_k_final",
            )
        }
        if self.partial_refine == "spectral":
            values["partial_init"] = "fspm"  # the paper's chain as a whole
        try:
            return core.Settings(**values)
        except ValueError as exc:
            raise api.RoifmapError(f"parameters: {exc}") from exc

    def outputs(self) -> api.OutputOptions:
        return api.OutputOptions(
            roi_group=self.out_roi_group,
            roi_weight=self.out_roi_weight,
            color=self.out_color,
            roi_color=self.out_roi_color,
            match=self.out_match,
            confidence=self.out_confidence,
            write_mode=self.write_mode,
            overwrite=self.overwrite,
            stage=self.out_stage,
        )


class ROIFMAP_PG_message(bpy.types.PropertyGroup):
    text: StringProperty()


class ROIFMAP_PG_state(bpy.types.PropertyGroup):
    running: BoolProperty(default=False)
    progress: FloatProperty(default=0.0, min=0.0, max=1.0, subtype="FACTOR")
    message: StringProperty(default="")
    # the last run or transfer, as the panel shows it: the summary, whether anything was written, every warning
    last_report: StringProperty(default="")
    last_ok: BoolProperty(default=True)
    last_warnings: CollectionProperty(type=ROIFMAP_PG_message)
    # the last run's status per object name, as JSON {name: "written" | "suspect" | "failed"} (the target list)
    last_statuses: StringProperty(default="")
    # Show Colormap / Show ROI: the colour attribute shown ("" when none), and the views and active colours it
    # replaced (api.view_state, as JSON), which pressing the same button again puts back
    shown_color: StringProperty(default="")
    shown_restore: StringProperty(default="")


class ROIFMAP_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = api.ROOT_PACKAGE

    use_disk_cache: BoolProperty(
        name="Cache eigenpairs on disk",
        default=True,
        description="Keep Laplacian eigenpairs in the extension's user folder, so reruns skip them",
    )
    use_worker: BoolProperty(
        name="Run in a worker process",
        default=True,
        description="Compute in a separate process so Blender stays responsive (Esc cancels)",
    )

    def draw(self, _context):
        self.layout.prop(self, "use_disk_cache")
        self.layout.prop(self, "use_worker")


CLASSES = (
    ROIFMAP_PG_roi, ROIFMAP_PG_target, ROIFMAP_PG_scene, ROIFMAP_PG_message, ROIFMAP_PG_state, ROIFMAP_AP_preferences
)


_register_classes, _unregister_classes = bpy.utils.register_classes_factory(CLASSES)


def register() -> None:
    _register_classes()
    bpy.types.Scene.roifmap = PointerProperty(type=ROIFMAP_PG_scene)
    bpy.types.WindowManager.roifmap_state = PointerProperty(type=ROIFMAP_PG_state)
    bpy.types.Mesh.roifmap_rois = CollectionProperty(type=ROIFMAP_PG_roi)
    bpy.types.Mesh.roifmap_rois_index = IntProperty(default=0, name="Active ROI")


def unregister() -> None:
    del bpy.types.Mesh.roifmap_rois_index
    del bpy.types.Mesh.roifmap_rois
    del bpy.types.WindowManager.roifmap_state
    del bpy.types.Scene.roifmap
    _unregister_classes()
