"""Where a collection's independent work runs: in this process (the default) or on a cluster.

refine_collection hands each stage's independent items (one task per shape, per network edge, per requested
vertex map) to a runner as calls of module-level functions on plain arrays; the global step, the consistent
latent basis, runs in the caller. ``InProcess`` runs the tasks one after another, here; the command line's
``core.dask_runner.DaskRunner`` submits them to a Dask cluster, which schedules, moves data and retries
them. A runner's ``run`` returns handles: the results themselves in process, futures on a cluster, which
later tasks take as arguments so that large results stay where they were computed; ``fetch`` brings them
to the caller. The core never imports Dask.
"""

from __future__ import annotations

from collections.abc import Callable
from contextvars import ContextVar
from dataclasses import dataclass

# what tick() reports to while InProcess runs a task (None: outside tasks, or on a cluster's workers)
_TICK: ContextVar[Callable[[str], None] | None] = ContextVar("roifmap_tick", default=None)


@dataclass(frozen=True)
class Task:
    """One call ``fn(*args)``; args may hold handles of earlier tasks. key names it ("shape-3",
    "edge-0-1", "map-roi-2-0"): a cluster's task names, and the runner's progress messages."""

    fn: Callable
    args: tuple
    key: str
    label: str


@dataclass(frozen=True)
class Failure:
    """What a task returns instead of raising an error its item can have (a bad mesh, a pair that cannot be
    matched): the message, reported for that shape or edge while the rest of the collection goes on."""

    reason: str


def tick(message: str) -> None:
    """A step inside a running task (a ZoomOut size, a phase of an eigensolve): reported as the task's progress,
    "label: message", where the runner reports from inside its tasks (InProcess), ignored elsewhere (a cluster's
    workers report as tasks finish). A task on a 200k-vertex mesh runs for tens of seconds; its steps keep the
    progress moving (issue 12) and a cancel raised by the progress callback stops it there."""
    report = _TICK.get()
    if report is not None:
        report(message)


class InProcess:
    """Runs every task here, in order, before returning (refine_collection's default runner)."""

    def run(self, tasks: list[Task], report: Callable | None = None) -> list:
        """The tasks' results, in order; report(done, total, label) before each task and at each tick() in it."""
        out = []
        for count, task in enumerate(tasks):
            if report is not None:
                report(count, len(tasks), task.label)

            def step(message, count=count, label=task.label):
                report(count, len(tasks), f"{label}: {message}")

            token = _TICK.set(None if report is None else step)
            try:
                out.append(task.fn(*task.args))
            finally:
                _TICK.reset(token)
        return out

    def share(self, value, key: str):
        """A handle of a large input that several tasks take (here the value itself)."""
        return value

    def fetch(self, handles: list) -> list:
        return list(handles)


__all__ = ["Failure", "InProcess", "Task", "tick"]
