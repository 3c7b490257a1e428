"""Metric scale from ArUco markers seen in the registered photos.

Markers are detected with OpenCV in the undistorted (pinhole) images, their corners
triangulated from every registered view that sees them, and the scale (metres per
model unit) is

- **markers**: the known side length over the reconstructed side length, the median
  over all markers (each marker's side being the mean of its four edges); the
  uncertainty is the standard error of the per-marker estimates (relative);
- **scale bar**: the known distance between the centres of two marker ids over the
  reconstructed distance; the uncertainty comes from a jackknife over the views.

Without markers the job stays in model units ("unscaled").
"""

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..core.geometry import refine_point, triangulate


@dataclass(frozen=True)
class MarkerObservation:
    image: str
    marker_id: int
    corners: np.ndarray  # [4, 2] pixels, COLMAP convention (top-left pixel centre at 0.5, 0.5)


@dataclass
class ScaleEstimate:
    source: str  # "markers", "scale_bar" or "unscaled"
    metres_per_unit: float | None = None
    relative_uncertainty: float | None = None  # one standard error, as a fraction of the scale
    markers_used: list[int] = field(default_factory=list)
    note: str = ""


def detect_markers(images: dict[str, Path], dictionary: str, min_edge_px: float = 0.0) -> list[MarkerObservation]:
    """ArUco markers of ``dictionary`` (an OpenCV name such as DICT_4X4_50) in every image.

    Sightings whose shortest edge is below ``min_edge_px`` are dropped: measured on
    rendered scenes, markers seen at 10-15 px triangulate about 2 % too small.
    """
    aruco = cv2.aruco
    if not hasattr(aruco, dictionary):
        raise ValueError(f"unknown ArUco dictionary {dictionary!r}")
    params = aruco.DetectorParameters()
    # Measured on rendered markers of 25-40 px: SUBPIX corners sit ~0.3 px inside the
    # square (perimeter -1.9 %), CONTOUR -4.5 %, APRILTAG's edge fit -0.15 % +- 0.3 %.
    params.cornerRefinementMethod = aruco.CORNER_REFINE_APRILTAG
    detector = aruco.ArucoDetector(aruco.getPredefinedDictionary(getattr(aruco, dictionary)), params)
    found = []
    for name, path in images.items():
        gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            continue
        corners, ids, _ = detector.detectMarkers(gray)
        if ids is None:
            continue
        for marker_corners, marker_id in zip(corners, ids.ravel()):
            quad = marker_corners.reshape(4, 2).astype(float)
            if np.linalg.norm(quad - np.roll(quad, -1, axis=0), axis=1).min() < min_edge_px:
                continue
            # OpenCV puts pixel centres at integers; COLMAP at half-integers.
            found.append(MarkerObservation(name, int(marker_id), quad + 0.5))
    return found


def triangulate_markers(
    observations: list[MarkerObservation], projections: dict[str, np.ndarray], exclude_view: str | None = None
) -> dict[int, np.ndarray]:
    """{marker id: corners [4, 3]} for markers seen in at least two registered views."""
    by_marker: dict[int, list[MarkerObservation]] = {}
    for obs in observations:
        if obs.image in projections and obs.image != exclude_view:
            by_marker.setdefault(obs.marker_id, []).append(obs)
    corners3d = {}
    for marker_id, views in by_marker.items():
        if len(views) < 2:
            continue
        ps = [projections[v.image] for v in views]
        pixels = [[v.corners[k] for v in views] for k in range(4)]
        corners3d[marker_id] = np.array([refine_point(ps, uv, triangulate(ps, uv)) for uv in pixels])
    return corners3d


def scale_from_markers(corners3d: dict[int, np.ndarray], side_m: float) -> ScaleEstimate:
    if not corners3d:
        return ScaleEstimate(
            "unscaled",
            note="no marker was seen large enough to measure (see marker_min_px) in two "
            "or more registered photos; use bigger markers or photograph them closer",
        )
    per_marker = []
    for corners in corners3d.values():
        edges = np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1)
        per_marker.append(side_m / edges.mean())
    scale = float(np.median(per_marker))
    if len(per_marker) > 1:
        spread = float(np.std(per_marker, ddof=1)) / np.sqrt(len(per_marker))
    else:  # one marker: its four edges are all there is to judge by
        edges = np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1)
        spread = float(np.std(side_m / edges, ddof=1)) / 2.0
    return ScaleEstimate("markers", scale, spread / scale, sorted(corners3d))


def scale_from_bar(
    observations: list[MarkerObservation], projections: dict[str, np.ndarray], ids: tuple[int, int], distance_m: float
) -> ScaleEstimate:
    def estimate(exclude: str | None) -> float | None:
        corners3d = triangulate_markers(observations, projections, exclude)
        if ids[0] not in corners3d or ids[1] not in corners3d:
            return None
        gap = np.linalg.norm(corners3d[ids[0]].mean(0) - corners3d[ids[1]].mean(0))
        return distance_m / gap if gap > 0 else None

    full = estimate(None)
    if full is None:
        return ScaleEstimate(
            "unscaled",
            note=f"the scale-bar markers {ids[0]} and {ids[1]} were not both seen in two or more registered photos",
        )
    views = sorted({o.image for o in observations if o.marker_id in ids and o.image in projections})
    samples = [s for s in (estimate(v) for v in views) if s is not None]
    uncertainty = float("nan")
    if len(samples) >= 2:
        n = len(samples)
        uncertainty = float(np.sqrt((n - 1) / n * np.sum((np.array(samples) - np.mean(samples)) ** 2))) / full
    return ScaleEstimate("scale_bar", float(full), uncertainty, list(ids))
