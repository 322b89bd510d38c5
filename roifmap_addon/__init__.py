"""Blender layer of roifmap: properties (props), operators (ops), the sidebar panel (ui), and the headless
scripting API (api) they all use. api gathers the modules named for each concern: roi, landmarks, job (prepare),
solver (solve, WorkerRun), writing (apply, clear_results), transfer, qa, options and report; mesh_io does the bpy
reading and writing, results the per-vertex outputs, worker runs the core in its own process.

The modules are imported in register(), so importing this package needs no bpy.
"""


def register() -> None:
    """Register properties, operators and panels, in that order."""
    from . import ops, props, ui

    props.register()
    ops.register()
    ui.register()


def unregister() -> None:
    """Unregister what register() registered."""
    from . import ops, props, ui

    ui.unregister()
    ops.unregister()
    props.unregister()
