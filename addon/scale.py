"""Scale from a known distance: the modeler picks two vertices of an imported object, types
their true distance, and the whole photo set's import becomes metres.

:func:`measure` reads the two selected vertices (Edit Mode) and :func:`scale_set` scales
the set's objects about the package origin: each mesh's vertices and the object's
location (so object scale stays 1, as modelling wants), the cameras' positions, every
length and area among the custom properties, the drafts (their record, their deviation
attribute and colours) and the results box. The factor is kept in the scene
(``typed_scale``, the engine's ``export.typed-scale`` syntax, with the job it belongs to):
the next Start passes it to the engine, whose package then comes out in metres (the
drafts and the report follow), and a re-import of a package that is still unscaled
applies it again.
"""

import json

import bmesh
import bpy
import numpy as np
from mathutils import Matrix

from ..engine.core.names import parse_typed_scale
from . import drafts, points

LENGTHS = ("radius", "height", "diameter", "thickness", "deviation_rms", "deviation_max", "deviation_tolerance")
LENGTH_LISTS = ("centroid", "bbox_min", "bbox_max", "center", "origin", "size", "block_sizes")
AREAS = ("area", "outline_area")


class ScaleError(Exception):
    """Why the scale cannot be set, said to the user."""


def measure(obj) -> float:
    """The distance (Blender units, world space) between the two selected vertices of ``obj`` in Edit Mode."""
    if obj is None or obj.type != "MESH" or obj.mode != "EDIT":
        raise ScaleError("Scale from Distance works in Edit Mode: select two vertices of an imported object")
    mesh = bmesh.from_edit_mesh(obj.data)
    chosen = [v.co.copy() for v in mesh.verts if v.select]
    if len(chosen) != 2:
        raise ScaleError(f"Select exactly two vertices whose true distance you know ({len(chosen)} are selected)")
    a, b = (obj.matrix_world @ c for c in chosen)
    distance = (a - b).length
    if distance <= 0:
        raise ScaleError("The two selected vertices are at the same place; pick two vertices apart")
    return distance


def scale_record(record: dict, factor: float) -> dict:
    """A draft record (or any manifest-like record) with its lengths and areas scaled."""
    out = dict(record)
    for key in ("radius", "height", "thickness"):
        if out.get(key) is not None:
            out[key] = out[key] * factor
    for key in ("center", "origin", "size"):
        if key in out:
            out[key] = [x * factor for x in out[key]]
    if "outline_uv" in out:
        out["outline_uv"] = [[x * factor for x in p] for p in out["outline_uv"]]
    if out.get("outline_area") is not None:
        out["outline_area"] = out["outline_area"] * factor**2
    if "deviation" in out:
        out["deviation"] = {
            k: (v * factor if k in ("rms", "max", "tolerance") else v) for k, v in out["deviation"].items()
        }
    if "blocks" in out:
        out["blocks"] = [scale_record(block, factor) for block in out["blocks"]]
    return out


def _scale_properties(obj, factor: float) -> None:
    for key in LENGTHS:
        if key in obj:
            obj[key] = obj[key] * factor
    for key in LENGTH_LISTS:
        if key in obj:
            obj[key] = [x * factor for x in obj[key]]
    for key in AREAS:
        if key in obj:
            obj[key] = obj[key] * factor**2
    for key in list(obj.keys()):
        if key.startswith("damage_") and key.endswith("_area"):
            obj[key] = obj[key] * factor**2
    if "yz_draft" in obj:
        obj["yz_draft"] = json.dumps(scale_record(json.loads(obj["yz_draft"]), factor))
    if "units" in obj:
        obj["units"] = "metres"


def set_objects(root, set_id: str) -> list:
    """Every object of one photo set in an import (a single-set import: all of them)."""
    return [o for o in root.all_objects if o.get("set", set_id) == set_id]


def scale_set(scene, root, set_id: str, factor: float, value_range: float) -> int:
    """Scale one set's imported objects by ``factor`` about the package origin; how many."""
    objects = set_objects(root, set_id)
    for obj in objects:
        if obj.type == "MESH":
            obj.data.transform(Matrix.Scale(factor, 4))
            if drafts.DEVIATION in obj.data.attributes:
                values = np.empty(len(obj.data.vertices), np.float32)
                obj.data.attributes[drafts.DEVIATION].data.foreach_get("value", values)
                drafts.set_deviation(obj.data, values * factor, value_range)
            points.rescale(obj, factor)
        obj.location = obj.location * factor
        _scale_properties(obj, factor)
    root["units"] = "metres"
    state = scene.yingzao
    for row in state.results:
        row.area *= factor**2
    state.imported_units = "metres"
    return len(objects)


def typed_factor(state, job_key: str, set_id: str) -> float | None:
    """The metres per model unit the scene keeps for one set of one job (None: none typed)."""
    if state.typed_scale_job != job_key:
        return None
    return (parse_typed_scale(state.typed_scale) or {}).get(set_id)


def set_scales(root) -> dict:
    """{set id: {"source", "metres_per_unit"}} of an import: what its Blender units are per set."""
    return json.loads(root.get("yz_set_scales", "{}"))


def apply_typed_scale(scene, root, job_key: str, value_range: float) -> list[str]:
    """After an import: the sets whose package is still unscaled but have a typed scale in the
    scene get it applied (a re-import keeps the modeler's scale); the sets scaled."""
    scales, done = set_scales(root), []
    for set_id, entry in scales.items():
        factor = typed_factor(scene.yingzao, job_key, set_id)
        if factor is not None and entry.get("source") == "unscaled":
            scale_set(scene, root, set_id, factor, value_range)
            scales[set_id] = {"source": "typed distance", "metres_per_unit": factor}
            done.append(set_id)
    root["yz_set_scales"] = json.dumps(scales)
    return done


def record(state, job_key: str, set_id: str, metres_per_unit: float) -> None:
    """Keep a set's typed scale in the scene (the engine's ``export.typed-scale`` syntax)."""
    scales = (parse_typed_scale(state.typed_scale) or {}) if state.typed_scale_job == job_key else {}
    scales[set_id] = metres_per_unit
    state.typed_scale = ",".join(f"{k}={v:.9g}" for k, v in sorted(scales.items()))
    state.typed_scale_job = job_key
    state.scale_source = "DISTANCE"


def scale_from_distance(scene, obj, true_mm: float, value_range: float) -> float:
    """Scale ``obj``'s photo set so the two selected vertices are ``true_mm`` apart; the factor applied."""
    if not true_mm > 0:
        raise ScaleError(f"{true_mm} mm: type the true distance between the two vertices, in millimetres")
    state = scene.yingzao
    root = state.imported_collection
    if root is None or obj is None or obj.name not in root.all_objects:
        raise ScaleError("Select two vertices of an object of the current Yingzao import")
    measured = measure(obj)
    set_id = obj.get("set", "")
    scales = set_scales(root)
    current = scales.get(set_id, {"source": "unscaled", "metres_per_unit": 1.0})
    if current.get("source") not in ("unscaled", "typed distance"):
        raise ScaleError(
            f"The set '{set_id}' is scaled by its {current.get('source')}; Scale from Distance is for "
            "sets without markers"
        )
    factor = true_mm / 1000.0 / measured
    bpy.ops.object.mode_set(mode="OBJECT")
    scale_set(scene, root, set_id, factor, value_range)
    metres_per_unit = float(current.get("metres_per_unit") or 1.0) * factor
    scales[set_id] = {"source": "typed distance", "metres_per_unit": metres_per_unit}
    root["yz_set_scales"] = json.dumps(scales)
    record(state, root.get("yingzao_job", ""), set_id, metres_per_unit)
    return factor  # in Object Mode: the whole change is one (global) undo step
