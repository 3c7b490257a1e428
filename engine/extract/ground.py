"""The ground plane from the geometry: the cue the photos' labels are weighed against (issue 34).

A network trained on facades calls paving "wall" or "background" (fountain-P11's
paving: mostly not ground). The surface says otherwise: the ground is the lowest broad
surface that faces up, and everything else stands on it. Here:

1. **up** is the cameras' (``report.up_direction``: photos are taken level);
2. the **ground plane** is fitted to the faces that face up (within ``max_tilt_deg``) in
   the lowest part of the model, then refitted to its inliers (area-weighted PCA), and
   kept only when it is broad (``min_share`` of the up-facing area lies on it) and below
   the model (``max_below`` of the whole area lies under it): a bracket set in the air, or a
   wall with no paving in view, has none; a fit that tilts more than ``max_slope_deg`` from
   up (the treads of a flight of steps pulling it) is replaced by the level plane;
3. the cues on it (the paving, the steps above it, what is too high to be ground) and how
   they weigh against the photos are engine/extract/cues.py's.

Lengths are in the mesh's own units (the unit box); ``band`` is a share of the model's
height along up.
"""

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class GroundPlane:
    normal: np.ndarray  # [3] unit, pointing up
    offset: float  # the plane is {x : normal . x = offset}
    share: float  # share of the up-facing area on the plane
    below: float  # share of the whole area under it (beyond the band)


def fit_ground_plane(
    centroids: np.ndarray,
    normals: np.ndarray,
    areas: np.ndarray,
    up: np.ndarray,
    *,
    max_tilt_deg: float = 25.0,
    band: float = 0.02,
    lowest: float = 0.3,
    min_share: float = 0.15,
    max_below: float = 0.03,
    max_slope_deg: float = 25.0,
    inferred: np.ndarray | None = None,
) -> GroundPlane | None:
    """The ground plane of a mesh (faces' ``centroids``, unit ``normals``, ``areas``), or None.
    ``inferred`` (bool per face): faces no photo pair measured (filled from the field's depth); they
    do not count as standing below the plane. The field's fill under paving seen at a grazing
    angle is a wavy sheet a few bands down (Herz-Jesus-P8: 4.2 % of the area, all of it inferred,
    most of it facing down), and it vetoed the measured paving's plane."""
    heights = centroids @ up
    span = float(np.ptp(heights)) if len(heights) else 0.0
    facing = (normals @ up) >= np.cos(np.radians(max_tilt_deg))
    if facing.sum() < 10 or span <= 0:
        return None
    width = band * span
    low = facing & (heights <= np.quantile(heights[facing], lowest))
    normal, offset = up.astype(float), float(np.median(heights[low]))
    for _ in range(3):  # refit to the inliers: the paving may slope
        inliers = facing & (np.abs(centroids @ normal - offset) < width)
        if inliers.sum() < 3:
            return None
        normal, offset = _weighted_plane(centroids[inliers], areas[inliers], up)
        if normal @ up < np.cos(np.radians(max_slope_deg)):  # steps or a kerb tilt the fit: stay level
            normal, offset = up.astype(float), float(np.median(centroids[inliers] @ up))
    distance = centroids @ normal - offset
    on = facing & (np.abs(distance) < width)
    share = float(areas[on].sum() / max(areas[facing].sum(), 1e-12))
    counted = np.ones(len(areas), bool) if inferred is None else ~inferred
    below = float(areas[counted & (distance < -2 * width)].sum() / max(areas[counted].sum(), 1e-12))
    if share < min_share or below > max_below:
        return None
    return GroundPlane(normal, offset, share, below)


def _weighted_plane(points: np.ndarray, weights: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, float]:
    centre = (points * weights[:, None]).sum(0) / weights.sum()
    d = points - centre
    scatter = (d * weights[:, None]).T @ d
    normal = np.linalg.eigh(scatter)[1][:, 0]
    normal = normal if normal @ up >= 0 else -normal
    return normal, float(normal @ centre)
