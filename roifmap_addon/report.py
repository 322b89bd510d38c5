"""What the add-on's calls answer: RoifmapError for bad input or a failed run, require_mesh (the check every entry
point starts with), and a run's outcome per object (RunReport, TargetReport). No bpy.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field


class RoifmapError(ValueError):
    """Bad input or a failed run; the message names the object and the problem."""


def require_mesh(obj, role: str) -> None:
    if obj is None:
        raise RoifmapError(f"no {role} object given")
    if obj.type != "MESH":
        raise RoifmapError(f"{obj.name} is a {obj.type.lower()} object, not a mesh; the {role} must be a mesh")


@dataclass
class TargetReport:
    """What happened to one shape: status 'written', 'suspect' (written, but the run doubts the match: reason says
    why) or 'failed' (nothing written: reason says why); the target list later shows 'stale' for a shape whose mesh
    changed since (writing.is_stale). confidence: the core's data-free confidence of a partial scan's map
    (core.partial.map_confidence; None for full shapes). partial: whether the shape was matched as a partial scan
    (None: left out before the run), partial_source how that was decided: "set" (the caller, the target list),
    "detected" (core.partial.detect_partial) or "reference"."""

    name: str
    status: str
    reason: str = ""
    outputs: list[str] = field(default_factory=list)
    n_vertices: int = 0
    roi_vertices: int = 0
    warnings: list[str] = field(default_factory=list)
    confidence: float | None = None
    partial: bool | None = None
    partial_source: str = ""


@dataclass
class RunReport:
    """The outcome of a run: one TargetReport per target (and the reference), warnings, core diagnostics."""

    reference: str
    targets: list[TargetReport]
    warnings: list[str] = field(default_factory=list)
    diagnostics: dict = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return all(t.status == "written" for t in self.targets)

    @property
    def written(self) -> list[str]:
        return [t.name for t in self.targets if t.status == "written"]

    @property
    def failed(self) -> dict[str, str]:
        return {t.name: t.reason for t in self.targets if t.status == "failed"}

    @property
    def suspect(self) -> dict[str, str]:
        """Targets written whose match the run doubts, name -> why."""
        return {t.name: t.reason for t in self.targets if t.status == "suspect"}

    def summary(self) -> str:
        parts = []
        if self.written:
            parts.append("written: " + ", ".join(self.written))
        if self.suspect:
            parts.append("suspect: " + "; ".join(f"{n} ({r})" for n, r in self.suspect.items()))
        if self.failed:
            parts.append("failed: " + "; ".join(f"{n} ({r})" for n, r in self.failed.items()))
        return f"roifmap ({self.reference}): " + " | ".join(parts or ["nothing to do"])

    def as_dict(self) -> dict:
        return asdict(self)
