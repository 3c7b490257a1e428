"""Yingzao extension entry point.

Blender loads the extension from the folder that holds the manifest, so this file must
live at the root; everything that touches bpy lives in ``addon/``, imported only when
Blender registers the extension (so importing this package alone stays cheap).
"""


def register() -> None:
    from .addon import register as register_addon

    register_addon()


def unregister() -> None:
    from .addon import unregister as unregister_addon

    unregister_addon()
