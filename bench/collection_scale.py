"""Bench: a whole collection end to end (core.refine_collection, spectra and the roi vertex maps the add-on
writes included): wall time, peak memory
and how steadily progress is reported.

A generated collection (`core.synthetic.make_collection`: a reference and deformed, remeshed, moved
instances; `--partial` cuts them) with an ROI ball around the reference's left arm tip. The collection is
generated in the parent and handed to a child process that only runs `refine_collection`, so the child's
peak resident memory (`getrusage(RUSAGE_CHILDREN).ru_maxrss`, interpreter and imports included) is the
memory figure. The child reports every progress call; the longest gap between two calls is the
"progress throughout" figure. Targets (issues 4, 6 and 12): 10 full shapes of ~5k vertices in < 60 s; of ~50k
vertices in < 3 min with a peak < 4 GB; of ~200k vertices in < 10 min with a peak < 8 GB and no gap between
progress calls over 10 s. The load average is recorded at start and end (rerun when it exceeds 1 at start).
Figures are printed, not asserted.

    .venv/bin/python bench/collection_scale.py [--shapes 10] [--vertices 5000] [--partial] [--json out.json]
"""

import argparse
import json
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
from core.synthetic import ball_roi_faces, make_collection  # noqa: E402

# vertices -> (seconds, bytes, longest progress gap in seconds)
TARGETS = {5000: (60.0, None, None), 50000: (180.0, 4 * 2**30, None), 200000: (600.0, 8 * 2**30, 10.0)}


def _worker(collection_path, partial, result_path):
    """Child process: refine the saved collection; progress lines and the result summary on stdout."""
    with np.load(collection_path) as data:
        n = int(data["n"])
        shapes = [(data[f"v{i}"], data[f"f{i}"]) for i in range(n)]
        roi = data["roi"]
    start = time.perf_counter()

    def progress(fraction, message):
        print(json.dumps({"t": time.perf_counter() - start, "fraction": fraction, "message": message}), flush=True)

    result = refine_collection(shapes, roi, partial=partial, progress=progress)
    # vertex maps are computed on request: the time includes those the add-on writes (the roi stage, both
    # directions between the reference and every instance), read as the command line reads them (core.cli:
    # CollectionResult.vertex_maps), with a progress call before each map
    def map_progress(done, total, label):
        progress(1.0, f"vertex map {done + 1} of {total}: {label}")

    requests = [(i, j, "roi") for k in range(1, n) for i, j in ((k, 0), (0, k))]
    maps = {f"roi_{i}_{j}": p2p for (i, j, _), p2p in result.vertex_maps(requests, progress=map_progress)}
    seconds = time.perf_counter() - start
    np.savez(result_path, **maps)
    print(json.dumps({"seconds": seconds, "timings": result.diagnostics["timings"],
                      "warnings": result.diagnostics["warnings"]}))


def run(n_shapes, n_vertices, partial, seed):
    load_start = os.getloadavg()
    t = time.perf_counter()
    coll = make_collection(n_shapes, n_vertices, seed=seed, partial=partial)
    generate_seconds = time.perf_counter() - t
    ref = coll.shapes[0]
    roi = ball_roi_faces(ref.vertices, ref.faces, ref.landmarks["arm_l"], 0.08)
    with tempfile.TemporaryDirectory(prefix="roifmap-collection-") as tmp:
        data_path, result_path = Path(tmp) / "collection.npz", Path(tmp) / "maps.npz"
        arrays = {"n": n_shapes, "roi": roi}
        for i, s in enumerate(coll.shapes):
            arrays[f"v{i}"], arrays[f"f{i}"] = s.vertices, s.faces
        np.savez(data_path, **arrays)
        t = time.perf_counter()
        child = subprocess.run(
            [sys.executable, __file__, "--worker", str(data_path), str(int(partial)), str(result_path)],
            capture_output=True, text=True, check=False,
        )
        child_seconds = time.perf_counter() - t
        if child.returncode != 0:
            raise RuntimeError(f"collection child process failed ({child.returncode}):\n{child.stderr}")
        peak_bytes = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024
        lines = [json.loads(line) for line in child.stdout.strip().splitlines()]
    calls, summary = lines[:-1], lines[-1]
    times = [0.0] + [c["t"] for c in calls] + [summary["seconds"]]
    gaps = np.diff(times)
    worst = int(np.argmax(gaps))
    return {
        "n_shapes": n_shapes,
        "vertices": [len(s.vertices) for s in coll.shapes],
        "partial": partial,
        "seed": seed,
        "generate_seconds": generate_seconds,
        "seconds": summary["seconds"],
        "child_wall_seconds": child_seconds,
        "stage_seconds": summary["timings"],
        "peak_rss_bytes": int(peak_bytes),
        "progress_calls": len(calls),
        "longest_progress_gap_seconds": float(gaps[worst]),
        "longest_gap_after": calls[worst - 1]["message"] if worst > 0 else "start",
        "warnings": summary["warnings"],
        "load_average_start": list(load_start),
        "load_average_end": list(os.getloadavg()),
    }


def main(argv=None):
    if argv is None:
        argv = sys.argv[1:]
    if argv[:1] == ["--worker"]:
        _worker(argv[1], bool(int(argv[2])), argv[3])
        return 0
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", type=int, default=10)
    parser.add_argument("--vertices", type=int, default=5000, help="vertices of the reference (instances +-20 %%)")
    parser.add_argument("--partial", action="store_true", help="cut the instances by planes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)

    fig = run(args.shapes, args.vertices, args.partial, args.seed)
    kind = "partial" if args.partial else "full"
    print(f"collection: {fig['n_shapes']} generated {kind} shapes, {min(fig['vertices'])}-{max(fig['vertices'])} "
          f"vertices (generated in {fig['generate_seconds']:.1f} s, not counted)")
    print(f"refine_collection end to end: {fig['seconds']:.1f} s; stages: "
          + ", ".join(f"{k} {v:.1f}" for k, v in fig["stage_seconds"].items()))
    print(f"peak memory of the child (ru_maxrss): {fig['peak_rss_bytes'] / 2**20:.0f} MiB")
    print(f"progress: {fig['progress_calls']} calls, longest gap {fig['longest_progress_gap_seconds']:.1f} s "
          f"(after '{fig['longest_gap_after']}')")
    print("load average at start / end: " + " ".join(f"{x:.2f}" for x in fig["load_average_start"]) + " / "
          + " ".join(f"{x:.2f}" for x in fig["load_average_end"]))
    target_seconds, target_bytes, target_gap = TARGETS.get(args.vertices, (None, None, None))
    if target_seconds is not None and not args.partial and args.shapes == 10:
        print(f"target time < {target_seconds:.0f} s: {'PASS' if fig['seconds'] < target_seconds else 'FAIL'}")
        if target_bytes is not None:
            ok = fig["peak_rss_bytes"] < target_bytes
            print(f"target memory < {target_bytes / 2**30:.0f} GiB: {'PASS' if ok else 'FAIL'}")
        if target_gap is not None:
            ok = fig["longest_progress_gap_seconds"] <= target_gap
            print(f"target progress gap <= {target_gap:.0f} s: {'PASS' if ok else 'FAIL'}")
    if fig["warnings"]:
        print("warnings:\n  " + "\n  ".join(fig["warnings"]))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(fig, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
