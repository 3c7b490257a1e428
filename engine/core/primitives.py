"""The primitives a restoration draft is drawn with (plane, cylinder, oriented box, a set of
blocks), their signed distance and their records in the package.

Numpy only: the add-on draws the drafts and colours each scanned object by its deviation from
its draft in Blender's Python. The fitting (RANSAC, least squares, the block search) is
``engine.drafts.fit``'s.
"""

from dataclasses import dataclass, field
from typing import Any, Optional, Union

import numpy as np

UP = np.array([0.0, 0.0, 1.0])

PRIMITIVES = {
    "column": "cylinder",
    "wall": "plane",
    "roof": "plane",
    "ground": "plane",
    "beam": "box",
    "stele": "box",
    "bracket_set": "blocks",
}


@dataclass(frozen=True)
class Stats:
    """How well a fit matches the whole object (area-weighted)."""

    rms: float  # root mean square deviation
    max_abs: float  # largest |deviation| (the 99.5th area percentile: one stray face does not set it)
    within: float  # share of the area within the tolerance
    tolerance: float

    def to_dict(self) -> dict[str, float]:
        return {"rms": self.rms, "max": self.max_abs, "within_share": self.within, "tolerance": self.tolerance}


@dataclass(frozen=True)
class Plane:
    origin: np.ndarray  # a point of the plane: the inliers' weighted centroid
    normal: np.ndarray  # unit, oriented like most of the inliers' normals
    stats: Optional[Stats] = field(default=None, compare=False)


@dataclass(frozen=True)
class Cylinder:
    center: np.ndarray  # the middle of the axis segment the surface covers
    axis: np.ndarray  # unit, pointing up (z >= 0)
    radius: float
    height: float  # extent of the inliers along the axis
    stats: Optional[Stats] = field(default=None, compare=False)

    @property
    def lean_deg(self) -> float:
        """Angle of the axis from the vertical (the frame's +z)."""
        return float(np.degrees(np.arccos(np.clip(abs(self.axis @ UP), -1.0, 1.0))))


@dataclass(frozen=True)
class Box:
    center: np.ndarray
    axes: np.ndarray  # [3, 3], rows are the box's unit axes (a right-handed rotation)
    size: np.ndarray  # [3], full extents along the axes
    stats: Optional[Stats] = field(default=None, compare=False)
    faces_seen: tuple[int, ...] = (2, 2, 2)  # per axis, how many of its two faces the surface shows: with
    # fewer than two, that size is the extent of the faces that were seen (a lower bound)


Primitive = Union[Plane, Cylinder, Box, "Blocks"]


def deviation(fit: Primitive, points: np.ndarray) -> np.ndarray:
    """Signed distance of ``points`` [N, 3] to the fitted surface: positive outside (in
    front of a plane), negative inside."""
    points = np.asarray(points, float)
    if isinstance(fit, Plane):
        return (points - fit.origin) @ fit.normal
    if isinstance(fit, Cylinder):  # the capped cylinder
        offset = points - fit.center
        along = offset @ fit.axis
        q = np.stack(
            [np.linalg.norm(offset - np.outer(along, fit.axis), axis=1) - fit.radius, np.abs(along) - fit.height / 2],
            axis=1,
        )
        return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(1), 0.0)
    if isinstance(fit, Blocks):  # the union of the boxes
        return np.min([deviation(box, points) for box in fit.boxes], axis=0)
    local = (points - fit.center) @ fit.axes.T
    q = np.abs(local) - fit.size / 2
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    return outside + np.minimum(q.max(1), 0.0)


@dataclass(frozen=True)
class Blocks:
    """Oriented boxes (the blocks of a bracket set: dou, gong, ang), each in the set's frame or in
    one turned out of it (``block_frames``)."""

    boxes: tuple[Box, ...]
    stats: Optional[Stats] = field(default=None, compare=False)


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def across(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors that make a right-handed frame with ``axis``."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = unit(np.cross(axis, helper))
    return e1, np.cross(axis, e1)


def parameters(fit: "Primitive") -> dict[str, Any]:
    """A fit's parameters as JSON-able lists and numbers."""
    if isinstance(fit, Cylinder):
        return {
            "center": fit.center.tolist(),
            "axis": fit.axis.tolist(),
            "radius": fit.radius,
            "height": fit.height,
            "lean_deg": fit.lean_deg,
        }
    if isinstance(fit, Box):
        return {
            "center": fit.center.tolist(),
            "axes": fit.axes.tolist(),
            "size": fit.size.tolist(),
            "faces_seen": list(fit.faces_seen),
        }
    if isinstance(fit, Blocks):
        return {"blocks": [parameters(box) for box in fit.boxes]}
    return {"origin": fit.origin.tolist(), "normal": fit.normal.tolist()}


def primitive_of(record: dict[str, Any]) -> "Primitive":
    """The fit back from a draft record (for the deviation of other points)."""
    kind = record["primitive"]
    if kind == "cylinder":
        return Cylinder(np.asarray(record["center"]), np.asarray(record["axis"]), record["radius"], record["height"])
    if kind == "box":
        return _box(record)
    if kind == "blocks":
        return Blocks(tuple(_box(block) for block in record["blocks"]))
    return Plane(np.asarray(record["origin"]), np.asarray(record["normal"]))


def _box(record: dict[str, Any]) -> Box:
    return Box(
        np.asarray(record["center"]),
        np.asarray(record["axes"]),
        np.asarray(record["size"]),
        faces_seen=tuple(record.get("faces_seen", (2, 2, 2))),
    )
