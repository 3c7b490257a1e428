"""Operators of the panel: photo sets, Start, Cancel, Open job folder, Import, results."""

from pathlib import Path

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty

from ..engine.core import package, taxonomy
from ..engine.core.names import default_set_name
from . import engine_client, importer, sample_render
from .extension import is_file


class YINGZAO_OT_photo_set_add(bpy.types.Operator):
    """Add a folder of photos as a photo set"""

    bl_idname = "yingzao.photo_set_add"
    bl_label = "Add Photo Set"
    bl_options = {"REGISTER", "UNDO"}

    directory: StringProperty(subtype="DIR_PATH", name="Folder")
    name: StringProperty(name="Name", description="What this part of the site is called; empty: the folder's name")

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        folder = Path(bpy.path.abspath(self.directory)) if self.directory else None
        if folder is None or not folder.is_dir():
            self.report({"ERROR"}, f"{folder or 'No folder'} is not a folder; choose the folder of the photos")
            return {"CANCELLED"}
        state = context.scene.yingzao
        name = self.name.strip() or default_set_name(folder.resolve())
        taken = {s.name.lower() for s in state.photo_sets}
        base, n = name, 2
        while name.lower() in taken:
            name, n = f"{base} {n}", n + 1
        item = state.photo_sets.add()
        item.name, item.path = name, str(folder)
        state.active_photo_set = len(state.photo_sets) - 1
        return {"FINISHED"}


class YINGZAO_OT_photo_set_remove(bpy.types.Operator):
    """Remove the selected photo set from the list (the photos stay on disk)"""

    bl_idname = "yingzao.photo_set_remove"
    bl_label = "Remove Photo Set"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        state = context.scene.yingzao
        return 0 <= state.active_photo_set < len(state.photo_sets) and not engine_client.is_running()

    def execute(self, context):
        state = context.scene.yingzao
        state.photo_sets.remove(state.active_photo_set)
        state.active_photo_set = max(0, min(state.active_photo_set, len(state.photo_sets) - 1))
        return {"FINISHED"}


class YINGZAO_OT_start(bpy.types.Operator):
    """Run the engine on the photo sets (resumes a cancelled or failed job)"""

    bl_idname = "yingzao.start"
    bl_label = "Start"

    @classmethod
    def poll(cls, context):
        return not engine_client.is_running()

    def execute(self, context):
        try:
            engine_client.start(context.scene)
        except engine_client.StartRefused as refused:
            state = context.scene.yingzao
            state.status, state.status_text = "FAILED", "Not started"
            state.error_code, state.error_message, state.error_hint = "NOT_STARTED", str(refused), ""
            self.report({"ERROR"}, str(refused))
            return {"CANCELLED"}
        return {"FINISHED"}


class YINGZAO_OT_cancel(bpy.types.Operator):
    """Stop the engine; it saves its state so that Start resumes it"""

    bl_idname = "yingzao.cancel"
    bl_label = "Cancel"

    @classmethod
    def poll(cls, context):
        return engine_client.is_running()

    def execute(self, context):
        engine_client.cancel()
        return {"FINISHED"}


class YINGZAO_OT_sample_add(bpy.types.Operator):
    """Render a procedural heritage scene with exact ground truth and add its photos as a photo set"""

    bl_idname = "yingzao.sample_add"
    bl_label = "Add Sample Photo Set"

    sample: EnumProperty(
        name="Scene",
        items=[
            ("bracket", "Bracket Set", "A dougong bracket set on a lacquered column under a beam"),
            ("wall", "City Wall", "A brick wall section with cracks, spalling, moss and weathering"),
            ("stele", "Stele", "A stone stele with an inscription engraved 2 mm deep"),
            ("street", "Historic Street", "Paving, two facades with doors and windows, a memorial archway"),
            ("portal", "Church Portal", "Cobbles, steps to a recessed door, two free-standing columns, shrubs"),
        ],
    )
    photos: IntProperty(name="Photos", default=24, min=3, max=400)
    width: IntProperty(name="Width", default=400, min=64, max=4096)
    height: IntProperty(name="Height", default=300, min=48, max=4096)
    samples: IntProperty(name="Samples", default=8, min=1, max=1024, description="Cycles samples per pixel")
    seed: IntProperty(name="Variant", default=0, min=0, description="The same variant always gives the same scene")
    marker_size_mm: FloatProperty(
        name="Markers (mm)",
        default=0.0,
        min=0.0,
        description="Lay four ArUco markers of this size on the ground; 0: none",
    )
    directory: StringProperty(
        name="Folder", subtype="DIR_PATH", description="Where to render; empty: next to the .blend file"
    )

    @classmethod
    def poll(cls, context):
        return not sample_render.is_running()

    def invoke(self, context, event):
        return context.window_manager.invoke_props_dialog(self)

    def execute(self, context):
        out = Path(bpy.path.abspath(self.directory)) if self.directory else None
        try:
            sample_render.start(
                context.scene,
                self.sample,
                photos=self.photos,
                size=(self.width, self.height),
                samples=self.samples,
                seed=self.seed,
                marker_size_m=self.marker_size_mm / 1000.0,
                out=out,
            )
        except (OSError, RuntimeError) as exc:
            self.report({"ERROR"}, f"Cannot render the sample: {exc}")
            return {"CANCELLED"}
        self.report({"INFO"}, f"Rendering {self.photos} photos of the {self.sample} sample in the background")
        return {"FINISHED"}


class YINGZAO_OT_open_job_folder(bpy.types.Operator):
    """Open the job folder of the last run in the file manager"""

    bl_idname = "yingzao.open_job_folder"
    bl_label = "Open Job Folder"

    @classmethod
    def poll(cls, context):
        return bool(context.scene.yingzao.job_dir_used)

    def execute(self, context):
        folder = context.scene.yingzao.job_dir_used
        if not Path(folder).is_dir():
            self.report({"ERROR"}, f"{folder} no longer exists")
            return {"CANCELLED"}
        bpy.ops.wm.path_open(filepath=folder)
        return {"FINISHED"}


def _job_dir(context) -> Path | None:
    folder = context.scene.yingzao.job_dir_used
    return Path(bpy.path.abspath(folder)) if folder else None


class YINGZAO_OT_import_result(bpy.types.Operator):
    """Import the job's result into the scene; replaces an earlier import of the same job"""

    bl_idname = "yingzao.import_result"
    bl_label = "Import Result"

    @classmethod
    def poll(cls, context):
        folder = _job_dir(context)
        return (
            folder is not None
            and not importer.is_running()
            and not engine_client.is_running()
            and is_file(importer.package_manifest(folder))
        )

    def execute(self, context):
        importer.start(context.scene, _job_dir(context))
        self.report({"INFO"}, f"Importing {importer.package_dir(_job_dir(context))}")
        return {"FINISHED"}


class YINGZAO_OT_import_package(bpy.types.Operator):
    """Import a Yingzao result package (its manifest.json) into this scene, from any job or folder"""

    bl_idname = "yingzao.import_package"
    bl_label = "Import Yingzao Package"
    bl_options = {"REGISTER"}  # the import pushes its own undo step when it is built (importer.push_undo)

    filepath: bpy.props.StringProperty(subtype="FILE_PATH", options={"SKIP_SAVE"})  # type: ignore[valid-type]
    filter_glob: bpy.props.StringProperty(default=package.MANIFEST, options={"HIDDEN"})  # type: ignore[valid-type]

    @classmethod
    def poll(cls, context):
        return context.scene is not None and not importer.is_running()

    def invoke(self, context, event):
        if self.filepath:  # dropped on the window (the file handler): no browser
            return self.execute(context)
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        picked = bpy.path.abspath(self.filepath)
        try:
            job_dir, root = importer.locate_package(Path(picked))
        except importer.ImportFailed as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        importer.start(context.scene, job_dir, package_root=root)
        self.report({"INFO"}, f"Importing {root}")
        return {"FINISHED"}


PREVIEWS = {  # per stage, the pictures it leaves in each set's folder (glob patterns)
    "ipsa": ("previews/*.png",),
    "depth": ("previews/*.png",),
    "field": ("renders/*.png", "renders/*.jpg"),
    "mesh": ("preview.png",),
}


def stage_previews(job_dir: Path, stage: str) -> list[Path]:
    """The pictures ``stage`` left in the job, set by set, in name order."""
    folder = Path(job_dir) / stage
    if not folder.is_dir():
        return []
    found = []
    for set_dir in sorted(p for p in folder.iterdir() if p.is_dir()):
        for pattern in PREVIEWS[stage]:
            found += sorted(set_dir.glob(pattern))
    return found


class YINGZAO_OT_open_previews(bpy.types.Operator):
    """Open the pictures a stage left in the job (segmentation, depth maps, held-out renders, mesh) in an
    Image Editor"""

    bl_idname = "yingzao.open_previews"
    bl_label = "Open Previews"

    stage: bpy.props.EnumProperty(
        items=[
            ("ipsa", "Labels", "The segmentation of every photo"),  # type: ignore
            ("depth", "Depth", "The depth map of every photo"),
            ("field", "Renders", "The field's renders of the held-out photos"),
            ("mesh", "Mesh", "The labelled mesh"),
        ],
        name="Stage",
    )

    @classmethod
    def poll(cls, context):
        return _job_dir(context) is not None

    def execute(self, context):
        pictures = stage_previews(_job_dir(context), self.stage)
        if not pictures:
            self.report(
                {"ERROR"},
                f"The {self.stage} stage has left no pictures in {_job_dir(context)} yet; run it first (Start)",
            )
            return {"CANCELLED"}
        images = [bpy.data.images.load(str(path), check_existing=True) for path in pictures]
        shown = False
        for area in context.screen.areas if context.screen is not None else ():
            if area.type == "IMAGE_EDITOR":
                area.spaces.active.image = images[0]
                shown = True
                break
        where = "in the Image Editor" if shown else "(open an Image Editor: they are in its list of images)"
        self.report({"INFO"}, f"{len(images)} {self.stage} pictures loaded {where}; the first: {pictures[0].name}")
        return {"FINISHED"}


class YINGZAO_FH_package(bpy.types.FileHandler):
    """Drop a package's manifest.json on the 3D viewport or the outliner to import it."""

    bl_idname = "YINGZAO_FH_package"
    bl_label = "Yingzao Package"
    bl_import_operator = "yingzao.import_package"
    bl_file_extensions = ".json"

    @classmethod
    def poll_drop(cls, context):
        return context.area is not None and context.area.type in ("VIEW_3D", "OUTLINER")


def menu_import(self, context) -> None:
    self.layout.operator(YINGZAO_OT_import_package.bl_idname, text="Yingzao Package (manifest.json)")


class YINGZAO_OT_cancel_import(bpy.types.Operator):
    """Stop the import; the scene stays as it was before it"""

    bl_idname = "yingzao.cancel_import"
    bl_label = "Cancel Import"

    @classmethod
    def poll(cls, context):
        return importer.is_running()

    def execute(self, context):
        importer.cancel()
        return {"FINISHED"}


class YINGZAO_OT_select_result(bpy.types.Operator):
    """Select the objects of this row (shift: add to the selection)"""

    bl_idname = "yingzao.select_result"
    bl_label = "Select Objects"
    bl_options = {"REGISTER", "UNDO"}

    index: IntProperty(default=-1)
    extend: BoolProperty(default=False, description="Add to the selection")

    def invoke(self, context, event):
        self.extend = event.shift
        return self.execute(context)

    def execute(self, context):
        state = context.scene.yingzao
        if not 0 <= self.index < len(state.results):
            return {"CANCELLED"}
        row = state.results[self.index]
        objects = importer.result_objects(context.scene, row.kind, row.key)
        view_layer = context.view_layer
        if not self.extend:
            for obj in view_layer.objects:
                obj.select_set(False)
        chosen = [o for o in objects if o.name in view_layer.objects and o.visible_get(view_layer=view_layer)]
        for obj in chosen:
            obj.select_set(True)
        if chosen:
            view_layer.objects.active = chosen[0]
        hidden = len(objects) - len(chosen)
        note = f" ({hidden} hidden)" if hidden else ""
        self.report({"INFO"}, f"Selected {len(chosen)} {row.name} object{'s' if len(chosen) != 1 else ''}{note}")
        return {"FINISHED"}


class YINGZAO_OT_open_report(bpy.types.Operator):
    """Open the condition report (CSV: one row per object, with areas and damage shares)"""

    bl_idname = "yingzao.open_report"
    bl_label = "Open Report"

    @classmethod
    def poll(cls, context):
        folder = _job_dir(context)
        return folder is not None and is_file(importer.package_dir(folder) / "report.csv")

    def execute(self, context):
        bpy.ops.wm.path_open(filepath=str(importer.package_dir(_job_dir(context)) / "report.csv"))
        return {"FINISHED"}


class YINGZAO_OT_elevation(bpy.types.Operator):
    """Render a true orthographic elevation of the selected wall (any object with a fitted plane) at a typed
    scale, with a scale bar, into the job's elevations folder"""

    bl_idname = "yingzao.elevation"
    bl_label = "Elevation"
    bl_options = {"REGISTER", "UNDO"}  # its camera comes and goes in one undo step

    mm_per_pixel: FloatProperty(
        name="mm per Pixel",
        default=5.0,
        min=0.01,
        soft_max=100.0,
        description="Millimetres on the wall per pixel of the drawing; not given: the panel's mm per Pixel",
    )

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        return obj is not None and "yz_draft" in obj

    def execute(self, context):
        from . import elevation

        scene = context.scene
        job = scene.yingzao.job_dir_used or scene.yingzao.job_dir
        folder = Path(bpy.path.abspath(job)) / "elevations" if job else Path(bpy.app.tempdir) / "elevations"
        if not self.properties.is_property_set("mm_per_pixel"):
            self.mm_per_pixel = scene.yingzao.elevation_mm_per_pixel
        try:
            out = elevation.render_elevation(scene, context.active_object, self.mm_per_pixel, folder)
        except elevation.ElevationError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Elevation written to {out}")
        return {"FINISHED"}


class YINGZAO_OT_scale_from_distance(bpy.types.Operator):
    """Scale the import so the two selected vertices are the distance you type apart; its units become metres,
    and the next Start writes the package in metres"""

    bl_idname = "yingzao.scale_from_distance"
    bl_label = "Scale from Distance"
    bl_options = {"REGISTER", "UNDO"}

    distance_mm: FloatProperty(
        name="True Distance (mm)",
        default=1000.0,
        min=0.0,
        description="The real distance between the two selected vertices",
    )

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        return obj is not None and obj.mode == "EDIT" and obj.get("kind") in ("element", "damage")

    def execute(self, context):
        from . import scale

        scene = context.scene
        try:
            factor = scale.scale_from_distance(
                scene, context.active_object, self.distance_mm, scene.yingzao.deviation_range_mm / 1000.0
            )
        except scale.ScaleError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report(
            {"INFO"}, f"Scaled by {factor:.6g}: lengths are in metres now; the next Start writes the package in metres"
        )
        return {"FINISHED"}


class YINGZAO_OT_set_label(bpy.types.Operator):
    """Give the selected faces (Edit Mode) or objects an element label; the next Start re-splits, re-drafts
    and reports with it, and keeps it in the job"""

    bl_idname = "yingzao.set_label"
    bl_label = "Set Label"
    bl_options = {"REGISTER", "UNDO"}

    label: EnumProperty(
        name="Label",
        items=[(c.key, c.name, f"Mark the selection as {c.name}") for c in taxonomy.ELEMENTS if c.key != "background"],
        default="wall",
        description="The element the selection is",
    )

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        return obj is not None and obj.get("kind") == "element" and "yingzao_id" in obj

    def execute(self, context):
        from . import labels

        try:
            objects, faces = labels.set_label(context, self.label)
        except labels.LabelError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        what = f"{faces} faces of {objects} object(s)" if faces else f"{objects} object(s)"
        self.report(
            {"INFO"}, f"Set Label: {what} marked {self.label}; press Start to re-split, re-draft and report with it"
        )
        return {"FINISHED"}


CLASSES = (
    YINGZAO_OT_photo_set_add,
    YINGZAO_OT_photo_set_remove,
    YINGZAO_OT_start,
    YINGZAO_OT_cancel,
    YINGZAO_OT_open_job_folder,
    YINGZAO_OT_sample_add,
    YINGZAO_OT_import_result,
    YINGZAO_OT_import_package,
    YINGZAO_FH_package,
    YINGZAO_OT_open_previews,
    YINGZAO_OT_cancel_import,
    YINGZAO_OT_elevation,
    YINGZAO_OT_scale_from_distance,
    YINGZAO_OT_set_label,
    YINGZAO_OT_select_result,
    YINGZAO_OT_open_report,
)
