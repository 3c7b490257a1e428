"""A camera's photo as a plane in the scene: the quad its image covers at a chosen depth in
front of the camera, textured with the photo (unlit), so a modeler can compare the model
with the photo from any viewpoint, not only through the camera (Import Photo Planes).

The plane's corners are the photo's corners back-projected through the camera's K and pose
(OpenCV convention, the manifest's; ``engine.core.camera.PinholeCamera.unproject``), so looking
through the camera the plane covers the photo exactly.
"""

from typing import Any

import bpy
import numpy as np
from mathutils import Matrix

from ..engine.core.camera import PinholeCamera
from .points import unlit_material


def plane_depth(entry: dict[str, Any], centroids: np.ndarray, fallback: float = 1.0) -> float:
    """The median camera-frame depth of the set's object centroids in front of the camera."""
    if len(centroids) == 0:
        return fallback
    depths = PinholeCamera.from_record(entry).to_camera(centroids)[:, 2]
    ahead = depths[depths > 0]
    return float(np.median(ahead)) if len(ahead) else fallback


def plane_corners(entry: dict[str, Any], depth: float) -> np.ndarray:
    """The photo's four corners (top-left, top-right, bottom-right, bottom-left) at ``depth``, in the world."""
    camera = PinholeCamera.from_record(entry)
    width, height = float(camera.width), float(camera.height)
    pixels = np.array([[0.0, 0.0], [width, 0.0], [width, height], [0.0, height]])
    return camera.unproject(pixels, np.full(4, depth))


def photo_plane(name: str, entry: dict[str, Any], image: bpy.types.Image, depth: float) -> bpy.types.Object:
    """The plane object (mesh and unlit material made here; the caller owns and links them)."""
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata([tuple(c) for c in plane_corners(entry, depth)], [], [(3, 2, 1, 0)])
    uv = mesh.uv_layers.new(name="UVMap")
    corners_uv = {0: (0.0, 1.0), 1: (1.0, 1.0), 2: (1.0, 0.0), 3: (0.0, 0.0)}  # Blender's v runs up the image
    for loop in mesh.loops:
        uv.data[loop.index].uv = corners_uv[loop.vertex_index]
    material, colour_input = unlit_material(name)
    texture = material.node_tree.nodes.new("ShaderNodeTexImage")
    texture.image = image
    texture.location = (colour_input.node.location.x - 300, colour_input.node.location.y)
    material.node_tree.links.new(texture.outputs["Color"], colour_input)
    mesh.materials.append(material)
    obj = bpy.data.objects.new(name, mesh)
    obj.matrix_world = Matrix.Identity(4)
    obj["photo"], obj["depth"] = entry["name"], depth
    return obj
