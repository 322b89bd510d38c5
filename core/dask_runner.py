"""A collection's tasks on a Dask cluster: the command line's ``--dask`` (Dask is its optional dependency).

``DaskRunner`` is core.executor's runner on a ``distributed.Client``. Each task is one ``client.submit``
named by its key and the run; its result stays on the worker that computed it, later tasks take its future
and Dask moves the data once to each worker that needs it; progress is reported as tasks finish. Dask
retries the tasks of a worker that dies and recomputes the results it held from their inputs, which is why a
large input is submitted as a task of its own (``share``) and not scattered: scattered data a dead worker
held is lost for good. This module is imported only by the command line when ``--dask`` is given.
"""

from __future__ import annotations

import re
import uuid

import dask
from distributed import Client, Future, LocalCluster, as_completed

from .executor import Task


class DaskRunner:
    """Submits core.executor Tasks to the cluster behind ``client``."""

    def __init__(self, client: Client):
        self.client = client
        self.run_id = uuid.uuid4().hex[:8]  # task keys are unique per run: a cluster may serve several

    def run(self, tasks: list[Task], report=None) -> list[Future]:
        """Futures of the tasks, once all have finished; report(done, total, label) as each one finishes."""
        futures = [self.client.submit(task.fn, *task.args, key=f"{task.key}-{self.run_id}") for task in tasks]
        labels = {future.key: task.label for future, task in zip(futures, tasks, strict=True)}
        for done, future in enumerate(as_completed(futures), start=1):
            if report is not None:
                report(done, len(tasks), labels[future.key])
        return futures

    def share(self, value, key: str):
        """A future of ``value`` (a future is itself): a task that returns it, so Dask can recompute it."""
        if isinstance(value, Future):
            return value
        return self.client.submit(_value, value, key=f"{key}-{self.run_id}")

    def fetch(self, handles: list) -> list:
        """The results to this process; a task's unexpected error is raised here."""
        return self.client.gather(list(handles))


def _value(value):
    return value


def connect(address: str) -> tuple[Client, LocalCluster | None]:
    """(client, the cluster it started or None) for ``--dask ADDRESS``: a scheduler address such as
    tcp://host:8786, or local:N for a LocalCluster of N single-threaded worker processes on this machine."""
    match = re.fullmatch(r"local:(\d+)", address)
    if match is None:
        return Client(address), None
    n_workers = int(match.group(1))
    if n_workers < 1:
        raise ValueError(f"--dask {address}: the number of local workers must be at least 1")
    # one thread per process: the per-task work is numpy/scipy holding the GIL between BLAS calls, and Dask's
    # nannies pin each worker's BLAS to one thread. Dask also sets MALLOC_TRIM_THRESHOLD_, which turns off
    # glibc's adaptive mmap threshold: every large numpy temporary is then a fresh mmap, and a pairwise match
    # took 2x as long (1.1 s against 0.5 s); None leaves glibc's default
    with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
        cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=None)
    return Client(cluster), cluster


def task_placements(stream: list[dict]) -> dict[str, dict[str, int]]:
    """{task kind: {worker address: tasks run}} from distributed.get_task_stream's records (one per run of a
    task; a retried task counts on each worker that ran it). The kind is the key without its ids and run id:
    shape, edge, lmh, map-roi, ..."""
    out: dict[str, dict[str, int]] = {}
    for record in stream:
        key = record["key"] if isinstance(record["key"], str) else str(record["key"])
        kind = re.sub(r"(-\d+)*-[0-9a-f]{8}$", "", key)
        workers = out.setdefault(kind, {})
        workers[record["worker"]] = workers.get(record["worker"], 0) + 1
    return out


__all__ = ["DaskRunner", "connect", "task_placements"]
