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


def rasterize(xy: np.ndarray, width: int, height: int, depth: Optional[np.ndarray] = None,
              conservative: float = 0.0, budget: int = 4_000_000) -> Raster:
    """Rasterise triangles ``xy`` [F, 3, 2] (pixel units; the centre of pixel (i, j) is
    (i + 0.5, j + 0.5)) into a ``width`` x ``height`` image.

    ``depth`` [F, 3]: per-vertex depths (> 0); the nearest triangle wins each pixel and
    barycentrics are perspective-correct. Without it, later triangles win overlaps.
    ``conservative``: a pixel centre up to this many pixels outside a triangle still
    counts as covered (texture atlases use half a texel, so edge texels get a face).
    """
    face = np.full(height * width, -1, np.int64)
    bary = np.zeros((height * width, 3), np.float32)
    best = np.full(height * width, np.inf, np.float32)
    xy = np.asarray(xy, np.float64)
    if not len(xy):
        return Raster(face.reshape(height, width), bary.reshape(height, width, 3), best.reshape(height, width))
    lo = np.floor(xy.min(1) - 0.5 - conservative).astype(np.int64)
    hi = np.ceil(xy.max(1) - 0.5 + conservative).astype(np.int64)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [width - 1, height - 1])
    size = hi - lo + 1
    alive = (size > 0).all(1)
    extent = np.where(alive, size.max(1), 0)
    bucket = np.where(extent > 0, np.ceil(np.log2(np.maximum(extent, 1))).astype(int), -1)
    a, b, c = xy[:, 0], xy[:, 1], xy[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    alive &= np.abs(area) > 1e-12
    for level in np.unique(bucket[alive]):
        side = 1 << int(level)
        members = np.flatnonzero(alive & (bucket == level))
        per = side * side
        step = max(1, budget // per)
        oy, ox = np.divmod(np.arange(per), side)
        for start in range(0, len(members), step):
            tri = members[start:start + step]
            px = lo[tri, 0, None] + ox[None]  # [T, per]
            py = lo[tri, 1, None] + oy[None]
            inside_box = (px <= hi[tri, 0, None]) & (py <= hi[tri, 1, None])
            cx, cy = px + 0.5, py + 0.5
            ta, tb, tc = a[tri], b[tri], c[tri]
            inv = 1.0 / area[tri][:, None]
            w0 = ((tb[:, 0, None] - cx) * (tc[:, 1, None] - cy) - (tb[:, 1, None] - cy) * (tc[:, 0, None] - cx)) * inv
            w1 = ((tc[:, 0, None] - cx) * (ta[:, 1, None] - cy) - (tc[:, 1, None] - cy) * (ta[:, 0, None] - cx)) * inv
            w2 = 1.0 - w0 - w1
            if conservative > 0:
                # an edge function in pixels: barycentric times the opposite edge's height
                lengths = np.stack([np.linalg.norm(tc - tb, axis=1), np.linalg.norm(ta - tc, axis=1),
                                    np.linalg.norm(tb - ta, axis=1)], 1)
                heights = np.abs(area[tri])[:, None] / np.maximum(lengths, 1e-12)
                tol = conservative / np.maximum(heights, 1e-12)
                inside = inside_box & (w0 >= -tol[:, :1]) & (w1 >= -tol[:, 1:2]) & (w2 >= -tol[:, 2:])
            else:
                inside = inside_box & (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
            t_idx, p_idx = np.nonzero(inside)
            if not len(t_idx):
                continue
            pixel = py[t_idx, p_idx] * width + px[t_idx, p_idx]
            weights = np.stack([w0[t_idx, p_idx], w1[t_idx, p_idx], w2[t_idx, p_idx]], 1)
            if conservative > 0:
                weights = np.clip(weights, 0.0, None)
                weights /= weights.sum(1, keepdims=True)
            owner = tri[t_idx]
            if depth is not None:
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
                pixel, z, weights, owner = pixel[closer], z[closer], weights[closer], owner[closer]
                best[pixel] = z
            face[pixel] = owner
            bary[pixel] = weights
    if depth is None:
        best[face >= 0] = 0.0
    return Raster(face.reshape(height, width), bary.reshape(height, width, 3), best.reshape(height, width))
