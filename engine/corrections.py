"""The modeler's label corrections, recorded in the job; the mesh stage follows them (issue 34).

In Blender, **Set Label** gives selected faces (Edit Mode) or whole objects an element
label. The add-on hands the next Start a request file (``run --corrections FILE``)::

    {"request": "5f0c...", "corrections": [{"set": "portal", "object": "wall_03", "label": "column",
                                            "points": [[x, y, z], ...]}]}  # package frame; no "points": all

naming the objects of the package the modeler sees. The engine resolves it at once
against the mesh stage's surface: each point to the nearest face of that object (the
whole object without points), kept as those faces' centroids in the surface's own frame,
so that a correction outlives the mesh it was made on; each keeps the ``request`` id (the
add-on clears what it has pending once the job holds it). The job keeps them, in order, in
``corrections.json`` beside ``job.json``; the mesh stage's fingerprint includes them, so
the next run labels again, splits, drafts and reports with them. When the mesh stage
labels a surface, each corrected centroid gives its label to the nearest face within
``radius`` (later corrections over earlier ones), after the graph cut and before the
split into objects.
"""

import hashlib
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.spatial import cKDTree

from . import files
from .core import taxonomy
from .core.names import CORRECTIONS_FILE
from .errors import EngineError
from .records import MeshArrays
from .stages import outputs

if TYPE_CHECKING:
    from .job import Job

FILE = CORRECTIONS_FILE
FIX = (
    'give a JSON file {"corrections": [{"set": SET, "object": OBJECT, "label": LABEL, '
    '"points": [[x, y, z], ...]}]} (no "points": the whole object)'
)


def read_request(path: Path) -> list[dict[str, Any]]:
    """The corrections a request file asks for, checked; CORRECTIONS_INVALID naming the file otherwise."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise EngineError(
            "CORRECTIONS_INVALID", f"the corrections file {path} cannot be read ({exc.strerror})", FIX
        ) from None
    except ValueError as exc:
        raise EngineError("CORRECTIONS_INVALID", f"the corrections file {path} is not JSON ({exc})", FIX) from None
    entries = data.get("corrections") if isinstance(data, dict) else None
    if not isinstance(entries, list):
        raise EngineError("CORRECTIONS_INVALID", f'{path} has no list "corrections"', FIX)
    for n, entry in enumerate(entries, 1):
        where = f"{path}, correction {n}"
        if not isinstance(entry, dict) or not all(isinstance(entry.get(k), str) for k in ("set", "object", "label")):
            raise EngineError("CORRECTIONS_INVALID", f'{where} needs "set", "object" and "label" names', FIX)
        if entry["label"] not in taxonomy.ELEMENT_BY_KEY:
            raise EngineError(
                "CORRECTIONS_INVALID",
                f"{where}: unknown element label {entry['label']!r}",
                f"use one of {', '.join(taxonomy.ELEMENT_BY_KEY)}",
            )
        points = entry.get("points")
        if points is not None:
            try:
                array = np.asarray(points, float).reshape(-1, 3)
            except (TypeError, ValueError):
                array = None
            if array is None or not len(array) or not np.isfinite(array).all():
                raise EngineError("CORRECTIONS_INVALID", f'{where}: "points" must be a list of [x, y, z]', FIX)
    request = str(data.get("request", ""))
    return [{**entry, "request": request} for entry in entries]


def resolve(job: "Job", entries: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each request entry as the faces it means: their centroids in the surface's frame (the
    unit box), with the label. Needs the mesh stage's output of the entry's set."""
    resolved = []
    meshes: dict[str, Any] = {}
    frames: dict[str, np.ndarray] = {}  # per set: unit_from_export, read once
    for n, entry in enumerate(entries, 1):
        set_id = entry["set"]
        if set_id not in meshes:
            if not (job.stage_dir("mesh") / set_id / MeshArrays.FILE).is_file():
                raise EngineError(
                    "CORRECTIONS_INVALID",
                    f"correction {n}: photo set {set_id!r} has no labelled surface in this job yet",
                    "run the job (Start) once before correcting labels",
                )
            meshes[set_id] = outputs.MeshSet.load(job, set_id)
        mesh = meshes[set_id]
        objects = {o.name: o for o in mesh.objects if o.kind == "element"}
        if entry["object"] not in objects:
            raise EngineError(
                "CORRECTIONS_INVALID",
                f"correction {n}: set {set_id!r} has no element object {entry['object']!r}",
                "correct an imported object of this job's latest results (import them again after a run)",
            )
        faces = objects[entry["object"]].face_index
        centroids = mesh.arrays.vertices[mesh.arrays.faces[faces]].mean(1)
        if entry.get("points") is not None:
            if set_id not in frames:
                frames[set_id] = _unit_from_package(job, set_id, mesh)
            frame = frames[set_id]
            unit = np.asarray(entry["points"], float).reshape(-1, 3) @ frame[:3, :3].T + frame[:3, 3]
            centroids = centroids[np.unique(cKDTree(centroids).query(unit)[1])]
        resolved.append(
            {
                "set": set_id,
                "label": entry["label"],
                "object": entry["object"],
                "request": entry.get("request", ""),
                "centroids": np.round(centroids, 6).tolist(),
            }
        )
    return resolved


def _unit_from_package(job: "Job", set_id: str, mesh: Any) -> np.ndarray:
    """The 4x4 taking the result package's frame (what Blender shows) back to the surface's own."""
    _, scale = outputs.packaged_set(job, outputs.sfm_summary(job, set_id))
    _, export_from_unit = mesh.package_frame(job, job.config.export.upright, scale)
    return np.linalg.inv(np.asarray(export_from_unit, float))


def load(job_root: Path) -> list[dict[str, Any]]:
    """The job's corrections, oldest first ([] when there are none)."""
    path = Path(job_root) / FILE
    if not path.is_file():
        return []
    return files.read_json(path).get("corrections", [])


def record(job: "Job", resolved: list[dict[str, Any]]) -> None:
    """Add ``resolved`` corrections to the job's, after those it has."""
    if resolved:
        files.write_json(job.root / FILE, {"schema": 1, "corrections": load(job.root) + resolved})


def fingerprint(job_root: Path) -> str:
    """A digest of the job's corrections (the mesh stage's input)."""
    return hashlib.sha256(json.dumps(load(job_root), sort_keys=True).encode()).hexdigest()[:16]


def apply(
    entries: list[dict[str, Any]],
    set_id: str,
    vertices: np.ndarray,
    faces: np.ndarray,
    element: np.ndarray,
    radius: float,
) -> tuple[np.ndarray, int]:
    """``element`` [F] with the corrections of ``set_id`` laid over it (each centroid's label to
    the nearest face within ``radius``, later over earlier), and how many faces changed."""
    out = element.copy()
    mine = [e for e in entries if e["set"] == set_id]
    if not mine or not len(faces):
        return out, 0
    tree = cKDTree(vertices[faces].mean(1))
    for entry in mine:
        distance, nearest = tree.query(np.asarray(entry["centroids"], float).reshape(-1, 3))
        out[nearest[distance <= radius]] = taxonomy.ELEMENT_BY_KEY[entry["label"]].id
    return out, int((out != element).sum())
