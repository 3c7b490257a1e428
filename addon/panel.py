"""The "Yingzao" tab of the 3D view's sidebar."""

import bpy

from . import engine_client, importer, sample_render
from .extension import is_file
from .properties import STATUS_MESSAGES


class YINGZAO_UL_photo_sets(bpy.types.UIList):
    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
        row = layout.row(align=True)
        row.prop(item, "name", text="", emboss=False, icon="IMAGE_DATA")
        row.label(text=bpy.path.basename(item.path.rstrip("/\\")) or "(no folder)")


class YINGZAO_UL_messages(bpy.types.UIList):
    """The run's log: every message the engine sent (the last MAX_MESSAGES), scrollable."""

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
        icon = {"WARNING": "ERROR", "ERROR": "CANCEL"}.get(item.level, "DOT")
        layout.label(text=item.text, icon=icon)


class _Tab:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Yingzao"


class YINGZAO_PT_main(_Tab, bpy.types.Panel):
    """The tab: Start or Cancel and the run's status; the sub-panels below hold the rest."""

    bl_label = "Yingzao"
    bl_idname = "YINGZAO_PT_main"

    def draw(self, context):
        layout = self.layout
        state = context.scene.yingzao
        running = engine_client.is_running()
        row = layout.row(align=True)
        row.scale_y = 1.4
        if running:
            row.operator("yingzao.cancel", icon="CANCEL")
        else:
            label = "Resume" if state.status in ("CANCELLED", "FAILED") and state.job_dir_used else "Start"
            row.operator("yingzao.start", icon="PLAY", text=label)
        if state.status != "IDLE":
            _draw_status(layout, state, running)


class YINGZAO_PT_photo_sets(_Tab, bpy.types.Panel):
    bl_label = "Photo Sets"
    bl_idname = "YINGZAO_PT_photo_sets"
    bl_parent_id = "YINGZAO_PT_main"

    def draw(self, context):
        layout = self.layout
        state = context.scene.yingzao
        running = engine_client.is_running()
        row = layout.row()
        row.template_list("YINGZAO_UL_photo_sets", "", state, "photo_sets", state, "active_photo_set", rows=3)
        buttons = row.column(align=True)
        buttons.operator("yingzao.photo_set_add", icon="ADD", text="")
        buttons.operator("yingzao.photo_set_remove", icon="REMOVE", text="")
        job = sample_render.current()
        if job is not None and not job.finished:
            layout.progress(
                factor=job.done / max(1, job.total),
                type="BAR",
                text=f"Sample {job.sample}: {job.message or 'starting'}",
            )
        else:
            layout.operator("yingzao.sample_add", icon="SCENE_DATA")
        if 0 <= state.active_photo_set < len(state.photo_sets):
            item = state.photo_sets[state.active_photo_set]
            box = layout.box()
            box.enabled = not running
            box.prop(item, "name")
            box.prop(item, "path")
            box.prop(item, "labels")
            if item.photos_used >= 0:
                text = f"{item.photos_used} photos used"
                if item.photos_rejected:
                    text += f", {item.photos_rejected} rejected ({item.rejected_reasons})"
                box.label(text=text, icon="ERROR" if item.photos_rejected else "CHECKMARK")


class YINGZAO_PT_options(_Tab, bpy.types.Panel):
    bl_label = "Options"
    bl_idname = "YINGZAO_PT_options"
    bl_parent_id = "YINGZAO_PT_main"

    def draw(self, context):
        state = context.scene.yingzao
        col = self.layout.column()
        col.enabled = not engine_client.is_running()
        col.prop(state, "preset")
        col.prop(state, "device")
        col.prop(state, "workers")
        col.prop(state, "run_until")
        col.prop(state, "scale_source")
        if state.scale_source == "MARKERS":
            col.prop(state, "marker_size_mm")
        elif state.scale_source == "SCALE_BAR":
            row = col.row(align=True)
            row.prop(state, "scale_bar_ids")
            row.prop(state, "scale_bar_mm")
        elif state.scale_source == "DISTANCE":
            col.label(
                text=f"Metres per unit: {state.typed_scale}"
                if state.typed_scale
                else "Type a distance on the import: Edit Mode, two vertices, Scale from Distance",
                icon="INFO",
            )
        col.prop(state, "control_points")
        if state.control_points.strip():
            col.prop(state, "control_crs")
        col.prop(state, "job_dir")


class YINGZAO_PT_result(_Tab, bpy.types.Panel):
    bl_label = "Result"
    bl_idname = "YINGZAO_PT_result"
    bl_parent_id = "YINGZAO_PT_main"

    def draw(self, context):
        state = context.scene.yingzao
        _draw_results(self.layout, context, state, engine_client.is_running())


class YINGZAO_PT_log(_Tab, bpy.types.Panel):
    bl_label = "Log"
    bl_idname = "YINGZAO_PT_log"
    bl_parent_id = "YINGZAO_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        state = context.scene.yingzao
        self.layout.template_list("YINGZAO_UL_messages", "", state, "messages", state, "active_message", rows=8)
        if state.log_path:
            self.layout.label(text=f"Engine log: {state.log_path}")


class YINGZAO_PT_advanced(_Tab, bpy.types.Panel):
    bl_label = "Advanced"
    bl_idname = "YINGZAO_PT_advanced"
    bl_parent_id = "YINGZAO_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        state = context.scene.yingzao
        col = layout.column()
        col.enabled = not engine_client.is_running()
        col.prop(state, "engine_options")
        if state.device_found:
            layout.label(text=f"The engine ran on: {state.device_found}", icon="MEMORY")
        if state.job_dir_used:
            row = layout.row(align=True)
            for stage, text in (("ipsa", "Labels"), ("depth", "Depth"), ("field", "Renders"), ("mesh", "Mesh")):
                row.operator("yingzao.open_previews", text=text, icon="IMAGE_DATA").stage = stage


def _draw_results(layout, context, state, running):
    """After a run: Import, then the objects per label, the damage table and the toggles."""
    job = importer.current()
    has_package = bool(state.job_dir_used) and is_file(importer.package_manifest(state.job_dir_used))
    if not (has_package or state.import_status != "NONE"):
        layout.label(text="No result yet: press Start, or import a package")
        layout.operator("yingzao.import_package", icon="IMPORT", text="Import Package…")
        return
    box = layout.column()
    if state.import_status == "IMPORTING" and job is not None:
        row = box.row(align=True)
        row.progress(factor=state.import_progress, type="BAR", text=f"Importing {job.done}/{job.total}")
        row.operator("yingzao.cancel_import", icon="CANCEL", text="")
        return
    if state.import_status == "FAILED":
        col = box.column(align=True)
        col.alert = True
        for line in _wrap(state.import_message):
            col.label(text=line)
    imported = state.import_status == "IMPORTED" and state.imported_collection is not None
    if imported:
        unit = "m²" if state.imported_units == "metres" else "units²"
        col = box.column(align=True)
        for index, row in enumerate(state.results):
            if row.kind != "element":
                continue
            op = col.operator(
                "yingzao.select_result",
                emboss=False,
                icon="RESTRICT_SELECT_OFF",
                text=f"{row.name}: {row.count} object{'s' if row.count != 1 else ''}, {row.area:.3g} {unit}",
            )
            op.index = index
        _draw_damage_table(box, state, unit)
        toggles = box.row(align=True)
        toggles.prop(state, "show_damage", toggle=True, icon="ERROR")
        toggles.prop(state, "color_by_label", toggle=True, icon="COLOR")
        if state.has_drafts:
            _draw_draft_tools(box, state)
        if state.imported_units != "metres":
            box.label(
                text="Unscaled: lengths are in model units (add markers for metres, or select two "
                "vertices in Edit Mode and type their distance)",
                icon="INFO",
            )
        edit = context.active_object is not None and context.active_object.mode == "EDIT"
        if edit:
            row = box.row(align=True)
            row.prop(state, "true_distance_mm")
            row.operator("yingzao.scale_from_distance", icon="DRIVER_DISTANCE").distance_mm = state.true_distance_mm
        _draw_set_label(box, state, edit)
    row = box.row(align=True)
    row.enabled = not running
    row.operator("yingzao.import_result", icon="IMPORT", text="Re-import" if imported else "Import")
    row.operator("yingzao.open_report", icon="TEXT", text="Report")
    row.operator("yingzao.open_job_folder", icon="FILE_FOLDER", text="Folder")


def _draw_status(layout, state, running):
    box = layout.box()
    if running or state.status == "FINISHED":
        eta = f" · about {state.eta_s:.0f} s left" if state.eta_s >= 0 and running else ""
        count = f" {state.done}/{state.total}" if state.total else ""
        box.progress(factor=state.progress, type="BAR", text=f"{state.stage or 'engine'}{count}{eta}")
    icon = {"FAILED": "ERROR", "CANCELLED": "CANCEL", "FINISHED": "CHECKMARK"}.get(state.status, "TIME")
    box.label(text=state.status_text or state.status.title(), icon=icon)
    if state.status == "FAILED" and state.error_message:
        col = box.column(align=True)
        col.alert = True
        for line in _wrap(state.error_message):
            col.label(text=line)
        for line in _wrap(state.error_hint):
            box.label(text=line, icon="INFO")
    if state.job_dir_used:
        box.operator("yingzao.open_job_folder", icon="FILE_FOLDER")
    if state.messages:  # the last few; the Log sub-panel has them all
        msgs = box.column(align=True)
        for message in list(state.messages)[-STATUS_MESSAGES:]:
            icon = {"WARNING": "ERROR", "ERROR": "CANCEL"}.get(message.level, "DOT")
            msgs.label(text=message.text[:160], icon=icon)


def _wrap(text: str, width: int = 60) -> list[str]:
    lines, line = [], ""
    for word in text.split():
        if line and len(line) + 1 + len(word) > width:
            lines.append(line)
            line = word
        else:
            line = f"{line} {word}".strip()
    return lines + ([line] if line else [])


def _draw_damage_table(box, state, unit: str) -> None:
    """The condition report's damage classes: regions, area and share; a click selects a class."""
    damage_rows = [(i, r) for i, r in enumerate(state.results) if r.kind == "damage"]
    if not damage_rows:
        box.label(text="No damage regions found", icon="CHECKMARK")
        return
    table = box.column(align=True)
    header = table.row()
    header.label(text="Damage")
    header.label(text="Regions")
    header.label(text=f"Area ({unit})")
    header.label(text="Share")
    for index, row in damage_rows:
        line = table.row()
        op = line.operator("yingzao.select_result", emboss=False, text=row.name.split(" (")[0])
        op.index = index
        line.label(text=str(row.count))
        line.label(text=f"{row.area:.3g}")
        line.label(text=f"{100 * row.share:.2f} %")


def _draw_draft_tools(box, state) -> None:
    """Deviation shading with its range, and Elevation at the typed mm per pixel."""
    metres = state.imported_units == "metres"
    deviation = box.row(align=True)
    deviation.prop(state, "show_deviation", toggle=True, icon="MOD_LENGTH")
    deviation.prop(state, "deviation_range_mm", text="+- mm" if metres else "+- 1/1000 unit")
    elevation = box.row(align=True)
    elevation.prop(state, "elevation_mm_per_pixel", text="mm/px" if metres else "1/1000 unit/px")
    elevation.operator("yingzao.elevation", icon="VIEW_ORTHO")


def _draw_set_label(box, state, edit: bool) -> None:
    """Set Label and how many of its corrections wait for Start."""
    from .labels import pending

    box.operator_menu_enum(
        "yingzao.set_label",
        "label",
        icon="GROUP_VERTEX",
        text="Set Label of Selected Faces" if edit else "Set Label of Selected Objects",
    )
    waiting = len(pending(state))
    if waiting:
        box.label(text=f"{waiting} label correction(s) wait for Start", icon="INFO")


CLASSES = (
    YINGZAO_UL_photo_sets,
    YINGZAO_UL_messages,
    YINGZAO_PT_main,
    YINGZAO_PT_photo_sets,
    YINGZAO_PT_options,
    YINGZAO_PT_result,
    YINGZAO_PT_log,
    YINGZAO_PT_advanced,
)
