"""The depth stage's maps fused into one coloured point cloud, for tools that take points
(CloudCompare, MeshLab, a surveyor's LAS viewer).

Every pixel with a depth (the depth stage kept only depths that its neighbours' maps agree
with, engine/mvs/consistency.py) is lifted into the world with its photo's colour and its
normal; the points are then merged on a voxel grid whose cell is the median footprint of a
map pixel, so a surface seen by ten photos gives one point per cell, not ten: the merged
point is the mean of what fell in the cell, its colour the mean colour, its normal the
mean normal, ``views`` the number of photos that saw it. Every depth kept is already one
that other maps agree with, so by default one map's point is enough (``min_views`` 1): with
cells as small as a pixel's footprint, asking for two would punch holes wherever two maps'
pixels happen to fall into neighbouring cells.
"""

from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from .maps import DepthMap


@dataclass
class PointCloud:
    points: np.ndarray  # [N, 3] float64
    colours: np.ndarray  # [N, 3] uint8 sRGB
    normals: np.ndarray  # [N, 3] float32, unit
    views: np.ndarray  # [N] uint16: photos whose maps put a point in the cell
    cell: float  # the voxel size the cloud was merged on, in the cloud's units

    def __len__(self) -> int:
        return len(self.points)

    def transformed(self, matrix: np.ndarray) -> "PointCloud":
        """The cloud under a 4x4 similarity (rotation, translation, uniform scale)."""
        linear = np.asarray(matrix, float)[:3, :3]
        scale = float(np.cbrt(abs(np.linalg.det(linear))))
        normals = self.normals @ (linear / scale).T
        return PointCloud(
            self.points @ linear.T + np.asarray(matrix, float)[:3, 3],
            self.colours,
            normals.astype(np.float32),
            self.views,
            self.cell * scale,
        )


def lifted(depth_map: DepthMap, photo: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(world points, colours uint8, world normals, pixel footprints) of one map's valid pixels;
    ``photo`` is its RGB image at any size (resized to the map's)."""
    camera = depth_map.camera
    height, width = depth_map.depth.shape
    if photo.shape[:2] != (height, width):
        photo = cv2.resize(photo, (width, height), interpolation=cv2.INTER_AREA)
    valid = np.isfinite(depth_map.depth) & (depth_map.depth > 0)
    rows, cols = np.nonzero(valid)
    depth = depth_map.depth[rows, cols].astype(float)
    uv = np.stack([cols + 0.5, rows + 0.5], 1).astype(float)
    points = camera.unproject(uv, depth)
    normals = depth_map.normal[rows, cols].astype(float) @ camera.R  # camera frame to world: R^T n
    footprint = depth / camera.K[0, 0]
    return points, photo[rows, cols, :3].astype(np.uint8), normals, footprint


def fuse(
    maps: list[DepthMap], photos: list[np.ndarray], min_views: int = 1, cell: Optional[float] = None
) -> PointCloud:
    """One cloud from the maps (``photos[i]`` the RGB image of ``maps[i]``), merged on a
    grid of ``cell`` (default: the median pixel footprint over all maps)."""
    parts = [lifted(m, p) for m, p in zip(maps, photos)]
    parts = [(n, *part) for n, part in enumerate(parts) if len(part[0])]
    if not parts:
        return PointCloud(
            np.zeros((0, 3)),
            np.zeros((0, 3), np.uint8),
            np.zeros((0, 3), np.float32),
            np.zeros(0, np.uint16),
            float(cell or 0.0),
        )
    points = np.concatenate([p[1] for p in parts])
    colours = np.concatenate([p[2] for p in parts]).astype(float)
    normals = np.concatenate([p[3] for p in parts])
    view = np.concatenate([np.full(len(p[1]), p[0]) for p in parts])
    if cell is None:
        cell = float(np.median(np.concatenate([p[4] for p in parts])))
    keys = np.floor((points - points.min(0)) / cell).astype(np.int64)
    dims = keys.max(0) + 1
    linear = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]  # one int64 per cell
    order = np.argsort(linear, kind="stable")  # a sort, not np.unique's hash: 5x faster on a million points
    ordered = linear[order]
    inverse = np.empty(len(linear), np.int64)
    inverse[order] = np.cumsum(np.r_[True, ordered[1:] != ordered[:-1]]) - 1
    counts = np.bincount(inverse)
    cells = len(counts)
    views = np.zeros(cells, np.int64)
    pairs = np.sort(inverse * len(maps) + view)  # (cell, photo) pairs, each once below
    seen = pairs[np.r_[True, pairs[1:] != pairs[:-1]]]
    np.add.at(views, seen // len(maps), 1)

    def mean(values: np.ndarray) -> np.ndarray:
        return (
            np.stack([np.bincount(inverse, values[:, k], cells) for k in range(values.shape[1])], 1) / counts[:, None]
        )

    merged_normals = mean(normals)
    merged_normals /= np.maximum(np.linalg.norm(merged_normals, axis=1, keepdims=True), 1e-12)
    keep = views >= min_views
    return PointCloud(
        mean(points)[keep],
        np.clip(np.round(mean(colours)), 0, 255).astype(np.uint8)[keep],
        merged_normals[keep].astype(np.float32),
        views[keep].astype(np.uint16),
        cell,
    )
