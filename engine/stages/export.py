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

import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .. import __version__, files, taxonomy
from ..config import ExportConfig, config_to_dict
from ..errors import EngineError
from ..extract import package
from ..extract import report as rows
from ..reporting import StageProgress
from . import outputs

if TYPE_CHECKING:
    from ..job import Job

NAME = "export"
VERSION = 2
DEPENDS: tuple[str, ...] = ("ingest", "sfm", "field", "mesh", "texture", "drafts")


def inputs(job: "Job", cfg: ExportConfig) -> dict[str, Any]:
    return {}


def run(job: "Job", cfg: ExportConfig, progress: StageProgress) -> dict[str, Any]:
    started = time.monotonic()
    out = progress.workdir
    for folder in ("objects", "textures"):
        if (out / folder).exists():
            shutil.rmtree(out / folder)
        (out / folder).mkdir()
    inputs_ = read_inputs(job)
    objects, report_objects, cameras, quality, sets, damage = [], [], [], [], [], {}
    for set_entry in inputs_["mesh_sets"]:
        written = export_set(job, cfg, inputs_, set_entry, out, progress)
        objects += written["objects"]
        report_objects += [{k: v for k, v in o.items() if k not in ("glb", "textures")} for o in written["objects"]]
        cameras += written["cameras"]
        quality.append(written["quality"])
        sets.append(written["set"])
        damage[set_entry["id"]] = written["damage"]
    units = {s["units"] for s in sets}
    report = {"schema": package.SCHEMA, "units": "metres" if units == {"metres"} else "unscaled",
              "damage_classes": [d.key for d in taxonomy.DAMAGES[1:]], "objects": report_objects,
              "damage": damage, "quality": quality, "drafts": rows.draft_rows(objects)}
    package.write_json(out / "report.json", report)
    files.write_text(out / "report.csv", package.report_csv(report))
    manifest = {
        "schema": package.SCHEMA, "engine_version": __version__, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "units": report["units"], "up": "+Z", "frame": "z-up; one frame per photo set (sets are not aligned)",
        "sets": sets, "config": config_to_dict(job.config), "cameras": cameras, "objects": objects,
        "report": "report.json", "report_csv": "report.csv", "taxonomy": rows.taxonomy_entry(),
    }
    package.write_json(out / package.MANIFEST, manifest)
    try:
        package.read_manifest(out)  # what every reader checks, checked before anyone reads it
    except package.PackageError as exc:
        raise EngineError("PACKAGE_INVALID", str(exc), "this is a bug in the export stage; please report it "
                          "with the job's engine.log") from None
    progress.metric("objects", len(objects))
    return {"manifest": package.MANIFEST, "objects": len(objects), "units": report["units"],
            "seconds": round(time.monotonic() - started, 2)}


def read_inputs(job: "Job") -> dict[str, Any]:
    """The per-set summaries of the stages the package is made from."""
    return {"sfm": {s["id"]: outputs.packaged_set(job, s) for s in outputs.sfm_sets(job)},
            "field": {s["id"]: s for s in outputs.field_sets(job)},
            "mesh_sets": outputs.mesh_sets(job), "ingest": outputs.IngestOutputs.load(job),
            "drafts": {s["id"]: s for s in outputs.draft_sets(job)}}


def export_set(job: "Job", cfg: ExportConfig, inputs_: dict[str, Any], set_entry: dict[str, Any], out: Path,
               progress: StageProgress) -> dict[str, Any]:
    """One set's objects (glb and textures written), cameras, damage, quality and manifest entry."""
    from ..extract.gltf import vertex_normals, write_glb
    from ..extract.surface import face_areas

    set_id, name = set_entry["id"], set_entry["name"]
    (sfm_set, scale), texture = inputs_["sfm"][set_id], outputs.TextureSet.load(job, set_id)
    loaded = outputs.MeshSet.load(job, set_id)
    arrays, summary = loaded.arrays, loaded.summary
    images = outputs.SfmSet.load(job, set_id).cameras["images"]
    export_from_scene, to_export = loaded.package_frame(job, cfg.upright, scale)
    vertices = rows.transform(to_export, arrays["vertices"])
    mesh = rows.SetMesh(vertices, arrays["faces"], face_areas(vertices, arrays["faces"]), arrays)
    diagonal = float(np.linalg.norm(vertices.max(0) - vertices.min(0)))
    maps_of = texture.maps
    regions_of = rows.damage_regions_of(summary["objects"])
    drafts_of = {d["object"]: {k: v for k, v in d.items() if k not in ("object", "label", "instance")}
                 for d in inputs_["drafts"].get(set_id, {}).get("drafts", [])}
    tally, objects = rows.DamageTally(), []
    for n, entry in enumerate(summary["objects"]):
        progress.update(n, len(summary["objects"]), f"{name}: writing {entry['name']}")
        atlas_vertices, atlas_faces, uvs = texture.atlas(entry["name"])
        object_vertices = rows.transform(to_export, atlas_vertices)
        if entry["kind"] == "damage":
            object_vertices = object_vertices + (vertex_normals(object_vertices, atlas_faces) * cfg.damage_offset
                                                 * diagonal)
        row = rows.object_row(set_id, name, entry, mesh, object_vertices, len(atlas_faces),
                              regions_of.get(entry["name"], 0))
        tally.add(row, float(mesh.areas[entry["face_index"]].sum()))
        textures = {}
        for key, file_name in maps_of[entry["name"]].items():
            textures[key] = f"textures/{set_id}-{file_name}"
            shutil.copyfile(texture.folder / file_name, out / textures[key])
        glb = f"objects/{row['id']}.glb"
        write_glb(out / glb, row["id"], object_vertices, atlas_faces, uvs, texture_uri=f"../{textures['color']}",
                  extras=rows.glb_extras(row, rows.units_of(sfm_set)))
        draft = drafts_of.get(entry["name"])
        if draft is not None:
            row = {**row, "draft": draft}
        objects.append({**row, "glb": glb, "textures": textures})
    damage = tally.summary()
    return {"objects": objects, "damage": damage,
            "cameras": rows.camera_rows(set_id, images, export_from_scene, inputs_["ingest"].source_names(set_id)),
            "quality": rows.quality_row(set_id, sfm_set, inputs_["field"].get(set_id, {}), texture.summary,
                                        summary, mesh, tally.element_area),
            "set": rows.set_row(set_id, name, sfm_set, export_from_scene)}
