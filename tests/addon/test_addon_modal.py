"""The modal Refine and transfer, driven as Blender's event loop would: bpy fires no timers, so the tests call
the operator's modal() with synthetic TIMER and ESC events, and bound the time of every step."""

import importlib
import os
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from addon_helpers import add_mesh

pytestmark = pytest.mark.bpy

TIMER = SimpleNamespace(type="TIMER", value="NOTHING")
ESC = SimpleNamespace(type="ESC", value="PRESS")
MOUSEMOVE = SimpleNamespace(type="MOUSEMOVE", value="NOTHING")
STEP_S = 0.25  # the longest a polling step may block the UI
APPLY_S = 2.0  # the final step writes the outputs of three ~1000-vertex meshes


@pytest.fixture
def operator(addon):
    """A stand-in for the operator instance Blender would create, running the real class's methods."""
    ops = importlib.import_module(f"{addon.__name__}.roifmap_addon.ops")
    cls = ops.ROIFMAP_OT_refine_and_transfer

    class Driver:
        start, modal, cancel = cls.start, cls.modal, cls.cancel

        def __init__(self):
            self.reports = []

        def report(self, level, message):
            self.reports.append((next(iter(level)), message))

    return Driver()


def _drive(context, op, *, timeout=120.0, until=None):
    """Send TIMER events until modal() ends (or `until()` holds); returns (result or None, step durations)."""
    steps, deadline = [], time.monotonic() + timeout
    while time.monotonic() < deadline:
        start = time.perf_counter()
        result = op.modal(context, TIMER)
        steps.append(time.perf_counter() - start)
        if result in ({"FINISHED"}, {"CANCELLED"}):
            return result, steps
        if until is not None and until():
            return None, steps
        time.sleep(0.05)
    raise AssertionError(f"the modal run did not end within {timeout} s")


def _written(obj) -> bool:
    return "roifmap_run" in obj or any(a.name == "roifmap_match" for a in obj.data.attributes)


def test_modal_run_reports_progress_stays_responsive_and_writes(bpy, api, operator, scene):
    reference, targets = scene
    cache = Path(api.cache_dir())
    for file in cache.glob("*.npz"):
        file.unlink()
    state = bpy.context.window_manager.roifmap_state

    assert operator.start(bpy.context) == {"RUNNING_MODAL"}
    run = operator._run
    assert state.running
    assert not bpy.ops.roifmap.refine_and_transfer.poll()  # one run at a time
    start = time.perf_counter()
    assert operator.modal(bpy.context, MOUSEMOVE) == {"PASS_THROUGH"}  # other events go to Blender
    assert time.perf_counter() - start < STEP_S
    progress = []
    _, steps = _drive(bpy.context, operator, until=lambda: progress.append(state.progress) or state.progress > 0.5)
    result, more = _drive(bpy.context, operator)
    steps += more

    assert result == {"FINISHED"}
    assert max(steps[:-1]) < STEP_S, max(steps[:-1])
    assert steps[-1] < APPLY_S, steps[-1]
    assert progress == sorted(progress) and progress[-1] > 0.5
    assert not state.running
    assert all(_written(o) for o in (reference, *targets))
    assert ("INFO", "roifmap (reference): written: reference, shape_1, shape_2") in operator.reports
    assert not os.path.exists(run.dir) and run.process.poll() is not None
    assert len(list(cache.glob("*.npz"))) == 3  # the worker cached the spectra of the three shapes


def test_escape_cancels_and_leaves_every_object_as_it_was(bpy, operator, scene):
    reference, targets = scene
    state = bpy.context.window_manager.roifmap_state
    assert operator.start(bpy.context) == {"RUNNING_MODAL"}
    run = operator._run
    _drive(bpy.context, operator, until=lambda: state.progress > 0)  # the worker is computing

    start = time.perf_counter()
    assert operator.modal(bpy.context, ESC) == {"RUNNING_MODAL"}
    assert time.perf_counter() - start < STEP_S
    result, steps = _drive(bpy.context, operator, timeout=30.0)

    assert result == {"CANCELLED"}
    assert max(steps) < STEP_S
    assert ("WARNING", "roifmap: cancelled, nothing was written") in operator.reports
    assert not any(_written(o) for o in (reference, *targets))
    assert not state.running
    assert run.process.poll() is not None and not os.path.exists(run.dir)


def test_worker_errors_are_reported_and_nothing_is_written(bpy, api, operator, scene, monkeypatch):
    reference, targets = scene
    # the worker finds no input (this process writes it under another name): it fails, after starting
    monkeypatch.setattr(api.worker, "INPUT_FILE", "elsewhere.npz")
    assert operator.start(bpy.context) == {"RUNNING_MODAL"}
    result, _ = _drive(bpy.context, operator, timeout=60.0)
    assert result == {"CANCELLED"}
    level, message = operator.reports[-1]
    assert level == "ERROR" and message.startswith("roifmap: ") and "input.npz" in message, message
    assert not any(_written(o) for o in (reference, *targets))


def test_a_target_the_core_cannot_use_is_left_out_and_the_others_are_written(bpy, operator, scene):
    reference, targets = scene
    flat = add_mesh(bpy, "flat", np.zeros((4, 3)), np.array([[0, 1, 2], [0, 2, 3]]))  # zero area
    bpy.context.scene.roifmap.targets.add().object = flat
    assert operator.start(bpy.context) == {"RUNNING_MODAL"}
    assert ("WARNING", "flat: left out, the surface has zero area") in operator.reports
    result, _ = _drive(bpy.context, operator, timeout=60.0)
    assert result == {"FINISHED"}
    assert all(_written(o) for o in (reference, *targets)) and not _written(flat)
    summary = "roifmap (reference): written: reference, shape_1, shape_2 | failed: flat (the surface has zero area)"
    assert operator.reports[-1] == ("INFO", summary)


def test_objects_removed_during_the_run_are_reported(bpy, operator, scene):
    reference, targets = scene
    assert operator.start(bpy.context) == {"RUNNING_MODAL"}
    bpy.data.objects.remove(targets[1])
    result, _ = _drive(bpy.context, operator)
    assert result == {"FINISHED"}
    assert ("WARNING", "shape_2: the object was removed during the run") in operator.reports
    assert _written(bpy.data.objects["shape_1"])


def test_bad_input_never_starts_a_worker(bpy, operator, scene):
    reference, _ = scene
    bpy.context.scene.roifmap.targets.add().object = reference
    assert operator.start(bpy.context) == {"CANCELLED"}
    assert operator.reports == [("ERROR", "reference is the reference; it cannot also be a target")]
    assert not hasattr(operator, "_run")
    assert not bpy.context.window_manager.roifmap_state.running
