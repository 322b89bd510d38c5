"""The built-in demo: build the extension, install it into the bpy module, and run it headless on a generated
collection with known truth (issue 5 item 8).

    .venv/bin/python scripts/demo.py [--out out/demo] [--shapes 5] [--vertices 2500] [--seed 0] [--from-tree]

Steps: build this platform's zip with scripts/build_extension.py (the flavour of the running Python); install
and enable it with Blender's own operator in an isolated BLENDER_USER_RESOURCES (<out>/blender_user); make the
demo collection (core.synthetic: a reference creature and posed, remeshed, partly cut scans); select the ROI
faces (the geodesic ball around the left arm's tip) in Edit Mode and press "Set ROI from selected faces"; add
the scans as targets and run "Refine and transfer" (blocking, as in background Blender); then write
  <out>/demo.blend          the scene with every output, shaded by the transferred ROI
  <out>/contact_sheet.png   Workbench render of the collection coloured by the transferred ROI
  <out>/report.json         mean geodesic ROI errors per stage per scan against the truth, ROI overlaps, timings
Between the first run and the outputs, what an artist does next: a second ROI (the head) added to the list, a
landmark pair picked in Edit Mode on the reference and a scan, a second run (both ROIs; the edges and stages that
nothing changed for come from the caches), and Transfer More of a smooth gradient, interpolated through the point
maps and, to compare, by nearest vertex (report.json: "second_run", "transfer_more").
--from-tree loads the working tree as an extension (symlinked repository) instead of building a zip.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
ROI_LANDMARK, ROI_AREA = "arm_l", 0.10
HEAD_ROI = "head"  # the second ROI of the artist's iteration, around this protrusion's tip
GRADIENT = "demo_gradient"
STAGES = ("initial", "pairwise", "groupwise", "roi")


def blender_platform() -> str:
    """This machine as an extension platform name (linux-x64, macos-arm64, ...)."""
    system = {"Linux": "linux", "Darwin": "macos", "Windows": "windows"}[platform.system()]
    machine = {"x86_64": "x64", "AMD64": "x64", "arm64": "arm64", "aarch64": "arm64"}[platform.machine()]
    return f"{system}-{machine}"


def build_zip(out: Path) -> Path:
    """Build this platform's zip for the running Python's flavour with scripts/build_extension.py."""
    flavour = "py311" if sys.version_info[:2] == (3, 11) else "py313"
    plat = blender_platform()
    dist = out / "dist"
    cmd = [sys.executable, str(REPO / "scripts" / "build_extension.py"), "--flavour", flavour, "--platform", plat]
    subprocess.run([*cmd, "--out", str(dist)], check=True)
    zips = sorted((dist / flavour).glob(f"roifmap-*-{plat.replace('-', '_')}.zip"))
    if not zips:
        raise SystemExit(f"demo: the build wrote no {plat} zip under {dist / flavour}")
    return zips[-1]


def enable_extension(bpy, zip_path: Path | None, out: Path) -> str:
    """Install the zip (or link the working tree) and enable it; returns the extension's module name."""
    import addon_utils

    if zip_path is not None:
        bpy.ops.extensions.package_install_files(filepath=str(zip_path), repo="user_default", enable_on_install=True)
        name = "bl_ext.user_default.roifmap"
    else:
        repo_dir = out / "tree_repo"
        repo_dir.mkdir(exist_ok=True)
        (repo_dir / "roifmap").symlink_to(REPO, target_is_directory=True)
        bpy.context.preferences.extensions.repos.new(
            name="tree", module="tree_repo", custom_directory=str(repo_dir), source="USER"
        )
        name = "bl_ext.tree_repo.roifmap"
        addon_utils.enable(name, default_set=True, handle_error=lambda exc: print("enable failed:", exc))
    if not addon_utils.check(name)[1]:
        raise SystemExit(f"demo: the extension {name} is not enabled")
    return name


def add_object(bpy, name: str, shape, offset: np.ndarray):
    """A mesh object of `shape`, its data centred and the object moved to `offset` (a row in the scene)."""
    centre = shape.vertices.mean(axis=0)
    me = bpy.data.meshes.new(name)
    me.from_pydata((shape.vertices - centre).tolist(), [], shape.faces.tolist())
    me.update()
    obj = bpy.data.objects.new(name, me)
    obj.location = offset.tolist()
    bpy.context.scene.collection.objects.link(obj)
    return obj


def select_in_edit_mode(bpy, obj, faces: np.ndarray) -> None:
    """What a user does: make `obj` active, enter Edit Mode, face select mode, select `faces`."""
    import bmesh

    for other in bpy.context.view_layer.objects:
        other.select_set(other == obj)
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.context.tool_settings.mesh_select_mode = (False, False, True)
    bm = bmesh.from_edit_mesh(obj.data)
    wanted = set(faces.tolist())
    for face in bm.faces:
        face.select_set(face.index in wanted)
    bmesh.update_edit_mesh(obj.data)


def roi_errors(collection, roi_vertices: np.ndarray, result, names: list[str], i_shape: int, scan: str) -> dict:
    """Mean geodesic errors (/ sqrt(area)) of every stage on the ROI, both directions, against the truth."""
    from core.evaluate import mean_geodesic_error

    i = names.index(scan)
    ref, part = collection.shapes[0], collection.shapes[i_shape]
    truth_i0 = collection.truth(i_shape, 0)  # the reference is uncut: every scan vertex has its truth
    mask_i = roi_vertices[truth_i0]
    truth_0i = collection.truth(0, i_shape)  # -1 where the scan was cut away: those rows are left out
    rows = np.flatnonzero(roi_vertices & (truth_0i >= 0))
    out = {"roi_vertices_on_scan": int(mask_i.sum()), "roi_vertices_of_reference_on_scan": int(len(rows))}
    for direction in ("scan_to_reference", "reference_to_scan"):
        out[direction] = {}
        for stage in STAGES:
            if direction == "scan_to_reference":
                p2p, err_args = result.vertex_map(i, 0, stage), (ref.vertices, ref.faces)
                value = mean_geodesic_error(*err_args, p2p, truth_i0, mask=mask_i) if mask_i.any() else None
            else:
                p2p = result.vertex_map(0, i, stage)
                value = (
                    mean_geodesic_error(part.vertices, part.faces, p2p, truth_0i[rows], rows_a=rows)
                    if len(rows)
                    else None
                )
            out[direction][stage] = value
    return out


def roi_overlap(obj, truth_roi: np.ndarray, group: str, weight: str) -> dict:
    """IoU of the written ROI vertex group and of the functional weight (>= 0.5) with the true ROI."""
    pointwise = np.zeros(len(obj.data.vertices), dtype=bool)
    index = obj.vertex_groups[group].index
    for v in obj.data.vertices:
        pointwise[v.index] = any(g.group == index and g.weight > 0 for g in v.groups)
    values = np.zeros(len(obj.data.vertices), dtype=np.float32)
    obj.data.attributes[weight].data.foreach_get("value", values)

    def iou(mask):
        union = (mask | truth_roi).sum()
        return float((mask & truth_roi).sum() / union) if union else None

    return {"pointwise_iou": iou(pointwise), "functional_iou": iou(values >= 0.5)}


def artist_iteration(bpy, api, collection, objs, seconds: dict) -> dict:
    """What an artist does next: a second ROI (the head) in the reference's list, one landmark pair picked in
    Edit Mode on the reference and a scan (a protrusion tip both keep), and Refine and transfer again: both ROIs in
    one run, the pairwise edges and the groupwise stage read from the caches where nothing they depend on changed.
    Returns the figures: the run's seconds, every edge's cache status, each scan's IoU of the head ROI against
    the truth, and how many rings from its partner the landmark is mapped."""
    import bmesh

    from core.synthetic import ball_roi_faces

    ref_obj, ref = objs[0], collection.shapes[0]
    bpy.ops.roifmap.roi_add(name=HEAD_ROI)
    select_in_edit_mode(bpy, ref_obj, ball_roi_faces(ref.vertices, ref.faces, ref.landmarks[HEAD_ROI], ROI_AREA))
    bpy.ops.roifmap.set_roi_from_selection()
    bpy.ops.object.mode_set(mode="OBJECT")

    i_scan, tip = next((i, name) for i, shape in enumerate(collection.shapes[1:], start=1)
                       for name in shape.landmarks if name in ref.landmarks)
    scan_obj = objs[i_scan]
    picks = {ref_obj.name: ref.landmarks[tip], scan_obj.name: collection.shapes[i_scan].landmarks[tip]}
    for obj in bpy.context.view_layer.objects:
        obj.select_set(obj.name in picks)
    bpy.context.view_layer.objects.active = ref_obj
    bpy.ops.object.mode_set(mode="EDIT")  # both meshes in Edit Mode together
    bpy.context.tool_settings.mesh_select_mode = (True, False, False)
    for obj in (ref_obj, scan_obj):
        bm = bmesh.from_edit_mesh(obj.data)
        for v in bm.verts:
            v.select_set(v.index == picks[obj.name])
        bm.select_flush_mode()
        bmesh.update_edit_mesh(obj.data)
    bpy.ops.roifmap.landmark_add()
    bpy.ops.object.mode_set(mode="OBJECT")

    t = time.perf_counter()
    result = bpy.ops.roifmap.refine_and_transfer("INVOKE_DEFAULT")
    seconds["second_run"] = time.perf_counter() - t
    if result != {"FINISHED"}:
        raise SystemExit(f"demo: the second Refine and transfer returned {result}")
    run = api.last_result()
    statuses = [e["status"] for obj in objs[1:] if "roifmap_run" in obj
                for e in json.loads(obj["roifmap_run"]).get("pairwise_edges", [])]
    head = np.zeros(len(ref.vertices), dtype=bool)
    head[ref.faces[ball_roi_faces(ref.vertices, ref.faces, ref.landmarks[HEAD_ROI], ROI_AREA)].ravel()] = True
    group, weight = bpy.context.scene.roifmap.outputs().roi_outputs(HEAD_ROI)
    iou = {obj.name: roi_overlap(obj, head[collection.truth(i, 0)], group, weight)["pointwise_iou"]
           for i, obj in enumerate(objs[1:], start=1) if group in obj.vertex_groups}
    image = int(run.vertex_map(run.names.index(scan_obj.name), 0, "pairwise")[picks[scan_obj.name]])
    return {
        "rois": api.roi_names(ref_obj),
        "edge_statuses": {status: statuses.count(status) for status in sorted(set(statuses))},
        "head_roi_iou": {name: round(value, 3) if value is not None else None for name, value in iou.items()},
        "landmark": {"scan": scan_obj.name, "tip": tip, "reference_vertex": picks[ref_obj.name],
                     "scan_vertex": picks[scan_obj.name], "mapped_to": image,
                     "rings_from_partner": rings(ref.faces, picks[ref_obj.name], image)},
    }


def rings(faces: np.ndarray, a: int, b: int) -> int:
    """Edge hops between vertices a and b of a mesh (faces (F, 3))."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import shortest_path

    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    n = int(faces.max()) + 1
    graph = sp.csr_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    return int(shortest_path(graph, directed=False, unweighted=True, indices=[a])[0, b])


def interpolated_transfer(bpy, collection, objs) -> dict:
    """Transfer More of a smooth function of the shapes' common parameter (the x of core.synthetic's sphere
    points, in [0, 1]) from the reference to the scans, interpolated through the point maps and by copying the
    matched vertex's value; the mean errors against each scan's own parameter (the truth) over every scan."""
    def gradient(shape):
        return (shape.sphere_points[:, 0] + 1.0) / 2.0

    ref_obj = objs[0]
    attr = ref_obj.data.attributes.new(GRADIENT, "FLOAT", "POINT")
    attr.data.foreach_set("value", gradient(collection.shapes[0]).astype(np.float32))
    props = bpy.context.scene.roifmap
    props.transfer_source, props.transfer_mode = GRADIENT, "REPLACE"
    errors = {}
    for interpolate, output in ((True, f"{GRADIENT}_interpolated"), (False, f"{GRADIENT}_nearest")):
        props.transfer_interpolate, props.transfer_output = interpolate, output
        if bpy.ops.roifmap.transfer_attribute() != {"FINISHED"}:
            raise SystemExit(f"demo: Transfer More ({output}) failed")
        per_vertex = []
        for obj, shape in zip(objs[1:], collection.shapes[1:], strict=True):
            if output in obj.data.attributes:
                values = np.zeros(len(obj.data.vertices), dtype=np.float32)
                obj.data.attributes[output].data.foreach_get("value", values)
                per_vertex.append(np.abs(values - gradient(shape)))
        errors[interpolate] = float(np.mean(np.concatenate(per_vertex)))
    return {"function": "x of the sphere parameter, in [0, 1]", "interpolated_mean_error": errors[True],
            "nearest_mean_error": errors[False], "ratio": errors[True] / errors[False]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=REPO / "out" / "demo")
    parser.add_argument("--shapes", type=int, default=5, help="reference + scans")
    parser.add_argument("--vertices", type=int, default=2500, help="vertices of the reference (scans: +-20 %%)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--from-tree", action="store_true", help="load the working tree instead of a built zip")
    args = parser.parse_args(argv)
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    seconds = {}

    t = time.perf_counter()
    zip_path = None if args.from_tree else build_zip(out)
    seconds["build"] = time.perf_counter() - t

    # a fresh, isolated Blender user folder: the developer's config and extensions stay untouched
    user = out / "blender_user"
    shutil.rmtree(user, ignore_errors=True)
    shutil.rmtree(out / "tree_repo", ignore_errors=True)
    os.environ["BLENDER_USER_RESOURCES"] = str(user)
    import bpy

    t = time.perf_counter()
    module = enable_extension(bpy, zip_path, out)
    api = importlib.import_module(f"{module}.roifmap_addon.api")
    seconds["install"] = time.perf_counter() - t
    bpy.ops.wm.read_homefile(use_empty=True)

    sys.path.insert(0, str(REPO))  # the repository's core, for the demo's data and scoring only
    from core.synthetic import ball_roi_faces, make_collection

    t = time.perf_counter()
    collection = make_collection(args.shapes, args.vertices, seed=args.seed, partial=True)
    names = ["reference"] + [f"scan_{i}" for i in range(1, args.shapes)]
    objs = [
        add_object(bpy, n, s, np.array([3.5 * i, 0.0, 0.0]))
        for i, (n, s) in enumerate(zip(names, collection.shapes, strict=True))
    ]
    ref = collection.shapes[0]
    roi = ball_roi_faces(ref.vertices, ref.faces, ref.landmarks[ROI_LANDMARK], ROI_AREA)
    seconds["collection"] = time.perf_counter() - t

    props = bpy.context.scene.roifmap
    props.reference = objs[0]
    select_in_edit_mode(bpy, objs[0], roi)
    bpy.ops.roifmap.set_roi_from_selection()
    bpy.ops.object.mode_set(mode="OBJECT")
    for obj in bpy.context.view_layer.objects:
        obj.select_set(obj.name != "reference")
    bpy.ops.roifmap.target_add_selected()  # each scan's kind left at Detect: the run tells the cut scans itself

    t = time.perf_counter()
    result = bpy.ops.roifmap.refine_and_transfer("INVOKE_DEFAULT")  # background Blender: the blocking execute()
    seconds["refine_and_transfer"] = time.perf_counter() - t
    if result != {"FINISHED"}:
        raise SystemExit(f"demo: Refine and transfer returned {result}")
    run = api.last_result()
    iteration = artist_iteration(bpy, api, collection, objs, seconds)
    transfer = interpolated_transfer(bpy, collection, objs)

    t = time.perf_counter()
    bpy.ops.roifmap.contact_sheet(filepath=str(out / "contact_sheet.png"))
    seconds["contact_sheet"] = time.perf_counter() - t
    bpy.ops.roifmap.show_colormap(which="ROI")
    bpy.ops.wm.save_as_mainfile(filepath=str(out / "demo.blend"))

    roi_vertices = np.zeros(len(ref.vertices), dtype=bool)
    roi_vertices[ref.faces[roi].ravel()] = True
    outputs = props.outputs()
    scans = {}
    for i_shape, scan in enumerate(names[1:], start=1):
        obj = bpy.data.objects[scan]
        entry = {
            "vertices": len(obj.data.vertices),
            "kept_fraction": len(collection.shapes[i_shape].vertices) / len(collection.uncut[i_shape].vertices),
        }
        if scan in run.names:
            entry["mean_geodesic_roi_error"] = roi_errors(collection, roi_vertices, run, run.names, i_shape, scan)
            truth_roi = roi_vertices[collection.truth(i_shape, 0)]
            entry["roi_overlap"] = roi_overlap(obj, truth_roi, outputs.roi_group, outputs.roi_weight)
        scans[scan] = entry
    mean = {}
    for direction in ("scan_to_reference", "reference_to_scan"):
        mean[direction] = {}
        for stage in STAGES:
            values = [
                s["mean_geodesic_roi_error"][direction][stage]
                for s in scans.values()
                if "mean_geodesic_roi_error" in s and s["mean_geodesic_roi_error"][direction][stage] is not None
            ]
            mean[direction][stage] = float(np.mean(values)) if values else None
    record = json.loads(objs[0]["roifmap_run"])
    diagnostics = json.loads(str(run.arrays["diagnostics"]))
    report = {
        "what": "mean geodesic error / sqrt(area) of the vertex maps on the ROI, per stage, against the truth",
        "blender": bpy.app.version_string,
        "core_version": record["core_version"],
        "extension": module,
        "installed_from": str(zip_path) if zip_path else "working tree",
        "collection": {"shapes": args.shapes, "vertices": args.vertices, "seed": args.seed, "partial": True},
        "roi": {"landmark": ROI_LANDMARK, "area_fraction": ROI_AREA, "faces": int(len(roi))},
        "mean_over_scans": mean,
        "scans": scans,
        "written": run.names,
        "second_run": iteration,
        "transfer_more": transfer,
        "seconds": seconds,
        "core_timings": diagnostics.get("timings", {}),
        "warnings": [str(w) for w in diagnostics.get("warnings", [])],
        "outputs": {"blend": str(out / "demo.blend"), "contact_sheet": str(out / "contact_sheet.png")},
    }
    (out / "report.json").write_text(json.dumps(report, indent=1))

    print(f"\nroifmap demo ({args.shapes} shapes, {args.vertices} vertices, partial scans), ROI errors / sqrt(area):")
    print(f"  {'stage':<10} {'scan -> reference':>18} {'reference -> scan':>18}")
    for stage in STAGES:
        a, b = mean["scan_to_reference"][stage], mean["reference_to_scan"][stage]
        print(f"  {stage:<10} {a:>18.4f} {b:>18.4f}")
    print(f"  refine and transfer: {seconds['refine_and_transfer']:.1f} s")
    print(f"  second run, ROIs {' + '.join(iteration['rois'])} and a landmark pair on {iteration['landmark']['scan']}: "
          f"{seconds['second_run']:.1f} s; pairwise edges {iteration['edge_statuses']}; head ROI IoU per scan "
          f"{iteration['head_roi_iou']}; landmark mapped {iteration['landmark']['rings_from_partner']} rings from "
          "its partner")
    print(f"  Transfer More of a smooth gradient: mean error interpolated {transfer['interpolated_mean_error']:.4f}, "
          f"nearest vertex {transfer['nearest_mean_error']:.4f} (ratio {transfer['ratio']:.2f})")
    for key in ("blend", "contact_sheet"):
        print(f"  {key}: {report['outputs'][key]}")
    print(f"  report: {out / 'report.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
