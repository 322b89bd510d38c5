"""Maps in and out: export_maps() writes the maps of the last run in the command line's ``maps.npz`` format
(``python -m core``, core/cli.py), load_maps() reads such a file (made here or headless) for Transfer More.

maps.npz keys (vertex ids 0-based; shape 0 is the reference):
  <stage>_<i>_<j>      (N_i,) int: the vertex of shape j matched to each vertex of shape i (stage: initial,
                       pairwise, groupwise, roi); the add-on keeps the pairs with the reference, (i, 0) and (0, i)
  roi_mask_<i>         (N_i,) bool, roi_function_<i> (N_i,) float, covered_<i> (N_0,) bool (partial scans)
Written by the add-on only (the command line writes none of them, and readers of its format can skip them):
  names                (n,) str: the objects' names, shape 0 the reference
  pointface_<stage>_<i>_0, pointbary_<stage>_<i>_0   the precise point map i -> reference: (N_i,) triangle ids
                       of triangles_0 and (N_i, 3) barycentric weights of their corners
  triangles_0          (T, 3) int: the reference's triangles the point maps index (Blender's loop triangles)
  triangle_face_0      (T,) int: the reference polygon each of them belongs to
"""

from __future__ import annotations

import os
import re
import zipfile
from dataclasses import dataclass, field

import bpy
import numpy as np

from . import writing
from .report import RoifmapError, require_mesh
from .worker import STAGES

_MAP_KEY = re.compile(r"(initial|pairwise|groupwise|roi)_(\d+)_(\d+)")


@dataclass
class MapLink:
    """How one target's vertices land on the reference: match (N,) reference vertex ids, and optionally a point
    map (faces (N,) ids of `triangles` (T, 3) reference vertex ids, bary (N, 3)); triangle_face (T,) polygons."""

    match: np.ndarray
    faces: np.ndarray | None = None
    bary: np.ndarray | None = None
    triangles: np.ndarray | None = None
    triangle_face: np.ndarray | None = None


@dataclass
class LoadedMaps:
    """Maps read from a maps.npz file for the reference and targets they were checked against (names only)."""

    path: str
    stage: str
    reference: str
    n_reference: int
    links: dict[str, MapLink]
    warnings: list[str] = field(default_factory=list)

    def summary(self) -> str:
        kind = "point maps" if any(link.faces is not None for link in self.links.values()) else "vertex maps"
        return (
            f"roifmap: loaded the {self.stage} {kind} of {len(self.links)} targets of {self.reference} from "
            f"{os.path.basename(self.path)}"
        )


_LOADED: LoadedMaps | None = None


def loaded_maps() -> LoadedMaps | None:
    """The maps of the latest load_maps() in this session (None before any)."""
    return _LOADED


def forget_loaded_maps() -> None:
    global _LOADED
    _LOADED = None


def _file_path(path: str) -> str:
    path = os.path.abspath(bpy.path.abspath(str(path)))
    return os.path.join(path, "maps.npz") if os.path.isdir(path) else path


def export_maps(path: str, result: writing.RunResult | None = None) -> str:
    """Write the maps of `result` (default: the last run of this session, writing.last_result()) to `path` (a
    folder gets maps.npz) in the command line's maps.npz format, plus the add-on's extra keys (module doc).
    Returns the file's path. RoifmapError when there is no run."""
    run = result or writing.last_result()
    if run is None:
        raise RoifmapError("no run in this session to export: press Refine and transfer first")
    arrays, path = run.arrays, _file_path(path)
    out: dict[str, np.ndarray] = {"names": np.array(run.names, dtype=str)}
    point_stages = [str(stage) for stage in arrays["point_stages"]] if "point_stages" in arrays else None
    for i in range(len(run.names)):
        for stage in STAGES:
            if i > 0 and f"map_i0_{stage}_{i}" in arrays:
                out[f"{stage}_{i}_0"] = np.asarray(arrays[f"map_i0_{stage}_{i}"], dtype=np.int64)
                out[f"{stage}_0_{i}"] = np.asarray(arrays[f"map_0i_{stage}_{i}"], dtype=np.int64)
        for key in ("roi_mask", "roi_function", "covered"):
            if f"{key}_{i}" in arrays:
                out[f"{key}_{i}"] = arrays[f"{key}_{i}"]
        stage = point_stages[i] if point_stages else None  # each target's point map is of its own stage
        if stage and i > 0 and f"point_face_{i}" in arrays and f"{stage}_{i}_0" in out:
            out[f"pointface_{stage}_{i}_0"] = np.asarray(arrays[f"point_face_{i}"], dtype=np.int64)
            out[f"pointbary_{stage}_{i}_0"] = np.asarray(arrays[f"point_bary_{i}"], dtype=np.float64)
    if run.reference_triangles is not None:
        out["triangles_0"] = np.asarray(run.reference_triangles, dtype=np.int64)
        if run.reference_triangle_face is not None:
            out["triangle_face_0"] = np.asarray(run.reference_triangle_face, dtype=np.int64)
    folder = os.path.dirname(path)
    if folder:
        os.makedirs(folder, exist_ok=True)
    try:
        with open(path, "wb") as fh:  # a file object: numpy adds no .npz suffix
            np.savez_compressed(fh, **out)
    except OSError as exc:
        raise RoifmapError(f"cannot write {path}: {exc}") from exc
    return path


def load_maps(path: str, reference, targets, *, stage: str = "auto") -> LoadedMaps:
    """Read a maps.npz file (export_maps' or the command line's) for `reference` and `targets` and check that it
    fits them: target k is the shape of its name in the file's `names`, else shape k + 1 (the command line's order:
    reference first, then the instances as given). stage: one of the stages, or "auto" (the latest the file
    holds). RoifmapError naming the object and the problem when a map does not fit a mesh's vertex count, or the
    file holds no map for it. The result is kept for loaded_maps() (Transfer More's "Loaded file") and returned."""
    global _LOADED
    require_mesh(reference, "reference")
    path = _file_path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise RoifmapError(f"{os.path.basename(path)}: cannot read maps ({exc})") from exc
    found = {}
    for key in arrays:
        if (m := _MAP_KEY.fullmatch(key)) is not None and int(m[3]) == 0 and int(m[2]) > 0:
            found.setdefault(m[1], set()).add(int(m[2]))
    if not found:
        raise RoifmapError(f"{os.path.basename(path)}: no vertex maps <stage>_<i>_0 in the file: not a maps.npz")
    if stage == "auto":
        stage = next(s for s in reversed(STAGES) if s in found)
    elif stage not in found:
        raise RoifmapError(f"{os.path.basename(path)}: no {stage} maps in the file (it has {', '.join(sorted(found))})")
    names = [str(n) for n in arrays["names"]] if "names" in arrays else None
    n_ref = len(reference.data.vertices)
    ref_len = len(arrays["roi_mask_0"]) if "roi_mask_0" in arrays else None
    if ref_len is None:
        back = [f"{stage}_0_{i}" for i in sorted(found[stage]) if f"{stage}_0_{i}" in arrays]
        ref_len = len(arrays[back[0]]) if back else None
    if ref_len is not None and ref_len != n_ref:
        raise RoifmapError(
            f"{reference.name}: the file's reference (shape 0) has {ref_len} vertices, the mesh has {n_ref}"
        )
    triangles = arrays.get("triangles_0")
    if triangles is not None and (
        triangles.ndim != 2 or triangles.shape[1] != 3 or triangles.max(initial=0) >= n_ref
    ):
        raise RoifmapError(f"{reference.name}: the file's reference triangles do not fit its {n_ref} vertices")
    triangle_face = arrays.get("triangle_face_0")
    if triangle_face is not None and (
        triangles is None
        or len(triangle_face) != len(triangles)
        or triangle_face.max(initial=0) >= len(reference.data.polygons)
    ):
        triangle_face = None  # the polygons changed: face data fall back to the matched vertices' faces
    links, warnings = {}, []
    for k, obj in enumerate(t for t in targets if t is not None):
        require_mesh(obj, "target")
        if names is not None and obj.name in names[1:]:
            i = names.index(obj.name)
        else:
            i = k + 1
            if names is not None:
                known = names[i] if i < len(names) else "?"
                warnings.append(f"{obj.name}: not named in the file; taken as its shape {i} ({known})")
        key = f"{stage}_{i}_0"
        if key not in arrays:
            raise RoifmapError(
                f"{obj.name}: the file has no map {key} for shape {i} (it has {len(found[stage])} targets)"
            )
        match = np.asarray(arrays[key])
        n = len(obj.data.vertices)
        if match.ndim != 1 or len(match) != n:
            raise RoifmapError(f"{obj.name}: the file's map {key} has {len(match)} entries, the mesh has {n} vertices")
        if len(match) and (match.min() < 0 or match.max() >= n_ref):
            raise RoifmapError(
                f"{obj.name}: the file's map {key} points to reference vertex {int(match.max())}, but {reference.name} "
                f"has {n_ref} vertices"
            )
        link = MapLink(match=match.astype(np.int64))
        faces, bary = arrays.get(f"pointface_{stage}_{i}_0"), arrays.get(f"pointbary_{stage}_{i}_0")
        if faces is not None and bary is not None and triangles is not None:
            if len(faces) != n or bary.shape != (n, 3) or not 0 <= faces.min(initial=0) <= faces.max(initial=0) < len(
                triangles
            ):
                raise RoifmapError(f"{obj.name}: the file's point map pointface_{stage}_{i}_0 does not fit the mesh")
            link.faces, link.bary = faces.astype(np.int64), bary.astype(np.float64)
            link.triangles, link.triangle_face = triangles.astype(np.int64), triangle_face
        links[obj.name] = link
    if not links:
        raise RoifmapError("no target meshes to load maps for")
    _LOADED = LoadedMaps(path, stage, reference.name, n_ref, links, warnings)
    return _LOADED
