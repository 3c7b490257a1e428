"""UV atlases (xatlas) and colour baked from the photos.

For every texel of an object's atlas: the surface point and normal under it
(rasterised in texture space), every photo that sees the point (inside the image,
facing the camera, not hidden: its depth against the mesh's own depth map from that
camera, 3 x 3 minimum so silhouette pixels never bleed), a weight cos^2 / distance^2
per photo, the best ``top_views`` photos averaged by weight after per-photo exposure
gains, the field's colour where no photo sees the texel, and the colours grown a few
texels past every chart's edge so that mip-mapping and bilinear lookups never reach
the empty background.
"""

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Optional

import cv2
import numpy as np
import xatlas

from ..core.camera import PinholeCamera
from .raster import rasterize
from .surface import face_normals

if TYPE_CHECKING:  # a photo with its camera in the mesh's (unit) frame
    from ..field.data import View


@dataclass
class Atlas:
    vertices: np.ndarray  # [V', 3] positions (a vertex per UV corner: seams split vertices)
    faces: np.ndarray  # [F, 3] into ``vertices``, same face order as the input mesh
    uvs: np.ndarray  # [V', 2] glTF convention: (0, 0) is the image's top-left corner
    source: np.ndarray  # [V'] the input vertex each atlas vertex came from
    size: int  # the texture is size x size texels


def texture_side(area: float, texels_per_unit: float, minimum: int, maximum: int, fill: float = 0.7) -> int:
    """The power-of-two side of a square texture holding ``area`` at ``texels_per_unit``."""
    needed = np.sqrt(max(area, 1e-12) * texels_per_unit**2 / fill)
    side = 1 << int(np.ceil(np.log2(max(needed, 1.0))))
    return int(np.clip(side, minimum, maximum))


def unwrap(vertices: np.ndarray, faces: np.ndarray, size: int, padding: int = 2) -> Atlas:
    """A UV atlas of one object filling a ``size`` x ``size`` texture (xatlas)."""
    atlas = xatlas.Atlas()
    atlas.add_mesh(vertices.astype(np.float32), faces.astype(np.uint32))
    pack = xatlas.PackOptions()
    pack.resolution = size
    pack.padding = padding
    pack.bilinear = True
    pack.texels_per_unit = 0.0  # scale the charts to fill the resolution
    atlas.generate(xatlas.ChartOptions(), pack)
    vmapping, indices, uvs = atlas[0]
    if atlas.atlas_count != 1:
        raise RuntimeError(f"xatlas packed the object into {atlas.atlas_count} atlases, expected one")
    return Atlas(vertices[vmapping], indices.astype(np.int64), uvs.astype(np.float64), vmapping.astype(np.int64), size)


@dataclass
class Texels:
    """The surface under every texel an atlas covers."""

    rows: np.ndarray  # [T] texel row
    cols: np.ndarray  # [T] texel column
    face: np.ndarray  # [T] face of the atlas
    points: np.ndarray  # [T, 3]
    normals: np.ndarray  # [T, 3] (the face's)


def atlas_texels(atlas: Atlas) -> Texels:
    xy = atlas.uvs[atlas.faces] * atlas.size  # [F, 3, 2], (u, v) -> (column, row)
    raster = rasterize(xy, atlas.size, atlas.size, conservative=0.75)
    rows, cols = np.nonzero(raster.face >= 0)
    face = raster.face[rows, cols]
    bary = raster.bary[rows, cols].astype(np.float64)
    corners = atlas.vertices[atlas.faces[face]]  # [T, 3, 3]
    points = (bary[:, :, None] * corners).sum(1)
    normals = face_normals(atlas.vertices, atlas.faces)[face]
    return Texels(rows, cols, face, points, normals)


def depth_maps(photos: "list[View]", vertices: np.ndarray, faces: np.ndarray, progress=None) -> list[np.ndarray]:
    """The mesh's z-depth seen by each photo's camera, 3 x 3 minimum-filtered (inf: nothing);
    ``progress(done, total)`` before each photo (a cancellation point)."""
    maps = []
    for n, photo in enumerate(photos):
        if progress is not None:
            progress(n, len(photos))
        uv, z = photo.camera.project(vertices)
        in_front = (z[faces] > photo.camera.near * 0.5).all(1)
        chosen = faces[in_front]
        h, w = photo.image.shape[:2]
        raster = rasterize(uv[chosen], w, h, depth=z[chosen])
        depth = np.where(np.isfinite(raster.depth), raster.depth, 1e30).astype(np.float32)
        maps.append(cv2.erode(depth, np.ones((3, 3), np.uint8)))
    return maps


def _sample(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear colours [N, 3] in [0, 1] at COLMAP pixel coordinates ``uv`` [N, 2]
    (edge pixels repeat past the border)."""
    h, w = image.shape[:2]
    x = np.clip(uv[:, 0] - 0.5, 0.0, w - 1.0)
    y = np.clip(uv[:, 1] - 0.5, 0.0, h - 1.0)
    x0 = np.minimum(x.astype(np.int64), max(w - 2, 0))
    y0 = np.minimum(y.astype(np.int64), max(h - 2, 0))
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    return ((top * (1 - fy) + bottom * fy) / 255.0).astype(np.float32)


def observations(
    photos: "list[View]",
    depths: list[np.ndarray],
    points: np.ndarray,
    normals: np.ndarray,
    tolerance: float,
    min_cos: float = 0.1,
) -> tuple[np.ndarray, np.ndarray]:
    """(weights [C, N] (0: that photo does not see the point), colours [C, N, 3])."""
    weights = np.zeros((len(photos), len(points)), np.float32)
    colours = np.zeros((len(photos), len(points), 3), np.float32)
    for i, (photo, depth) in enumerate(zip(photos, depths)):
        camera = photo.camera
        uv, z = camera.project(points)
        h, w = depth.shape
        inside = (uv[:, 0] >= 0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] >= 0.5) & (uv[:, 1] < h - 0.5) & (z > 0)
        to_camera = camera.center - points
        distance = np.linalg.norm(to_camera, axis=1)
        cos = (normals * to_camera).sum(1) / np.maximum(distance, 1e-12)
        ok = inside & (cos > min_cos)
        index = np.flatnonzero(ok)
        col = np.clip(uv[index, 0].astype(int), 0, w - 1)
        row = np.clip(uv[index, 1].astype(int), 0, h - 1)
        # the 3 x 3 minimum of the depth map sits up to ~2 pixels' footprint nearer on a slope
        slack = tolerance + 2.0 * z[index] / camera.K[0, 0] / np.maximum(cos[index], 0.2)
        visible = z[index] <= depth[row, col] + slack
        index = index[visible]
        weights[i, index] = (cos[index] ** 2 / np.maximum(distance[index], 1e-9) ** 2).astype(np.float32)
        colours[i, index] = _sample(photo.image, uv[index])
    return weights, colours


def blend(weights: np.ndarray, colours: np.ndarray, gains: np.ndarray, top_views: int) -> np.ndarray:
    """Weighted mean colour [N, 3] over each point's ``top_views`` best cameras (NaN: none)."""
    weights = weights.copy()
    if top_views < len(weights):
        cut = np.partition(weights, len(weights) - top_views, axis=0)[len(weights) - top_views]
        weights[weights < cut[None]] = 0.0
    total = weights.sum(0)
    corrected = colours * gains[:, None, :]
    mixed = (weights[..., None] * corrected).sum(0) / np.maximum(total, 1e-20)[:, None]
    mixed[total <= 0] = np.nan
    return np.clip(mixed, 0.0, 1.0)


def exposure_gains(
    photos: "list[View]",
    depths: list[np.ndarray],
    points: np.ndarray,
    normals: np.ndarray,
    tolerance: float,
    rounds: int = 3,
) -> np.ndarray:
    """Per-photo RGB gains [C, 3] that make the photos agree where they see the same
    surface: each photo's median ratio to the consensus colour, geometric mean 1."""
    weights, colours = observations(photos, depths, points, normals, tolerance)
    gains = np.ones((len(photos), 3), np.float32)
    seen_by = (weights > 0).sum(0)
    shared = seen_by >= 2
    if shared.sum() < 50:
        return gains
    w, c = weights[:, shared], colours[:, shared]
    for _ in range(rounds):
        consensus = (w[..., None] * c * gains[:, None]).sum(0) / w.sum(0)[:, None]
        for i in range(len(photos)):
            mine = (w[i] > 0) & (consensus.mean(1) > 0.05) & (c[i].mean(1) > 0.02)
            if mine.sum() >= 30:
                gains[i] = np.median(consensus[mine] / np.maximum(c[i][mine], 1e-3), axis=0)
        gains /= np.exp(np.log(gains).mean(0, keepdims=True))
    return np.clip(gains, 0.5, 2.0)


def grow(image: np.ndarray, filled: np.ndarray, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Spread colours from filled texels into empty neighbours, ``iterations`` texels far."""
    image = image.copy()
    filled = filled.copy()
    kernel = np.ones((3, 3), np.float32)
    for _ in range(iterations):
        if filled.all():
            break
        weight = cv2.filter2D(filled.astype(np.float32), -1, kernel, borderType=cv2.BORDER_CONSTANT)
        summed = cv2.filter2D(image * filled[..., None], -1, kernel, borderType=cv2.BORDER_CONSTANT)
        new = (~filled) & (weight > 0)
        image[new] = summed[new] / weight[new][:, None]
        filled |= new
    return image, filled


@dataclass
class Baked:
    colour: np.ndarray  # [S, S, 3] uint8 RGB
    seen: float  # share of the covered texels that some photo sees
    texels: Texels


def bake(
    atlas: Atlas,
    photos: "list[View]",
    depths: list[np.ndarray],
    gains: np.ndarray,
    *,
    tolerance: float,
    top_views: int,
    fallback=None,
    padding: int = 4,
    chunk: int = 200_000,
) -> Baked:
    """The colour texture of ``atlas``. ``fallback(points, normals) -> [N, 3]`` colours
    the texels no photo sees (the field's colour); without it they take the mean."""
    texels = atlas_texels(atlas)
    colour = np.full((len(texels.face), 3), np.nan, np.float32)
    for start in range(0, len(texels.face), chunk):
        part = slice(start, start + chunk)
        weights, colours = observations(photos, depths, texels.points[part], texels.normals[part], tolerance)
        colour[part] = blend(weights, colours, gains, top_views)
    missing = np.isnan(colour[:, 0])
    seen = float(1.0 - missing.mean()) if len(missing) else 0.0
    if missing.any():
        if fallback is not None:
            colour[missing] = fallback(texels.points[missing], texels.normals[missing])
        else:
            colour[missing] = np.nanmean(colour, 0) if (~missing).any() else 0.5
    image = np.zeros((atlas.size, atlas.size, 3), np.float32)
    filled = np.zeros((atlas.size, atlas.size), bool)
    image[texels.rows, texels.cols] = colour
    filled[texels.rows, texels.cols] = True
    image, filled = grow(image, filled, padding)
    if filled.any():
        image[~filled] = image[filled].mean(0)
    return Baked((np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8), seen, texels)


def label_map(
    atlas: Atlas, texels: Texels, face_colour: np.ndarray, padding: int = 4, background: Optional[np.ndarray] = None
) -> np.ndarray:
    """A texture [S, S, 3] uint8 painting each texel with its face's colour (``face_colour`` [F, 3])."""
    image = np.zeros((atlas.size, atlas.size, 3), np.float32)
    filled = np.zeros((atlas.size, atlas.size), bool)
    image[texels.rows, texels.cols] = face_colour[texels.face]
    filled[texels.rows, texels.cols] = True
    image, filled = grow(image, filled, padding)
    if background is not None:
        image[~filled] = background
    return np.clip(image, 0, 255).astype(np.uint8)


def render_textured(objects: list[dict[str, Any]], camera: PinholeCamera) -> tuple[np.ndarray, np.ndarray]:
    """(RGB [H, W, 3] in [0, 1], covered [H, W]): textured meshes (dicts with vertices,
    faces, uvs and an RGB uint8 texture) seen by a pinhole camera; nearest surface wins."""
    vertices = np.concatenate([o["vertices"] for o in objects])
    offsets = np.cumsum([0] + [len(o["vertices"]) for o in objects])
    faces = np.concatenate([o["faces"] + offsets[i] for i, o in enumerate(objects)])
    owner = np.concatenate([np.full(len(o["faces"]), i) for i, o in enumerate(objects)])
    uvs = np.concatenate([o["uvs"] for o in objects])
    width, height = camera.size
    pixel, z = camera.project(vertices)
    front = (z[faces] > 1e-3).all(1)
    chosen = np.flatnonzero(front)
    raster = rasterize(pixel[faces[chosen]], width, height, depth=z[faces[chosen]])
    covered = raster.face >= 0
    face = chosen[raster.face[covered]]
    bary = raster.bary[covered].astype(float)
    uv = (bary[:, :, None] * uvs[faces[face]]).sum(1)
    image = np.zeros((height, width, 3), np.float32)
    colours = np.zeros((len(face), 3), np.float32)
    for i, o in enumerate(objects):
        mine = owner[face] == i
        if mine.any():
            size = o["texture"].shape[0]
            colours[mine] = _sample(o["texture"], uv[mine] * size)
    image[covered] = colours
    return image, covered
