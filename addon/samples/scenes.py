"""The four procedural heritage scenes, in metres, deterministic from a seed (bpy).

Each builder fills a collection with labelled meshes and returns a :class:`Layout`:
where the cameras go (an orbit at two heights around an object, or sweeps along a
facade, as a surveyor would take them) and what the scene holds.
"""

import dataclasses
import math
import random
from dataclasses import dataclass

import bpy
from mathutils import Matrix, Vector

from . import build
from .build import box, cylinder, grid, ribbon, set_labels

# OpenCV's DICT_4X4_50 markers 0-8 (the 4x4 inner bits, 1 = white), so that
# Blender can lay real, detectable markers without OpenCV: 0-3 the scale markers, 4-8 the
# survey control markers.
ARUCO_4X4_50 = {
    0: ("1011", "0101", "0011", "0010"),
    1: ("0000", "1111", "1001", "1010"),
    2: ("0011", "0011", "0010", "1101"),
    3: ("1001", "1001", "0100", "0110"),
    4: ("0101", "0100", "1001", "1110"),
    5: ("0111", "1001", "1100", "1101"),
    6: ("1001", "1110", "0010", "1110"),
    7: ("1100", "0100", "1111", "0010"),
    8: ("1111", "1110", "1101", "1010"),
}
DEG = math.pi / 180
SCALE_MARKERS = (0, 1, 2, 3)
CONTROL_MARKERS = (4, 5, 6, 7, 8)  # the last is the check point


@dataclass
class Rig:
    kind: str  # "orbit" or "sweep"
    target: tuple[float, float, float]
    radius: float = 3.0  # orbit: distance from the target axis
    heights: tuple[float, float] = (1.5, 2.5)
    arc_deg: float = 360.0  # orbit: the arc covered, centred on the -y direction ...
    arc_centre_deg: float = 0.0  # ... turned this far about +z
    sweep_from: tuple[float, float] = (-2.0, 2.0)  # sweep: x range
    sweep_y: float = -2.5  # sweep: the cameras' distance in front of the facade
    lens_mm: float = 24.0


@dataclass
class Layout:
    name: str
    rig: Rig
    marker_origin: tuple[float, float] = (0.0, -1.2)  # where the optional markers lie on the ground
    # where the optional survey control markers lie: (x, y, z of the centre, "up" flat on the ground or
    # "front" on a facade facing -y); empty: on the ground around the rig
    control_spots: tuple[tuple[float, float, float, str], ...] = ()


def _materials(rng: random.Random) -> dict:
    s = rng.random() * 100
    return {
        "paving": build.textured("paving", (0.22, 0.21, 0.2), (0.62, 0.6, 0.56), scale=8, seed=s),
        "lacquer": build.textured(
            "lacquer", (0.2, 0.02, 0.01), (0.7, 0.16, 0.08), scale=40, seed=s + 1, stretch=(1, 1, 0.3)
        ),
        "timber_green": build.textured("timber green", (0.01, 0.1, 0.07), (0.3, 0.6, 0.45), scale=40, seed=s + 2),
        "timber_blue": build.textured("timber blue", (0.01, 0.05, 0.16), (0.35, 0.5, 0.75), scale=40, seed=s + 3),
        "timber_red": build.textured(
            "timber red", (0.18, 0.04, 0.02), (0.7, 0.32, 0.15), scale=35, seed=s + 4, stretch=(0.3, 1, 1)
        ),
        "brick": build.brick("brick", (0.45, 0.2, 0.13), (0.62, 0.6, 0.55)),
        "brick_core": build.textured(
            "spalled brick", (0.5, 0.3, 0.22), (0.85, 0.65, 0.5), scale=70, seed=s + 5, bump=0.8
        ),
        "moss": build.textured("moss", (0.05, 0.12, 0.02), (0.3, 0.45, 0.08), scale=90, seed=s + 6, bump=0.6),
        "stain": build.textured(
            "weathering stain", (0.12, 0.1, 0.08), (0.3, 0.26, 0.2), scale=35, seed=s + 7, stretch=(1, 1, 0.2)
        ),
        "crack": build.dark_diffuse("crack"),
        "stone": build.textured("stone", (0.3, 0.3, 0.29), (0.7, 0.69, 0.65), scale=40, seed=s + 8),
        "groove": build.textured("engraved stone", (0.08, 0.08, 0.08), (0.2, 0.2, 0.19), scale=60, seed=s + 9),
        "plaster": build.textured("plaster", (0.5, 0.45, 0.38), (0.85, 0.8, 0.7), scale=15, seed=s + 10),
        "roof": build.textured(
            "roof tiles", (0.08, 0.08, 0.09), (0.35, 0.35, 0.38), scale=14, seed=s + 11, stretch=(4, 1, 1)
        ),
        "wood_dark": build.textured(
            "dark wood", (0.08, 0.04, 0.02), (0.3, 0.17, 0.08), scale=20, seed=s + 12, stretch=(0.3, 1, 1)
        ),
        "white": build.textured("marker white", (0.92, 0.92, 0.92), (0.95, 0.95, 0.95), scale=1, bump=0, spots=0),
        "black": build.dark_diffuse("marker black"),
    }


def ground(collection, m, size=(5.0, 5.0), cell=0.25):
    return grid(
        "ground",
        size[0],
        size[1],
        cell,
        collection,
        element="ground",
        transform=Matrix.Identity(4),
        materials=[m["paving"]],
    )


def markers(collection, m, origin, side: float) -> dict[int, list]:
    """ArUco markers 0-3 of ``side`` metres flat on the ground; {id: corners [4][3]} in OpenCV's order."""
    corners = {}
    for marker_id in SCALE_MARKERS:
        cx = origin[0] + (marker_id % 2 - 0.5) * side * 2.2
        cy = origin[1] + (marker_id // 2 - 0.5) * side * 2.2
        corners[marker_id] = lay_marker(collection, m, marker_id, (cx, cy, 0.0), side)
    return corners


def control_markers(collection, m, layout: "Layout", side: float) -> dict[int, list]:
    """The survey control markers 4-8 of ``side`` metres flat at the layout's control spots (or
    spread around its rig); {id: corners [4][3]}."""
    spots = layout.control_spots or control_spots(layout.rig)
    return {
        i: lay_marker(collection, m, i, (x, y, z), side, facing) for i, (x, y, z, facing) in zip(CONTROL_MARKERS, spots)
    }


def control_spots(rig: "Rig") -> tuple[tuple[float, float, float, str], ...]:
    """Five spots on the ground the rig's cameras see: an orbit's cameras look across its centre, so
    on the far side of its arc (a ring at half its radius, the fifth, the check point, among the
    four); a sweep's in two rows in front of the facade."""
    tx, ty, _ = rig.target
    if rig.kind == "orbit":
        ring = [(145.0, 0.55), (215.0, 0.55), (110.0, 0.5), (250.0, 0.5), (180.0, 0.35)]
        spots = [(tx + rig.radius * r * math.sin(a * DEG), ty - rig.radius * r * math.cos(a * DEG)) for a, r in ring]
        return tuple((x, y, 0.0, "up") for x, y in spots)
    x0, x1 = rig.sweep_from
    near, far = rig.sweep_y * 0.55, rig.sweep_y * 0.3
    rows = ((x0 * 0.6, near), (x1 * 0.6, near), (x0 * 0.6, far), (x1 * 0.6, far), (0.0, near))
    return tuple((x, y, 0.0, "up") for x, y in rows)


def lay_marker(collection, m, marker_id: int, centre: tuple[float, float, float], side: float, facing="up") -> list:
    """ArUco ``marker_id`` of ``side`` metres 2 mm proud of a surface at ``centre``: flat on the ground
    (``facing`` "up", its top towards +y) or on a facade facing -y ("front", its top up); its
    corners [4][3] in OpenCV's order (top-left, top-right, bottom-right, bottom-left)."""
    bits = ARUCO_4X4_50[marker_id]
    cx, cy, cz = centre

    def at(u: float, v: float) -> tuple[float, float, float]:
        """The point ``u`` to the marker's right and ``v`` up it from its centre."""
        return (cx + u, cy + v, cz + 0.002) if facing == "up" else (cx + u, cy - 0.002, cz + v)

    cell = side / 6.0
    verts, faces, mats = [], [], []
    # 8x8 cells: a white frame, the black border, the 4x4 bits.
    for j in range(8):
        for i in range(8):
            u0, v0 = (i - 4) * cell, (4 - j) * cell  # row j counts down from the top
            k = len(verts)
            verts += [at(u0, v0 - cell), at(u0 + cell, v0 - cell), at(u0 + cell, v0), at(u0, v0)]
            faces.append((k, k + 1, k + 2, k + 3))
            inner = 2 <= i <= 5 and 2 <= j <= 5
            white = i in (0, 7) or j in (0, 7) or (inner and bits[j - 2][i - 2] == "1")
            mats.append(0 if white else 1)
    mesh = bpy.data.meshes.new(f"marker {marker_id}")
    mesh.from_pydata(verts, [], faces)
    mesh.materials.append(m["white"])
    mesh.materials.append(m["black"])
    mesh.polygons.foreach_set("material_index", mats)
    build.new_object(f"marker {marker_id}", mesh, collection)
    set_labels(mesh, "ground" if facing == "up" else "wall")
    half = 3 * cell
    return [at(-half, half), at(half, half), at(half, -half), at(-half, -half)]


# --------------------------------------------------------------------- scenes


def _bracket_tiers(collection, m: dict, z: float) -> float:
    """The bracket set's two tiers from height ``z``: crossed gong arms, a dou block at each arm's end;
    returns the height of the top."""
    tiers = [(1.3, 0.55), (1.9, 0.85)]
    for tier, (length, reach) in enumerate(tiers):
        material = m["timber_blue"] if tier % 2 == 0 else m["timber_green"]
        for angle in (0.0, math.pi / 2):
            box(
                f"gong {tier} {angle:.1f}",
                (length, 0.14, 0.16),
                (0, 0, z + 0.08),
                collection,
                rotation=(0, 0, angle),
                element="bracket_set",
                material=material,
            )
        z += 0.16
        for k in range(4):
            a = k * math.pi / 2
            box(
                f"dou {tier} {k}",
                (0.2, 0.2, 0.12),
                (reach * math.cos(a), reach * math.sin(a), z + 0.06),
                collection,
                element="bracket_set",
                material=m["timber_green"],
                taper=0.75,
            )
        z += 0.12
    return z


def bracket(collection, rng: random.Random) -> Layout:
    """A dougong bracket set on a lacquered column under a beam."""
    m = _materials(rng)
    ground(collection, m)
    column_h = 2.2
    cylinder("column", 0.22, column_h, (0, 0, column_h / 2), collection, element="column", material=m["lacquer"])
    ribbon(
        "column crack",
        [(0.05 * math.sin(t * 3.1), -0.2205 - 0.0005 * t, 0.5 + 0.12 * t) for t in range(9)],
        0.004,
        (0, -1, 0),
        collection,
        element="column",
        damage="crack",
        material=m["crack"],
    )
    z = column_h
    box(
        "lu dou",
        (0.56, 0.56, 0.22),
        (0, 0, z + 0.11),
        collection,
        element="bracket_set",
        material=m["timber_green"],
        taper=0.8,
    )
    z += 0.22
    z = _bracket_tiers(collection, m, z)
    for side in (-1, 1):
        box(
            f"ang {side}",
            (1.5, 0.14, 0.14),
            (side * 0.7, 0, z - 0.2),
            collection,
            rotation=(0, side * 0.35, 0),
            element="bracket_set",
            material=m["timber_red"],
        )
    box("beam", (3.2, 0.32, 0.36), (0, 0, z + 0.18), collection, element="beam", material=m["timber_red"])
    return Layout(
        "bracket", Rig("orbit", (0.0, 0.0, 2.45), radius=2.4, heights=(2.0, 2.9), lens_mm=28), marker_origin=(0.0, -0.9)
    )


def _blob(cx: float, cz: float, radius: float, rng: random.Random):
    """A lobed region of the wall's face around (cx, cz): inside(x, z) -> (inside?, distance / local radius)."""
    lobes = [rng.uniform(0.7, 1.3) for _ in range(5)]
    phase = rng.uniform(0, math.tau)

    def inside(x, z):
        angle = math.atan2(z - cz, x - cx)
        r = radius * (1 + 0.25 * sum(math.sin(k * angle + phase) * lobes[k] for k in range(1, 4)) / 3)
        return math.hypot(x - cx, z - cz) < r, math.hypot(x - cx, z - cz) / r

    return inside


def _damage_patches(mesh, plans: list, rng: random.Random) -> None:
    """Each planned (damage, material, centre x, centre z, radius) patch labelled on the wall face's
    polygons not yet damaged; a spall also sinks the surface up to 2 cm."""
    damage = [0] * len(mesh.polygons)
    materials = [0] * len(mesh.polygons)
    for key, material_index, cx, cz, radius in plans:
        inside = _blob(cx, cz, radius, rng)
        faces = []
        for poly in mesh.polygons:
            c = poly.center
            if damage[poly.index] == 0 and inside(c.x, c.z)[0]:
                faces.append(poly.index)
        if not faces:
            continue
        for index in faces:
            damage[index], materials[index] = 1, material_index
        set_labels(mesh, "wall", key, faces)
        if key == "spalling":  # material lost: the surface sinks up to 2 cm
            for v in mesh.vertices:
                hit, rel = inside(v.co.x, v.co.z)
                if hit:
                    v.co.y += 0.02 * (1 - rel**2)
    mesh.polygons.foreach_set("material_index", materials)


def _cracks(collection, m: dict, rng: random.Random) -> None:
    """Three thin cracks running down the wall's face."""
    for k in range(3):
        x, z = rng.uniform(-1.6, 1.6), rng.uniform(1.2, 2.2)
        points = []
        for _ in range(14):
            points.append((x, -0.001, z))
            x += rng.uniform(-0.04, 0.04)
            z -= rng.uniform(0.04, 0.07)
        ribbon(f"crack {k}", points, 0.006, (0, -1, 0), collection, element="wall", damage="crack", material=m["crack"])


def wall(collection, rng: random.Random) -> Layout:
    """A brick city-wall section with cracks, spalled holes, moss and weathering stains."""
    m = _materials(rng)
    ground(collection, m, size=(6.0, 4.0))
    width, height, cell = 4.0, 2.4, 0.02
    to_world = Matrix.Translation((0, 0, height / 2)) @ Matrix.Rotation(math.pi / 2, 4, "X")
    face = grid(
        "wall face",
        width,
        height,
        cell,
        collection,
        element="wall",
        transform=to_world,
        materials=[m["brick"], m["brick_core"], m["moss"], m["stain"]],
    )
    box(
        "wall body",
        (width, 0.45, height),
        (0, 0.03 + 0.225, height / 2),
        collection,
        element="wall",
        material=m["brick"],
    )
    box("coping", (width + 0.1, 0.6, 0.12), (0, 0.25, height + 0.06), collection, element="roof", material=m["roof"])
    mesh = face.data

    plans = [
        ("spalling", 1, rng.uniform(-1.2, -0.6), rng.uniform(0.8, 1.6), 0.16),
        ("spalling", 1, rng.uniform(0.8, 1.4), rng.uniform(1.4, 1.9), 0.11),
        ("biological", 2, rng.uniform(-1.6, -0.2), rng.uniform(0.15, 0.35), 0.3),
        ("biological", 2, rng.uniform(0.4, 1.6), 2.2, 0.22),
        ("weathering", 3, rng.uniform(-0.2, 0.5), rng.uniform(0.7, 1.3), 0.35),
    ]
    _damage_patches(mesh, plans, rng)
    _cracks(collection, m, rng)
    return Layout(
        "wall",
        Rig("sweep", (0.0, 0.0, 1.2), heights=(1.0, 1.9), sweep_from=(-2.0, 2.0), sweep_y=-2.6, lens_mm=24),
        marker_origin=(0.0, -0.9),
        # near the wall's corners, the check point among them
        control_spots=(
            (-1.65, 0.0, 0.45, "front"),
            (1.65, 0.0, 0.45, "front"),
            (-1.65, 0.0, 2.05, "front"),
            (1.65, 0.0, 2.05, "front"),
            (0.35, 0.0, 1.3, "front"),
        ),
    )


def _glyph_strokes(bottom: float, height: float, rng: random.Random):
    """The inscription's glyphs, 4 columns of 8 characters of 3-6 strokes 12 mm wide, as a test:
    on_stroke(x, z, half) is whether (x, z) on the face lies within ``half`` of a stroke."""
    strokes = []
    for col in range(4):
        for row in range(8):
            cx = -0.27 + col * 0.18
            cz = bottom + height - 0.2 - row * 0.15
            for _ in range(rng.randint(3, 6)):
                if rng.random() < 0.5:
                    x0, z0 = cx + rng.uniform(-0.05, 0.0), cz + rng.uniform(-0.05, 0.05)
                    strokes.append((x0, z0, x0 + rng.uniform(0.04, 0.1), z0))
                else:
                    x0, z0 = cx + rng.uniform(-0.05, 0.05), cz + rng.uniform(0.0, 0.05)
                    strokes.append((x0, z0, x0 + rng.uniform(-0.02, 0.02), z0 - rng.uniform(0.04, 0.1)))

    def on_stroke(x, z, half=0.006):
        for x0, z0, x1, z1 in strokes:
            dx, dz = x1 - x0, z1 - z0
            t = max(0.0, min(1.0, ((x - x0) * dx + (z - z0) * dz) / (dx * dx + dz * dz)))
            if math.hypot(x - x0 - t * dx, z - z0 - t * dz) < half:
                return True
        return False

    return on_stroke


def stele(collection, rng: random.Random) -> Layout:
    """A stone stele on a plinth with a carved crown and an inscription engraved 2 mm deep."""
    m = _materials(rng)
    ground(collection, m)
    box("plinth", (1.1, 0.6, 0.35), (0, 0, 0.175), collection, element="stele", material=m["stone"])
    width, height, cell, depth = 0.8, 1.5, 0.005, 0.002
    bottom = 0.35
    # The slab's body sits 1 cm behind its carved front face (a separate fine grid).
    box(
        "slab", (width, 0.19, height), (0, 0.005, bottom + height / 2), collection, element="stele", material=m["stone"]
    )
    to_world = Matrix.Translation((0, -0.1, bottom + height / 2)) @ Matrix.Rotation(math.pi / 2, 4, "X")
    face = grid(
        "stele face",
        width,
        height,
        cell,
        collection,
        element="stele",
        transform=to_world,
        materials=[m["stone"], m["groove"]],
    )
    box(
        "crown",
        (0.92, 0.26, 0.32),
        (0, 0.03, bottom + height + 0.16),
        collection,
        element="ornament",
        material=m["stone"],
    )
    on_stroke = _glyph_strokes(bottom, height, rng)
    mesh = face.data
    for v in mesh.vertices:
        if on_stroke(v.co.x, v.co.z, 0.0065):
            v.co.y += depth
    carved = [p.index for p in mesh.polygons if on_stroke(p.center.x, p.center.z)]
    set_labels(mesh, "inscription", "none", carved)
    materials = [0] * len(mesh.polygons)
    for index in carved:
        materials[index] = 1
    mesh.polygons.foreach_set("material_index", materials)
    lichen = [p.index for p in mesh.polygons if math.hypot(p.center.x - 0.3, p.center.z - (bottom + 0.15)) < 0.12]
    set_labels(mesh, "stele", "biological", [i for i in lichen if i not in set(carved)])
    return Layout(
        "stele",
        Rig("orbit", (0.0, 0.0, 1.1), radius=2.0, heights=(1.0, 1.8), arc_deg=200, lens_mm=28),
        marker_origin=(0.0, -0.8),
    )


def _facade(collection, m: dict, side: int, rng: random.Random) -> None:
    """One side's plastered facade along the street with its roof, doors, windows and upper windows."""
    y = side * 3.2
    box(
        f"facade {side}",
        (10.0, 0.4, 4.5),
        (0, y + side * 0.2, 2.25),
        collection,
        element="wall",
        material=m["plaster"],
    )
    box(
        f"roof {side}",
        (10.4, 1.4, 0.25),
        (0, y + side * 0.3, 4.6),
        collection,
        rotation=(side * 0.35, 0, 0),
        element="roof",
        material=m["roof"],
    )
    for k in range(-2, 3):
        x = k * 2.0 + rng.uniform(-0.2, 0.2)
        if k % 2 == 0:
            box(
                f"door {side} {k}",
                (1.2, 0.06, 2.3),
                (x, y - side * 0.03, 1.15),
                collection,
                element="opening",
                material=m["wood_dark"],
            )
        else:
            box(
                f"window {side} {k}",
                (1.0, 0.06, 1.1),
                (x, y - side * 0.03, 1.7),
                collection,
                element="opening",
                material=m["wood_dark"],
            )
        box(
            f"upper window {side} {k}",
            (0.9, 0.06, 0.9),
            (x, y - side * 0.03, 3.4),
            collection,
            element="opening",
            material=m["wood_dark"],
        )


def street(collection, rng: random.Random) -> Layout:
    """A street segment: paving, two facades with doors and windows, a memorial archway."""
    m = _materials(rng)
    ground(collection, m, size=(12.0, 8.0), cell=0.5)
    for side in (-1, 1):
        _facade(collection, m, side, rng)
    # The memorial archway spans the street; the photographer walks under it.
    for side in (-1, 1):
        cylinder(
            f"archway column {side}",
            0.18,
            4.0,
            (1.0, side * 2.4, 2.0),
            collection,
            element="column",
            material=m["lacquer"],
        )
    box("archway beam", (0.3, 5.2, 0.4), (1.0, 0, 3.8), collection, element="beam", material=m["timber_red"])
    box("archway plaque", (0.08, 1.0, 0.4), (0.82, 0, 3.25), collection, element="inscription", material=m["groove"])
    box("archway frieze", (0.12, 4.4, 0.3), (1.0, 0, 2.9), collection, element="ornament", material=m["timber_green"])
    box("archway roof", (1.0, 5.6, 0.3), (1.0, 0, 4.2), collection, element="roof", material=m["roof"])
    return Layout(
        "street",
        Rig("sweep", (0.0, 3.2, 2.0), heights=(1.6, 2.4), sweep_from=(-3.5, 3.5), sweep_y=-1.2, lens_mm=20),
        marker_origin=(-2.5, -0.6),
    )


def _portal_materials(m: dict, tone: float, rng: random.Random) -> tuple:
    """The portal's cobbles, its wall (ashlar blocks, plaster or rough stone), step stone and leaves."""
    paving = build.cobbles(
        "cobbles",
        (0.16 * tone, 0.15 * tone, 0.14),
        (0.5 * tone, 0.47 * tone, 0.43),
        size=rng.uniform(0.09, 0.16),
        seed=rng.random() * 50,
    )
    ashlar = rng.choice(
        [  # the wall: ashlar blocks, plaster or rough stone
            lambda: build.brick(
                "ashlar",
                (0.7 * tone, 0.62, 0.5 * tone),
                (0.4, 0.38, 0.35),
                brick_size=(rng.uniform(0.45, 0.7), rng.uniform(0.25, 0.35)),
            ),
            lambda: m["plaster"],
            lambda: m["stone"],
        ]
    )()
    stone = build.textured(
        "step stone", (0.38 * tone, 0.35, 0.3), (0.72, 0.68 * tone, 0.6), scale=14, seed=rng.random() * 50, bump=0.4
    )
    leaves = build.textured(
        "leaves", (0.03, 0.09, 0.02), (0.22, 0.42, 0.1), scale=120, seed=rng.random() * 50, bump=1.0, spots=0.8
    )
    return paving, ashlar, stone, leaves


def _portal_columns(
    collection, m: dict, stone, leaves, door_w: float, door_h: float, sill: float, rng: random.Random
) -> None:
    """The two free-standing columns on the top step (``sill`` high), their carved capitals, and shrubs."""
    for side in (-1, 1):  # the free-standing columns on the top step, their capitals carved
        x = side * (door_w / 2 + 0.45)
        cylinder(
            f"portal column {side}",
            0.16,
            door_h,
            (x, -0.3, sill + door_h / 2),
            collection,
            element="column",
            material=stone,
        )
        box(
            f"capital {side}",
            (0.42, 0.42, 0.22),
            (x, -0.3, sill + door_h + 0.11),
            collection,
            element="ornament",
            material=m["stone"],
            taper=0.75,
        )
        for k in range(rng.randint(1, 3)):
            build.bush(
                f"shrub {side} {k}",
                rng.uniform(0.35, 0.6),
                (side * rng.uniform(2.6, 4.2), -rng.uniform(0.5, 0.9), 0.25),
                collection,
                rng,
                material=leaves,
            )


def portal(collection, rng: random.Random) -> Layout:
    """A church portal on a cobbled square: a flight of three steps up to a door recessed
    into an ashlar wall, a carved tympanum over it, two free-standing columns before the
    jambs, windows, a roof, and shrubs at the wall's foot (the classes the facades lack)."""
    m = _materials(rng)
    tone = rng.uniform(0.85, 1.15)
    paving, ashlar, stone, leaves = _portal_materials(m, tone, rng)
    grid(
        "square",
        12.0,
        8.0,
        0.5,
        collection,
        element="ground",
        transform=Matrix.Translation((0, -3.0, 0)),
        materials=[paving],
    )
    door_w, door_h, rise = rng.uniform(1.4, 1.9), rng.uniform(2.4, 2.9), 0.15
    for k in range(3):  # the steps, each 35 cm deep, the top one at the wall
        box(
            f"step {k}",
            (door_w + 2.4 - 0.4 * k, 0.35 * (3 - k), rise),
            (0, -0.175 * (3 - k), rise * (k + 0.5)),
            collection,
            element="ground",
            material=stone,
        )
    _portal_front(collection, m, ashlar, door_w, door_h, 3 * rise)
    _portal_columns(collection, m, stone, leaves, door_w, door_h, 3 * rise, rng)
    return Layout(
        "portal",
        Rig("sweep", (0.0, 0.0, 2.0), heights=(1.4, 2.2), sweep_from=(-3.5, 3.5), sweep_y=-6.5, lens_mm=24),
        marker_origin=(0.0, -2.0),
    )


def _portal_door(collection, m, ashlar, door_w: float, door_h: float, sill: float, depth: float, recess: float) -> None:
    """The door ``recess`` into the wall: the sill under it, the threshold in front, the door leaf."""
    box(
        "door sill",
        (door_w, depth - recess, sill),
        (0, recess + (depth - recess) / 2, sill / 2),
        collection,
        element="wall",
        material=ashlar,
    )
    box(
        "threshold",
        (door_w, recess, sill),
        (0, recess / 2, sill / 2),
        collection,
        element="ground",
        material=m["stone"],
    )
    box(
        "door",
        (door_w, depth - recess, door_h),
        (0, recess + (depth - recess) / 2, sill + door_h / 2),
        collection,
        element="opening",
        material=m["wood_dark"],
    )


def _portal_front(collection, m, ashlar, door_w: float, door_h: float, sill: float) -> None:
    """The wall around a door recessed 0.4 m, the door leaf, the tympanum, windows and roof."""
    wall_w, wall_h, depth, recess = 9.0, 4.6, 0.6, 0.4
    side_w = (wall_w - door_w) / 2
    for side in (-1, 1):
        box(
            f"wall {side}",
            (side_w, depth, wall_h),
            (side * (door_w + side_w) / 2, depth / 2, wall_h / 2),
            collection,
            element="wall",
            material=ashlar,
        )
        box(
            f"window {side}",
            (0.9, 0.05, 1.4),
            (side * 3.0, -0.02, 3.2),
            collection,
            element="opening",
            material=m["wood_dark"],
        )
    top = sill + door_h
    box(
        "wall over the door",
        (door_w, depth, wall_h - top),
        (0, depth / 2, (wall_h + top) / 2),
        collection,
        element="wall",
        material=ashlar,
    )
    _portal_door(collection, m, ashlar, door_w, door_h, sill, depth, recess)
    box(
        "tympanum",
        (door_w + 0.5, 0.12, 0.7),
        (0, -0.06, top + 0.5),
        collection,
        element="ornament",
        material=build.textured("carving", (0.3, 0.27, 0.24), (0.75, 0.7, 0.62), scale=25, bump=1.0, spots=0.9),
    )
    box(
        "roof",
        (wall_w + 0.6, 2.2, 0.3),
        (0, 0.5, wall_h + 0.3),
        collection,
        rotation=(-0.35, 0, 0),
        element="roof",
        material=m["roof"],
    )


def rig_part(rig: Rig, start: float, end: float) -> Rig:
    """The part ``start``-``end`` (fractions, 0-1) of the rig's path: an orbit's arc or a sweep's
    run, for photo sets of one scene taken from different sides."""
    if rig.kind == "orbit":
        arc = rig.arc_deg if rig.arc_deg < 360 else 360.0
        first = rig.arc_centre_deg - arc / 2
        return dataclasses.replace(rig, arc_deg=arc * (end - start), arc_centre_deg=first + arc * (start + end) / 2)
    x0, x1 = rig.sweep_from
    return dataclasses.replace(rig, sweep_from=(x0 + (x1 - x0) * start, x0 + (x1 - x0) * end))


SCENES = {"bracket": bracket, "wall": wall, "stele": stele, "street": street, "portal": portal}


def camera_poses(rig: Rig, photos: int) -> list[tuple[Vector, Vector]]:
    """(camera location, point it looks at) for ``photos`` photos, half at each height."""
    poses = []
    per_ring = [photos - photos // 2, photos // 2]
    target = Vector(rig.target)
    for ring, count in enumerate(per_ring):
        for i in range(count):
            t = (i + 0.5 * ring) / max(1, count)
            if rig.kind == "orbit":
                if rig.arc_deg >= 360:
                    angle = 2 * math.pi * t
                else:
                    step = (i + 0.5 * ring) / max(1, count - 0.5)
                    angle = math.radians(rig.arc_centre_deg - rig.arc_deg / 2 + rig.arc_deg * step)
                location = Vector(
                    (
                        target.x + rig.radius * math.sin(angle),
                        target.y - rig.radius * math.cos(angle),
                        rig.heights[ring],
                    )
                )
                poses.append((location, target))
            else:
                x0, x1 = rig.sweep_from
                x = x0 + (x1 - x0) * (i + 0.5 * ring) / max(1, count - 0.5)
                location = Vector((x, rig.sweep_y, rig.heights[ring]))
                poses.append((location, Vector((x * 0.7, target.y, target.z))))
    return poses
