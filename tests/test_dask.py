"""The command line on Dask (``--dask``): the same maps.npz as in process, tasks spread over the workers, a
killed worker survived, a broken instance reported; and Dask stays out of the core and the add-on."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

distributed = pytest.importorskip("distributed", reason="Dask is the command line's optional dependency "
                                  "(requirements/dev.txt)")
trimesh = pytest.importorskip("trimesh", reason="the command line's optional mesh reader (requirements/dev.txt)")

from core.synthetic import ball_roi_faces, make_collection  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FAST = ["--set", "fit_k=20", "--set", "zoomout_k_final=30", "--set", "lmh_k=8", "--set", "lmh_m=4"]
# both sides pin BLAS to one thread (Dask's nannies do so for their workers), so that floating-point sums run
# in the same order in every process
PINNED = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
          "PYTHONPATH": str(ROOT)}
N_GOOD = 4
BROKEN = "broken"


@pytest.fixture(scope="module")
def collection(tmp_path_factory):
    """Four generated shapes and a broken instance (two triangles: too few vertices for the spectra)."""
    folder = tmp_path_factory.mktemp("dask")
    coll = make_collection(N_GOOD, 1200, seed=4, deform=0.3)
    paths = []
    for i, shape in enumerate(coll.shapes):
        paths.append(folder / f"shape{i}.off")
        trimesh.Trimesh(shape.vertices, shape.faces, process=False).export(paths[-1])
    paths.insert(2, folder / f"{BROKEN}.off")
    square = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    trimesh.Trimesh(square, np.array([[0, 1, 2], [0, 2, 3]]), process=False).export(paths[2])
    ref = coll.shapes[0]
    np.savetxt(folder / "roi.txt", ball_roi_faces(ref.vertices, ref.faces, ref.landmarks["head"], 0.12), fmt="%d")
    return folder, paths


def _cli(collection, out: Path, *extra: str) -> subprocess.CompletedProcess:
    folder, paths = collection
    argv = [sys.executable, "-m", "core", *map(str, paths), "--roi-faces", str(folder / "roi.txt"), "--out", str(out),
            "--quiet", *FAST, *extra]
    done = subprocess.run(argv, cwd=ROOT, env=PINNED, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return done


@pytest.fixture(scope="module")
def runs(collection, tmp_path_factory):
    """(in-process output folder, --dask local:2 output folder)."""
    base = tmp_path_factory.mktemp("runs")
    _cli(collection, base / "inproc")
    _cli(collection, base / "dask", "--dask", "local:2")
    return base / "inproc", base / "dask"


def _same_maps(folder_a: Path, folder_b: Path) -> None:
    a, b = np.load(folder_a / "maps.npz"), np.load(folder_b / "maps.npz")
    assert sorted(a.files) == sorted(b.files)
    different = [key for key in a.files if not np.array_equal(a[key], b[key])]
    assert not different, f"arrays differ between the runs: {different}"


def test_dask_gives_the_same_maps_npz_as_in_process(runs):
    inproc, dask = runs
    _same_maps(inproc, dask)
    files = np.load(dask / "maps.npz").files
    # every stage on the pairs with the reference, for the four refined shapes (the broken one is left out)
    assert {f"roi_{i}_0" for i in (1, 3, 4)} <= set(files) and not any("_2_" in f or f.endswith("_2") for f in files)


def test_every_shape_and_edge_ran_as_a_task_on_both_workers(runs):
    summary = json.loads((runs[1] / "summary.json").read_text())
    workers, tasks = summary["dask"]["workers"], summary["dask"]["tasks"]
    assert len(workers) == 2
    # one task per input shape (the broken one included) and one per matched pair: the network of paper Fig. 2
    # without the broken shape 2 is 0-1, 0-3, 0-4 and 3-4
    assert sum(tasks["shape"].values()) == N_GOOD + 1
    assert sum(tasks["edge"].values()) == 4
    for kind in ("shape", "edge"):
        assert set(tasks[kind]) == set(workers), f"{kind} tasks ran on {sorted(tasks[kind])} only"


def test_a_broken_instance_is_named_in_failed_as_in_process(runs):
    summaries = [json.loads((folder / "summary.json").read_text()) for folder in runs]
    failed = [s["diagnostics"]["failed"] for s in summaries]
    assert list(failed[0]) == [BROKEN] and failed[0] == failed[1]
    assert "too few" in failed[1][BROKEN]


def test_a_worker_killed_mid_run_is_replaced_and_the_run_completes(collection, runs, tmp_path):
    """A worker is killed (SIGKILL) while it runs an edge task; Dask retries its tasks and recomputes the
    results it held, and the maps equal the in-process run's."""
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
    with cluster, distributed.Client(cluster) as client:
        killed = []

        def kill_during_an_edge():
            deadline = time.time() + 300
            while time.time() < deadline and not killed:
                for worker, keys in client.processing().items():
                    if any(str(k).startswith("edge-") for k in keys):
                        pid = client.run(os.getpid, workers=[worker])[worker]
                        os.kill(pid, signal.SIGKILL)
                        killed.append(worker)
                        return
                time.sleep(0.02)

        watcher = threading.Thread(target=kill_during_an_edge)
        watcher.start()
        _cli(collection, tmp_path / "killed", "--dask", cluster.scheduler_address)
        watcher.join()
    assert killed, "no edge task was seen running"
    summary = json.loads((tmp_path / "killed" / "summary.json").read_text())
    assert killed[0] not in summary["dask"]["workers"]  # its nanny starts a new worker, at another address
    _same_maps(runs[0], tmp_path / "killed")


def test_an_in_process_run_never_imports_dask():
    """(tests/test_packaging.py checks the imports of the source files.)"""
    code = ("import sys; from core import refine_collection; "
            "from core.synthetic import make_collection, ball_roi_faces; c = make_collection(3, 500, seed=1); "
            "r = c.shapes[0]; "
            "refine_collection([(s.vertices, s.faces) for s in c.shapes], "
            "ball_roi_faces(r.vertices, r.faces, r.landmarks['head'], 0.15), "
            "settings=__import__('core').Settings(fit_k=15, zoomout_k_final=20, lmh_k=6, lmh_m=3)); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')))")
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=PINNED, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "[]"
