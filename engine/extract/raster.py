"""Triangle rasterisation in numpy: which triangle covers each pixel, where inside it,
and how deep, for many small triangles at once.

Used twice: in texture space (which face and where on it each texel lies) and in
camera space (depth maps of the mesh, for the visibility test of texture baking).
Triangles are grouped by the size of their pixel bounding box, and every group is
tested against all pixel centres of its boxes in one vectorised pass.
"""

from dataclasses import dataclass
from typing import Optional

import numpy as np


@dataclass
class Raster:
    face: np.ndarray  # [H, W] int64, -1 where no triangle covers the pixel centre
    bary: np.ndarray  # [H, W, 3] float32 barycentric coordinates (perspective-correct when depths are given)
    depth: np.ndarray  # [H, W] float32, inf where empty


def rasterize(
    xy: np.ndarray,
    width: int,
    height: int,
    depth: Optional[np.ndarray] = None,
    conservative: float = 0.0,
    budget: int = 4_000_000,
) -> Raster:
    """Rasterise triangles ``xy`` [F, 3, 2] (pixel units; the centre of pixel (i, j) is
    (i + 0.5, j + 0.5)) into a ``width`` x ``height`` image.

    ``depth`` [F, 3]: per-vertex depths (> 0); the nearest triangle wins each pixel and
    barycentrics are perspective-correct. Without it, later triangles win overlaps.
    ``conservative``: a pixel centre up to this many pixels outside a triangle still
    counts as covered (texture atlases use half a texel, so edge texels get a face).

    Triangles go in buckets by the power of two their bounding box fits, and each bucket in
    chunks of at most ``budget`` candidate pixels, so memory stays bounded.
    """
    face = np.full(height * width, -1, np.int64)
    bary = np.zeros((height * width, 3), np.float32)
    best = np.full(height * width, np.inf, np.float32)
    xy = np.asarray(xy, np.float64)
    if len(xy):
        boxes = _Boxes.of(xy, width, height, conservative)
        for level in np.unique(boxes.bucket[boxes.alive]):
            side = 1 << int(level)
            members = np.flatnonzero(boxes.alive & (boxes.bucket == level))
            step = max(1, budget // (side * side))
            for start in range(0, len(members), step):
                tri = members[start : start + step]
                pixel, weights, owner = _covered(xy, boxes, tri, side, width, conservative)
                if depth is not None:
                    pixel, weights, owner, z = _nearest(pixel, weights, owner, depth, best)
                    best[pixel] = z
                face[pixel] = owner
                bary[pixel] = weights
    if depth is None:
        best[face >= 0] = 0.0
    return Raster(face.reshape(height, width), bary.reshape(height, width, 3), best.reshape(height, width))


@dataclass(frozen=True)
class _Boxes:
    """Each triangle's pixel bounding box (``lo``..``hi`` inclusive, clipped to the image), its size
    bucket (log2 of the box's longer side), whether it can cover a pixel, and its signed double area."""

    lo: np.ndarray
    hi: np.ndarray
    bucket: np.ndarray
    alive: np.ndarray
    area: np.ndarray

    @classmethod
    def of(cls, xy: np.ndarray, width: int, height: int, conservative: float) -> "_Boxes":
        lo = np.maximum(np.floor(xy.min(1) - 0.5 - conservative).astype(np.int64), 0)
        hi = np.minimum(np.ceil(xy.max(1) - 0.5 + conservative).astype(np.int64), [width - 1, height - 1])
        size = hi - lo + 1
        alive = (size > 0).all(1)
        extent = np.where(alive, size.max(1), 0)
        bucket = np.where(extent > 0, np.ceil(np.log2(np.maximum(extent, 1))).astype(int), -1)
        a, b, c = xy[:, 0], xy[:, 1], xy[:, 2]
        area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
        return cls(lo, hi, bucket, alive & (np.abs(area) > 1e-12), area)


def _covered(
    xy: np.ndarray, boxes: _Boxes, tri: np.ndarray, side: int, width: int, conservative: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pixel index, barycentrics [N, 3], triangle) of every pixel centre the triangles ``tri`` cover,
    each searched over a ``side`` x ``side`` window from its box's corner."""
    oy, ox = np.divmod(np.arange(side * side), side)
    px = boxes.lo[tri, 0, None] + ox[None]  # [T, side^2]
    py = boxes.lo[tri, 1, None] + oy[None]
    inside_box = (px <= boxes.hi[tri, 0, None]) & (py <= boxes.hi[tri, 1, None])
    cx, cy = px + 0.5, py + 0.5
    ta, tb, tc = xy[tri, 0], xy[tri, 1], xy[tri, 2]
    inv = 1.0 / boxes.area[tri][:, None]
    w0 = ((tb[:, 0, None] - cx) * (tc[:, 1, None] - cy) - (tb[:, 1, None] - cy) * (tc[:, 0, None] - cx)) * inv
    w1 = ((tc[:, 0, None] - cx) * (ta[:, 1, None] - cy) - (tc[:, 1, None] - cy) * (ta[:, 0, None] - cx)) * inv
    w2 = 1.0 - w0 - w1
    if conservative > 0:
        # an edge function in pixels: barycentric times the opposite edge's height
        lengths = np.stack(
            [np.linalg.norm(tc - tb, axis=1), np.linalg.norm(ta - tc, axis=1), np.linalg.norm(tb - ta, axis=1)], 1
        )
        heights = np.abs(boxes.area[tri])[:, None] / np.maximum(lengths, 1e-12)
        tol = conservative / np.maximum(heights, 1e-12)
        inside = inside_box & (w0 >= -tol[:, :1]) & (w1 >= -tol[:, 1:2]) & (w2 >= -tol[:, 2:])
    else:
        inside = inside_box & (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
    t_idx, p_idx = np.nonzero(inside)
    pixel = py[t_idx, p_idx] * width + px[t_idx, p_idx]
    weights = np.stack([w0[t_idx, p_idx], w1[t_idx, p_idx], w2[t_idx, p_idx]], 1)
    if conservative > 0 and len(weights):
        weights = np.clip(weights, 0.0, None)
        weights /= weights.sum(1, keepdims=True)
    return pixel, weights, tri[t_idx]


def _nearest(
    pixel: np.ndarray, weights: np.ndarray, owner: np.ndarray, depth: np.ndarray, best: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The covered pixels where a triangle is nearer than ``best`` (and the nearest of this chunk's),
    with perspective-correct barycentrics and the depth there."""
    inv_z = weights / depth[owner]
    z = 1.0 / inv_z.sum(1)
    weights = inv_z * z[:, None]
    # nearest first, then the first occurrence of each pixel wins
    order = np.lexsort((z, pixel))
    pixel, z, weights, owner = pixel[order], z[order], weights[order], owner[order]
    first = np.ones(len(pixel), bool)
    first[1:] = pixel[1:] != pixel[:-1]
    pixel, z, weights, owner = pixel[first], z[first], weights[first], owner[first]
    closer = z < best[pixel]
    return pixel[closer], weights[closer], owner[closer], z[closer]
