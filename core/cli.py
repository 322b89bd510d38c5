"""Command line for researchers without Blender: ``python -m core REFERENCE INSTANCE... --roi-faces FILE``.

Reads OFF/PLY/OBJ meshes (with trimesh, an optional dependency of this command only; vertex order is kept),
the ROI as face indices or a per-vertex 0/1 mask on the reference, optional initial vertex maps, runs
core.refine_collection and writes ``maps.npz`` (every stage's vertex maps on the network's edges and
between the reference and every shape, the ROI masks and functions) and ``summary.json`` (inputs,
parameters, library versions, diagnostics). Vertex ids in all files are 0-based.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

from . import __version__
from .collection import STAGES, Cancelled, refine_collection
from .settings import Settings


class CliError(ValueError):
    """A bad command-line input; the message names the file and the problem."""


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (N, 3) float64, triangles (F, 3) int64) of an OFF/PLY/OBJ file, in the file's vertex order."""
    try:
        import trimesh
    except ImportError as exc:
        raise CliError("reading meshes needs trimesh: pip install trimesh") from exc
    try:
        mesh = trimesh.load(path, process=False, force="mesh")
    except (OSError, ValueError, KeyError, IndexError) as exc:
        raise CliError(f"{path}: cannot read a mesh ({exc})") from exc
    vertices, faces = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise CliError(f"{path}: no triangles found")
    return vertices, faces


def read_ids(path: Path, what: str) -> np.ndarray:
    """Integers from a text file (whitespace separated) or a .npy file."""
    try:
        values = np.load(path) if path.suffix == ".npy" else np.loadtxt(path, dtype=np.float64, ndmin=1)
    except (OSError, ValueError) as exc:
        raise CliError(f"{path}: cannot read {what} ({exc})") from exc
    values = np.asarray(values).ravel()
    if values.size and not np.all(values == np.round(values)):
        raise CliError(f"{path}: {what} must be integers")
    return values.astype(np.int64)


def roi_faces_from_mask(mask: np.ndarray, n_vertices: int, faces: np.ndarray, path: Path) -> np.ndarray:
    """Faces whose three vertices are all in the per-vertex mask (n_vertices entries)."""
    if len(mask) != n_vertices:
        raise CliError(f"{path}: the ROI mask has {len(mask)} entries, the reference has {n_vertices} vertices")
    if not np.isin(mask, (0, 1)).all():
        raise CliError(f"{path}: the ROI mask must hold 0 or 1 per vertex")
    return np.flatnonzero(mask.astype(bool)[faces].all(axis=1))


def parse_settings(pairs: list[str]) -> Settings:
    """Settings from ``name=value`` strings, each value parsed with the field's type."""
    types = {f.name: f.type for f in dataclasses.fields(Settings)}
    values = {}
    for pair in pairs:
        name, sep, text = pair.partition("=")
        if not sep or name not in types:
            raise CliError(f"--set {pair!r}: expected name=value with a name among {sorted(types)}")
        kind = types[name]
        try:
            if "int" in kind and "None" in kind and text.lower() == "none":
                values[name] = None
            elif kind.startswith("int"):
                values[name] = int(text)
            elif kind == "float":
                values[name] = float(text)
            elif kind == "str":
                values[name] = text
            else:
                raise CliError(f"--set {name}: this parameter cannot be set from the command line")
        except ValueError as exc:
            raise CliError(f"--set {pair!r}: {exc}") from exc
    try:
        return Settings(**values)
    except ValueError as exc:
        raise CliError(str(exc)) from exc


def _versions() -> dict:
    import robust_laplacian
    import scipy

    return {
        "roifmap_core": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "robust_laplacian": getattr(robust_laplacian, "__version__", "unknown"),
    }


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m core", description=__doc__.splitlines()[0])
    parser.add_argument("reference", type=Path, help="mesh of the reference (shape 0), full")
    parser.add_argument("instances", type=Path, nargs="+", help="meshes of the other shapes (1, 2, ...)")
    roi = parser.add_mutually_exclusive_group(required=True)
    roi.add_argument("--roi-faces", type=Path, help="text/.npy file of 0-based face ids on the reference")
    roi.add_argument("--roi-mask", type=Path, help="text/.npy file of one 0/1 per reference vertex")
    parser.add_argument("--partial", action="store_true", help="the instances are partial scans (same units)")
    parser.add_argument(
        "--initial-map",
        nargs=3,
        action="append",
        metavar=("I", "J", "FILE"),
        help="a vertex map from shape I to shape J (one 0-based id on J per vertex of I); repeat per edge. "
        "The given edges define the network.",
    )
    parser.add_argument("--set", dest="settings", action="append", default=[], metavar="NAME=VALUE",
                        help="override a core.Settings parameter, e.g. --set cclb_m=20")
    parser.add_argument("--out", type=Path, default=Path("roifmap_out"), help="output folder (created)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    return parser


def run(args: argparse.Namespace) -> dict:
    """Run the command described by parsed arguments; returns the summary written to summary.json."""
    settings = parse_settings(args.settings)
    paths = [args.reference, *args.instances]
    shapes = [read_mesh(p) for p in paths]
    names = [p.stem for p in paths]
    if args.roi_faces is not None:
        roi_faces = read_ids(args.roi_faces, "ROI face ids")
    else:
        mask = read_ids(args.roi_mask, "the ROI mask")
        roi_faces = roi_faces_from_mask(mask, len(shapes[0][0]), shapes[0][1], args.roi_mask)
    initial = None
    if args.initial_map:
        initial = {}
        for i, j, file in args.initial_map:
            try:
                key = (int(i), int(j))
            except ValueError as exc:
                raise CliError(f"--initial-map {i} {j}: I and J must be shape indices") from exc
            initial[key] = read_ids(Path(file), f"the vertex map {i} -> {j}")

    def progress(fraction, message):
        if not args.quiet:
            print(f"[{100 * fraction:5.1f}%] {message}", file=sys.stderr, flush=True)

    start = time.perf_counter()
    result = refine_collection(shapes, roi_faces, partial=args.partial, initial_maps=initial, settings=settings,
                               progress=progress, names=names)
    elapsed = time.perf_counter() - start

    n = len(shapes)
    pairs = sorted(set(result.edges) | {(i, 0) for i in range(1, n)} | {(0, i) for i in range(1, n)})
    arrays = {f"{stage}_{i}_{j}": result.vertex_map(i, j, stage) for stage in STAGES for i, j in pairs}
    for i in range(n):
        arrays[f"roi_mask_{i}"] = result.roi_mask(i)
        arrays[f"roi_function_{i}"] = result.roi_function(i)
        covered = result.covered(i)
        if covered is not None:
            arrays[f"covered_{i}"] = covered
    args.out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out / "maps.npz", **arrays)
    summary = {
        "inputs": {"shapes": [str(p) for p in paths], "vertices": [len(v) for v, _ in shapes],
                   "roi_faces": int(len(roi_faces)), "partial": args.partial,
                   "initial_maps": sorted(f"{i}->{j}" for i, j in (initial or {}))},
        "outputs": {"maps.npz": "keys <stage>_<i>_<j> (vertex map i -> j, (N_i,) ids on j), roi_mask_<i>, "
                                "roi_function_<i>, covered_<i> (partial: reference vertices covered by i)",
                    "pairs": [f"{i}->{j}" for i, j in pairs], "stages": list(STAGES)},
        "seconds": elapsed,
        "versions": _versions(),
        "diagnostics": result.diagnostics,
    }
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1, default=_json_default))
    return summary


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        summary = run(args)
    except Cancelled:
        print("cancelled", file=sys.stderr)
        return 130
    except ValueError as exc:  # MeshError, RoiError, CliError and bad settings: the message says what and where
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out / 'maps.npz'} and {args.out / 'summary.json'} ({summary['seconds']:.1f} s)")
    return 0
