"""Bench: a collection on a local Dask cluster against the same collection in process (issue 14).

A generated collection (`core.synthetic.make_collection`, default 60 full shapes of ~5k vertices) with an ROI
ball around the reference's left arm tip, refined twice, each run in a child process of its own:
  in process   refine_collection with its default runner, at the machine's default BLAS threading;
  local:N      the same with core.dask_runner.DaskRunner on the command line's --dask local:N (a
               LocalCluster of N single-threaded worker processes).
Each run ends with the roi vertex maps the add-on writes (the reference <-> every instance, both ways;
result.vertex_maps, tasks on the cluster). Figures: wall time per stage (the result's timings, plus the
maps), peak resident memory per process (client and each worker), the load average at the start and the
end, and from the cluster's task stream the mean compute time of each kind of task, from which a 500-shape,
50-worker run is projected (see bench/README.md). Targets: on local:2 the per-shape (spectra) and per-edge
(pairwise) stages at most 0.8 x their in-process time, the whole run at most 1.0 x. The two runs' maps are
compared too (equal only when BLAS runs single-threaded on both sides, so not a target here).

    .venv/bin/python bench/collection_dask.py [--shapes 60] [--vertices 5000] [--workers 2] [--json out.json]
"""

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))

from core import refine_collection  # noqa: E402
from core.network import network_edges  # noqa: E402
from core.synthetic import ball_roi_faces, make_collection  # noqa: E402

PROJECT_SHAPES, PROJECT_WORKERS = 500, 50


def _child(collection_path: str, workers: int, result_path: str) -> None:
    """Refine the saved collection in process (workers 0) or on a LocalCluster; figures as JSON on stdout."""
    with np.load(collection_path) as data:
        n = int(data["n"])
        shapes = [(data[f"v{i}"], data[f"f{i}"]) for i in range(n)]
        roi = data["roi"]
    requests = [(i, j, "roi") for k in range(1, n) for i, j in ((k, 0), (0, k))]
    figures = {}
    if workers == 0:
        start = time.perf_counter()
        result = refine_collection(shapes, roi)
        t = time.perf_counter()
        maps = dict(result.vertex_maps(requests))
    else:
        from distributed import get_task_stream

        from core.dask_runner import DaskRunner, connect

        client, cluster = connect(f"local:{workers}")
        runner = DaskRunner(client)
        with get_task_stream(client) as stream:
            start = time.perf_counter()
            result = refine_collection(shapes, roi, runner=runner)
            t = time.perf_counter()
            maps = dict(result.vertex_maps(requests, runner))
        figures["task_seconds"] = _task_seconds(stream.data)
        figures["worker_peak_rss_bytes"] = sorted(client.run(_peak_rss).values())
        client.close()
        cluster.close()
    end = time.perf_counter()
    figures["timings"] = {**result.diagnostics["timings"], "maps": end - t}
    figures["seconds"] = end - start
    figures["client_peak_rss_bytes"] = _peak_rss()
    np.savez(result_path, **{f"{i}_{j}": p2p for (i, j, _), p2p in maps.items()})
    print(json.dumps(figures))


def _peak_rss() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def _task_seconds(stream: list[dict]) -> dict:
    """{task kind: [count, mean compute seconds]} from the task stream's records."""
    from core.dask_runner import task_placements

    out = {}
    for record in stream:
        kind = next(iter(task_placements([record])))
        compute = sum(s["stop"] - s["start"] for s in record["startstops"] if s["action"] == "compute")
        count, total = out.get(kind, (0, 0.0))
        out[kind] = (count + 1, total + compute)
    return {kind: [count, total / count] for kind, (count, total) in out.items()}


def _run_child(data_path: Path, workers: int, result_path: Path) -> dict:
    child = subprocess.run([sys.executable, __file__, "--child", str(data_path), str(workers), str(result_path)],
                           capture_output=True, text=True, check=False)
    if child.returncode != 0:
        raise RuntimeError(f"child ({workers} workers) failed ({child.returncode}):\n{child.stderr[-4000:]}")
    return json.loads(child.stdout.strip().splitlines()[-1])


def projection(task_seconds: dict, global_seconds: float) -> dict:
    """Seconds of a PROJECT_SHAPES-shape run on PROJECT_WORKERS workers from the measured mean task costs:
    each kind of task in waves of PROJECT_WORKERS, the global step (cclb) as measured by bench/cclb_scale.py
    at 500 shapes (given), transfers left out."""
    n = PROJECT_SHAPES
    counts = {"shape": n, "ready": n, "edge": len({(min(e), max(e)) for e in network_edges(n)}), "lmh": n,
              "embedding-roi": n, "map-roi": 2 * (n - 1)}
    out = {kind: math.ceil(count / PROJECT_WORKERS) * task_seconds[kind][1] for kind, count in counts.items()
           if kind in task_seconds}
    out["global (cclb)"] = global_seconds
    out["total"] = sum(out.values())
    return out


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:
        _child(argv[1], int(argv[2]), argv[3])
        return 0
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", type=int, default=60)
    parser.add_argument("--vertices", type=int, default=5000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--global-500", type=float, default=None,
                        help="seconds of the global step at 500 shapes (bench/cclb_scale.py) for the projection")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)

    load_start = os.getloadavg()
    t = time.perf_counter()
    coll = make_collection(args.shapes, args.vertices, seed=args.seed)
    generate_seconds = time.perf_counter() - t
    ref = coll.shapes[0]
    roi = ball_roi_faces(ref.vertices, ref.faces, ref.landmarks["arm_l"], 0.08)
    with tempfile.TemporaryDirectory(prefix="roifmap-dask-") as tmp:
        data_path = Path(tmp) / "collection.npz"
        arrays = {"n": args.shapes, "roi": roi}
        for i, s in enumerate(coll.shapes):
            arrays[f"v{i}"], arrays[f"f{i}"] = s.vertices, s.faces
        np.savez(data_path, **arrays)
        inproc = _run_child(data_path, 0, Path(tmp) / "inproc.npz")
        dask = _run_child(data_path, args.workers, Path(tmp) / "dask.npz")
        with np.load(Path(tmp) / "inproc.npz") as a, np.load(Path(tmp) / "dask.npz") as b:
            equal_rows = float(np.mean([np.mean(a[k] == b[k]) for k in a.files]))
    load_end = os.getloadavg()

    ratios = {stage: dask["timings"][stage] / inproc["timings"][stage] for stage in inproc["timings"]}
    ratios["whole run"] = dask["seconds"] / inproc["seconds"]
    fig = {"n_shapes": args.shapes, "vertices": [len(s.vertices) for s in coll.shapes], "workers": args.workers,
           "generate_seconds": generate_seconds, "load_average_start": load_start, "load_average_end": load_end,
           "in_process": inproc, "dask": dask, "ratios": ratios, "equal_map_rows": equal_rows}
    print(f"collection: {args.shapes} generated shapes, {min(fig['vertices'])}-{max(fig['vertices'])} vertices; "
          f"load average at start {load_start[0]:.2f}, at end {load_end[0]:.2f}")
    print(f"{'stage':14s} {'in process':>11s} {f'local:{args.workers}':>9s} {'ratio':>6s}")
    for stage, ratio in ratios.items():
        a = inproc["seconds"] if stage == "whole run" else inproc["timings"][stage]
        b = dask["seconds"] if stage == "whole run" else dask["timings"][stage]
        print(f"{stage:14s} {a:10.1f}s {b:8.1f}s {ratio:6.2f}")
    print(f"peak memory: in process {inproc['client_peak_rss_bytes'] / 2**20:.0f} MiB; on the cluster client "
          f"{dask['client_peak_rss_bytes'] / 2**20:.0f} MiB, workers "
          + ", ".join(f"{b / 2**20:.0f}" for b in dask["worker_peak_rss_bytes"]) + " MiB")
    print(f"maps equal on {100 * equal_rows:.2f} % of rows (BLAS threads differ between the runs)")
    print("mean compute per task: " + ", ".join(f"{k} {c} x {s:.2f} s" for k, (c, s) in dask["task_seconds"].items()))
    for stage, limit in (("spectra", 0.8), ("pairwise", 0.8), ("whole run", 1.0)):
        print(f"target {stage} <= {limit} x in process: {'PASS' if ratios[stage] <= limit else 'FAIL'} "
              f"({ratios[stage]:.2f})")
    if args.global_500 is not None:
        fig["projection_500_on_50"] = projection(dask["task_seconds"], args.global_500)
        print(f"projection, {PROJECT_SHAPES} shapes on {PROJECT_WORKERS} workers (transfers left out): "
              + ", ".join(f"{k} {v:.0f} s" for k, v in fig["projection_500_on_50"].items()))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(fig, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
