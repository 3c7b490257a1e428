"""Add-on preferences: the engine interpreter, its environment (Set up, Repair, Remove) and
the import options."""

import functools
import shutil

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, StringProperty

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
    install_ray: BoolProperty(
        name="Ray for More Workers",
        default=False,
        description="Set up engine (and Repair) also installs Ray (about 0.1 GB to download): the panel's "
        "Workers over 1 and a Ray Cluster need it",
    )
    ray_cluster: StringProperty(
        name="Ray Cluster",
        description="Address of a Ray cluster to run the depth stage's photos on ('ray start --head' prints "
        "it, e.g. 192.168.1.20:6379); its machines need the engine's requirements. Empty: this machine",
    )
    setup_status: StringProperty(name="Set-up status")
    setup_progress: FloatProperty(name="Set-up progress", min=0.0, max=1.0, subtype="FACTOR")
    torch_build: EnumProperty(
        name="PyTorch",
        description="Which PyTorch build Set up engine installs",
        items=[(key, label, f"{label}: {cost}") for key, (label, _index, cost) in engine_setup.TORCH_BUILDS.items()],
        default="CPU",
    )
    auto_import: BoolProperty(
        name="Import When Finished",
        default=True,
        description="Import the result into the scene as soon as a run finishes",
    )
    pack_textures: BoolProperty(
        name="Pack Textures",
        default=False,
        description="Store the baked textures inside the .blend file; off: link them "
        "from the job folder (smaller .blend, the job folder must stay)",
    )
    import_cameras: BoolProperty(
        name="Import Cameras",
        default=True,
        description="Add the photos' cameras, each showing its photo, in their own collection",
    )
    import_photo_planes: BoolProperty(
        name="Photo Planes",
        default=False,
        description="Also place each camera's photo as a plane in front of it, at "
        "the model's depth, to compare the model with the photo from "
        "any viewpoint",
    )
    import_points: BoolProperty(
        name="Import Points",
        default=True,
        description="Add each set's dense point cloud (from the depth maps) and sparse "
        "points (from structure-from-motion), hidden, in their own collection",
    )

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "engine_python")
        python = engine_client.engine_python()
        row = layout.row()
        if python is not None and python.is_file():
            row.label(text=f"Engine: {python}", icon="CHECKMARK")
        else:
            row.label(text="The engine is not set up yet", icon="ERROR")
        if not self.engine_python:
            self._draw_setup(layout)
        elif self.setup_status:
            layout.label(text=self.setup_status)
        layout.prop(self, "cancel_grace_s")
        layout.prop(self, "ray_cluster")
        col = layout.column(heading="Import")
        col.prop(self, "auto_import")
        col.prop(self, "pack_textures")
        col.prop(self, "import_cameras")
        col.prop(self, "import_photo_planes")
        col.prop(self, "import_points")

    def _draw_setup(self, layout) -> None:
        box = layout.box()
        row = box.row()
        row.prop(self, "torch_build")
        row.label(text=engine_setup.TORCH_BUILDS[self.torch_build][2])
        box.prop(self, "install_ray")
        if self.torch_build == "CPU" and _nvidia_driver():
            box.label(text="An NVIDIA driver is installed: choose the CUDA build to use the GPU", icon="INFO")
        row = box.row()
        if engine_setup.is_running():
            row.progress(factor=self.setup_progress, text=f"{100 * self.setup_progress:.0f} %")
            row.operator(YINGZAO_OT_setup_engine_cancel.bl_idname, icon="CANCEL")
        else:
            row.operator(YINGZAO_OT_setup_engine.bl_idname, icon="CONSOLE")
            row.operator(YINGZAO_OT_repair_engine.bl_idname, icon="TOOL_SETTINGS")
            row.operator(YINGZAO_OT_remove_engine.bl_idname, icon="TRASH")
            problem = engine_setup.environment_problem(engine_setup.managed_env_dir())
            if problem is not None and engine_setup.env_python(engine_setup.managed_env_dir()).is_file():
                box.label(text=problem, icon="ERROR")
        if self.setup_status:
            box.label(text=self.setup_status)


@functools.lru_cache(maxsize=1)
def _nvidia_driver() -> bool:
    """Whether NVIDIA's driver tools are installed (looked up once, not on every redraw)."""
    return shutil.which("nvidia-smi") is not None


def _start_setup(operator, repair: bool) -> set:
    prefs = preferences()
    if not bpy.app.online_access:
        if prefs is not None:
            prefs.setup_status = engine_setup.OFFLINE_MESSAGE
        operator.report({"ERROR"}, engine_setup.OFFLINE_MESSAGE)
        return {"CANCELLED"}
    if engine_setup.is_running():
        operator.report({"WARNING"}, "The engine set-up is already running")
        return {"CANCELLED"}
    if engine_client.is_running():
        operator.report({"ERROR"}, "The engine is running; wait for it or cancel it before changing its environment")
        return {"CANCELLED"}
    build = prefs.torch_build if prefs is not None else "CPU"
    try:
        engine_setup.start(torch_build=build, repair=repair, ray=prefs is not None and prefs.install_ray)
    except OSError as exc:
        operator.report({"ERROR"}, f"Cannot start the engine set-up: {exc}")
        return {"CANCELLED"}
    operator.report(
        {"INFO"},
        f"{'Repairing' if repair else 'Setting up'} the engine; this downloads {engine_setup.TORCH_BUILDS[build][2]}",
    )
    return {"FINISHED"}


class YINGZAO_OT_repair_engine(bpy.types.Operator):
    """Install this release's engine packages again into the existing environment (after an update or an
    interrupted set-up)"""

    bl_idname = "yingzao.repair_engine"
    bl_label = "Repair"

    def execute(self, context):
        return _start_setup(self, repair=True)


class YINGZAO_OT_remove_engine(bpy.types.Operator):
    """Delete the engine environment that Set up engine made (its packages; your jobs stay)"""

    bl_idname = "yingzao.remove_engine"
    bl_label = "Remove"

    def execute(self, context):
        if engine_client.is_running():
            self.report({"ERROR"}, "The engine is running; wait for it or cancel it before removing its environment")
            return {"CANCELLED"}
        try:
            self.report({"INFO"}, engine_setup.remove())
        except (RuntimeError, OSError) as exc:
            self.report({"ERROR"}, f"Cannot remove the engine environment: {exc}")
            return {"CANCELLED"}
        return {"FINISHED"}


class YINGZAO_OT_setup_engine(bpy.types.Operator):
    """Create the engine environment in the extension's user folder and install its packages"""

    bl_idname = "yingzao.setup_engine"
    bl_label = "Set up engine"

    def execute(self, context):
        return _start_setup(self, repair=False)


class YINGZAO_OT_setup_engine_cancel(bpy.types.Operator):
    """Stop setting up the engine environment"""

    bl_idname = "yingzao.setup_engine_cancel"
    bl_label = "Cancel set-up"

    def execute(self, context):
        engine_setup.cancel()
        return {"FINISHED"}


CLASSES = (
    YINGZAO_AP_preferences,
    YINGZAO_OT_setup_engine,
    YINGZAO_OT_setup_engine_cancel,
    YINGZAO_OT_repair_engine,
    YINGZAO_OT_remove_engine,
)
