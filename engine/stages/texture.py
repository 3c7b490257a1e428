"""Stage ``texture``: a UV atlas and baked textures for every object.

Per photo set: the mesh's depth map from every photo (for the visibility test), one
exposure gain per photo and channel from where the photos overlap, then per object:
an atlas (xatlas, after decimation, one object at a time: it is slow on big meshes)
sized by the object's area out of the set's texel budget, colour from its best
photos, the field's colour where no photo sees the surface, and label and damage
maps.

Outputs in ``texture/<set id>/``: ``<object>.npz`` (the atlas mesh: positions in
the unit box, faces, UVs, source vertex), ``<object>_color.png`` (and
``_label.png``, ``_damage.png``), ``texture.json`` (sizes, photo coverage, times).
"""

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .. import files
from ..config import TextureConfig
from ..errors import EngineError
from ..records import MeshArrays, MeshObject, StageOutcome, StageSets, TextureObject, TextureSummary
from ..reporting import StageProgress
from . import outputs
from .per_set import SetRun, from_data, run_sets

if TYPE_CHECKING:
    from ..job import Job

NAME = "texture"
VERSION = 1
DEPENDS: tuple[str, ...] = ("sfm", "field", "mesh")


def inputs(job: "Job", cfg: TextureConfig) -> dict[str, Any]:
    return {}  # the split comes with the field's record (an upstream fingerprint)


def run(job: "Job", cfg: TextureConfig, progress: StageProgress) -> StageOutcome:
    refs = outputs.stage_sets(job, "mesh").refs
    summaries = run_sets(
        job, progress, refs, lambda run: texture_set(run, cfg), from_data(TextureSummary.from_json), keep_partial=False
    )
    seen = {s.id: s.seen for s in summaries}
    return StageOutcome(StageSets.file_name(NAME), {"seen": seen})


def texture_set(run: SetRun, cfg: TextureConfig) -> TextureSummary:
    import torch

    from ..extract import bake
    from ..extract.surface import face_areas, face_normals

    name, progress = run.name, run.progress
    started = time.monotonic()
    loaded = outputs.MeshSet.load(run.job, run.id)
    mesh, summary = loaded.arrays, loaded.summary
    vertices, faces = mesh.vertices, mesh.faces
    field = outputs.FieldSet.load(run.job, run.id)
    data = outputs.SfmSet.load(run.job, run.id).photo_set(field.held_out)
    chosen = range(len(data.views)) if cfg.held_out else data.train_views
    photos = [data.views[i] for i in chosen]
    saved = field.field(run.device)
    tolerance = 2.0 * 2.0 / summary.resolution  # two lattice cells of the mesh stage
    depths = bake.depth_maps(
        photos, vertices, faces, progress=run.reporter(f"{name}: visibility from {{done}} of {{total}} photos")
    )
    normals = face_normals(vertices, faces)
    centroids = vertices[faces].mean(1)
    rng = np.random.default_rng(0)
    sample = rng.choice(len(faces), min(len(faces), 40000), replace=False)
    gains = (
        bake.exposure_gains(photos, depths, centroids[sample], normals[sample], tolerance)
        if cfg.exposure
        else np.ones((len(photos), 3), np.float32)
    )

    def fallback(points: np.ndarray, point_normals: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return saved.query(points, -point_normals).rgb

    objects = loaded.objects
    areas = face_areas(vertices, faces)
    total_area = sum(float(areas[o.face_index].sum()) for o in objects)
    density = np.sqrt(cfg.texels * 0.7 / max(total_area, 1e-12))
    rows = []
    for n, entry in enumerate(objects):
        progress.check()
        progress.update(n, len(objects), f"{name}: baking {entry.name} ({n + 1} of {len(objects)})")
        side = bake.texture_side(float(areas[entry.face_index].sum()), density, cfg.min_size, cfg.max_size)
        rows.append(bake_object(run, cfg, entry, side, SetPhotos(mesh, photos, depths, gains, tolerance, fallback)))
    seen = float(np.average([r.seen for r in rows], weights=[r.size**2 for r in rows])) if rows else 0.0
    progress.metric("texture_seen", round(100 * seen, 1), "%")
    return TextureSummary(
        run.id,
        name,
        len(photos),
        tuple(rows),
        round(seen, 4),
        tuple((g[0], g[1], g[2]) for g in np.round(gains, 3).tolist()),
        round(time.monotonic() - started, 1),
    )


@dataclass
class SetPhotos:
    """What baking any object of a set takes: the set's mesh arrays, the photos with the
    mesh's depth from each (visibility) and their exposure gains, the depth tolerance of
    the visibility test and the field's colour for texels no photo sees."""

    mesh: MeshArrays
    photos: list
    depths: list[np.ndarray]
    gains: np.ndarray
    tolerance: float
    fallback: Callable[[np.ndarray, np.ndarray], np.ndarray]


def bake_object(run: SetRun, cfg: TextureConfig, entry: MeshObject, side: int, seen: SetPhotos) -> TextureObject:
    """One object unwrapped (xatlas) and baked from the photos into ``side``-texel maps
    (colour; labels and damage with ``label_maps``), its atlas mesh saved; its row."""
    from ..extract import bake
    from ..extract.split import submesh

    mesh, work, set_name = seen.mesh, run.work, run.name
    which, stem = entry.face_index, entry.name
    obj_vertices, obj_faces = submesh(mesh.vertices, mesh.faces, which)
    t0 = time.monotonic()
    try:
        atlas = bake.unwrap(obj_vertices, obj_faces, side)
    except RuntimeError as exc:
        raise EngineError(
            "TEXTURE_FAILED",
            f"{set_name}: {stem}: {exc}",
            "lower mesh.max-faces (fewer faces per object) or raise texture.max-size",
        ) from None
    unwrap_s = time.monotonic() - t0
    baked = bake.bake(
        atlas,
        seen.photos,
        seen.depths,
        seen.gains,
        tolerance=seen.tolerance,
        top_views=cfg.top_views,
        fallback=seen.fallback,
        padding=cfg.padding,
    )
    maps = write_maps(work, stem, atlas, baked, mesh, which, cfg)
    files.save_npz(
        work / f"{stem}.npz",
        vertices=atlas.vertices.astype(np.float32),
        faces=atlas.faces.astype(np.int32),
        uvs=atlas.uvs.astype(np.float32),
        source=atlas.source.astype(np.int32),
    )
    return TextureObject(
        name=stem,
        size=side,
        faces=int(len(atlas.faces)),
        uv_vertices=int(len(atlas.vertices)),
        seen=round(baked.seen, 4),
        maps=maps,
        unwrap_seconds=round(unwrap_s, 2),
        seconds=round(time.monotonic() - t0, 2),
    )


def write_maps(
    work: Path, stem: str, atlas: Any, baked: Any, mesh: MeshArrays, which: np.ndarray, cfg: TextureConfig
) -> dict[str, str]:
    """The object's baked colour map, and with ``label_maps`` its label and damage maps: {map: file name}."""
    import cv2

    from ..core import taxonomy
    from ..extract import bake
    from ..image_files import write_image

    write_image(work / f"{stem}_color.png", cv2.cvtColor(baked.colour, cv2.COLOR_RGB2BGR))
    maps = {"color": f"{stem}_color.png"}
    if cfg.label_maps:
        for key, classes, ids in (
            ("label", taxonomy.ELEMENTS, mesh.element),
            ("damage", taxonomy.DAMAGES, mesh.damage),
        ):
            palette = np.array([c.colour for c in classes], np.float32)
            image = bake.label_map(atlas, baked.texels, palette[ids[which]], cfg.padding)
            write_image(work / f"{stem}_{key}.png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            maps[key] = f"{stem}_{key}.png"
    return maps
