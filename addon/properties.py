"""Scene properties: the photo sets of a job, its options, and the state of its run.

Everything lives under ``scene.yingzao``. The run state (status, stage, progress,
messages) is written only by :func:`engine_client.drain` on the main thread.
"""

import bpy
from bpy.props import (
    BoolProperty,
    CollectionProperty,
    EnumProperty,
    FloatProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

from ..engine.core import names

PRESET_ITEMS = list(names.PRESETS)
DEVICE_ITEMS = list(names.DEVICES)
RUN_UNTIL_ITEMS = [("all", "Everything", "Run every stage, up to the imported model"), *names.STOP_AFTER]
SCALE_ITEMS = [
    ("NONE", "Unscaled", "No markers: measurements are in model units"),
    ("MARKERS", "ArUco Markers", "Markers of one known size lie in the scene"),
    ("SCALE_BAR", "Scale Bar", "Two markers at a known distance (a scale bar)"),
    ("DISTANCE", "Typed Distance", "A distance typed between two vertices of the import (Scale from Distance)"),
]
STATUS_ITEMS = [
    ("IDLE", "Idle", "No run yet"),
    ("RUNNING", "Running", "The engine is working"),
    ("CANCELLING", "Cancelling", "Waiting for the engine to save its state and stop"),
    ("FINISHED", "Finished", "The last run finished"),
    ("CANCELLED", "Cancelled", "The last run was cancelled; Start resumes it"),
    ("FAILED", "Failed", "The last run failed; see the message"),
]
IMPORT_ITEMS = [
    ("NONE", "None", "Nothing imported yet"),
    ("IMPORTING", "Importing", "The result is being imported, a few objects per moment"),
    ("IMPORTED", "Imported", "The result is in the scene"),
    ("FAILED", "Failed", "The import failed; see the message"),
]
MAX_MESSAGES = 1000  # the run's log in the panel (its Log sub-panel scrolls); the job's events.jsonl has all
STATUS_MESSAGES = 8  # the status box shows the last few


def _view_changed(self, context) -> None:
    from . import importer

    importer.apply_view(context.scene)


def _deviation_range_changed(self, context) -> None:
    from . import drafts

    root = self.imported_collection
    if root is not None:
        drafts.recolour(root.all_objects, self.deviation_range_mm / 1000.0)


class YINGZAO_PG_photo_set(bpy.types.PropertyGroup):
    """One folder of photos of one part of the site, reconstructed on its own."""

    name: StringProperty(name="Name", description="What this part of the site is called, e.g. east wall")
    path: StringProperty(name="Folder", description="The folder that holds the photos", subtype="DIR_PATH")
    labels: StringProperty(
        name="Labels",
        subtype="DIR_PATH",
        description="Optional: a folder of label masks for a few of the photos (<photo>_element.png / "
        "<photo>_damage.png in Yingzao class ids, or LabelMe <photo>.json); the segmentation adapts "
        "to them before labelling the whole set",
    )
    # What the last run's ingest stage made of the folder (engine_client.read_ingest); -1: not yet run.
    photos_used: IntProperty(name="Photos used", default=-1)
    photos_rejected: IntProperty(name="Photos rejected", default=0)
    rejected_reasons: StringProperty(name="Why", description="The rejected files' reasons, counted")


class YINGZAO_PG_message(bpy.types.PropertyGroup):
    text: StringProperty()
    level: StringProperty(default="INFO")  # INFO, WARNING or ERROR


class YINGZAO_PG_result_row(bpy.types.PropertyGroup):
    """One row of the results box: the objects of one label, or the regions of one damage class."""

    kind: StringProperty()  # element or damage
    key: StringProperty()  # taxonomy key
    count: IntProperty()  # objects (elements) or regions (damage)
    area: FloatProperty()
    share: FloatProperty()  # damage: of the element area


class YINGZAO_PG_scene(bpy.types.PropertyGroup):
    photo_sets: CollectionProperty(type=YINGZAO_PG_photo_set)
    active_photo_set: IntProperty(default=0)
    preset: EnumProperty(name="Preset", items=PRESET_ITEMS, default=names.DEFAULT_PRESET)
    device: EnumProperty(name="Device", items=DEVICE_ITEMS, default="auto")
    workers: IntProperty(
        name="Workers",
        min=1,
        max=64,
        default=1,
        description="Photos the engine's depth stage works on at once: over 1, on a local Ray instance "
        "(or the Ray Cluster of the preferences). The result is the same; each worker takes a CPU core",
    )
    run_until: EnumProperty(
        name="Run",
        items=RUN_UNTIL_ITEMS,
        default="all",
        description="How far the engine goes; Start again later continues from there",
    )
    scale_source: EnumProperty(
        name="Scale", items=SCALE_ITEMS, default="NONE", description="Where the model's metric scale comes from"
    )
    marker_size_mm: FloatProperty(
        name="Marker Size (mm)",
        min=0.0,
        default=100.0,
        description="Side length of the printed ArUco markers (dictionary 4x4_50), black square only",
    )
    scale_bar_ids: StringProperty(
        name="Marker IDs", default="0,1", description="The two ArUco ids at the ends of the scale bar, e.g. 0,1"
    )
    scale_bar_mm: FloatProperty(
        name="Distance (mm)",
        min=0.0,
        default=1000.0,
        description="Distance between the centres of the two scale-bar markers",
    )
    control_points: StringProperty(
        name="Control Points",
        subtype="FILE_PATH",
        description="CSV of survey control markers: ArUco number, x, y, z in metres (z up), optionally 'check'. "
        "The sets that see three or more are placed in those coordinates; empty: none",
    )
    control_crs: StringProperty(
        name="Coordinate System",
        default="",
        description="The control points' coordinate system, recorded in the result (e.g. EPSG:25833); "
        "empty: a local survey grid",
    )
    job_dir: StringProperty(
        name="Job Folder",
        description="Where the engine keeps this job's work and results; empty: next to the .blend file",
        subtype="DIR_PATH",
    )
    engine_options: StringProperty(
        name="Engine Options",
        description="Extra engine command-line options for experts, e.g. --field.steps 3000 "
        "(see python -m engine run --help)",
    )

    # Run state, written by engine_client.drain().
    status: EnumProperty(name="Status", items=STATUS_ITEMS, default="IDLE")
    job_dir_used: StringProperty(name="Job folder of the last run", subtype="DIR_PATH")
    device_found: StringProperty(name="Device the engine uses")
    stage: StringProperty(name="Stage")
    done: IntProperty(name="Done", min=0)
    total: IntProperty(name="Total", min=0)
    progress: FloatProperty(name="Progress", min=0.0, max=1.0, subtype="FACTOR")
    eta_s: FloatProperty(name="Time left (s)", default=-1.0)
    status_text: StringProperty(name="Status text")
    error_code: StringProperty()
    error_message: StringProperty()
    error_hint: StringProperty()
    result_path: StringProperty(subtype="FILE_PATH")
    log_path: StringProperty(subtype="FILE_PATH")
    messages: CollectionProperty(type=YINGZAO_PG_message)
    active_message: IntProperty(name="Message", default=0)

    # The imported result, written by importer.
    import_status: EnumProperty(name="Import", items=IMPORT_ITEMS, default="NONE")
    import_message: StringProperty()
    import_progress: FloatProperty(min=0.0, max=1.0, subtype="FACTOR")
    imported_collection: PointerProperty(type=bpy.types.Collection, name="Imported collection")
    imported_units: StringProperty()
    results: CollectionProperty(type=YINGZAO_PG_result_row)
    show_damage: BoolProperty(
        name="Damage", default=True, update=_view_changed, description="Show the damage regions (viewport and render)"
    )
    color_by_label: BoolProperty(
        name="Colour by Label",
        default=False,
        update=_view_changed,
        description="Shade the objects in their label's colour instead of their textures "
        "(Solid view and Workbench renders)",
    )
    has_drafts: BoolProperty(name="The import has restoration drafts")
    typed_scale: StringProperty(
        name="Typed Scale",
        description="Metres per model unit per photo set, from Scale "
        "from Distance (SET=FACTOR pairs); passed to the engine at Start",
    )
    typed_scale_job: StringProperty(description="The job the typed scale belongs to")
    label_corrections: StringProperty(
        name="Label Corrections",
        default="[]",
        description="Set Label corrections not yet recorded in the job (JSON); passed to the engine at Start",
    )
    label_corrections_job: StringProperty(description="The job the pending label corrections belong to")
    label_corrections_request: StringProperty(description="The id of the request that carries them to the engine")
    true_distance_mm: FloatProperty(
        name="True Distance (mm)",
        default=1000.0,
        min=0.0,
        description="The real distance between the two selected vertices",
    )
    show_deviation: BoolProperty(
        name="Deviation",
        default=False,
        update=_view_changed,
        description="Shade the scanned objects by their deviation from the fitted "
        "restoration draft: blue inside, white on it, red outside (Solid view "
        "and Workbench renders)",
    )
    elevation_mm_per_pixel: FloatProperty(
        name="mm per Pixel",
        default=5.0,
        min=0.01,
        soft_max=100.0,
        description="Elevation: millimetres on the wall per pixel of the drawing "
        "(thousandths of a unit when unscaled; 5: a 4 m wall is 800 "
        "pixels wide)",
    )
    deviation_range_mm: FloatProperty(
        name="Range (mm)",
        default=20.0,
        min=0.1,
        soft_max=200.0,
        update=_deviation_range_changed,
        description="Deviation at full colour, +- this many millimetres (thousandths of a unit for an unscaled model)",
    )

    def push_message(self, text: str, level: str = "INFO") -> None:
        """Keep the last MAX_MESSAGES messages for the panel's log."""
        item = self.messages.add()
        item.text, item.level = text, level
        while len(self.messages) > MAX_MESSAGES:
            self.messages.remove(0)


CLASSES = (YINGZAO_PG_photo_set, YINGZAO_PG_message, YINGZAO_PG_result_row, YINGZAO_PG_scene)


def register_properties() -> None:
    bpy.types.Scene.yingzao = PointerProperty(type=YINGZAO_PG_scene)


def unregister_properties() -> None:
    del bpy.types.Scene.yingzao
