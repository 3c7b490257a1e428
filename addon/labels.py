"""Set Label: the modeler corrects what the engine labelled, and the next Start follows (issue 34).

:func:`set_label` takes the selected faces of imported element objects (Edit Mode) or
whole selected objects (Object Mode) and keeps, in the scene, a pending correction per
object: its photo set, its name in the package, the new element label and, for faces,
their centres in the package's frame (Blender's coordinates of the import, less the
modeler's typed scale). Whole objects take their new label and colour at once. The next
Start hands the pending corrections to the engine (``run --corrections FILE``; the file
carries a request id), which records them in the job (``corrections.json``): labels,
objects, drafts and the report of the new results follow them, and they outlive every
later run. Once the job holds the request, the scene's pending list is cleared
(:func:`settle`, when the run ends and before the next Start). The operator is one undo
step (from Edit Mode it returns to Object Mode, as Scale from Distance does, so the step
is the scene's); the pending list is scene data, so a re-import keeps it.
"""

import json
import tempfile
import uuid
from pathlib import Path

import bmesh
import bpy
from mathutils import Vector

from ..engine.core import taxonomy
from ..engine.core.names import CORRECTIONS_FILE  # in the job folder, written by the engine (engine/corrections.py)


class LabelError(Exception):
    """Why the label cannot be set, said to the user."""


def pending(state) -> list[dict]:
    try:
        entries = json.loads(state.label_corrections or "[]")
    except ValueError:
        return []
    return entries if isinstance(entries, list) else []


def _package_name(obj) -> str:
    """The object's name in its package (``wall_03``), from its id (``<set>-wall_03``)."""
    ident, set_id = obj.get("yingzao_id", ""), obj.get("set", "")
    return ident[len(set_id) + 1 :] if ident.startswith(f"{set_id}-") else ident


def _blender_per_package(root, set_id: str) -> float:
    """Blender units per package unit of one set (the modeler's typed scale applied in Blender)."""
    try:
        entry = json.loads(root.get("yz_set_scales", "{}")).get(set_id, {}) if root is not None else {}
    except ValueError:
        entry = {}
    return float(entry.get("metres_per_unit", 1.0)) if entry.get("source") == "typed distance" else 1.0


def _targets(context) -> list:
    objects = list(context.objects_in_mode) if context.mode == "EDIT_MESH" else list(context.selected_objects)
    if not objects:
        raise LabelError("Select imported objects (Object Mode) or their faces (Edit Mode) to set a label")
    foreign = [o.name for o in objects if o.get("kind") != "element" or "yingzao_id" not in o]
    if foreign:
        raise LabelError(
            f"{foreign[0]} is not an element object of a Yingzao import (damage regions and drafts "
            "follow their elements)"
        )
    return objects


def _selected_face_points(obj, scale: float) -> list[list[float]]:
    """Centres of the selected faces of ``obj`` (in Edit Mode) in the package's frame."""
    mesh = bmesh.from_edit_mesh(obj.data)
    origin = Vector(obj.get("centroid", (0.0, 0.0, 0.0)))
    return [
        [round(float(x) / scale, 6) for x in (face.calc_center_median() + origin)] for face in mesh.faces if face.select
    ]


def set_label(context, label: str) -> tuple[int, int]:
    """Record ``label`` for the selection; (objects, faces) it covers (faces 0: whole objects)."""
    from .importer import JOB_KEY, label_colour

    if label not in taxonomy.ELEMENT_BY_KEY or label == "background":
        raise LabelError(f"{label!r} is not an element label")
    state = context.scene.yingzao
    objects = _targets(context)
    jobs = {o.get(JOB_KEY, "") for o in objects}
    if len(jobs) != 1 or not next(iter(jobs)):
        raise LabelError("The selection mixes imports of different jobs; correct one job's objects at a time")
    job = next(iter(jobs))
    entries = pending(state) if state.label_corrections_job == job else []
    faces = 0
    for obj in objects:
        entry = {"set": obj.get("set", ""), "object": _package_name(obj), "label": label}
        if context.mode == "EDIT_MESH":
            points = _selected_face_points(obj, _blender_per_package(state.imported_collection, entry["set"]))
            if not points:
                continue
            entry["points"] = points
            faces += len(points)
        else:
            obj["label"], obj["label_id"] = label, taxonomy.ELEMENT_BY_KEY[label].id
            obj.color = label_colour("element", label)
        entries.append(entry)
    if not entries or (context.mode == "EDIT_MESH" and faces == 0):
        raise LabelError("No faces are selected: select the faces to relabel in Edit Mode")
    if context.mode == "EDIT_MESH":  # back to Object Mode: the step is the scene's, undone as one
        bpy.ops.object.mode_set(mode="OBJECT")
    state.label_corrections = json.dumps(entries)
    state.label_corrections_job = job
    return len(objects), faces


def request_file(state, job_dir: Path) -> Path | None:
    """The pending corrections of ``job_dir`` as a request file for the engine (None: none)."""
    settle(state, job_dir)
    entries = pending(state)
    if not entries or state.label_corrections_job != str(Path(job_dir).resolve()):
        return None
    if not state.label_corrections_request:
        state.label_corrections_request = uuid.uuid4().hex
    path = Path(tempfile.gettempdir()) / f"yingzao-corrections-{state.label_corrections_request}.json"
    path.write_text(json.dumps({"request": state.label_corrections_request, "corrections": entries}), encoding="utf-8")
    return path


def settle(state, job_dir: Path) -> bool:
    """Clear the pending corrections once the job records their request; whether it did."""
    request = state.label_corrections_request
    if not request or state.label_corrections_job != str(Path(job_dir).resolve()):
        return False
    try:
        recorded = json.loads((Path(job_dir) / CORRECTIONS_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    if any(e.get("request") == request for e in recorded.get("corrections", [])):
        state.label_corrections = "[]"
        state.label_corrections_request = ""
        return True
    return False
