"""Transfer More: carry any vertex group or point attribute of the reference to the targets through the maps of
their latest run (the match attribute), like the Data Transfer modifier without needing aligned meshes.
"""

from __future__ import annotations

from . import mesh_io, results
from .report import RoifmapError, RunReport, TargetReport, require_mesh
from .writing import read_run_record


def transfer_attribute(
    reference, targets, name: str, *, output: str | None = None, mode: str = "REPLACE", overwrite: bool = False
) -> RunReport:
    """Carry vertex group or point attribute `name` of `reference` to every target through the refined maps
    (the target's match attribute of its latest run with this reference): value on target vertex q = value on
    reference vertex match[q]. Output: same kind and type, called `output` (default 'roifmap_<name>').
    Vertex groups and FLOAT attributes combine by `mode`; other types are replaced."""
    require_mesh(reference, "reference")
    output = output or f"roifmap_{name}"
    weights = mesh_io.read_vertex_group(reference, name)
    kind = "vgroup" if weights is not None else "attr"
    source = None
    if weights is None:
        try:
            source = mesh_io.read_point_attribute(reference, name)
        except ValueError as exc:
            raise RoifmapError(str(exc)) from exc
        if source is None:
            raise RoifmapError(f"{reference.name} has no vertex group or point attribute '{name}'")
    report = RunReport(reference=reference.name, targets=[])
    plan = []
    for obj in (t for t in targets if t is not None):
        entry = TargetReport(obj.name, "failed", n_vertices=len(obj.data.vertices) if obj.type == "MESH" else 0)
        report.targets.append(entry)
        record = read_run_record(obj) if obj.type == "MESH" else None
        if obj.type != "MESH":
            entry.reason = "not a mesh"
        elif obj == reference:
            entry.reason = "it is the reference"
        elif record is None or record.get("role") != "target" or record.get("reference") != reference.name:
            entry.reason = f"no roifmap run with reference {reference.name}; run Refine and transfer first"
        elif (reason := mesh_io.clash(obj, kind, output, overwrite=overwrite)) is not None:
            entry.reason = reason
        else:
            match = mesh_io.read_point_attribute(obj, record["outputs"]["match"])
            if match is None or match[1].max(initial=-1) >= len(reference.data.vertices) or match[1].min() < 0:
                entry.reason = "its match attribute is missing or does not fit the reference's vertices"
            else:
                plan.append((obj, entry, match[1][:, 0]))
    with mesh_io.object_mode():
        for obj, entry, match in plan:
            if kind == "vgroup":
                mesh_io.write_vertex_group(obj, output, weights[match], mode)
            else:
                data_type, values = source
                new = values[match]
                if data_type == "FLOAT" and mode != "REPLACE":
                    old = mesh_io.read_point_attribute(obj, output)
                    new = results.combine(None if old is None else old[1], new, mode)
                mesh_io.write_point_attribute(obj, output, data_type, new)
            obj.data.update()
            entry.status, entry.outputs = "written", [output]
    return report
