"""Stage ``export``: the result package and the condition report.

Writes into ``export/`` (docs/guide.md, "The result package"): ``objects/<set>-<object>.glb``
(one textured mesh each, node extras with label, instance and metrics),
``textures/*.png``, ``manifest.json`` (schema, units and scale source, engine
version, configuration, cameras, objects) and the condition report ``report.json`` /
``report.csv``: per object its label, instance, area, bounding box and centroid, its
draft's primitive and dimensions; per damage class the affected area, its share of the
surface, the regions and their centroids; quality figures (reprojection error, held-out
PSNR / SSIM, texture coverage). Per set, ``sets/<set id>/`` holds what other tools open
(engine/extract/exchange.py): one self-contained .glb, OBJ + MTL with textures, the dense
point cloud as PLY and LAZ, and the COLMAP model as text, all in the package's frame.
Lengths are metres when the SfM stage found a scale, else model units.
The package's frame is z-up: turned so that the photos' mean up direction is +Z, the
lowest point at z = 0, centred in x and y (``export.upright``).
"""

import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .. import __version__, files
from ..config import ExportConfig, config_to_dict
from ..core import package, taxonomy
from ..errors import EngineError
from ..extract import report as rows
from ..records import DraftRecord, FieldSummary, MeshObject, SetRef, SfmSummary, StageOutcome
from ..reporting import StageProgress
from . import outputs

if TYPE_CHECKING:
    from ..extract.exchange import ExchangeObject
    from ..job import Job

NAME = "export"
VERSION = 3  # 3: sets/<set id>/ (self-contained .glb, OBJ, point clouds, COLMAP text), drafts in report.csv
DEPENDS: tuple[str, ...] = ("ingest", "sfm", "depth", "field", "mesh", "texture", "drafts")


def inputs(job: "Job", cfg: ExportConfig) -> dict[str, Any]:
    return {}


def run(job: "Job", cfg: ExportConfig, progress: StageProgress) -> StageOutcome:
    started = time.monotonic()
    out = progress.workdir
    for folder in ("objects", "textures", "sets"):
        if (out / folder).exists():
            shutil.rmtree(out / folder)
        (out / folder).mkdir()
    inputs_ = read_inputs(job)
    written = [export_set(job, cfg, inputs_, ref, out, progress) for ref in inputs_.mesh_sets]
    objects = [o for w in written for o in w.objects]
    frame = rows.frame_entry([inputs_.sfm[w.set_id][0] for w in written])
    kept = [{k: v for k, v in o.items() if k not in ("glb", "textures")} for o in objects]
    surveyed = frame.get("crs", {}).get("sets", [])
    origin = frame["crs"]["origin"] if surveyed else None
    report_objects = [rows.with_survey_centroid(o, origin if o["set"] in surveyed else None) for o in kept]
    sets = [w.set_row for w in written]
    units = "metres" if {w.units for w in written} == {"metres"} else "unscaled"
    report = {
        "schema": package.SCHEMA,
        "units": units,
        **frame,
        "damage_classes": [d.key for d in taxonomy.DAMAGES[1:]],
        "objects": report_objects,
        "damage": {w.set_id: w.damage for w in written},
        "quality": [w.quality for w in written],
        "drafts": rows.draft_rows(objects),
    }
    package.write_json(out / package.REPORT, report)
    files.write_text(out / package.REPORT_CSV, package.report_csv(report))
    manifest = {
        "schema": package.SCHEMA,
        "engine_version": __version__,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "units": units,
        "up": "+Z",
        **frame,
        "sets": sets,
        "config": config_to_dict(job.config),
        "cameras": [c for w in written for c in w.cameras],
        "objects": objects,
        "report": package.REPORT,
        "report_csv": package.REPORT_CSV,
        "taxonomy": rows.taxonomy_entry(),
    }
    package.write_json(out / package.MANIFEST, manifest)
    try:
        package.read_manifest(out)  # what every reader checks, checked before anyone reads it
    except package.PackageError as exc:
        raise EngineError(
            "PACKAGE_INVALID", str(exc), "this is a bug in the export stage; please report it with the job's engine.log"
        ) from None
    progress.metric("objects", len(objects))
    seconds = round(time.monotonic() - started, 2)
    return StageOutcome(package.MANIFEST, {"objects": len(objects), "units": units, "seconds": seconds})


@dataclass(frozen=True)
class _Inputs:
    """The per-set summaries of the stages the package is made from, by set id."""

    sfm: dict[str, tuple[SfmSummary, float]]  # the sfm summary as packaged, and its frame's scale factor
    field: dict[str, FieldSummary]
    mesh_sets: list[SetRef]
    ingest: "outputs.IngestOutputs"
    drafts: dict[str, tuple[DraftRecord, ...]]  # each set's drafts


def read_inputs(job: "Job") -> _Inputs:
    return _Inputs(
        sfm={s.id: outputs.packaged_set(job, s) for s in outputs.sfm_sets(job)},
        field={s.id: s for s in outputs.field_sets(job)},
        mesh_sets=outputs.stage_sets(job, "mesh").refs,
        ingest=outputs.IngestOutputs.load(job),
        drafts={s.id: s.drafts for s in outputs.draft_sets(job)},
    )


@dataclass(frozen=True)
class _SetWritten:
    """What one set adds to the package: its objects (their files written), cameras, damage,
    quality and manifest entry."""

    set_id: str
    units: str
    objects: list[dict[str, Any]]
    cameras: list[dict[str, Any]]
    damage: dict[str, Any]
    quality: dict[str, Any]
    set_row: dict[str, Any]


def export_set(
    job: "Job",
    cfg: ExportConfig,
    inputs_: _Inputs,
    ref: SetRef,
    out: Path,
    progress: StageProgress,
) -> _SetWritten:
    """One set's objects (glb and textures written), cameras, damage, quality and manifest entry."""
    from ..extract.surface import face_areas

    set_id, name = ref.id, ref.name
    (sfm_set, scale), texture = inputs_.sfm[set_id], outputs.TextureSet.load(job, set_id)
    loaded = outputs.MeshSet.load(job, set_id)
    arrays, summary = loaded.arrays, loaded.summary
    sfm = outputs.SfmSet.load(job, set_id)
    export_from_scene, to_export = loaded.package_frame(job, cfg.upright, scale)
    vertices = rows.transform(to_export, arrays.vertices)
    mesh = rows.SetMesh(vertices, arrays.faces, face_areas(vertices, arrays.faces), arrays)
    diagonal = float(np.linalg.norm(vertices.max(0) - vertices.min(0)))
    regions_of = rows.damage_regions_of(loaded.objects)
    drafts_of = {d.object: d.fit for d in inputs_.drafts.get(set_id, ())}
    units = rows.units_of(sfm_set)
    context = _SetObjects(set_id, name, texture, to_export, mesh, diagonal, regions_of, drafts_of, units, out, cfg)
    tally, objects, exchanged = rows.DamageTally(), [], []
    for n, entry in enumerate(loaded.objects):
        progress.update(n, len(loaded.objects), f"{name}: writing {entry.name}")
        row, exchange_object = context.write(entry)
        tally.add(row, float(mesh.areas[entry.face_index].sum()))
        objects.append(row)
        exchanged.append(exchange_object)
    maps = outputs.depth_maps(job, set_id)
    photos, map_photos = write_photos(
        sfm, out, f"sets/{set_id}/photos", cfg.photo_side, {m.name: m.depth.shape[::-1] for m in maps}
    )
    frames = (export_from_scene, to_export)
    exchange = write_exchange(sfm, inputs_.ingest, ref, units, exchanged, (maps, map_photos), frames, out, progress)
    return _SetWritten(
        set_id,
        units,
        objects,
        rows.camera_rows(set_id, sfm.cameras.images, export_from_scene, inputs_.ingest.source_names(set_id), photos),
        tally.summary(),
        rows.quality_row(
            set_id, sfm_set, inputs_.field.get(set_id), texture.summary, summary, mesh, tally.element_area
        ),
        {**rows.set_row(set_id, name, sfm_set, export_from_scene), "exchange": exchange},
    )


@dataclass
class _SetObjects:
    """What writing one set's objects into the package needs (the set's frame, mesh, textures, drafts)."""

    set_id: str
    name: str
    texture: "outputs.TextureSet"
    to_export: np.ndarray  # 4x4, the unit frame to the package's
    mesh: Any  # rows.SetMesh in the package's frame
    diagonal: float
    regions_of: dict[str, int]
    drafts_of: dict[str, dict[str, Any]]
    units: str
    out: Path
    cfg: ExportConfig

    def write(self, entry: MeshObject) -> tuple[dict[str, Any], "ExchangeObject"]:
        """One object's textures copied and .glb written: (its manifest row, its exchange object). A damage
        region is lifted off the surface by ``export.damage-offset`` of the set's diagonal."""
        from ..core.gltf import vertex_normals, write_glb
        from ..extract.exchange import ExchangeObject

        atlas_vertices, atlas_faces, uvs = self.texture.atlas(entry.name)
        object_vertices = rows.transform(self.to_export, atlas_vertices)
        if entry.kind == "damage":
            lift = vertex_normals(object_vertices, atlas_faces) * self.cfg.damage_offset * self.diagonal
            object_vertices = object_vertices + lift
        row = rows.object_row(
            self.set_id,
            self.name,
            entry,
            self.mesh,
            object_vertices,
            len(atlas_faces),
            self.regions_of.get(entry.name, 0),
        )
        textures = {}
        for key, file_name in self.texture.maps[entry.name].items():
            textures[key] = f"textures/{self.set_id}-{file_name}"
            shutil.copyfile(self.texture.folder / file_name, self.out / textures[key])
        object_id, colour = rows.object_id(self.set_id, entry.name), textures["color"]
        glb = f"objects/{object_id}.glb"
        extras = rows.glb_extras(row, self.units)
        write_glb(
            self.out / glb, object_id, object_vertices, atlas_faces, uvs, texture_uri=f"../{colour}", extras=extras
        )
        exchanged = ExchangeObject(object_id, object_vertices, atlas_faces, uvs, self.out / colour, extras)
        draft = self.drafts_of.get(entry.name)
        return {**row, **({"draft": draft} if draft is not None else {}), "glb": glb, "textures": textures}, exchanged


def write_photos(
    sfm: "outputs.SfmSet", out: Path, relative: str, max_side: int, map_sizes: dict[str, tuple[int, int]]
) -> tuple[dict[str, str], dict[str, np.ndarray]]:
    """The undistorted photos the manifest's cameras describe, as JPEG (long side at most
    ``max_side``; 0: none), for the cameras' background images, each photo read once: ({working
    name: path}, {working name: the RGB photo at its depth map's ``map_sizes`` (w, h)}, for the
    dense cloud's colours)."""
    import cv2

    from ..image_files import write_image

    if max_side > 0:
        (out / relative).mkdir(parents=True, exist_ok=True)
    written, small = {}, {}
    for entry in sfm.registered:
        if max_side <= 0 and entry.name not in map_sizes:
            continue
        image = cv2.imread(str(sfm.folder / entry.file), cv2.IMREAD_COLOR)
        if image is None:
            continue
        if entry.name in map_sizes:
            small[entry.name] = cv2.cvtColor(
                cv2.resize(image, tuple(map_sizes[entry.name]), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB
            )
        if max_side <= 0:
            continue
        factor = min(1.0, max_side / max(image.shape[:2]))
        if factor < 1.0:
            size = (max(1, round(image.shape[1] * factor)), max(1, round(image.shape[0] * factor)))
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        path = f"{relative}/{Path(entry.name).stem}.jpg"
        write_image(out / path, image, [cv2.IMWRITE_JPEG_QUALITY, 90])
        written[entry.name] = path
    return written, small


def write_exchange(
    sfm: "outputs.SfmSet",
    ingest: "outputs.IngestOutputs",
    ref: SetRef,
    units: str,
    objects: list["ExchangeObject"],
    depth: tuple[list, dict[str, np.ndarray]],
    frames: tuple[np.ndarray, np.ndarray],
    out: Path,
    progress: StageProgress,
) -> dict[str, Any]:
    """``sets/<set id>/``: the files other tools open (engine/extract/exchange.py); their paths,
    relative to the package, and counts. ``depth``: the set's depth maps and each one's photo."""
    import pycolmap

    from ..extract import exchange
    from ..mvs import fusion
    from ..sfm.colmap_text import colmap_name, write_text_model

    set_id, name, (export_from_scene, export_from_unit) = ref.id, ref.name, frames
    folder = out / "sets" / set_id
    folder.mkdir(parents=True, exist_ok=True)  # the photos are already there
    relative = f"sets/{set_id}"
    header = f"Yingzao {__version__}: photo set {name!r}; z up, {units}"
    progress.update(0, 4, f"{name}: one .glb and OBJ of every object")
    exchange.write_set_glb(folder / f"{set_id}.glb", name, objects, {"set": set_id, "units": units})
    obj_files = exchange.write_obj(folder, set_id, objects, header)
    progress.update(1, 4, f"{name}: the dense point cloud from the depth maps")
    maps, map_photos = depth
    seen = [m for m in maps if m.name in map_photos]
    cloud = fusion.fuse(seen, [map_photos[m.name] for m in seen]).transformed(export_from_unit)
    exchange.write_ply(folder / f"{set_id}-points.ply", cloud, header)
    exchange.write_laz(folder / f"{set_id}-points.laz", cloud, metres=units == "metres")
    progress.update(3, 4, f"{name}: the COLMAP model")
    names = ingest.source_names(set_id)
    counts = write_text_model(
        pycolmap.Reconstruction(str(sfm.folder / "sparse")),
        folder / "colmap",
        export_from_scene,
        names,
        ingest.working_scales(set_id),
    )
    renamed = sorted(name for name in names.values() if colmap_name(name) != name)
    return {
        "glb": f"{relative}/{set_id}.glb",
        "obj": f"{relative}/{obj_files[0]}",
        "mtl": f"{relative}/{obj_files[1]}",
        "points_ply": f"{relative}/{set_id}-points.ply",
        "points_laz": f"{relative}/{set_id}-points.laz",
        "colmap": f"{relative}/colmap",
        "points": len(cloud),
        "point_spacing": round(cloud.cell, 9),
        "colmap_counts": counts,
        "colmap_renamed": renamed,
    }
