"""The Blender side of Yingzao: everything that imports bpy.

Registration is cheap and symmetric; unregistering ends a running engine.
"""

import atexit

import bpy

from . import (
    engine_client,
    engine_setup,
    importer,
    operators,
    panel,
    preferences,
    properties,
    sample_render,
    translations,
)
from .extension import ADDON_PACKAGE

CLASSES = (*properties.CLASSES, *preferences.CLASSES, *operators.CLASSES, *panel.CLASSES)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    properties.register_properties()
    translations.register(ADDON_PACKAGE)
    bpy.types.TOPBAR_MT_file_import.append(operators.menu_import)
    if engine_client.on_load_post not in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.append(engine_client.on_load_post)
    if importer.on_load_pre not in bpy.app.handlers.load_pre:
        bpy.app.handlers.load_pre.append(importer.on_load_pre)
    if importer.on_run_finished not in engine_client.FINISHED_HANDLERS:
        engine_client.FINISHED_HANDLERS.append(importer.on_run_finished)
    atexit.register(_at_exit)


def unregister() -> None:
    atexit.unregister(_at_exit)
    _at_exit()
    if engine_client.on_load_post in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.remove(engine_client.on_load_post)
    if importer.on_load_pre in bpy.app.handlers.load_pre:
        bpy.app.handlers.load_pre.remove(importer.on_load_pre)
    if importer.on_run_finished in engine_client.FINISHED_HANDLERS:
        engine_client.FINISHED_HANDLERS.remove(importer.on_run_finished)
    importer.cancel()
    bpy.types.TOPBAR_MT_file_import.remove(operators.menu_import)
    translations.unregister(ADDON_PACKAGE)
    properties.unregister_properties()
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)


def _at_exit() -> None:
    """Quitting Blender or disabling the add-on ends a running engine and set-up."""
    engine_client.shutdown(grace_s=2.0)
    engine_setup.cancel()
    sample_render.cancel()
