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

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..config import TextureConfig
from ..errors import EngineError
from ..reporting import StageProgress
from .per_set import run_sets

NAME = "texture"
VERSION = 1
DEPENDS: tuple[str, ...] = ("sfm", "field", "mesh")


def inputs(job: Any, cfg: TextureConfig) -> dict[str, Any]:
    return {"eval_every": job.config.field.eval_every}


def run(job: Any, cfg: TextureConfig, progress: StageProgress) -> dict[str, Any]:
    mesh_summary = json.loads((job.stage_dir("mesh") / "mesh.json").read_text(encoding="utf-8"))
    summaries = run_sets(progress.workdir, mesh_summary["sets"],
                         lambda photo_set, work: texture_set(job, photo_set, cfg, progress, work), "texture.json",
                         keep_partial=False)
    return {"manifest": "texture.json", "seen": {s["id"]: s["seen"] for s in summaries}}


def texture_set(job: Any, photo_set: dict[str, Any], cfg: TextureConfig, progress: StageProgress,
                work) -> dict[str, Any]:
    import torch

    from ..device import detect_device
    from ..extract import bake
    from ..extract.field_io import load_field
    from ..extract.surface import face_areas, face_normals
    from ..field.data import load_sfm_set
    from .mesh import load_mesh

    name, set_id = photo_set["name"], photo_set["id"]
    started = time.monotonic()
    device = "cuda" if detect_device(job.spec.device).startswith("cuda") else "cpu"
    loaded = load_mesh(job.stage_dir("mesh") / set_id)
    mesh, summary = loaded["mesh"], loaded["summary"]
    vertices, faces = mesh["vertices"], mesh["faces"]
    data = load_sfm_set(job.stage_dir("sfm") / set_id, eval_every=job.config.field.eval_every)
    chosen = range(len(data.views)) if cfg.held_out else data.train_views
    cameras = [bake.Camera(v.image, v.K, v.rotation, v.center, v.near) for v in (data.views[i] for i in chosen)]
    saved = load_field(job.stage_dir("field") / set_id / "field.pt", device)
    tolerance = 2.0 * 2.0 / summary["resolution"]  # two lattice cells of the mesh stage
    progress.update(0, len(cameras), f"{name}: visibility from {len(cameras)} photos")
    depths = bake.depth_maps(cameras, vertices, faces)
    normals = face_normals(vertices, faces)
    centroids = vertices[faces].mean(1)
    rng = np.random.default_rng(0)
    sample = rng.choice(len(faces), min(len(faces), 40000), replace=False)
    gains = (bake.exposure_gains(cameras, depths, centroids[sample], normals[sample], tolerance) if cfg.exposure
             else np.ones((len(cameras), 3), np.float32))

    def fallback(points: np.ndarray, point_normals: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return saved.query(points, -point_normals)["rgb"]

    objects = summary["objects"]
    areas = face_areas(vertices, faces)
    total_area = sum(float(areas[o["face_index"]].sum()) for o in objects)
    density = np.sqrt(cfg.texels * 0.7 / max(total_area, 1e-12))
    rows = []
    for n, entry in enumerate(objects):
        progress.check()
        progress.update(n, len(objects), f"{name}: baking {entry['name']} ({n + 1} of {len(objects)})")
        side = bake.texture_side(float(areas[entry["face_index"]].sum()), density, cfg.min_size, cfg.max_size)
        rows.append(bake_object(name, entry, mesh, side, cameras, depths, gains, tolerance, fallback, cfg, work))
    texel_area = [r["size"] ** 2 for r in rows]
    seen = float(np.average([r["seen"] for r in rows], weights=texel_area)) if rows else 0.0
    result = {"id": set_id, "name": name, "photos": len(cameras), "objects": rows, "seen": round(seen, 4),
              "gains": np.round(gains, 3).tolist(), "seconds": round(time.monotonic() - started, 1)}
    (work / "texture.json").write_text(json.dumps(result, indent=2), encoding="utf-8")
    progress.metric("texture_seen", round(100 * seen, 1), "%")
    return result


def bake_object(set_name: str, entry: dict[str, Any], mesh: dict[str, np.ndarray], side: int, cameras: list,
                depths: list, gains: np.ndarray, tolerance: float, fallback: Any, cfg: TextureConfig,
                work: Path) -> dict[str, Any]:
    """One object unwrapped (xatlas) and baked from the photos into ``side``-texel maps
    (colour; labels and damage with ``label_maps``), its atlas mesh saved; its row."""
    import cv2

    from .. import taxonomy
    from ..extract import bake
    from ..extract.split import submesh

    which, stem = entry["face_index"], entry["name"]
    obj_vertices, obj_faces = submesh(mesh["vertices"], mesh["faces"], which)
    t0 = time.monotonic()
    try:
        atlas = bake.unwrap(obj_vertices, obj_faces, side)
    except RuntimeError as exc:
        raise EngineError("TEXTURE_FAILED", f"{set_name}: {stem}: {exc}",
                          "lower mesh.max-faces (fewer faces per object) or raise texture.max-size") from None
    unwrap_s = time.monotonic() - t0
    baked = bake.bake(atlas, cameras, depths, gains, tolerance=tolerance, top_views=cfg.top_views,
                      fallback=fallback, padding=cfg.padding)
    cv2.imwrite(str(work / f"{stem}_color.png"), cv2.cvtColor(baked.colour, cv2.COLOR_RGB2BGR))
    maps = {"color": f"{stem}_color.png"}
    if cfg.label_maps:
        for key, classes, ids in (("label", taxonomy.ELEMENTS, mesh["element"]),
                                  ("damage", taxonomy.DAMAGES, mesh["damage"])):
            palette = np.array([c.colour for c in classes], np.float32)
            image = bake.label_map(atlas, baked.texels, palette[ids[which]], cfg.padding)
            cv2.imwrite(str(work / f"{stem}_{key}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            maps[key] = f"{stem}_{key}.png"
    np.savez_compressed(work / f"{stem}.npz", vertices=atlas.vertices.astype(np.float32),
                        faces=atlas.faces.astype(np.int32), uvs=atlas.uvs.astype(np.float32),
                        source=atlas.source.astype(np.int32))
    return {"name": stem, "size": side, "faces": int(len(atlas.faces)), "uv_vertices": int(len(atlas.vertices)),
            "seen": round(baked.seen, 4), "maps": maps, "unwrap_seconds": round(unwrap_s, 2),
            "seconds": round(time.monotonic() - t0, 2)}
