"""Blender layer of roifmap: registration of the extension's Blender classes.

The operators, panels and properties arrive with the Blender UI; until then there is nothing to
register, and the extension enables and disables cleanly.
"""


def register() -> None:
    """Register the extension's Blender classes (none yet)."""


def unregister() -> None:
    """Unregister what ``register`` registered (nothing yet)."""
