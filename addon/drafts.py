"""Restoration drafts in Blender: the clean primitive of each fitted element, and the scan's
deviation from it as a colour attribute.

A draft (the manifest's ``draft`` of an object, ``engine.drafts.elements``) becomes a
low-poly object of real Blender topology: a cylinder is a ring of quads with two n-gon
caps, a box six quads, a plane patch one n-gon over its outline (or a quad over the
fitted points when there is no outline). Its parameters are custom properties.

Every scanned object with a draft gets two point attributes: ``yz_deviation`` (float, the
signed distance of each vertex to its primitive in the package's units, positive outside)
and ``Deviation`` (colour: blue inside, white on, red outside, full colour at the
scene's +-range). ``recolour`` repaints after the range changes.
"""

import json
from typing import Any

import bpy
import numpy as np

from ..engine.core.primitives import across, deviation, primitive_of

DEVIATION = "yz_deviation"
DEVIATION_COLOUR = "Deviation"
CYLINDER_SEGMENTS = 32


def primitive_mesh(draft: dict[str, Any]) -> tuple[np.ndarray, list[tuple[int, ...]]]:
    """The draft's vertices [N, 3] (package frame) and faces (quads and n-gons)."""
    kind = draft["primitive"]
    if kind == "cylinder":
        centre, axis, radius, height = (
            np.asarray(draft["center"]),
            np.asarray(draft["axis"]),
            draft["radius"],
            draft["height"],
        )
        e1, e2 = across(axis)
        angles = np.linspace(0.0, 2 * np.pi, CYLINDER_SEGMENTS, endpoint=False)
        ring = radius * (np.outer(np.cos(angles), e1) + np.outer(np.sin(angles), e2))
        n = CYLINDER_SEGMENTS
        vertices = np.vstack([centre - axis * height / 2 + ring, centre + axis * height / 2 + ring])
        sides = [(i, (i + 1) % n, n + (i + 1) % n, n + i) for i in range(n)]
        return vertices, [*sides, tuple(range(n - 1, -1, -1)), tuple(range(n, 2 * n))]
    if kind == "blocks":
        vertices, faces = np.zeros((0, 3)), []
        for block in draft["blocks"]:
            v, f = primitive_mesh({"primitive": "box", **block})
            faces += [tuple(i + len(vertices) for i in face) for face in f]
            vertices = np.vstack([vertices, v])
        return vertices, faces
    if kind == "box":
        centre, axes, half = np.asarray(draft["center"]), np.asarray(draft["axes"]), np.asarray(draft["size"]) / 2
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
        vertices = centre + (signs * half) @ axes
        faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
        if np.linalg.det(axes) < 0:
            faces = [tuple(reversed(f)) for f in faces]
        return vertices, faces
    origin, normal = np.asarray(draft["origin"]), np.asarray(draft["normal"])
    u, v = np.asarray(draft.get("u_axis", across(normal)[0])), np.asarray(draft.get("v_axis", across(normal)[1]))
    polygon = np.asarray(draft.get("outline_uv") or [[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]], float)
    vertices = origin + np.outer(polygon[:, 0], u) + np.outer(polygon[:, 1], v)
    counter_clockwise = _signed_area(polygon) > 0  # in (u, v): the face's normal is u x v
    face = tuple(range(len(polygon)))
    if counter_clockwise != (np.cross(u, v) @ normal > 0):
        face = tuple(reversed(face))
    return vertices, [face]


def _signed_area(polygon: np.ndarray) -> float:
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * float(x @ np.roll(y, -1) - y @ np.roll(x, -1))


def draft_properties(draft: dict[str, Any]) -> dict[str, Any]:
    """The custom properties of a draft object: its parameters and the scan's deviation."""
    props: dict[str, Any] = {"primitive": draft["primitive"]}
    for key in ("radius", "height", "lean_deg", "outline_area", "thickness"):
        if draft.get(key) is not None:
            props[key] = float(draft[key])
    for key in ("center", "axis", "size", "origin", "normal"):
        if key in draft:
            props[key] = [float(x) for x in draft[key]]
    if "axes" in draft:
        props["axes"] = [float(x) for row in draft["axes"] for x in row]
    if "blocks" in draft:
        props["blocks"] = len(draft["blocks"])
        props["block_sizes"] = [float(x) for block in draft["blocks"] for x in block["size"]]
    if draft["primitive"] == "cylinder":
        props["diameter"] = 2.0 * float(draft["radius"])
    props["yz_draft"] = json.dumps(draft)  # the whole record: what the elevation operator reads
    stats = draft.get("deviation", {})
    props.update({f"deviation_{k}": float(v) for k, v in stats.items()})
    props["outlier_share"] = float(draft.get("outlier_share", 0.0))
    if draft.get("measured_share") is not None:
        props["measured_share"] = float(draft["measured_share"])
    return props


def signed_deviation(draft: dict[str, Any], points: np.ndarray) -> np.ndarray:
    """Signed distance of ``points`` [N, 3] (package frame) to the draft's primitive."""
    return deviation(primitive_of(draft), points)


def deviation_colours(values: np.ndarray, value_range: float) -> np.ndarray:
    """Linear RGBA [N, 4]: blue (inside, -range) through white (on the primitive) to red (+range)."""
    t = np.clip(np.asarray(values, float) / max(value_range, 1e-12), -1.0, 1.0)[:, None]
    white, red, blue = np.ones(3), np.array([0.8, 0.02, 0.02]), np.array([0.02, 0.1, 0.8])
    rgb = np.where(t >= 0, white + t * (red - white), white + (-t) * (blue - white))
    return np.hstack([rgb, np.ones((len(rgb), 1))]).astype(np.float32)


def set_deviation(mesh: bpy.types.Mesh, values: np.ndarray, value_range: float) -> None:
    """Store the per-vertex signed deviation and its colours on ``mesh``."""
    if DEVIATION in mesh.attributes:
        mesh.attributes.remove(mesh.attributes[DEVIATION])
    attribute = mesh.attributes.new(DEVIATION, "FLOAT", "POINT")
    attribute.data.foreach_set("value", np.asarray(values, np.float32))
    paint(mesh, value_range)


def paint(mesh: bpy.types.Mesh, value_range: float) -> None:
    """(Re)paint ``Deviation`` from the stored ``yz_deviation`` at +-``value_range``."""
    if DEVIATION not in mesh.attributes:
        return
    values = np.empty(len(mesh.vertices), np.float32)
    mesh.attributes[DEVIATION].data.foreach_get("value", values)
    colours = mesh.color_attributes.get(DEVIATION_COLOUR) or mesh.color_attributes.new(
        DEVIATION_COLOUR, "FLOAT_COLOR", "POINT"
    )
    colours.data.foreach_set("color", deviation_colours(values, value_range).ravel())
    mesh.color_attributes.active_color = colours


def recolour(objects, value_range: float) -> int:
    """Repaint every object's deviation colours at +-``value_range``; how many were painted."""
    painted = 0
    for obj in list(objects):  # a list first: Blender rebuilds a collection's object cache under a live iterator
        if obj.type == "MESH" and DEVIATION in obj.data.attributes:
            paint(obj.data, value_range)
            painted += 1
    return painted
