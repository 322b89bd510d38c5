"""Command line for researchers without Blender: ``python -m core REFERENCE INSTANCE... --roi-faces FILE``.

Reads OFF/PLY/OBJ meshes (with trimesh, an optional dependency of this command only; vertex order is kept),
the ROI as face indices or a per-vertex 0/1 mask on the reference, optional initial vertex maps, runs
core.refine_collection and writes ``maps.npz`` (by default every stage's vertex maps on the network's edges
and between the reference and every shape, the ROI masks and functions; ``--stages`` and ``--pairs`` choose)
and ``summary.json`` (inputs, parameters, library versions, diagnostics). Vertex ids in all files are 0-based.
With ``--dask ADDRESS`` the per-shape, per-edge and per-map tasks run on a Dask cluster (core.dask_runner);
the maps are the same.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import platform
import sys
import time
import zipfile
from pathlib import Path

import numpy as np

from . import __version__
from .collection import STAGES, Cancelled, refine_collection
from .executor import InProcess, Task
from .settings import Settings

PAIRS = ("network", "reference", "all")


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
    parser.add_argument(
        "--landmarks",
        nargs=2,
        action="append",
        metavar=("I", "FILE"),
        help="corresponding vertices of the reference and shape I (a full shape or a partial scan): a text/.npy file "
        "of two integer columns, reference vertex and its partner on I; repeat per shape. They steer that pair's fit "
        "(a mirrored shape needs them) and keep their partners at every stage.",
    )
    parser.add_argument("--set", dest="settings", action="append", default=[], metavar="NAME=VALUE",
                        help="override a core.Settings parameter, e.g. --set cclb_m=20")
    parser.add_argument("--stages", default=",".join(STAGES), metavar="S[,S...]",
                        help=f"the stages whose maps maps.npz holds, among {','.join(STAGES)} (default: all)")
    parser.add_argument("--pairs", choices=PAIRS, default="network",
                        help="the pairs whose maps maps.npz holds: the network's edges and the pairs with the "
                        "reference (network, default), the pairs with the reference only (reference), or every "
                        "ordered pair (all; the initial and pairwise stages answer only the first two kinds)")
    parser.add_argument("--dask", metavar="ADDRESS",
                        help="run the per-shape, per-edge and per-map tasks on a Dask cluster: a scheduler address "
                        "(tcp://host:8786) or local:N for N local worker processes (needs dask[distributed])")
    parser.add_argument("--out", type=Path, default=Path("roifmap_out"), help="output folder (created)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    return parser


def run(args: argparse.Namespace) -> dict:
    """Run the command described by parsed arguments; returns the summary written to summary.json."""
    settings = parse_settings(args.settings)
    stages = parse_stages(args.stages)
    if args.dask is None:
        return _run(args, settings, stages, InProcess(), None)
    try:
        from distributed import get_task_stream

        from .dask_runner import DaskRunner, connect, task_placements
    except ImportError as exc:
        raise CliError("--dask needs Dask: pip install 'dask[distributed]'") from exc
    client, cluster = connect(args.dask)
    try:
        with get_task_stream(client) as stream:
            summary = _run(args, settings, stages, DaskRunner(client), client)
        summary["dask"] = {"address": args.dask, "workers": sorted(client.scheduler_info()["workers"]),
                           "tasks": task_placements(stream.data)}
        _write_summary(args.out, summary)
        return summary
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def parse_stages(text: str) -> list[str]:
    stages = [s.strip() for s in text.split(",") if s.strip()]
    unknown = [s for s in stages if s not in STAGES]
    if unknown or not stages:
        raise CliError(f"--stages {text!r}: expected a comma-separated list among {', '.join(STAGES)}")
    return [s for s in STAGES if s in stages]


def _run(args, settings: Settings, stages: list[str], runner, client) -> dict:
    paths = [args.reference, *args.instances]
    names = [p.stem for p in paths]
    # each mesh is read where its first task runs (a worker of the cluster, or here)
    meshes = runner.run([Task(read_mesh, (p,), f"mesh-{i}", f"reading {p.name}") for i, p in enumerate(paths)])
    (reference,) = runner.fetch(meshes[:1])
    vertex_counts = runner.fetch(runner.run([Task(_vertex_count, (m,), f"count-{i}", f"size of {names[i]}")
                                             for i, m in enumerate(meshes)]))
    if args.roi_faces is not None:
        roi_faces = read_ids(args.roi_faces, "ROI face ids")
    else:
        mask = read_ids(args.roi_mask, "the ROI mask")
        roi_faces = roi_faces_from_mask(mask, len(reference[0]), reference[1], args.roi_mask)
    initial = None
    if args.initial_map:
        initial = {}
        for i, j, file in args.initial_map:
            try:
                key = (int(i), int(j))
            except ValueError as exc:
                raise CliError(f"--initial-map {i} {j}: I and J must be shape indices") from exc
            initial[key] = read_ids(Path(file), f"the vertex map {i} -> {j}")

    landmarks = {}
    for i, file in args.landmarks or []:
        try:
            key = (0, int(i))
        except ValueError as exc:
            raise CliError(f"--landmarks {i}: I must be a shape index") from exc
        pairs = read_ids(Path(file), "landmark pairs")
        if pairs.size % 2:
            raise CliError(f"{file}: landmark pairs need two columns (reference vertex, vertex on shape {i})")
        pairs = pairs.reshape(-1, 2)
        landmarks[key] = (pairs[:, 0], pairs[:, 1])

    def progress(fraction, message):
        if not args.quiet:
            print(f"[{100 * fraction:5.1f}%] {message}", file=sys.stderr, flush=True)

    start = time.perf_counter()
    result = refine_collection(meshes, roi_faces, partial=args.partial, initial_maps=initial,
                               settings=settings, progress=progress, names=names, runner=runner,
                               landmarks=landmarks or None)
    requests = [(i, j, stage) for stage in stages for i, j in output_pairs(result, args.pairs)
                if stage in ("groupwise", "roi") or args.pairs != "all" or (i, j) in result.edges or 0 in (i, j)]

    def recovered(done, total, label):
        if not args.quiet:
            print(f"[maps {done}/{total}] {label}", file=sys.stderr, flush=True)

    args.out.mkdir(parents=True, exist_ok=True)
    items = ((f"{stage}_{i}_{j}", p2p) for (i, j, stage), p2p in result.vertex_maps(requests, runner, recovered))
    refined = [i for i in range(len(paths)) if i not in result.failed]
    extra = []
    for i in refined:
        extra += [(f"roi_mask_{i}", result.roi_mask(i)), (f"roi_function_{i}", result.roi_function(i))]
        covered = result.covered(i)
        if covered is not None:
            extra.append((f"covered_{i}", covered))
    write_npz(args.out / "maps.npz", itertools.chain(items, extra))
    elapsed = time.perf_counter() - start
    summary = {
        "inputs": {"shapes": [str(p) for p in paths], "vertices": vertex_counts,
                   "roi_faces": int(len(roi_faces)), "partial": args.partial,
                   "initial_maps": sorted(f"{i}->{j}" for i, j in (initial or {})),
                   "landmarks": {str(i): len(ids) for (_, i), (ids, _) in landmarks.items()}},
        "outputs": {"maps.npz": "keys <stage>_<i>_<j> (vertex map i -> j, (N_i,) ids on j), roi_mask_<i>, "
                                "roi_function_<i>, covered_<i> (partial: reference vertices covered by i)",
                    "pairs": sorted({f"{i}->{j}" for i, j, _ in requests}), "stages": stages},
        "seconds": elapsed,
        "versions": _versions(),
        "diagnostics": result.diagnostics,
    }
    _write_summary(args.out, summary)
    return summary


def output_pairs(result, which: str) -> list[tuple[int, int]]:
    """The (i, j) pairs of refined shapes whose maps are written (``--pairs``)."""
    n, failed = result.n_shapes, result.failed
    shapes = [i for i in range(n) if i not in failed]
    with_reference = {(i, 0) for i in shapes[1:]} | {(0, i) for i in shapes[1:]}
    if which == "reference":
        return sorted(with_reference)
    if which == "all":
        return [(i, j) for i in shapes for j in shapes if i != j]
    return sorted(set(result.edges) | with_reference)


def write_npz(path: Path, items) -> None:
    """An .npz file (np.load reads it) written one (name, array) item at a time, so that only one dense map
    is held at once."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, allowZip64=True) as archive:
        for name, array in items:
            with archive.open(f"{name}.npy", "w", force_zip64=True) as file:
                np.lib.format.write_array(file, np.asanyarray(array), allow_pickle=False)


def _vertex_count(mesh) -> int:
    return len(mesh[0])


def _write_summary(out: Path, summary: dict) -> None:
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=_json_default))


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
