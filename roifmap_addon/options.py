"""What a run is asked for: the names and write mode of its outputs and the stage they follow (OutputOptions), and
the core's parameters (make_settings). No bpy.
"""

from __future__ import annotations

from dataclasses import dataclass

from .. import core
from . import results
from .report import RoifmapError

OUTPUT_STAGES = ("auto", "roi", "groupwise", "pairwise")
MAX_NAME_BYTES = 63  # Blender's names (attributes, vertex groups) hold at most 63 bytes of UTF-8


@dataclass(frozen=True)
class OutputOptions:
    """Names of what a run writes on every shape, and how.

    roi_group   : vertex group, the pointwise ROI (reference ROI vertices pulled back through the refined map)
    roi_weight  : FLOAT point attribute, the functional ROI transfer in [0, 1]
    color       : FLOAT_COLOR point attribute, the reference's normalised coordinates as RGB (made active)
    roi_color   : FLOAT_COLOR point attribute, roi_weight as a grey-to-orange ramp (the contact sheet shows it)
    match       : INT point attribute, the matched reference vertex
    confidence  : FLOAT point attribute, round-trip agreement through the reference (results.round_trip_confidence)
    point_face  : INT point attribute, the precise point map to the reference: the reference triangle (an index of
                  its loop triangles, as the run triangulated it: mesh_io.mesh_arrays) each vertex maps into
    point_bary  : FLOAT_VECTOR point attribute, the barycentric weights of that triangle's three corners (Transfer
                  More interpolates through them)
    write_mode  : REPLACE, ADD or MAX: how roi_group and roi_weight combine with roifmap's previous values
    overwrite   : also write over same-named data that roifmap did not create; the user's original is put aside
                  first (hidden) and clear_results puts it back
    write_reference : write the same outputs on the reference (identity map), so all shapes compare side by side
    extra_rois  : the names of the reference's ROIs after the first (prepare fills it from the reference's list):
                  each writes '<roi_group>.<name>' and '<roi_weight>.<name>' (roi_outputs), from its own refinement
    stage       : whose vertex maps the outputs follow: "auto" (default: "roi", the most accurate on the ROI for
                  full shapes and partial scans alike), "roi", "groupwise" or "pairwise". Each target's run record
                  keeps the stage used.
    """

    roi_group: str = "roifmap_roi"
    roi_weight: str = "roifmap_roi_weight"
    color: str = "roifmap_color"
    roi_color: str = "roifmap_roi_color"
    match: str = "roifmap_match"
    confidence: str = "roifmap_confidence"
    point_face: str = "roifmap_point_face"
    point_bary: str = "roifmap_point_bary"
    write_mode: str = "REPLACE"
    overwrite: bool = False
    write_reference: bool = True
    stage: str = "auto"
    extra_rois: tuple[str, ...] = ()

    def resolved_stage(self) -> str:
        """The stage the outputs follow."""
        return "roi" if self.stage == "auto" else self.stage

    def roi_outputs(self, name: str) -> tuple[str, str]:
        """(vertex group, weight attribute) that a ROI after the first, named `name`, writes."""
        return f"{self.roi_group}.{name}", f"{self.roi_weight}.{name}"

    def entries(self) -> list[tuple[str, str]]:
        """(kind, name) of every output: kind 'vgroup' or 'attr' (with those of every ROI after the first)."""
        attrs = (self.roi_weight, self.color, self.roi_color, self.match, self.confidence, self.point_face,
                 self.point_bary)
        extra = [(kind, name) for roi in self.extra_rois
                 for kind, name in zip(("vgroup", "attr"), self.roi_outputs(roi), strict=True)]
        return [("vgroup", self.roi_group)] + [("attr", name) for name in attrs] + extra

    def check(self) -> None:
        names = [name for _, name in self.entries()]
        if any(not name.strip() for name in names):
            raise RoifmapError("every output needs a name")
        if len(set(names)) != len(names):
            raise RoifmapError(f"output names must differ from each other, got {names}")
        if long := [name for name in names if len(name.encode("utf-8")) > MAX_NAME_BYTES]:
            raise RoifmapError(
                f"output name '{long[0]}' takes {len(long[0].encode('utf-8'))} bytes; Blender's names hold at most "
                f"{MAX_NAME_BYTES} (shorten the output name, or the ROI's name it ends with)"
            )
        if self.write_mode not in results.WRITE_MODES:
            raise RoifmapError(f"write mode must be one of {results.WRITE_MODES}, got {self.write_mode!r}")
        if self.stage not in OUTPUT_STAGES:
            raise RoifmapError(f"the outputs' stage must be one of {OUTPUT_STAGES}, got {self.stage!r}")


def make_settings(settings=None):
    """core.Settings from None (paper defaults), a dict of field overrides, or a Settings."""
    if settings is None:
        return core.Settings()
    if isinstance(settings, dict):
        try:
            return core.Settings(**settings)
        except (TypeError, ValueError) as exc:
            raise RoifmapError(f"settings: {exc}") from exc
    return settings
