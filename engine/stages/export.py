"""Stage ``export``: the result package and the condition report.

Writes into ``export/`` (DESIGN.md, "Result package"): ``objects/<set>-<object>.glb``
(one textured mesh each, node extras with label, instance and metrics),
``textures/*.png``, ``manifest.json`` (schema, units and scale source, engine
version, configuration, cameras, objects) and the condition report ``report.json`` /
``report.csv``: per object its label, instance, area, bounding box and centroid; per
damage class the affected area, its share of the surface, the regions and their
centroids; quality figures (reprojection error, held-out PSNR / SSIM, texture
coverage). Lengths are metres when the SfM stage found a scale, else model units.
The package's frame is z-up: turned so that the photos' mean up direction is +Z, the
lowest point at z = 0, centred in x and y (``export.upright``).
"""

import json
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__, taxonomy
from ..config import ExportConfig, config_to_dict
from ..errors import EngineError
from ..extract import package
from ..reporting import StageProgress

NAME = "export"
VERSION = 1
DEPENDS: tuple[str, ...] = ("ingest", "sfm", "field", "mesh", "texture")


def inputs(job: Any, cfg: ExportConfig) -> dict[str, Any]:
    return {}


def upright_transform(rotations: list[np.ndarray], points: np.ndarray) -> np.ndarray:
    """A rigid 4x4 transform turning the cameras' mean up direction (-y of each camera,
    cam_from_scene ``rotations``) to +Z, then moving ``points`` [N, 3] so that their lowest
    point has z = 0 and their x / y extent is centred on the origin."""
    up = -np.mean([r[1] for r in rotations], axis=0)
    up /= max(np.linalg.norm(up), 1e-12)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(up, z)
    s, c = np.linalg.norm(axis), float(up @ z)
    if s < 1e-9:
        rotation = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        k = axis / s
        skew = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        rotation = np.eye(3) + s * skew + (1 - c) * skew @ skew  # Rodrigues
    turned = points @ rotation.T
    lo, hi = turned.min(0), turned.max(0)
    shift = np.array([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    m = np.eye(4)
    m[:3, :3] = rotation
    m[:3, 3] = shift
    return m


def apply(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ m[:3, :3].T + m[:3, 3]


def run(job: Any, cfg: ExportConfig, progress: StageProgress) -> dict[str, Any]:
    from ..extract.gltf import vertex_normals, write_glb
    from ..extract.surface import face_areas
    from .mesh import load_mesh

    started = time.monotonic()
    out = progress.workdir
    for folder in ("objects", "textures"):
        if (out / folder).exists():
            shutil.rmtree(out / folder)
        (out / folder).mkdir()
    def sets_of(stage: str, file_name: str) -> dict[str, Any]:
        summary = json.loads((job.stage_dir(stage) / file_name).read_text(encoding="utf-8"))
        return {s["id"]: s for s in summary["sets"]}

    sfm = sets_of("sfm", "sfm.json")
    field_sets = sets_of("field", "field.json")
    texture_sets = sets_of("texture", "texture.json")
    ingest = json.loads((job.stage_dir("ingest") / "ingest.json").read_text(encoding="utf-8"))
    source_names = {s["id"]: {Path(p["file"]).name: p["source_name"] for p in s["photos"] if p.get("file")}
                    for s in ingest["sets"]}
    mesh_sets = json.loads((job.stage_dir("mesh") / "mesh.json").read_text(encoding="utf-8"))["sets"]
    units = {"metres" if sfm[s["id"]]["units"] == "metres" else "unscaled" for s in mesh_sets}
    manifest_objects, report_objects, cameras, quality, sets = [], [], [], [], []
    damage_summary: dict[str, dict[str, Any]] = {}
    for set_entry in mesh_sets:
        set_id, name = set_entry["id"], set_entry["name"]
        loaded = load_mesh(job.stage_dir("mesh") / set_id)
        mesh, summary = loaded["mesh"], loaded["summary"]
        scene_from_unit = np.asarray(mesh["scene_from_unit"], float)
        camera_file = json.loads((job.stage_dir("sfm") / set_id / "cameras.json").read_text(encoding="utf-8"))
        registered = [e for e in camera_file["images"] if e.get("registered")]
        scene_vertices = apply(scene_from_unit, mesh["vertices"])
        export_from_scene = (upright_transform([np.asarray(e["cam_from_world"])[:3, :3] for e in registered],
                                               scene_vertices) if cfg.upright else np.eye(4))
        to_export = export_from_scene @ scene_from_unit
        all_vertices = apply(to_export, mesh["vertices"])
        areas = face_areas(all_vertices, mesh["faces"])
        mesh["measured"] = mesh["measured"].astype(bool) if "measured" in mesh else np.zeros(len(areas), bool)
        diagonal = float(np.linalg.norm(all_vertices.max(0) - all_vertices.min(0)))
        texture_rows = {r["name"]: r for r in texture_sets[set_id]["objects"]}
        for entry in camera_file["images"]:
            if not entry.get("registered"):
                continue
            cam_from_export = np.asarray(entry["cam_from_world"]) @ np.linalg.inv(export_from_scene)
            photo = source_names.get(set_id, {}).get(entry["name"], entry["name"])
            cameras.append({"set": set_id, "name": photo, "width": entry["width"], "height": entry["height"],
                            "K": entry["K"], "cam_from_world": cam_from_export.tolist()})
        set_damage: dict[str, dict[str, Any]] = {d.key: {"area": 0.0, "regions": 0, "centroids": []}
                                                 for d in taxonomy.DAMAGES[1:]}
        element_area = 0.0
        regions_of: dict[str, int] = {}
        for entry in summary["objects"]:
            if entry["kind"] == "damage" and entry["parent"]:
                regions_of[entry["parent"]] = regions_of.get(entry["parent"], 0) + 1
        for n, entry in enumerate(summary["objects"]):
            progress.update(n, len(summary["objects"]), f"{name}: writing {entry['name']}")
            stem = entry["name"]
            which = entry["face_index"]
            with np.load(job.stage_dir("texture") / set_id / f"{stem}.npz") as npz:
                atlas_vertices, atlas_faces, uvs = npz["vertices"].astype(float), npz["faces"], npz["uvs"]
            vertices = apply(to_export, atlas_vertices)
            if entry["kind"] == "damage":
                vertices = vertices + vertex_normals(vertices, atlas_faces) * cfg.damage_offset * diagonal
            object_id = f"{set_id}-{stem}"
            textures = {}
            for key, file_name in texture_rows[stem]["maps"].items():
                target = f"textures/{set_id}-{file_name}"
                shutil.copyfile(job.stage_dir("texture") / set_id / file_name, out / target)
                textures[key] = target
            area = float(areas[which].sum())
            centroid = (np.average(all_vertices[mesh["faces"][which]].mean(1), axis=0, weights=areas[which])
                        if area > 0 else all_vertices[mesh["faces"][which]].mean((0, 1)))
            lo, hi = vertices.min(0), vertices.max(0)
            row: dict[str, Any] = {
                "id": object_id, "name": stem, "set": set_id, "set_name": name, "kind": entry["kind"],
                "label": entry["label"], "label_id": entry["label_id"], "instance": entry["instance"],
                "parent": f"{set_id}-{entry['parent']}" if entry["parent"] else "",
                "area": round(area, 6), "centroid": np.round(centroid, 5).tolist(),
                "bbox_min": np.round(lo, 5).tolist(), "bbox_max": np.round(hi, 5).tolist(),
                "faces": int(len(atlas_faces)),
                # the share of the surface that multi-view stereo measured (the rest is inferred)
                "measured_share": round(float(areas[which][mesh["measured"][which]].sum() / max(area, 1e-12)), 4),
            }
            if entry["kind"] == "element":
                element_area += area
                row["confidence"] = round(float(np.average(mesh["element_confidence"][which], weights=areas[which])),
                                          4) if area > 0 else 0.0
                row["damage"] = {}
                for d in taxonomy.DAMAGES[1:]:
                    hit = mesh["damage"][which] == d.id
                    damaged = float(areas[which][hit].sum())
                    row["damage"][d.key] = {"area": round(damaged, 6), "share": round(damaged / max(area, 1e-12), 6)}
                row["damage_regions"] = regions_of.get(stem, 0)
            else:
                row["confidence"] = round(float(np.average(mesh["damage_probability"][which], weights=areas[which])),
                                          4) if area > 0 else 0.0
                bucket = set_damage[entry["label"]]
                bucket["area"] += area
                bucket["regions"] += 1
                bucket["centroids"].append(row["centroid"])
            glb = f"objects/{object_id}.glb"
            extras = {k: row[k] for k in ("id", "set", "kind", "label", "label_id", "instance", "parent", "area",
                                          "confidence") if k in row}
            extras["units"] = units_of(sfm[set_id])
            if "damage" in row:
                extras["damage_share"] = {k: v["share"] for k, v in row["damage"].items()}
            write_glb(out / glb, object_id, vertices, atlas_faces, uvs,
                      texture_uri=f"../{textures['color']}", extras=extras)
            manifest_objects.append({**row, "glb": glb, "textures": textures})
            report_objects.append(row)
        for bucket in set_damage.values():
            bucket["area"] = round(bucket["area"], 6)
            bucket["share"] = round(bucket["area"] / max(element_area, 1e-12), 6)
        damage_summary[set_id] = set_damage
        field = field_sets.get(set_id, {})
        quality.append({
            "set": set_id, "photos": sfm[set_id].get("total"), "registered": sfm[set_id].get("registered"),
            "reprojection_error_px": sfm[set_id].get("mean_reprojection_error_px"),
            "held_out_psnr_db": field.get("eval", {}).get("psnr"), "held_out_ssim": field.get("eval", {}).get("ssim"),
            "texture_seen_share": texture_sets[set_id]["seen"], "faces": summary["faces"],
            "surface_area": round(float(areas.sum()), 6), "element_area": round(element_area, 6),
            "background_share": summary["background_share"],
        })
        sets.append({"id": set_id, "name": name, "units": units_of(sfm[set_id]),
                     "scale_source": sfm[set_id].get("scale", {}).get("source", "unscaled"),
                     "metres_per_unit": sfm[set_id].get("scale", {}).get("metres_per_unit"),
                     "scale_uncertainty": sfm[set_id].get("scale", {}).get("relative_uncertainty"),
                     "export_from_sfm": np.round(export_from_scene, 9).tolist()})
    report = {"schema": package.SCHEMA, "units": "metres" if units == {"metres"} else "unscaled",
              "damage_classes": [d.key for d in taxonomy.DAMAGES[1:]], "objects": report_objects,
              "damage": damage_summary, "quality": quality}
    package.write_json(out / "report.json", report)
    (out / "report.csv").write_text(package.report_csv(report), encoding="utf-8")
    manifest = {
        "schema": package.SCHEMA, "engine_version": __version__, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "units": report["units"], "up": "+Z", "frame": "z-up; one frame per photo set (sets are not aligned)",
        "sets": sets, "config": config_to_dict(job.config), "cameras": cameras, "objects": manifest_objects,
        "report": "report.json", "report_csv": "report.csv",
        "taxonomy": {"elements": [{"id": c.id, "key": c.key, "name": c.name, "colour": list(c.colour)}
                                  for c in taxonomy.ELEMENTS],
                     "damages": [{"id": c.id, "key": c.key, "name": c.name, "colour": list(c.colour)}
                                 for c in taxonomy.DAMAGES]},
    }
    package.write_json(out / package.MANIFEST, manifest)
    try:
        package.read_manifest(out)  # what every reader checks, checked before anyone reads it
    except package.PackageError as exc:
        raise EngineError("PACKAGE_INVALID", str(exc), "this is a bug in the export stage; please report it "
                          "with the job's engine.log") from None
    progress.metric("objects", len(manifest_objects))
    return {"manifest": package.MANIFEST, "objects": len(manifest_objects), "units": report["units"],
            "seconds": round(time.monotonic() - started, 2)}


def units_of(sfm_set: dict[str, Any]) -> str:
    return "metres" if sfm_set.get("units") == "metres" else "unscaled"
