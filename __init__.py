"""Yingzao extension entry point.

Blender loads the extension from the folder that holds the manifest, so this file must
live at the root; everything that touches bpy lives in ``addon/``.
"""

from .addon import register, unregister

__all__ = ["register", "unregister"]
