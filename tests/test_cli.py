"""The command line ``python -m core``: mesh files in, maps.npz and summary.json out, clear errors."""

import json
import subprocess
import sys

import numpy as np
import pytest

trimesh = pytest.importorskip("trimesh", reason="the command line's optional mesh reader (requirements/dev.txt)")

from core.cli import main  # noqa: E402
from core.collection import STAGES  # noqa: E402
from core.synthetic import ball_roi_faces, make_collection  # noqa: E402

FAST = ["--set", "fit_k=20", "--set", "zoomout_k_final=30", "--set", "cclb_k=20", "--set", "cclb_m=12",
        "--set", "lmh_k=8", "--set", "lmh_m=4", "--set", "zoomout_samples=0"]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("meshes")
    coll = make_collection(3, 700, seed=2, deform=0.3)
    paths = []
    for i, (shape, ext) in enumerate(zip(coll.shapes, ("off", "ply", "obj"), strict=True)):
        path = folder / f"shape{i}.{ext}"
        trimesh.Trimesh(shape.vertices, shape.faces, process=False).export(path)
        paths.append(path)
    ref = coll.shapes[0]
    roi = ball_roi_faces(ref.vertices, ref.faces, ref.landmarks["head"], 0.1)
    np.savetxt(folder / "roi.txt", roi, fmt="%d")
    mask = np.zeros(len(ref.vertices), dtype=int)
    mask[ref.faces[roi].ravel()] = 1
    np.savetxt(folder / "mask.txt", mask, fmt="%d")
    return folder, paths, coll, roi


def test_writes_every_stage_map_and_a_summary(files, tmp_path):
    folder, paths, coll, roi = files
    out = tmp_path / "out"
    assert main([*map(str, paths), "--roi-faces", str(folder / "roi.txt"), "--out", str(out), "--quiet", *FAST]) == 0
    maps = np.load(out / "maps.npz")
    sizes = [len(s.vertices) for s in coll.shapes]
    for stage in STAGES:
        for i, j in [(1, 0), (0, 1), (2, 0), (0, 2), (1, 2), (2, 1)]:
            p2p = maps[f"{stage}_{i}_{j}"]
            assert p2p.shape == (sizes[i],) and 0 <= p2p.min() and p2p.max() < sizes[j]
    roi_vertices = np.unique(coll.shapes[0].faces[roi])
    np.testing.assert_array_equal(np.flatnonzero(maps["roi_mask_0"]), roi_vertices)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["inputs"]["vertices"] == sizes
    assert summary["diagnostics"]["settings"]["cclb_m"] == 12
    assert {"numpy", "scipy", "roifmap_core"} <= set(summary["versions"])


def test_a_vertex_mask_gives_the_same_roi_as_its_faces(files, tmp_path):
    folder, paths, coll, roi = files
    out = tmp_path / "mask"
    argv = [*map(str, paths[:2]), "--roi-mask", str(folder / "mask.txt"), "--out", str(out), "--quiet", *FAST]
    assert main(argv) == 0
    mask = np.load(out / "maps.npz")["roi_mask_0"]
    # faces with all three vertices in the mask include the original ones, so the ROI can only grow
    assert mask[np.unique(coll.shapes[0].faces[roi])].all()


def test_given_initial_maps_define_the_network(files, tmp_path):
    folder, paths, coll, _ = files
    truth_10 = coll.truth(1, 0)
    truth_01 = coll.truth(0, 1)
    np.savetxt(tmp_path / "m10.txt", truth_10, fmt="%d")
    np.savetxt(tmp_path / "m01.txt", truth_01, fmt="%d")
    out = tmp_path / "given"
    argv = [*map(str, paths[:2]), "--roi-faces", str(folder / "roi.txt"), "--out", str(out), "--quiet", *FAST,
            "--initial-map", "1", "0", str(tmp_path / "m10.txt"), "--initial-map", "0", "1", str(tmp_path / "m01.txt")]
    assert main(argv) == 0
    np.testing.assert_array_equal(np.load(out / "maps.npz")["initial_1_0"], truth_10)


def test_bad_inputs_exit_2_with_a_message_naming_the_file(files, tmp_path, capsys):
    folder, paths, _, _ = files
    (tmp_path / "bad.txt").write_text("1.5 2\n")
    assert main([*map(str, paths[:2]), "--roi-faces", str(tmp_path / "bad.txt"), "--out", str(tmp_path)]) == 2
    assert "bad.txt: ROI face ids must be integers" in capsys.readouterr().err
    assert main([str(paths[0]), str(tmp_path / "missing.off"), "--roi-faces", str(folder / "roi.txt")]) == 2
    assert "missing.off" in capsys.readouterr().err
    assert main([*map(str, paths[:2]), "--roi-faces", str(folder / "roi.txt"), "--set", "nonsense=1"]) == 2
    assert "nonsense" in capsys.readouterr().err
    (tmp_path / "short.txt").write_text("1 0 1\n")
    assert main([*map(str, paths[:2]), "--roi-mask", str(tmp_path / "short.txt")]) == 2
    assert "3 entries" in capsys.readouterr().err


def test_runs_as_python_dash_m_core():
    done = subprocess.run([sys.executable, "-m", "core", "--help"], capture_output=True, text=True, check=False)
    assert done.returncode == 0 and "--roi-faces" in done.stdout


def test_landmark_pairs_from_a_file_keep_their_partners(files, tmp_path):
    folder, paths, coll, roi = files
    ref = coll.shapes[0]
    mirrored = tmp_path / "mirrored.off"
    trimesh.Trimesh(ref.vertices * [1.0, -1.0, 1.0], ref.faces[:, ::-1], process=False).export(mirrored)
    ids = np.array([ref.landmarks[k] for k in ("arm_l", "head", "leg_r")])
    np.savetxt(tmp_path / "landmarks.txt", np.stack([ids, ids], axis=1), fmt="%d")
    out = tmp_path / "out"
    argv = [str(paths[0]), str(paths[1]), str(mirrored), "--roi-faces", str(folder / "roi.txt"), "--out", str(out),
            "--landmarks", "2", str(tmp_path / "landmarks.txt"), "--quiet", *FAST]
    assert main(argv) == 0
    maps = np.load(out / "maps.npz")
    for stage in STAGES:
        np.testing.assert_array_equal(maps[f"{stage}_2_0"][ids], ids)
        np.testing.assert_array_equal(maps[f"{stage}_0_2"][ids], ids)
    assert json.loads((out / "summary.json").read_text())["inputs"]["landmarks"] == {"2": 3}
