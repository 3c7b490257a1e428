"""The extension's place in Blender: its package name and folder, its preferences, and
redrawing the views its panel lives in. Every add-on module may import this one; it
imports none of them."""

import time
from pathlib import Path

import bpy

ADDON_PACKAGE = __package__.rpartition(".")[0]  # the extension's package, e.g. bl_ext.user_default.yingzao
EXTENSION_ROOT = Path(__file__).resolve().parent.parent  # holds engine/


def preferences():
    """The add-on's preferences, or None when it is not enabled as an extension."""
    addon = bpy.context.preferences.addons.get(ADDON_PACKAGE)
    return addon.preferences if addon is not None else None


def tag_redraw(area_type: str = "VIEW_3D") -> None:
    """Redraw the 3D views (the panel lives there), or the areas of ``area_type`` (the
    preferences: "PREFERENCES"); nothing without a window."""
    wm = getattr(bpy.context, "window_manager", None)
    for window in getattr(wm, "windows", ()):
        for area in window.screen.areas:
            if area.type == area_type:
                area.tag_redraw()


_seen: dict[str, tuple[float, bool]] = {}
FILE_CHECK_TTL_S = 1.0


def is_file(path: Path) -> bool:
    """``path.is_file()`` at most once a second per path: panels draw and operators poll
    on every redraw, and a job folder may sit on a slow or network disk."""
    key, now = str(path), time.monotonic()
    checked = _seen.get(key)
    if checked is None or now - checked[0] > FILE_CHECK_TTL_S:
        checked = (now, Path(path).is_file())
        _seen[key] = checked
    return checked[1]


def forget_files() -> None:
    """Check again from now on (an engine run ended: its files may have appeared)."""
    _seen.clear()
