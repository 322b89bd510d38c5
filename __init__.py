"""Blender entry point of the roifmap extension.

Blender imports the repository root as the package ``bl_ext.<repo>.roifmap``. The Blender layer is
imported inside ``register``/``unregister`` only, so importing this package (pytest, plain Python,
the pure ``core``) never needs ``bpy``.
"""


def register() -> None:
    from . import roifmap_addon

    roifmap_addon.register()


def unregister() -> None:
    from . import roifmap_addon

    roifmap_addon.unregister()
