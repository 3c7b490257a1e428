"""Building blocks of the sample scenes: labelled meshes and textured materials (bpy).

Every mesh carries two integer face attributes, ``yz_element`` and ``yz_damage``
(taxonomy ids), so the ground truth is per face and exact. Materials are procedural
Cycles node trees with real texture detail (noise, grain, brick, wear) so that SIFT
finds features in the renders.
"""

import math

import bmesh
import bpy
from mathutils import Euler, Matrix, Vector

from ...engine.core import taxonomy

ELEMENT_ATTR = "yz_element"
DAMAGE_ATTR = "yz_damage"


# The custom property that records what a primitive was built as (its size in its own frame):
# the sample's ground truth for the restoration-draft fits (gt/elements.json).
PRIMITIVE = "yz_primitive"


def new_object(name: str, mesh: bpy.types.Mesh, collection: bpy.types.Collection) -> bpy.types.Object:
    obj = bpy.data.objects.new(name, mesh)
    collection.objects.link(obj)
    return obj


def set_labels(mesh: bpy.types.Mesh, element: str, damage: str = "none", faces=None) -> None:
    """Label all faces of ``mesh`` (or the face indices ``faces``) with taxonomy keys."""
    for attr, value in ((ELEMENT_ATTR, taxonomy.element(element).id), (DAMAGE_ATTR, taxonomy.damage(damage).id)):
        layer = mesh.attributes.get(attr) or mesh.attributes.new(attr, "INT", "FACE")
        values = [0] * len(mesh.polygons)
        layer.data.foreach_get("value", values)
        for index in faces if faces is not None else range(len(values)):
            values[index] = value
        layer.data.foreach_set("value", values)


def box(
    name: str,
    size,
    location,
    collection,
    *,
    rotation=(0.0, 0.0, 0.0),
    element: str,
    damage: str = "none",
    material=None,
    taper: float = 1.0,
) -> bpy.types.Object:
    """A box of ``size`` (x, y, z metres) centred at ``location``; ``taper`` < 1 narrows its bottom."""
    mesh = bpy.data.meshes.new(name)
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=1.0)
    for v in bm.verts:
        scale = taper if v.co.z < 0 else 1.0
        v.co = Vector((v.co.x * size[0] * scale, v.co.y * size[1] * scale, v.co.z * size[2]))
    bm.to_mesh(mesh)
    bm.free()
    obj = new_object(name, mesh, collection)
    obj.location = location
    obj.rotation_euler = Euler(rotation)
    if taper == 1.0:  # a tapered block is no box: no truth for a box fit
        obj[PRIMITIVE] = {"primitive": "box", "element": element, "size": [float(v) for v in size]}
    set_labels(mesh, element, damage)
    if material is not None:
        mesh.materials.append(material)
    return obj


def cylinder(
    name: str, radius: float, height: float, location, collection, *, element: str, material=None, segments: int = 32
) -> bpy.types.Object:
    mesh = bpy.data.meshes.new(name)
    bm = bmesh.new()
    bmesh.ops.create_cone(bm, cap_ends=True, segments=segments, radius1=radius, radius2=radius, depth=height)
    bm.to_mesh(mesh)
    bm.free()
    obj = new_object(name, mesh, collection)
    obj.location = location
    obj[PRIMITIVE] = {
        "primitive": "cylinder",
        "element": element,
        "radius": float(radius),
        "height": float(height),
        "segments": segments,
    }
    set_labels(mesh, element)
    if material is not None:
        mesh.materials.append(material)
    return obj


def grid(
    name: str, width: float, height: float, cell: float, collection, *, element: str, transform: Matrix, materials=()
) -> bpy.types.Object:
    """A flat grid in its local XY plane (x across, y up), ``cell`` metres per square."""
    nx, ny = max(1, round(width / cell)), max(1, round(height / cell))
    verts = [((i / nx - 0.5) * width, (j / ny - 0.5) * height, 0.0) for j in range(ny + 1) for i in range(nx + 1)]
    faces = [
        (j * (nx + 1) + i, j * (nx + 1) + i + 1, (j + 1) * (nx + 1) + i + 1, (j + 1) * (nx + 1) + i)
        for j in range(ny)
        for i in range(nx)
    ]
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(verts, [], faces)
    mesh.transform(transform)
    for material in materials:
        mesh.materials.append(material)
    obj = new_object(name, mesh, collection)
    obj[PRIMITIVE] = {
        "primitive": "plane",
        "element": element,
        "origin": list(transform @ Vector((0.0, 0.0, 0.0))),
        "normal": list((transform.to_3x3() @ Vector((0.0, 0.0, 1.0))).normalized()),
        "width": float(width),
        "height": float(height),
    }
    set_labels(mesh, element)
    return obj


def ribbon(
    name: str, points, width: float, normal, collection, *, element: str, damage: str, material
) -> bpy.types.Object:
    """A thin strip along ``points`` (world), facing ``normal``: a crack drawn on a surface."""
    normal = Vector(normal).normalized()
    verts, faces = [], []
    for i, p in enumerate(points):
        p = Vector(p)
        a = Vector(points[min(i + 1, len(points) - 1)]) - Vector(points[max(i - 1, 0)])
        side = normal.cross(a).normalized() * (width / 2) * (0.6 + 0.8 * math.sin(i * 1.7) ** 2)
        verts += [p - side, p + side]
        if i:
            faces.append((2 * i - 2, 2 * i - 1, 2 * i + 1, 2 * i))
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata([tuple(v) for v in verts], [], faces)
    mesh.materials.append(material)
    obj = new_object(name, mesh, collection)
    set_labels(mesh, element, damage)
    return obj


def bush(name: str, radius: float, location, collection, rng, *, material) -> bpy.types.Object:
    """A shrub: an icosphere pushed in and out per vertex, flattened at the foot (vegetation)."""
    mesh = bpy.data.meshes.new(name)
    bm = bmesh.new()
    bmesh.ops.create_icosphere(bm, subdivisions=3, radius=radius)
    for v in bm.verts:
        v.co *= rng.uniform(0.75, 1.15)
        v.co.z = max(v.co.z, -0.6 * radius)
    bm.to_mesh(mesh)
    bm.free()
    obj = new_object(name, mesh, collection)
    obj.location = location
    set_labels(mesh, "vegetation")
    mesh.materials.append(material)
    return obj


# ------------------------------------------------------------------ materials


def _principled(name: str):
    material = bpy.data.materials.new(name)
    material.use_nodes = True
    nodes, links = material.node_tree.nodes, material.node_tree.links
    return material, nodes, links, nodes["Principled BSDF"]


def _ramp(nodes, colours):
    ramp = nodes.new("ShaderNodeValToRGB")
    elements = ramp.color_ramp.elements
    for i, (position, colour) in enumerate(colours):
        element = elements[i] if i < len(elements) else elements.new(position)
        element.position = position
        element.color = (*colour, 1.0)
    return ramp


def _multiply(nodes, links, a, b):
    """A colour ``a`` times ``b`` (a Mix node in Multiply mode); its output socket."""
    multiply = nodes.new("ShaderNodeMix")
    multiply.data_type = "RGBA"
    multiply.blend_type = "MULTIPLY"
    multiply.inputs["Factor"].default_value = 1.0
    links.new(a, multiply.inputs["A"])
    links.new(b, multiply.inputs["B"])
    return multiply.outputs["Result"]


def _bump(nodes, links, height, bsdf, strength: float) -> None:
    """``height`` (a socket) as the BSDF's bump of ``strength``."""
    bump = nodes.new("ShaderNodeBump")
    bump.inputs["Strength"].default_value = strength
    links.new(height, bump.inputs["Height"])
    links.new(bump.outputs["Normal"], bsdf.inputs["Normal"])


def textured(
    name: str,
    dark,
    light,
    *,
    scale: float = 30.0,
    detail: float = 5.0,
    roughness: float = 0.7,
    stretch=(1.0, 1.0, 1.0),
    seed: float = 0.0,
    bump: float = 0.2,
    spots: float = 0.6,
):
    """A surface between ``dark`` and ``light``: contrasty multi-scale noise, plus Voronoi
    spots (grain, pores, paint wear; ``spots`` is their strength) so that SIFT finds
    corners as well as blobs."""
    material, nodes, links, bsdf = _principled(name)
    # World-space coordinates: two blocks of one material must not wear the same
    # pattern, or SfM matches the wrong block.
    coords = nodes.new("ShaderNodeNewGeometry")
    mapping = nodes.new("ShaderNodeMapping")
    mapping.inputs["Scale"].default_value = stretch
    mapping.inputs["Location"].default_value = (seed, seed * 0.37, seed * 0.71)
    noise = nodes.new("ShaderNodeTexNoise")
    noise.inputs["Scale"].default_value = scale
    noise.inputs["Detail"].default_value = detail
    noise.inputs["Roughness"].default_value = 0.7
    ramp = _ramp(nodes, [(0.38, dark), (0.62, light)])
    links.new(coords.outputs["Position"], mapping.inputs["Vector"])
    links.new(mapping.outputs["Vector"], noise.inputs["Vector"])
    links.new(noise.outputs["Fac"], ramp.inputs["Fac"])
    colour = ramp.outputs["Color"]
    if spots:
        voronoi = nodes.new("ShaderNodeTexVoronoi")
        voronoi.inputs["Scale"].default_value = scale * 1.5
        links.new(mapping.outputs["Vector"], voronoi.inputs["Vector"])
        spot_ramp = _ramp(nodes, [(0.12, (1.0 - spots,) * 3), (0.3, (1.0, 1.0, 1.0))])
        links.new(voronoi.outputs["Distance"], spot_ramp.inputs["Fac"])
        colour = _multiply(nodes, links, colour, spot_ramp.outputs["Color"])
    links.new(colour, bsdf.inputs["Base Color"])
    bsdf.inputs["Roughness"].default_value = roughness
    if bump:
        _bump(nodes, links, noise.outputs["Fac"], bsdf, bump)
    return material


def brick(name: str, brick_colour, mortar_colour, *, brick_size=(0.24, 0.053)):
    """Masonry: a brick pattern (metric brick size) with noise-varied bricks, on a wall in the XZ plane."""
    material, nodes, links, bsdf = _principled(name)
    world = nodes.new("ShaderNodeNewGeometry")
    coords = nodes.new("ShaderNodeMapping")  # the brick texture is 2D in XY: turn the wall's Z into Y
    coords.inputs["Rotation"].default_value = (math.pi / 2, 0.0, 0.0)
    links.new(world.outputs["Position"], coords.inputs["Vector"])
    bricks = nodes.new("ShaderNodeTexBrick")
    bricks.inputs["Scale"].default_value = 1.0
    bricks.inputs["Brick Width"].default_value = brick_size[0]
    bricks.inputs["Row Height"].default_value = brick_size[1]
    bricks.inputs["Mortar Size"].default_value = 0.008
    noise = nodes.new("ShaderNodeTexNoise")
    noise.inputs["Scale"].default_value = 60.0
    noise.inputs["Detail"].default_value = 5.0
    ramp = _ramp(nodes, [(0.25, tuple(c * 0.55 for c in brick_colour)), (0.75, brick_colour)])
    links.new(coords.outputs["Vector"], bricks.inputs["Vector"])
    links.new(coords.outputs["Vector"], noise.inputs["Vector"])
    links.new(noise.outputs["Fac"], ramp.inputs["Fac"])
    links.new(ramp.outputs["Color"], bricks.inputs["Color1"])
    bricks.inputs["Color2"].default_value = (*[c * 0.8 for c in brick_colour], 1.0)
    bricks.inputs["Mortar"].default_value = (*mortar_colour, 1.0)
    links.new(bricks.outputs["Color"], bsdf.inputs["Base Color"])
    bsdf.inputs["Roughness"].default_value = 0.85
    _bump(nodes, links, bricks.outputs["Fac"], bsdf, 0.4)
    return material


def cobbles(name: str, dark, light, *, size: float = 0.12, seed: float = 0.0):
    """Cobblestone paving: Voronoi cells of about ``size`` metres, each its own shade between
    ``dark`` and ``light``, dark sunken joints between them (a street, not a render's floor)."""
    material, nodes, links, bsdf = _principled(name)
    coords = nodes.new("ShaderNodeNewGeometry")
    mapping = nodes.new("ShaderNodeMapping")
    mapping.inputs["Location"].default_value = (seed, seed * 0.53, 0.0)
    links.new(coords.outputs["Position"], mapping.inputs["Vector"])
    cells = nodes.new("ShaderNodeTexVoronoi")
    cells.inputs["Scale"].default_value = 1.0 / size
    links.new(mapping.outputs["Vector"], cells.inputs["Vector"])
    edges = nodes.new("ShaderNodeTexVoronoi")
    edges.feature = "DISTANCE_TO_EDGE"
    edges.inputs["Scale"].default_value = 1.0 / size
    links.new(mapping.outputs["Vector"], edges.inputs["Vector"])
    shade = _ramp(nodes, [(0.0, dark), (1.0, light)])
    links.new(cells.outputs["Color"], shade.inputs["Fac"])
    joints = _ramp(nodes, [(0.03, (0.05, 0.045, 0.04)), (0.09, (1.0, 1.0, 1.0))])
    links.new(edges.outputs["Distance"], joints.inputs["Fac"])
    links.new(_multiply(nodes, links, shade.outputs["Color"], joints.outputs["Color"]), bsdf.inputs["Base Color"])
    bsdf.inputs["Roughness"].default_value = 0.9
    _bump(nodes, links, edges.outputs["Distance"], bsdf, 0.6)
    return material


def dark_diffuse(name: str):
    """A matt, nearly black surface: cracks, marker squares."""
    material, nodes, links, bsdf = _principled(name)
    bsdf.inputs["Base Color"].default_value = (0.02, 0.018, 0.015, 1.0)
    bsdf.inputs["Roughness"].default_value = 1.0
    return material
