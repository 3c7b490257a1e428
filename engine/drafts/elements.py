"""The restoration draft of one scanned element: the primitive its label implies, fitted.

    column                 cylinder: axis, radius, height, lean from the vertical
    wall, roof, ground     plane patch: normal, outline polygon and its area, thickness when
                           the back face was seen too
    beam, stele            oriented box: centre, axes, length / width / height, and per axis
                           how many of its two faces were seen (a size with one or none is a
                           lower bound: the extent of what was seen)
    bracket_set            its blocks (dou, gong, ang) as oriented boxes, in the set's own frame or
                           one turned out of it

Other labels get no draft. Every draft records its fit in the package's frame (z up;
metres when the set is scaled), its deviation statistics over the object's whole area
(RMS, 99.5th-percentile |deviation|, share within the tolerance) and the share of the
area the robust fit left out (outliers: damage, neighbouring parts, floaters).
"""

from dataclasses import dataclass
from typing import Any, Optional

import cv2
import numpy as np

from ..core.primitives import PRIMITIVES, Plane, deviation, parameters
from .fit import Samples, fit_blocks, fit_box, fit_cylinder, fit_plane


@dataclass(frozen=True)
class Outline:
    """A plane patch's boundary: polygon corners in the plane's (u, v) coordinates and in 3D."""

    u_axis: np.ndarray  # unit, horizontal where the plane is not horizontal
    v_axis: np.ndarray  # unit, normal x u (up the wall)
    polygon_uv: np.ndarray  # [K, 2]
    area: float  # of the outer boundary (holes such as damage cut-outs filled)


def plane_axes(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """In-plane axes: u horizontal (along the wall), v = normal x u (up the wall); for a
    horizontal plane u is +x."""
    up = np.array([0.0, 0.0, 1.0])
    u = np.cross(up, normal)
    if np.linalg.norm(u) < 1e-6:
        u = np.array([1.0, 0.0, 0.0]) - normal[0] * normal
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    return u, v


def outline_of(
    plane: Plane, vertices: np.ndarray, faces: np.ndarray, tolerance: float, max_cells: int = 1500
) -> Optional[Outline]:
    """The outline of the faces that lie on ``plane``: their projections rasterised in the
    plane, holes filled, the outer contour simplified to within two cells."""
    u, v = plane_axes(plane.normal)
    near = np.abs(deviation(plane, vertices)) <= 3 * tolerance
    on = faces[near[faces].all(1)]
    if len(on) == 0:
        return None
    uv = np.stack([(vertices - plane.origin) @ u, (vertices - plane.origin) @ v], axis=1)
    lo, hi = uv[np.unique(on)].min(0), uv[np.unique(on)].max(0)
    cell = max(tolerance, float((hi - lo).max()) / max_cells)
    size = np.ceil((hi - lo) / cell).astype(int) + 3
    pixels = np.round((uv - lo) / cell + 1).astype(np.int32)
    raster = np.zeros((size[1], size[0]), np.uint8)
    cv2.fillPoly(raster, list(pixels[on]), 1)
    raster = cv2.morphologyEx(raster, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))  # gaps between faces
    contours, _ = cv2.findContours(raster, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    outer = max(contours, key=cv2.contourArea)
    corners = cv2.approxPolyDP(outer, 2.0, True)[:, 0, :].astype(float)
    polygon = (corners - 1) * cell + lo
    x, y = polygon[:, 0], polygon[:, 1]
    area = 0.5 * abs(float(x @ np.roll(y, -1) - y @ np.roll(x, -1)))
    return Outline(u, v, polygon, area)


def thickness_of(plane: Plane, samples: Samples, tolerance: float) -> Optional[float]:
    """The distance to the back face when enough of it was seen: a parallel plane behind
    ``plane`` (normals opposite within 10 degrees) holding at least 5 % of the area."""
    behind = (samples.normals @ plane.normal <= -np.cos(np.radians(10.0))) & (
        deviation(plane, samples.points) < -3 * tolerance
    )
    if samples.weights[behind].sum() < 0.05 * samples.weights.sum() or behind.sum() < 20:
        return None
    back = fit_plane(samples.subset(behind), tolerance)
    if abs(back.normal @ plane.normal) < np.cos(np.radians(5.0)):
        return None
    return float(-deviation(plane, back.origin[None])[0])


def draft_of(
    label: str,
    vertices: np.ndarray,
    faces: np.ndarray,
    tolerance: float,
    seed: int = 0,
    measured: Optional[np.ndarray] = None,
) -> Optional[dict[str, Any]]:
    """The fitted draft of one element object (None for labels without a primitive, or when
    the object is too small to fit). ``measured`` (bool per face; None: all) says which faces
    a depth map measured: a cylinder's or a plane's shape is fitted to those when they hold at
    least half the area (``Samples.shape_samples``); the record's ``measured_share`` is their
    share of the area."""
    kind = PRIMITIVES.get(label)
    if kind is None or len(faces) < 8:
        return None
    samples = Samples.from_mesh(
        vertices, faces, count=60_000 if kind == "blocks" else 20_000, seed=seed, measured=measured
    )
    try:
        if kind == "cylinder":
            fit: Any = fit_cylinder(samples, tolerance, seed=seed)
        elif kind == "blocks":
            fit = fit_blocks(samples, tolerance, seed=seed)
        elif kind == "plane":
            fit = fit_plane(samples, tolerance, seed=seed)
        else:
            fit = fit_box(samples, tolerance, seed=seed)
    except ValueError as exc:
        return {"primitive": kind, "failed": str(exc)}
    record: dict[str, Any] = {
        "primitive": kind,
        **parameters(fit),
        "deviation": fit.stats.to_dict(),
        "outlier_share": round(1.0 - fit.stats.within, 4),
        "measured_share": round(samples.measured_share(), 4),
    }
    if isinstance(fit, Plane):
        outline = outline_of(fit, vertices, faces, tolerance)
        if outline is not None:
            record.update(
                u_axis=outline.u_axis.tolist(),
                v_axis=outline.v_axis.tolist(),
                outline_uv=np.round(outline.polygon_uv, 6).tolist(),
                outline_area=outline.area,
            )
        record["thickness"] = thickness_of(fit, samples, tolerance)
    return record
