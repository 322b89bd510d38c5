"""Transfer More as Data Transfer's users expect, and maps in and out (issue 15, items 4 and 5): values interpolated
through the stored point maps, Mix / Add / Max with a factor, face data by majority, maps.npz exported and loaded
(also from the headless command line), and files that do not fit refused.

The reference is a mixed quad/triangle mesh (adjacent triangles merged), so the point maps' triangles are not the
user's polygons; the target is a remeshed copy of the same surface (rest pose, same place), so the truth of any
function of position is that function at the target's vertex positions.
"""

import json

import numpy as np
import pytest
from addon_helpers import SMALL, group_weights, point_attribute

pytestmark = pytest.mark.bpy

STAGES = ("initial", "pairwise", "groupwise", "roi")


def _pair_into_quads(faces: np.ndarray) -> list[list[int]]:
    """Polygons: about half of the triangles merged with a neighbour into a quad, the others kept."""
    owner = {}
    for t, (a, b, c) in enumerate(faces.tolist()):
        for u, v, w in ((a, b, c), (b, c, a), (c, a, b)):
            owner[(u, v)] = (t, w)  # directed edge u -> v of triangle t, opposite corner w
    used = np.zeros(len(faces), dtype=bool)
    polygons = []
    for t, (a, b, c) in enumerate(faces.tolist()):
        if used[t]:
            continue
        used[t] = True
        for u, v, w in ((a, b, c), (b, c, a), (c, a, b)):
            other = owner.get((v, u))
            if other is not None and not used[other[0]]:
                used[other[0]] = True
                polygons.append([u, other[1], v, w])  # u -> x -> v (the neighbour), v -> w -> u (this one)
                break
        else:
            polygons.append([a, b, c])
    return polygons


def _mesh_object(bpy, name, vertices, polygons):
    me = bpy.data.meshes.new(name)
    me.from_pydata(vertices.tolist(), [], [list(p) for p in polygons])
    me.update()
    obj = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def _polygon_centers(obj) -> np.ndarray:
    centers = np.empty(3 * len(obj.data.polygons), dtype=np.float32)
    obj.data.polygons.foreach_get("center", centers)
    return centers.reshape(-1, 3).astype(np.float64)


def _loop_triangles(obj) -> np.ndarray:
    me = obj.data
    me.calc_loop_triangles()
    tris = np.empty(3 * len(me.loop_triangles), dtype=np.int32)
    me.loop_triangles.foreach_get("vertices", tris)
    return tris.reshape(-1, 3)


@pytest.fixture(scope="module")
def shapes():
    """(reference shape, remeshed copy of its surface, ROI faces of the reference's triangles)."""
    from core.synthetic import ball_roi_faces, make_shape

    ref = make_shape(1000, seed=3)
    copy = make_shape(1500, seed=11)
    return ref, copy, ball_roi_faces(ref.vertices, ref.faces, ref.landmarks["arm_l"], 0.12)


def _build(bpy, shapes):
    """Objects "reference" (quads and triangles, ROI stored) and "target"; the scene's panel set up for them."""
    ref, copy, roi = shapes
    polygons = _pair_into_quads(ref.faces)
    reference = _mesh_object(bpy, "reference", ref.vertices, polygons)
    target = _mesh_object(bpy, "target", copy.vertices, copy.faces)
    inside = np.zeros(len(ref.vertices), dtype=bool)
    inside[ref.faces[roi].ravel()] = True
    flags = np.array([inside[p].all() for p in polygons], dtype=np.int32)
    reference.data.attributes.new("roifmap_roi_faces", "INT", "FACE").data.foreach_set("value", flags)
    props = bpy.context.scene.roifmap
    props.reference = reference
    props.targets.add().object = target
    for key, value in SMALL.items():
        setattr(props, key, value)
    # a smooth function of position on the reference: a linear gradient along the body axis, in [0, 1]
    x = ref.vertices[:, 0]
    gradient = (x - x.min()) / np.ptp(x)
    reference.data.attributes.new("grad", "FLOAT", "POINT").data.foreach_set("value", gradient.astype(np.float32))
    return reference, target, gradient, (copy.vertices[:, 0] - x.min()) / np.ptp(x)


@pytest.fixture
def ran(bpy, api, shapes):
    """_build's objects after one run of Refine and transfer."""
    reference, target, gradient, truth = _build(bpy, shapes)
    report = api.refine_and_transfer(reference, [target], settings=SMALL)
    assert report.ok, report.summary()
    return reference, target, gradient, truth


def test_interpolated_transfer_of_a_gradient_halves_the_error_of_nearest_vertex_copying(bpy, api, ran):
    reference, target, gradient, truth = ran
    tris = _loop_triangles(reference)
    n = len(target.data.vertices)
    faces, bary = point_attribute(target, "roifmap_point_face"), point_attribute(target, "roifmap_point_bary")
    assert faces.shape == (n,) and bary.shape == (n, 3)
    assert faces.min() >= 0 and faces.max() < len(tris)  # ids of the reference's triangles, not of its polygons
    assert bary.min() >= -1e-6 and np.allclose(bary.sum(axis=1), 1.0, atol=1e-5)
    # the reference's own point map is the identity: its interpolated positions are its vertices
    ref_co = np.array([v.co for v in reference.data.vertices])
    own = (point_attribute(reference, "roifmap_point_bary")[:, :, None] * ref_co[tris[point_attribute(
        reference, "roifmap_point_face")]]).sum(axis=1)
    np.testing.assert_allclose(own, ref_co, atol=1e-5)

    report = api.transfer_attribute(reference, [target], "grad")
    assert report.ok and report.written == ["target"]
    api.transfer_attribute(reference, [target], "grad", output="grad_nearest", interpolate=False)
    interpolated = point_attribute(target, "roifmap_grad")
    nearest = point_attribute(target, "grad_nearest")
    err_interp, err_near = np.abs(interpolated - truth).mean(), np.abs(nearest - truth).mean()
    print(f"gradient mean error: interpolated {err_interp:.5f}, nearest {err_near:.5f}, ratio "
          f"{err_interp / err_near:.3f}")
    assert err_interp <= 0.5 * err_near, (err_interp, err_near)
    # nearest copying can only repeat the reference's values; interpolation gives (almost) every vertex its own
    assert len(np.unique(nearest)) <= len(reference.data.vertices)
    assert len(np.unique(interpolated)) > 0.95 * n

    # a vertex group is interpolated the same way
    group = reference.vertex_groups.new(name="grad_w")
    levels = np.round(gradient, 3)
    for level in np.unique(levels):
        group.add(np.flatnonzero(levels == level).tolist(), float(level), "REPLACE")
    api.transfer_attribute(reference, [target], "grad_w")
    api.transfer_attribute(reference, [target], "grad_w", output="grad_w_nearest", interpolate=False)
    err_w = np.abs(group_weights(target, "roifmap_grad_w") - truth).mean()
    err_w_near = np.abs(group_weights(target, "grad_w_nearest") - truth).mean()
    assert err_w <= 0.5 * err_w_near, (err_w, err_w_near)


def test_mix_add_and_max_combine_as_documented_on_constant_data(bpy, api, ran):
    reference, target, _, _ = ran
    n0 = len(reference.data.vertices)
    for name, value in (("one", 1.0), ("quarter", 0.25)):
        reference.data.attributes.new(name, "FLOAT", "POINT").data.foreach_set("value", np.full(n0, value, np.float32))
    for name, value in (("full", 1.0), ("half", 0.5)):
        reference.vertex_groups.new(name=name).add(list(range(n0)), value, "REPLACE")
    # constants are carried exactly by any map (the barycentric weights sum to 1): the truth is known
    api.transfer_attribute(reference, [target], "one", output="blend")
    np.testing.assert_allclose(point_attribute(target, "blend"), 1.0, atol=1e-5)
    api.transfer_attribute(reference, [target], "quarter", output="blend", mode="MIX", factor=0.4)
    np.testing.assert_allclose(point_attribute(target, "blend"), 1.0 + 0.4 * (0.25 - 1.0), atol=1e-5)
    api.transfer_attribute(reference, [target], "quarter", output="blend", mode="ADD")
    np.testing.assert_allclose(point_attribute(target, "blend"), 0.95, atol=1e-5)
    api.transfer_attribute(reference, [target], "quarter", output="blend", mode="MAX")
    np.testing.assert_allclose(point_attribute(target, "blend"), 0.95, atol=1e-5)
    api.transfer_attribute(reference, [target], "full", output="mixed_group")
    api.transfer_attribute(reference, [target], "half", output="mixed_group", mode="MIX", factor=0.5)
    np.testing.assert_allclose(group_weights(target, "mixed_group"), 0.75, atol=1e-5)
    # a MIX into nothing mixes with 0, like a vertex outside a group
    api.transfer_attribute(reference, [target], "one", output="fresh", mode="MIX", factor=0.3)
    np.testing.assert_allclose(point_attribute(target, "fresh"), 0.3, atol=1e-5)
    with pytest.raises(api.RoifmapError, match="mix factor"):
        api.transfer_attribute(reference, [target], "one", mode="MIX", factor=1.5)
    with pytest.raises(api.RoifmapError, match="mode must be one of"):
        api.transfer_attribute(reference, [target], "one", mode="SUBTRACT")
    with pytest.raises(api.RoifmapError, match="63 bytes"):
        api.transfer_attribute(reference, [target], "one", output="x" * 64)
    # the user's own data of the output's name are never overwritten silently
    target.data.attributes.new("mine", "FLOAT", "POINT")
    report = api.transfer_attribute(reference, [target], "one", output="mine", mode="MIX", factor=0.5)
    assert "was not written by roifmap" in report.failed["target"]
    np.testing.assert_array_equal(point_attribute(target, "mine"), 0.0)

    # the operator reads the panel's mode and factor
    props = bpy.context.scene.roifmap
    props.transfer_source, props.transfer_output = "one", "blend"
    props.transfer_mode, props.transfer_factor = "MIX", 0.5
    assert bpy.ops.roifmap.transfer_attribute() == {"FINISHED"}
    np.testing.assert_allclose(point_attribute(target, "blend"), 0.95 + 0.5 * (1.0 - 0.95), atol=1e-5)


def test_face_data_take_the_majority_of_the_matched_faces_and_clear_results_removes_them(bpy, api, ran):
    reference, target, _, _ = ran
    xs = np.array([v.co.x for v in reference.data.vertices])
    lo, hi = xs.min(), xs.max()

    def band(centers):  # three slabs across the body axis
        return np.clip(np.floor(3 * (centers[:, 0] - lo) / (hi - lo)), 0, 2).astype(np.int32)

    def side(centers):
        return np.where(centers[:, 1] > 0, 1, 2).astype(np.int32)

    ref_centers, tgt_centers = _polygon_centers(reference), _polygon_centers(target)
    reference.data.polygons.foreach_set("material_index", band(ref_centers))
    face_sets = reference.data.attributes.new(".sculpt_face_set", "INT", "FACE")
    face_sets.data.foreach_set("value", side(ref_centers))
    region = reference.data.attributes.new("region", "BOOLEAN", "FACE")
    region.data.foreach_set("value", band(ref_centers) == 1)
    # the user works in Edit Mode on the target: the mode and the selection come back
    target.select_set(True)
    bpy.context.view_layer.objects.active = target
    bpy.ops.object.mode_set(mode="EDIT")

    assert api.transfer_attribute(reference, [target], "material_index", output="material_index").ok
    assert api.transfer_attribute(reference, [target], "face_sets").ok
    assert api.transfer_attribute(reference, [target], "region").ok

    assert target.mode == "EDIT" and bpy.context.view_layer.objects.active == target
    bpy.ops.object.mode_set(mode="OBJECT")
    material = np.empty(len(target.data.polygons), dtype=np.int32)
    target.data.polygons.foreach_get("material_index", material)
    truth = band(tgt_centers)
    assert (material == truth).mean() > 0.95, (material == truth).mean()
    sets = target.data.attributes["roifmap_face_sets"]
    assert (sets.domain, sets.data_type) == ("FACE", "INT")
    got = np.empty(len(target.data.polygons), dtype=np.int32)
    sets.data.foreach_get("value", got)
    assert (got == side(tgt_centers)).mean() > 0.95
    attr = target.data.attributes["roifmap_region"]
    assert (attr.domain, attr.data_type) == ("FACE", "BOOLEAN")
    flags = np.empty(len(target.data.polygons), dtype=bool)
    attr.data.foreach_get("value", flags)
    assert (flags == (truth == 1)).mean() > 0.95

    cleared = api.clear_results([target])
    assert {"material_index", "roifmap_face_sets", "roifmap_region", "roifmap_point_face", "roifmap_point_bary"} <= set(
        cleared["target"]["removed"]
    )
    assert not [a.name for a in target.data.attributes if a.name.startswith("roifmap")]
    target.data.polygons.foreach_get("material_index", material)
    assert not material.any()  # every face back on the first material, as before the transfer


def test_maps_go_out_in_the_command_lines_format_and_come_back_in_to_drive_transfer_more(bpy, api, ran, shapes,
                                                                                         tmp_path):
    reference, target, _, truth = ran
    n0, n1 = len(reference.data.vertices), len(target.data.vertices)
    assert bpy.ops.roifmap.export_maps(filepath=str(tmp_path / "maps.npz")) == {"FINISHED"}
    with np.load(tmp_path / "maps.npz", allow_pickle=False) as data:
        files = set(data.files)
        for stage in STAGES:
            assert data[f"{stage}_1_0"].shape == (n1,) and data[f"{stage}_0_1"].shape == (n0,)
            assert 0 <= data[f"{stage}_1_0"].min() and data[f"{stage}_1_0"].max() < n0
        assert data["roi_mask_0"].shape == (n0,) and data["roi_function_1"].shape == (n1,)
        assert list(data["names"]) == ["reference", "target"]
        assert data["pointface_roi_1_0"].shape == (n1,) and data["pointbary_roi_1_0"].shape == (n1, 3)
        np.testing.assert_array_equal(data["triangles_0"], _loop_triangles(reference))
        roi_map = data["roi_1_0"]
    assert {"roi_mask_1", "roi_function_0"} <= files
    # the exported ROI map is accurate: the matched vertices lie where the target's vertices are
    err = np.linalg.norm(shapes[0].vertices[roi_map] - shapes[1].vertices, axis=1).mean()
    assert err < 0.05 * np.ptp(shapes[0].vertices, axis=0).max()

    # a fresh session: the same meshes, no run; the file drives Transfer More
    bpy.ops.wm.read_homefile(use_empty=True)
    reference, target, _, truth = _build(bpy, shapes)
    assert "roifmap_run" not in target
    assert bpy.ops.roifmap.load_maps(filepath=str(tmp_path / "maps.npz")) == {"FINISHED"}
    props = bpy.context.scene.roifmap
    assert props.transfer_maps == "FILE" and api.loaded_maps().stage == "roi"
    props.transfer_source = "grad"
    assert bpy.ops.roifmap.transfer_attribute() == {"FINISHED"}
    maps = api.loaded_maps()
    api.transfer_attribute(reference, [target], "grad", output="grad_nearest", interpolate=False, maps=maps)
    err_interp = np.abs(point_attribute(target, "roifmap_grad") - truth).mean()
    err_near = np.abs(point_attribute(target, "grad_nearest") - truth).mean()
    assert err_interp <= 0.5 * err_near, (err_interp, err_near)
    assert json.loads(target.data["roifmap_owned"])  # owned like every output: Clear results removes them

    # maps made headless by the command line serve in Blender too (vertex maps: the matched vertex's value)
    from core import cli

    ref_shape, copy, _ = shapes
    for name, shape in (("ref", ref_shape), ("scan", copy)):
        lines = ["OFF", f"{len(shape.vertices)} {len(shape.faces)} 0"]
        lines += [" ".join(f"{c:.9g}" for c in v) for v in shape.vertices]
        lines += ["3 " + " ".join(str(i) for i in f) for f in shape.faces]
        (tmp_path / f"{name}.off").write_text("\n".join(lines) + "\n")
    np.savetxt(tmp_path / "roi.txt", shapes[2], fmt="%d")
    settings = [arg for key, value in SMALL.items() for arg in ("--set", f"{key}={value}")]
    argv = [str(tmp_path / "ref.off"), str(tmp_path / "scan.off"), "--roi-faces", str(tmp_path / "roi.txt"),
            "--stages", "roi", "--pairs", "reference", "--out", str(tmp_path / "cli"), "--quiet", *settings]
    assert cli.main(argv) == 0
    loaded = api.load_maps(str(tmp_path / "cli" / "maps.npz"), reference, [target])
    assert loaded.stage == "roi" and loaded.links["target"].faces is None
    report = api.transfer_attribute(reference, [target], "grad", output="grad_cli", maps=loaded)
    assert report.ok
    err_cli = np.abs(point_attribute(target, "grad_cli") - truth).mean()
    assert err_cli < 0.02, err_cli


def test_a_maps_file_that_does_not_fit_the_meshes_is_refused_naming_the_object(bpy, api, shapes, tmp_path):
    reference, target, _, _ = _build(bpy, shapes)
    n0, n1 = len(reference.data.vertices), len(target.data.vertices)
    cases = {
        "short.npz": ({"roi_1_0": np.zeros(n1 - 3, np.int64)}, "target: the file's map roi_1_0 has"),
        "far.npz": ({"roi_1_0": np.full(n1, n0, np.int64)}, f"target: .* reference vertex {n0}, but reference has"),
        "ref.npz": ({"roi_1_0": np.zeros(n1, np.int64), "roi_mask_0": np.zeros(n0 + 1, bool)},
                    f"reference: the file's reference \\(shape 0\\) has {n0 + 1} vertices, the mesh has {n0}"),
        "none.npz": ({"something": np.zeros(3)}, "not a maps.npz"),
        "stage.npz": ({"pairwise_1_0": np.zeros(n1, np.int64)}, None),
    }
    for name, (arrays, message) in cases.items():
        np.savez(tmp_path / name, **arrays)
        if message is None:
            with pytest.raises(api.RoifmapError, match="no groupwise maps in the file"):
                api.load_maps(str(tmp_path / name), reference, [target], stage="groupwise")
            continue
        with pytest.raises(api.RoifmapError, match=message):
            api.load_maps(str(tmp_path / name), reference, [target])
    (tmp_path / "broken.npz").write_bytes(b"not a zip")
    with pytest.raises(api.RoifmapError, match="cannot read maps"):
        api.load_maps(str(tmp_path / "broken.npz"), reference, [target])
    # the operator says it in the Info log and the panel, and writes nothing
    with pytest.raises(RuntimeError, match="has .* entries, the mesh has"):
        bpy.ops.roifmap.load_maps(filepath=str(tmp_path / "short.npz"))
    state = bpy.context.window_manager.roifmap_state
    assert not state.last_ok and state.last_report.startswith("target:")
    assert not [a.name for a in target.data.attributes if a.name.startswith("roifmap")]
