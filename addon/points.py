"""Point clouds in Blender: the package's dense cloud (``sets/<id>/<id>-points.ply``) and the
sparse structure-from-motion points (``sets/<id>/colmap/points3D.txt``), each as one object.

Blender 5.0's Python cannot add points to a point-cloud datablock, and a mesh's loose
vertices are not drawn in Object Mode, so a cloud is a mesh of vertices only (with a
``Col`` point colour) under a Geometry Nodes modifier that turns them into points of a
given radius with a material showing their colour: drawn in the viewport, rendered by
Cycles, and still a plain mesh for a modeler who applies the modifier or snaps to it.
"""

from pathlib import Path

import bpy
import numpy as np

from ..engine.core import points as point_files

GROUP = "Yingzao points"
MATERIAL = "Yingzao point colour"
MAX_POINTS = 2_000_000  # more are thinned evenly: the viewport stays interactive


def cloud_mesh(name: str, points: np.ndarray, colours: np.ndarray, max_points: int = MAX_POINTS) -> bpy.types.Mesh:
    """A vertex-only mesh of ``points`` [N, 3] with their sRGB ``colours`` [N, 3] uint8 as ``Col``."""
    if len(points) > max_points:
        keep = np.linspace(0, len(points) - 1, max_points).astype(np.int64)
        points, colours = points[keep], colours[keep]
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(len(points))
    mesh.vertices.foreach_set("co", np.asarray(points, np.float32).reshape(-1))
    rgba = np.ones((len(points), 4), np.float32)
    rgba[:, :3] = np.asarray(colours, np.float32) / 255.0
    attribute = mesh.color_attributes.new("Col", "BYTE_COLOR", "POINT")
    attribute.data.foreach_set("color_srgb", rgba.reshape(-1))
    mesh.color_attributes.active_color = attribute  # what Solid view's Attribute colour shows
    mesh.update()
    return mesh


def point_material() -> bpy.types.Material:
    """The material that shows a cloud's ``Col`` as it was photographed: unlit (an emission of
    the colour), so the points read the same under any light (shared by every cloud)."""
    material = bpy.data.materials.get(MATERIAL)
    if material is not None:
        return material
    material, colour_input = unlit_material(MATERIAL)
    colour = material.node_tree.nodes.new("ShaderNodeAttribute")
    colour.attribute_name, colour.attribute_type = "Col", "GEOMETRY"
    colour.location = (colour_input.node.location.x - 250, colour_input.node.location.y)
    material.node_tree.links.new(colour.outputs["Color"], colour_input)
    return material


def unlit_material(name: str) -> tuple[bpy.types.Material, bpy.types.NodeSocket]:
    """A new material that shows a colour as it is, whatever the light (an emission of strength 1),
    and the socket to plug that colour into (points, photo planes)."""
    material = bpy.data.materials.new(name)
    if material.node_tree is None:  # Blender < 5 makes the tree on request
        material.use_nodes = True
    nodes, links = material.node_tree.nodes, material.node_tree.links
    for node in [n for n in nodes if n.type != "OUTPUT_MATERIAL"]:
        nodes.remove(node)
    output = next((n for n in nodes if n.type == "OUTPUT_MATERIAL"), None) or nodes.new("ShaderNodeOutputMaterial")
    emission = nodes.new("ShaderNodeEmission")
    emission.inputs["Strength"].default_value = 1.0
    emission.location = (output.location.x - 250, output.location.y)
    links.new(emission.outputs["Emission"], output.inputs["Surface"])
    return material, emission.inputs["Color"]


def point_group() -> bpy.types.NodeTree:
    """Geometry Nodes: Mesh to Points at the modifier's Radius, with the point material."""
    group = bpy.data.node_groups.get(GROUP)
    if group is not None:
        return group
    group = bpy.data.node_groups.new(GROUP, "GeometryNodeTree")
    group.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    radius = group.interface.new_socket("Radius", in_out="INPUT", socket_type="NodeSocketFloat")
    radius.default_value, radius.min_value = 0.01, 0.0
    group.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    inputs, outputs = group.nodes.new("NodeGroupInput"), group.nodes.new("NodeGroupOutput")
    to_points = group.nodes.new("GeometryNodeMeshToPoints")
    material = group.nodes.new("GeometryNodeSetMaterial")
    material.inputs["Material"].default_value = point_material()
    inputs.location, to_points.location, material.location, outputs.location = (-400, 0), (-150, 0), (100, 0), (350, 0)
    group.links.new(inputs.outputs["Geometry"], to_points.inputs["Mesh"])
    group.links.new(inputs.outputs["Radius"], to_points.inputs["Radius"])
    group.links.new(to_points.outputs["Points"], material.inputs["Geometry"])
    group.links.new(material.outputs["Geometry"], outputs.inputs["Geometry"])
    return group


def show_as_points(obj: bpy.types.Object, radius: float) -> None:
    modifier = obj.modifiers.new("Points", "NODES")
    group = point_group()
    modifier.node_group = group
    modifier[group.interface.items_tree["Radius"].identifier] = float(radius)


def rescale(obj: bpy.types.Object, factor: float) -> None:
    """Scale a cloud's point radius with its mesh (Scale from Distance)."""
    modifier = obj.modifiers.get("Points")
    group = modifier.node_group if modifier is not None else None
    if group is not None and "Radius" in group.interface.items_tree:
        key = group.interface.items_tree["Radius"].identifier
        modifier[key] = float(modifier[key]) * factor


def read_cloud(path: Path, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """(points, colours) of a package's dense PLY (``kind`` "dense") or COLMAP points3D.txt ("sparse")."""
    return point_files.read_ply_points(path) if kind == "dense" else point_files.read_colmap_points(path)
