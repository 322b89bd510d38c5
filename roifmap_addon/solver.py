"""Solving a Job with the core: solve() in this process (blocking), WorkerRun in a worker process (worker.py) that
the modal operator polls without blocking; cache_dir(), the eigenpair cache both use.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

import bpy
import numpy as np

from .. import core
from . import worker
from .job import Job
from .report import RoifmapError

ROOT_PACKAGE = __package__.rpartition(".")[0]  # bl_ext.<repo>.roifmap: what prefs and user folders key on
CANCEL_GRACE_S = 5.0  # after Esc, how long the worker may take to reach its next progress call


def _use_disk_cache() -> bool:
    addon = bpy.context.preferences.addons.get(ROOT_PACKAGE)
    prefs = getattr(addon, "preferences", None)
    return getattr(prefs, "use_disk_cache", True)


def cache_dir() -> str | None:
    """The on-disk eigenpair cache folder under the extension's user folder, or None (turned off in the
    preferences, or not loaded as an extension)."""
    if not _use_disk_cache():
        return None
    try:
        return bpy.utils.extension_path_user(ROOT_PACKAGE, path="cache", create=True)
    except ValueError:
        return None


def solve(job: Job, progress=None) -> dict:
    """Run the core on `job` in this process (blocking). progress(fraction, message) may raise
    core.Cancelled, which propagates. Core errors come back as RoifmapError."""
    folder = cache_dir()
    core.spectra.set_disk_cache(folder)
    try:
        return worker.solve(
            core,
            job.shapes,
            job.roi_triangles,
            partial=job.partial,
            settings=job.settings,
            names=job.names,
            progress=progress,
            point_stages=job.stages,
            cache_dir=folder,
            extra_rois=[(r.name, r.triangles) for r in job.extra_rois],
            extra_stages=job.stages,
            landmarks=job.shape_landmarks(),
        )
    except core.Cancelled:
        raise
    except ValueError as exc:
        raise RoifmapError(f"the core refused the collection: {exc}") from exc


class WorkerRun:
    """One job solved by worker.py in another process; every method returns at once (for a modal operator).

    poll() -> None while running, else 'done', 'cancelled' or 'error' (then .error says why).
    .progress (0..1) and .message follow the core's progress callback.
    """

    def __init__(self, job: Job):
        self.job = job
        self.dir = tempfile.mkdtemp(prefix="roifmap_job_")
        self.progress, self.message = 0.0, "starting the worker"
        self.status: str | None = None
        self.error = ""
        self._cancel_time: float | None = None
        self._buffer = b""
        self.started = time.perf_counter()
        arrays = {"roi_triangles": job.roi_triangles}
        arrays.update({f"roi_triangles_{k}": r.triangles for k, r in enumerate(job.extra_rois, start=1)})
        for i, (vertices, triangles) in enumerate(job.shapes):
            arrays[f"vertices_{i}"], arrays[f"triangles_{i}"] = vertices, triangles
        arrays.update({f"landmarks_{i}": pairs for i, pairs in job.shape_landmarks().items()})
        np.savez(os.path.join(self.dir, worker.INPUT_FILE), **arrays)
        spec = {
            "sys_path": [p for p in sys.path if isinstance(p, str) and p],
            "core_dir": os.path.dirname(core.__file__),
            "core_package": core.__name__,
            "cache_dir": cache_dir(),
            "partial": job.partial,
            "names": job.names,
            "settings": worker.settings_to_dict(job.settings),
            "point_stages": job.stages,
            "extra_rois": [r.name for r in job.extra_rois],
            "extra_stages": job.stages,
        }
        with open(os.path.join(self.dir, worker.JOB_FILE), "w", encoding="utf-8") as fh:
            json.dump(spec, fh)
        messages = os.path.join(self.dir, worker.MESSAGES_FILE)
        open(messages, "wb").close()
        self._messages = open(messages, "rb")  # noqa: SIM115 - read incrementally until close()
        self._stderr = open(os.path.join(self.dir, "stderr.txt"), "wb")  # noqa: SIM115
        flags = subprocess.CREATE_NO_WINDOW if os.name == "nt" else 0
        try:
            self.process = subprocess.Popen(
                [sys.executable, *bpy.app.python_args, worker.__file__, self.dir],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=self._stderr,
                creationflags=flags,
            )
        except OSError:
            self._messages.close()
            self._stderr.close()
            shutil.rmtree(self.dir, ignore_errors=True)
            raise

    def poll(self) -> str | None:
        if self.status is not None:
            return self.status
        self._buffer += self._messages.read()
        *lines, self._buffer = self._buffer.split(b"\n")
        for line in lines:
            message = json.loads(line)
            if "progress" in message:
                self.progress, self.message = message["progress"], message["message"]
            elif message.get("status"):
                self.status = message["status"]
                self.error = message.get("error", "")
        if self._cancel_time is not None:
            if self.status is not None or self.process.poll() is not None:
                self.status = "cancelled"
            elif time.perf_counter() - self._cancel_time > CANCEL_GRACE_S:
                self.process.kill()
                self.status = "cancelled"
        elif self.status is None and self.process.poll() is not None:
            self.status = "error"
            self.error = f"the worker process stopped (exit code {self.process.returncode}): {self._stderr_tail()}"
        return self.status

    def _stderr_tail(self) -> str:
        self._stderr.flush()
        with open(os.path.join(self.dir, "stderr.txt"), "rb") as fh:
            text = fh.read().decode("utf-8", "replace").strip()
        return text.splitlines()[-1] if text else "no output"

    def cancel(self) -> None:
        """Ask the worker to stop at its next progress call (killed after CANCEL_GRACE_S)."""
        if self._cancel_time is None:
            open(os.path.join(self.dir, worker.CANCEL_FILE), "wb").close()
            self._cancel_time = time.perf_counter()
            self.message = "cancelling"

    def result(self) -> dict:
        with np.load(os.path.join(self.dir, worker.RESULT_FILE), allow_pickle=False) as data:
            return {key: data[key] for key in data.files}

    def close(self) -> None:
        """Stop the process if it still runs and delete the job folder."""
        if self.process.poll() is None:
            try:
                self.process.wait(timeout=1.0)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self._messages.close()
        self._stderr.close()
        shutil.rmtree(self.dir, ignore_errors=True)
