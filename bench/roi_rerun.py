"""Bench: an ROI iteration in the add-on (issue 15 item 1): a rerun with another ROI against the first run.

On the demo collection (`core.synthetic.make_collection(5, 2500, seed=0, partial=True)`, as `scripts/demo.py`),
through the add-on loaded from the working tree into the bpy module with an empty, isolated user folder (so the
spectra and pairwise caches start empty), three blocking runs of Refine and transfer (the operator, as in
background Blender):
  first  : ROI A (the ball of 10 % of the area around the left arm's tip), every cache empty;
  rerun  : the ROI set to B (around the head) and run again: the pairwise and groupwise stages read the caches;
  fresh  : ROI B again with every cache emptied (disk and memory): what the rerun must equal.
Printed and written (`--json`): each run's seconds, rerun / first (target <= 0.40), whether every array of the
rerun's result (every stage's vertex maps, the point maps, the ROI transfer) equals the fresh run's, and each
target's pairwise edges and groupwise stage as the run records mark them (target: every edge "cached"), with the
load average at start and end.

    .venv/bin/python bench/roi_rerun.py [--json out/roi_rerun.json]
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "scripts"))

TARGET_RATIO = 0.40


def _set_roi(bpy, demo, obj, faces) -> None:
    demo.select_in_edit_mode(bpy, obj, faces)
    bpy.ops.roifmap.set_roi_from_selection()
    bpy.ops.object.mode_set(mode="OBJECT")


def _run(bpy, api) -> tuple[float, dict]:
    t = time.perf_counter()
    result = bpy.ops.roifmap.refine_and_transfer("INVOKE_DEFAULT")  # background Blender: the blocking execute()
    seconds = time.perf_counter() - t
    if result != {"FINISHED"}:
        raise SystemExit(f"roi_rerun: Refine and transfer returned {result}")
    return seconds, dict(api.last_result().arrays)


def _records(bpy, names: list[str]) -> dict:
    out = {}
    for name in names:
        record = json.loads(bpy.data.objects[name]["roifmap_run"])
        out[name] = {"pairwise_edges": [e["status"] for e in record.get("pairwise_edges", [])],
                     "groupwise_stage": record.get("groupwise_stage")}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    load_start = os.getloadavg()
    out = Path(tempfile.mkdtemp(prefix="roifmap-rerun-"))
    os.environ["BLENDER_USER_RESOURCES"] = str(out / "blender_user")
    import bpy
    import demo

    module = demo.enable_extension(bpy, None, out)
    api = importlib.import_module(f"{module}.roifmap_addon.api")
    bpy.ops.wm.read_homefile(use_empty=True)
    from core.synthetic import ball_roi_faces, make_collection

    collection = make_collection(5, 2500, seed=0, partial=True)
    names = ["reference"] + [f"scan_{i}" for i in range(1, 5)]
    objs = [demo.add_object(bpy, n, s, np.array([3.5 * i, 0.0, 0.0]))
            for i, (n, s) in enumerate(zip(names, collection.shapes, strict=True))]
    ref = collection.shapes[0]
    roi_a = ball_roi_faces(ref.vertices, ref.faces, ref.landmarks["arm_l"], 0.10)
    roi_b = ball_roi_faces(ref.vertices, ref.faces, ref.landmarks["head"], 0.10)
    props = bpy.context.scene.roifmap
    props.reference = objs[0]
    _set_roi(bpy, demo, objs[0], roi_a)
    for obj in bpy.context.view_layer.objects:
        obj.select_set(obj.name != "reference")
    bpy.ops.roifmap.target_add_selected()

    seconds = {}
    seconds["first"], _ = _run(bpy, api)
    first_records = _records(bpy, names[1:])
    _set_roi(bpy, demo, objs[0], roi_b)
    seconds["rerun"], rerun = _run(bpy, api)
    rerun_records = _records(bpy, names[1:])
    cache = api.cache_dir()
    if cache:
        shutil.rmtree(cache, ignore_errors=True)
    api.core.spectra.clear_cache()
    seconds["fresh"], fresh = _run(bpy, api)
    fresh_records = _records(bpy, names[1:])

    different = sorted(key for key in fresh if key != "diagnostics"
                       and not np.array_equal(np.asarray(fresh[key]), np.asarray(rerun.get(key))))
    edges = [status for record in rerun_records.values() for status in record["pairwise_edges"]]
    fig = {
        "collection": "make_collection(5, 2500, seed=0, partial=True)",
        "seconds": seconds,
        "rerun_over_first": seconds["rerun"] / seconds["first"],
        "target_ratio": TARGET_RATIO,
        "arrays_compared": len([key for key in fresh if key != "diagnostics"]),
        "arrays_different_from_fresh": different,
        "records": {"first": first_records, "rerun": rerun_records, "fresh": fresh_records},
        "every_rerun_edge_cached": bool(edges) and all(status == "cached" for status in edges),
        "load_average_start": load_start,
        "load_average_end": os.getloadavg(),
    }
    shutil.rmtree(out, ignore_errors=True)
    verdict = {True: "PASS", False: "FAIL"}
    print(f"first run {seconds['first']:.1f} s, rerun with another ROI {seconds['rerun']:.1f} s, fresh run with "
          f"that ROI {seconds['fresh']:.1f} s (load average {load_start[0]:.2f} -> {fig['load_average_end'][0]:.2f})")
    print(f"rerun / first = {fig['rerun_over_first']:.3f} (target <= {TARGET_RATIO}): "
          f"{verdict[fig['rerun_over_first'] <= TARGET_RATIO]}")
    print(f"rerun arrays equal to the fresh run's: {fig['arrays_compared'] - len(different)} of "
          f"{fig['arrays_compared']}: {verdict[not different]}" + (f" (differ: {', '.join(different)})" if different
                                                                    else ""))
    print(f"rerun edges marked cached: {edges.count('cached')} of {len(edges)}, groupwise stage "
          f"{sorted({r['groupwise_stage'] for r in rerun_records.values()}, key=str)}: "
          f"{verdict[fig['every_rerun_edge_cached']]}")
    if args.json:
        args.json.write_text(json.dumps(fig, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
