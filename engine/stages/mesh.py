"""Stage ``mesh``: the surface of every photo set, labelled per face and split into objects.

Per photo set, ``engine.extract.build.build_surface`` makes the surface from
``mesh.method``: ``mvs`` (default) fuses the depth stage's multi-view stereo maps into a
truncated signed distance field, ``fusion`` the field's rendered depths, ``density``
contours the field's density; faces too few maps end on, or that more maps see through,
go; floaters, small holes, quadric decimation to ``max_faces``. Every face takes its
element and damage probabilities from the IPSA maps of the photos that see it, times the
semantic field's (``label_source``), smoothed over neighbouring faces; then one object
per element label and connected instance (each column its own) and one per damage
region; each face records whether a depth map measured it.

Outputs in ``mesh/<set id>/`` (unit-box frame; ``scene_from_unit`` maps it to the
scene): ``mesh.npz`` (vertices, faces, per-face element / damage / confidences /
field colour / measured, the objects' faces), ``mesh.json`` (objects with their measured
share, counts, times), ``preview.png`` (a training photo | element labels | damage).
"""

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..config import MeshConfig
from ..errors import EngineError
from ..reporting import StageProgress
from .per_set import run_sets

NAME = "mesh"
VERSION = 2
DEPENDS: tuple[str, ...] = ("sfm", "ipsa", "depth", "field")


def inputs(job: Any, cfg: MeshConfig) -> dict[str, Any]:
    return {"eval_every": job.config.field.eval_every}


def run(job: Any, cfg: MeshConfig, progress: StageProgress) -> dict[str, Any]:
    field_summary = json.loads((job.stage_dir("field") / "field.json").read_text(encoding="utf-8"))
    summaries = run_sets(progress.workdir, field_summary["sets"],
                         lambda photo_set, work: mesh_set(job, photo_set, cfg, progress, work), "mesh.json",
                         keep_partial=False)
    return {"manifest": "mesh.json", "faces": {s["id"]: s["faces"] for s in summaries},
            "objects": {s["id"]: len(s["objects"]) for s in summaries}}


def mesh_set(job: Any, photo_set: dict[str, Any], cfg: MeshConfig, progress: StageProgress, work) -> dict[str, Any]:
    import torch

    from ..device import detect_device
    from ..extract import labels as face_labels
    from ..extract import surface as extraction
    from ..extract.build import build_surface
    from ..extract.field_io import load_field
    from ..extract.split import split_objects
    from ..field.data import load_sfm_set

    name, set_id = photo_set["name"], photo_set["id"]
    device = "cuda" if detect_device(job.spec.device).startswith("cuda") else "cpu"
    try:
        saved = load_field(job.stage_dir("field") / set_id / "field.pt", device)
        data = load_sfm_set(job.stage_dir("sfm") / set_id, eval_every=job.config.field.eval_every)
    except ValueError as exc:
        raise EngineError("MESH_BAD_INPUT", str(exc), "rerun the field stage (python -m engine field --job "
                          f"{job.root} --force)") from None

    def reporting(message: str):
        """A progress callback that is also a cancellation point."""
        def report(done: int, total: int) -> None:
            progress.check()
            progress.update(done, total, message.format(done=done, total=total))
        return report

    views = [data.views[i] for i in data.train_views]
    measured = mvs_depths(job, set_id) if cfg.method == "mvs" or cfg.label_source != "field" else []
    started = time.monotonic()
    with torch.inference_mode():
        try:
            built = build_surface(cfg.method, saved, views, measured, cfg, reporting, name)
        except ValueError as exc:
            raise EngineError("MESH_EMPTY", f"{name}: {exc}", empty_fix(job, set_id, cfg.method)) from None
        surface = built.surface
        progress.update(0, 1, f"{name}: labelling {len(surface.faces)} faces")
        cell = 2.0 / saved.field.spec.finest_resolution
        query = face_labels.query_faces(saved, surface.vertices, surface.faces, 0.5 * cell)
    element_p, damage_p = query["element"], query["damage"]
    if cfg.label_source != "field":
        element_p, damage_p = photo_probabilities(job, set_id, views, surface, element_p, damage_p,
                                                  use_field=cfg.label_source == "both")
    face_measured = (extraction.face_support(surface, measured, built.region.spacing) >= 1 if measured
                     else np.zeros(len(surface.faces), bool))
    adjacency = face_labels.face_adjacency(surface.faces)
    result = face_labels.label_faces(element_p, damage_p, surface.vertices, surface.faces,
                                     smoothing=cfg.smoothing, min_island_share=cfg.min_island_share,
                                     damage_threshold=cfg.damage_threshold, min_damage_share=cfg.min_damage_share,
                                     adjacency=adjacency)
    objects = split_objects(result.element, result.damage, adjacency, surface.areas,
                            keep_background=cfg.keep_background)
    built.seconds["labels"] = round(time.monotonic() - started - sum(built.seconds.values()), 2)
    write_set(work, saved, data, built, query, result, face_measured, objects)
    summary = set_summary(photo_set, cfg, saved, built, result, face_measured, objects)
    (work / "mesh.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
    progress.metric("faces", int(len(surface.faces)))
    progress.metric("objects", len(objects))
    return summary


def empty_fix(job: Any, set_id: str, method: str) -> str:
    if method == "mvs":
        return (f"check the depth stage's previews ({job.stage_dir('depth') / set_id / 'previews'}); "
                "take more overlapping photos")
    return ("the field learned no surface: check the field stage's renders "
            f"({job.stage_dir('field') / set_id / 'renders'}) and train longer")


def write_set(work: Path, saved: Any, data: Any, built: Any, query: dict, result: Any, face_measured: np.ndarray,
              objects: list) -> None:
    """``mesh.npz`` and ``preview.png`` of one set."""
    surface = built.surface
    object_faces = [o.faces for o in objects]
    np.savez_compressed(
        work / "mesh.npz", vertices=surface.vertices.astype(np.float32), faces=surface.faces.astype(np.int32),
        element=result.element, damage=result.damage, element_confidence=result.element_confidence,
        damage_probability=result.damage_probability, face_rgb=query["rgb"].astype(np.float32),
        measured=face_measured,
        object_faces=np.concatenate(object_faces).astype(np.int32) if objects else np.zeros(0, np.int32),
        object_offsets=np.cumsum([0] + [len(f) for f in object_faces]).astype(np.int64),
        scene_from_unit=saved.scene_from_unit)
    write_preview(work / "preview.png", data, surface.vertices, surface.faces, result.element, result.damage)


def set_summary(photo_set: dict[str, Any], cfg: MeshConfig, saved: Any, built: Any, result: Any,
                face_measured: np.ndarray, objects: list) -> dict[str, Any]:
    """``mesh.json`` of one set: counts, objects with their measured share, times."""
    surface, areas = built.surface, built.surface.areas
    unit_area = saved.unit_length ** 2

    def measured_share(faces: np.ndarray) -> float:
        return round(float(areas[faces][face_measured[faces]].sum() / max(areas[faces].sum(), 1e-12)), 4)

    return {
        "id": photo_set["id"], "name": photo_set["name"], "method": cfg.method, "resolution": cfg.resolution,
        "lattice": list(built.region.counts), "raw_faces": built.raw_faces, "faces": int(len(surface.faces)),
        "vertices": int(len(surface.vertices)), "floaters_removed": built.floaters_removed,
        "holes_filled": built.holes_filled, "area_scene_units": round(float(areas.sum()) * unit_area, 6),
        "background_share": round(float(areas[result.element == 0].sum() / max(areas.sum(), 1e-12)), 4),
        "objects": [{"name": o.name, "kind": o.kind, "label": o.label, "label_id": o.label_id,
                     "instance": o.instance, "faces": int(len(o.faces)), "parent": o.parent,
                     "area_scene_units": round(o.area * unit_area, 6),
                     "measured_share": measured_share(o.faces)} for o in objects],
        "measured_share": measured_share(np.arange(len(surface.faces))),
        "seconds": built.seconds, "scene_from_unit": saved.scene_from_unit.tolist(),
    }


def mvs_depths(job: Any, set_id: str) -> list:
    """The depth stage's filtered maps of a set as fusion inputs (NaN: unknown, carves nothing)."""
    from ..extract.surface import DepthView
    from ..mvs.maps import DepthOutputs

    return [DepthView(m.camera.as_dict(), m.depth) for m in DepthOutputs.load(job.stage_dir("depth"), set_id).maps()]


def photo_probabilities(job: Any, set_id: str, views: list, surface: Any, field_element: np.ndarray,
                        field_damage: np.ndarray, *, use_field: bool) -> tuple[np.ndarray, np.ndarray]:
    """Per-face element and damage probabilities from the ipsa stage's maps of the photos
    that see each face, combined with the semantic field's (``use_field``)."""
    from ..camera import PinholeCamera
    from ..extract.photo_labels import PhotoProbabilities, combine, fuse_photo_probabilities
    from ..field.data import read_probability_maps

    entries = {e["name"]: e for e in json.loads((job.stage_dir("sfm") / set_id / "cameras.json").read_text(
        encoding="utf-8"))["images"] if e.get("registered")}
    photos = []
    for view in views:
        path = job.stage_dir("ipsa") / set_id / "probs" / f"{Path(view.name).stem}.npz"
        if not path.is_file() or view.name not in entries:
            continue
        maps = read_probability_maps(path, entries[view.name], job.config.ipsa.output_side)
        h, w = maps["element"].shape[1:]
        photos.append(PhotoProbabilities(PinholeCamera.from_view(view).scaled(w, h), maps["element"], maps["damage"]))
    if not photos:
        return field_element, field_damage
    fused = fuse_photo_probabilities(surface.vertices, surface.faces, photos)
    seen = fused.views > 0
    return (combine(fused.element, field_element if use_field else None, seen),
            combine(fused.damage, field_damage if use_field else None, seen))


def load_mesh(folder) -> dict[str, Any]:
    """``mesh.npz`` and ``mesh.json`` of one set, with ``objects`` holding their face indices."""
    with np.load(folder / "mesh.npz") as npz:
        mesh = {k: npz[k] for k in npz.files}
    summary = json.loads((folder / "mesh.json").read_text(encoding="utf-8"))
    offsets = mesh.pop("object_offsets")
    flat = mesh.pop("object_faces")
    for n, entry in enumerate(summary["objects"]):
        entry["face_index"] = flat[offsets[n]:offsets[n + 1]].astype(np.int64)
    mesh["vertices"] = mesh["vertices"].astype(np.float64)
    mesh["faces"] = mesh["faces"].astype(np.int64)
    return {"mesh": mesh, "summary": summary}


def write_preview(path, data: Any, vertices: np.ndarray, faces: np.ndarray, element: np.ndarray,
                  damage: np.ndarray) -> None:
    """A training photo | the mesh's element labels | its damage labels, seen from that photo."""
    import cv2

    from .. import taxonomy
    from ..extract.bake import Camera
    from ..extract.raster import rasterize
    from ..extract.surface import face_normals

    view = data.views[data.train_views[0]]
    camera = Camera(view.image, view.K, view.rotation, view.center, view.near)
    uv, z = camera.project(vertices)
    front = (z[faces] > 0).all(1)
    h, w = view.image.shape[:2]
    raster = rasterize(uv[faces[front]], w, h, depth=z[faces[front]])
    index = np.flatnonzero(front)
    hit = raster.face >= 0
    face = index[raster.face[hit]]
    normals = face_normals(vertices, faces)[face]
    to_camera = view.center - vertices[faces[face]].mean(1)
    shade = 0.35 + 0.65 * np.abs((normals * to_camera).sum(1)) / np.linalg.norm(to_camera, axis=1)
    tiles = [view.image]
    for ids, classes in ((element, taxonomy.ELEMENTS), (damage, taxonomy.DAMAGES)):
        palette = np.array([c.colour for c in classes], np.float32)
        tile = np.full((h, w, 3), 255, np.uint8)
        tile[hit] = np.clip(palette[ids[face]] * shade[:, None] + (ids[face] == 0)[:, None] * 60 * shade[:, None],
                            0, 255).astype(np.uint8)
        tiles.append(tile)
    cv2.imwrite(str(path), cv2.cvtColor(np.concatenate(tiles, 1), cv2.COLOR_RGB2BGR))
