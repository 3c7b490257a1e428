"""Add-on preferences: the engine interpreter and the "Set up engine" operator."""

import bpy
from bpy.props import BoolProperty, FloatProperty, StringProperty

from . import engine_client, engine_setup
from .extension import ADDON_PACKAGE, preferences


class YINGZAO_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_PACKAGE

    engine_python: StringProperty(
        name="Engine Python",
        description=(
            "Python interpreter of the engine environment (torch, pycolmap, OpenCV). "
            "Empty: the environment that 'Set up engine' creates"
        ),
        subtype="FILE_PATH",
    )
    cancel_grace_s: FloatProperty(
        name="Cancel Grace Period",
        description="Seconds the engine gets to save its state after Cancel before it is ended",
        default=engine_client.DEFAULT_GRACE_S,
        min=1.0,
        max=120.0,
        unit="TIME_ABSOLUTE",
    )
    setup_status: StringProperty(name="Set-up status")
    auto_import: BoolProperty(name="Import When Finished", default=True,
                              description="Import the result into the scene as soon as a run finishes")
    pack_textures: BoolProperty(name="Pack Textures", default=False,
                                description="Store the baked textures inside the .blend file; off: link them "
                                            "from the job folder (smaller .blend, the job folder must stay)")
    import_cameras: BoolProperty(name="Import Cameras", default=True,
                                 description="Add the photos' cameras, in their own collection")

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "engine_python")
        python = engine_client.engine_python()
        row = layout.row()
        if python is not None and python.is_file():
            row.label(text=f"Engine: {python}", icon="CHECKMARK")
        else:
            row.label(text="The engine is not set up yet", icon="ERROR")
        row = layout.row()
        if engine_setup.is_running():
            row.operator(YINGZAO_OT_setup_engine_cancel.bl_idname, icon="CANCEL")
        else:
            row.operator(YINGZAO_OT_setup_engine.bl_idname, icon="CONSOLE")
        if self.setup_status:
            layout.label(text=self.setup_status)
        layout.prop(self, "cancel_grace_s")
        col = layout.column(heading="Import")
        col.prop(self, "auto_import")
        col.prop(self, "pack_textures")
        col.prop(self, "import_cameras")


class YINGZAO_OT_setup_engine(bpy.types.Operator):
    """Create the engine environment in the extension's user folder and install its packages"""

    bl_idname = "yingzao.setup_engine"
    bl_label = "Set up engine"

    def execute(self, context):
        prefs = preferences()
        if not bpy.app.online_access:
            if prefs is not None:
                prefs.setup_status = engine_setup.OFFLINE_MESSAGE
            self.report({"ERROR"}, engine_setup.OFFLINE_MESSAGE)
            return {"CANCELLED"}
        if engine_setup.is_running():
            self.report({"WARNING"}, "The engine set-up is already running")
            return {"CANCELLED"}
        try:
            engine_setup.start()
        except OSError as exc:
            self.report({"ERROR"}, f"Cannot start the engine set-up: {exc}")
            return {"CANCELLED"}
        self.report({"INFO"}, "Setting up the engine; this downloads about 1 GB")
        return {"FINISHED"}


class YINGZAO_OT_setup_engine_cancel(bpy.types.Operator):
    """Stop setting up the engine environment"""

    bl_idname = "yingzao.setup_engine_cancel"
    bl_label = "Cancel set-up"

    def execute(self, context):
        engine_setup.cancel()
        return {"FINISHED"}


CLASSES = (YINGZAO_AP_preferences, YINGZAO_OT_setup_engine, YINGZAO_OT_setup_engine_cancel)
