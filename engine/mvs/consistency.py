"""Geometric consistency across views: a depth is kept only where other photos' depth
maps agree with it (the forward-backward reprojection check of COLMAP's fusion and of
ACMM's filtering).

Pixel p of photo i with depth d is lifted to X, projected into neighbour j, where j's
own depth lifts it to X_j; X_j projected back into i must land within
``max_reprojection_px`` of p with a depth within ``max_relative_depth`` of d. A pixel
needs ``min_views`` agreeing neighbours.
"""

import numpy as np
import torch

from ..core.camera import PinholeCamera


def agreeing_views(
    camera: PinholeCamera,
    depth: np.ndarray,
    others: list[tuple[PinholeCamera, np.ndarray]],
    max_reprojection_px: float = 1.0,
    max_relative_depth: float = 0.01,
) -> np.ndarray:
    """How many of ``others`` (camera, depth map with NaN where unknown) agree with each
    pixel of ``depth`` [H, W] (NaN: no depth): int [H, W]."""
    h, w = depth.shape
    uv = camera.pixel_grid()
    d = depth.reshape(-1).astype(float)
    valid = np.isfinite(d) & (d > 0)
    count = np.zeros(h * w, np.int32)
    if not valid.any():
        return count.reshape(h, w)
    points = camera.unproject(uv[valid], d[valid])
    for other, other_depth in others:
        ouv, oz = other.project(points)
        col, row = np.floor(ouv[:, 0]).astype(np.int64), np.floor(ouv[:, 1]).astype(np.int64)
        inside = (oz > 0) & (col >= 0) & (col < other.width) & (row >= 0) & (row < other.height)
        od = np.full(len(points), np.nan)
        od[inside] = other_depth[row[inside], col[inside]]
        seen = np.isfinite(od) & (od > 0)
        back = np.full((len(points), 3), np.nan)
        back[seen] = other.unproject(ouv[seen], od[seen])
        buv, bz = camera.project(np.nan_to_num(back))
        error = np.linalg.norm(buv - uv[valid], axis=1)
        relative = np.abs(bz - d[valid]) / d[valid]
        agree = seen & (error <= max_reprojection_px) & (relative <= max_relative_depth)
        count[np.flatnonzero(valid)[agree]] += 1
    return count.reshape(h, w)


def depth_edges(depth: torch.Tensor, max_jump: float = 0.05) -> torch.Tensor:
    """bool [H, W]: pixels next to a depth discontinuity larger than ``max_jump`` (relative),
    where a window straddles two surfaces and the estimate is least trustworthy."""
    d = depth[None, None]
    pad = torch.nn.functional.pad(d, (1, 1, 1, 1), mode="replicate")
    neighbours = torch.stack([pad[..., 1:-1, :-2], pad[..., 1:-1, 2:], pad[..., :-2, 1:-1], pad[..., 2:, 1:-1]])
    jump = ((neighbours - d).abs() / d.clamp(min=1e-9)).amax(0)[0, 0]
    return jump > max_jump
