"""The extension's place in Blender: its package name and folder, its preferences, and
redrawing the views its panel lives in. Every add-on module may import this one; it
imports none of them."""

from pathlib import Path

import bpy

ADDON_PACKAGE = __package__.rpartition(".")[0]  # the extension's package, e.g. bl_ext.user_default.yingzao
EXTENSION_ROOT = Path(__file__).resolve().parent.parent  # holds engine/


def preferences():
    """The add-on's preferences, or None when it is not enabled as an extension."""
    addon = bpy.context.preferences.addons.get(ADDON_PACKAGE)
    return addon.preferences if addon is not None else None


def tag_redraw() -> None:
    """Redraw the 3D views (the panel lives there); nothing without a window."""
    wm = getattr(bpy.context, "window_manager", None)
    for window in getattr(wm, "windows", ()):
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()
