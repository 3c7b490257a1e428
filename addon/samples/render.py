"""Render a sample scene to a photo set with exact ground truth (bpy, in its own process).

Writes into OUT::

    images/NNN.png         the photos (Cycles, CPU)
    gt/cameras.json        per photo: K (pixels, COLMAP convention), cam_from_world (OpenCV axes, metres), size
    gt/mesh.ply            the scene's triangles with per-face element and damage ids
    gt/labels/NNN_element.png, NNN_damage.png   exact ids per pixel (ray cast at the pixel centre)
    gt/depth/NNN.npy       z-depth in metres (float32; 0 where the ray hits nothing)
    gt/damage.json         each damage region: class, area (m2), centroid (m), object
    gt/markers.json        ArUco marker corners (m), when markers were laid
    gt/control.csv         survey control markers 4-7 and check marker 8 in a survey grid (id,x,y,z,role), and
    gt/control.json        the survey grid's transform from the scene, when control markers were laid
    gt/elements.json       what each primitive was built as: cylinders, boxes, flat grids (metres)
    manifest.json          scene, seed, settings, versions, class pixel shares, times

This resets Blender's data (``read_factory_settings``), so it runs in a Blender
process of its own: ``tools/samples.py`` (command line) or the add-on's "Add sample
photo set" operator start one. Progress goes to stdout as ``YZ_PROGRESS {json}`` lines.
"""

import argparse
import json
import math
import random
import struct
import sys
import time
import zlib
from pathlib import Path

import bpy
import numpy as np
from mathutils import Vector
from mathutils.bvhtree import BVHTree

from ... import engine
from ...engine.core import taxonomy
from . import scenes
from .build import DAMAGE_ATTR, ELEMENT_ATTR, PRIMITIVE

PROGRESS_PREFIX = "YZ_PROGRESS "


def report(done: int, total: int, message: str) -> None:
    print(PROGRESS_PREFIX + json.dumps({"done": done, "total": total, "message": message}), flush=True)


def write_png_gray(path: Path, values: np.ndarray) -> None:
    """An 8-bit greyscale PNG, byte-exact (no colour management on the way)."""
    values = np.ascontiguousarray(values, dtype=np.uint8)
    height, width = values.shape
    raw = b"".join(b"\x00" + values[row].tobytes() for row in range(height))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")
    path.write_bytes(png)


def setup_render(scene, size, samples: int) -> None:
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_denoising = True
    # Measured at 400x300 on 2 cores: OIDN's default quality costs 3 s a photo, FAST 0.35 s.
    scene.cycles.denoising_quality = "FAST"
    scene.cycles.denoising_prefilter = "FAST"
    scene.cycles.max_bounces = 4
    scene.render.use_persistent_data = True  # keep the scene's BVH between the photos
    scene.render.resolution_x, scene.render.resolution_y = size
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGB"
    scene.view_settings.view_transform = "Standard"
    world = bpy.data.worlds.new("daylight")
    world.use_nodes = True
    background = world.node_tree.nodes["Background"]
    background.inputs["Color"].default_value = (0.75, 0.82, 0.95, 1.0)
    background.inputs["Strength"].default_value = 0.55
    scene.world = world
    sun = bpy.data.lights.new("sun", "SUN")
    sun.energy = 2.2
    sun.angle = math.radians(12)  # soft shadows, an overcast-leaning day
    sun_object = bpy.data.objects.new("sun", sun)
    sun_object.rotation_euler = (math.radians(50), math.radians(10), math.radians(35))
    scene.collection.objects.link(sun_object)


def add_cameras(scene, rig: scenes.Rig, photos: int) -> list:
    cameras = []
    for i, (location, target) in enumerate(scenes.camera_poses(rig, photos)):
        data = bpy.data.cameras.new(f"photo {i:03d}")
        data.lens = rig.lens_mm
        data.sensor_width = 36.0
        data.sensor_fit = "HORIZONTAL"
        camera = bpy.data.objects.new(f"photo {i:03d}", data)
        camera.location = location
        camera.rotation_euler = (target - location).to_track_quat("-Z", "Y").to_euler()
        scene.collection.objects.link(camera)
        cameras.append(camera)
    return cameras


def intrinsics(camera, size) -> np.ndarray:
    width, height = size
    fx = camera.data.lens / camera.data.sensor_width * width
    return np.array([[fx, 0.0, width / 2.0], [0.0, fx, height / 2.0], [0.0, 0.0, 1.0]])


def cam_from_world(camera) -> np.ndarray:
    """OpenCV axes (x right, y down, z forward) from Blender's camera (-z forward, y up)."""
    world_from_camera = np.array(camera.matrix_world)
    return np.diag([1.0, -1.0, -1.0, 1.0]) @ np.linalg.inv(world_from_camera)


def scene_mesh(depsgraph) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list]:
    """World-space triangles of every labelled mesh: verts [V,3], tris [T,3], element [T], damage [T], owners."""
    verts, tris, elements, damages, owners = [], [], [], [], []
    offset = 0
    for obj in bpy.data.objects:
        if obj.type != "MESH":
            continue
        evaluated = obj.evaluated_get(depsgraph)
        mesh = evaluated.to_mesh()
        mesh.calc_loop_triangles()
        matrix = np.array(obj.matrix_world)
        co = np.empty(len(mesh.vertices) * 3)
        mesh.vertices.foreach_get("co", co)
        co = co.reshape(-1, 3) @ matrix[:3, :3].T + matrix[:3, 3]
        tri = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int64)
        mesh.loop_triangles.foreach_get("vertices", tri)
        poly = np.empty(len(mesh.loop_triangles), dtype=np.int64)
        mesh.loop_triangles.foreach_get("polygon_index", poly)
        face_values = {}
        for attr in (ELEMENT_ATTR, DAMAGE_ATTR):
            layer = mesh.attributes.get(attr)
            values = np.zeros(len(mesh.polygons), dtype=np.int64)
            if layer is not None:
                layer.data.foreach_get("value", values)
            face_values[attr] = values
        verts.append(co)
        tris.append(tri.reshape(-1, 3) + offset)
        elements.append(face_values[ELEMENT_ATTR][poly])
        damages.append(face_values[DAMAGE_ATTR][poly])
        owners.append((obj.name, poly, offset, len(co)))
        offset += len(co)
        evaluated.to_mesh_clear()
    return (np.vstack(verts), np.vstack(tris), np.concatenate(elements), np.concatenate(damages), owners)


def write_mesh_ply(path: Path, verts: np.ndarray, tris: np.ndarray, element: np.ndarray, damage: np.ndarray) -> None:
    """Binary PLY: float vertices; faces with a vertex list and uchar element and damage ids."""
    header = (
        f"ply\nformat binary_little_endian 1.0\ncomment yingzao sample ground truth, metres\n"
        f"element vertex {len(verts)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(tris)}\nproperty list uchar int vertex_indices\n"
        "property uchar element\nproperty uchar damage\nend_header\n"
    )
    faces = np.empty(len(tris), dtype=[("n", "u1"), ("v", "<i4", 3), ("element", "u1"), ("damage", "u1")])
    faces["n"], faces["v"], faces["element"], faces["damage"] = 3, tris, element, damage
    with open(path, "wb") as stream:
        stream.write(header.encode("ascii"))
        stream.write(verts.astype("<f4").tobytes())
        stream.write(faces.tobytes())


def ray_cast_labels(bvh, k: np.ndarray, pose: np.ndarray, size, element: np.ndarray, damage: np.ndarray):
    """Element ids, damage ids and z-depth (m) at every pixel centre."""
    width, height = size
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    rays_cam = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1) @ np.linalg.inv(k).T
    rays_cam /= np.linalg.norm(rays_cam, axis=1, keepdims=True)
    rotation = pose[:3, :3]
    origin = -rotation.T @ pose[:3, 3]
    rays_world = rays_cam @ rotation  # R^T d
    labels_e = np.zeros(u.size, np.uint8)
    labels_d = np.zeros(u.size, np.uint8)
    depth = np.zeros(u.size, np.float32)
    from mathutils import Vector

    o = Vector(origin)
    for i, direction in enumerate(rays_world):
        _, _, index, distance = bvh.ray_cast(o, Vector(direction))
        if index is not None:
            labels_e[i], labels_d[i] = element[index], damage[index]
            depth[i] = distance * rays_cam[i, 2]
    shape = (height, width)
    return labels_e.reshape(shape), labels_d.reshape(shape), depth.reshape(shape)


def damage_regions(verts, tris, damage, owners) -> list[dict]:
    """Connected damaged areas per object and class: class, area (m2), centroid (m)."""
    regions = []
    areas = 0.5 * np.linalg.norm(
        np.cross(verts[tris[:, 1]] - verts[tris[:, 0]], verts[tris[:, 2]] - verts[tris[:, 0]]), axis=1
    )
    centres = verts[tris].mean(axis=1)
    start = 0
    for name, poly, _, _ in owners:
        span = slice(start, start + len(poly))
        start += len(poly)
        local = np.nonzero(damage[span])[0] + span.start
        if len(local) == 0:
            continue
        parent = {int(t): int(t) for t in local}

        def find(t: int, parent=parent) -> int:
            while parent[t] != t:
                parent[t] = parent[parent[t]]
                t = parent[t]
            return t

        by_vertex: dict[int, int] = {}
        for t in local:
            for vertex in tris[t]:
                other = by_vertex.setdefault(int(vertex), int(t))
                if damage[other] == damage[t]:
                    parent[find(int(t))] = find(other)
        groups: dict[int, list[int]] = {}
        for t in local:
            groups.setdefault(find(int(t)), []).append(int(t))
        for members in groups.values():
            weight = areas[members]
            regions.append(
                {
                    "class": taxonomy.DAMAGES[int(damage[members[0]])].key,
                    "object": name,
                    "area_m2": float(weight.sum()),
                    "centroid_m": ((weight[:, None] * centres[members]).sum(0) / weight.sum()).tolist()
                    if weight.sum() > 0
                    else None,
                    "triangles": len(members),
                }
            )
    return sorted(regions, key=lambda r: (r["class"], r["object"], -r["area_m2"]))


def element_truth(scene) -> list[dict]:
    """What every primitive of the scene was built as, in metres and world axes (``gt/elements.json``):
    cylinders (centre, axis, radius, height), boxes (centre, unit axes as rows, size along them) and
    flat grids (origin, normal, width, height)."""
    elements = []
    for obj in sorted(scene.objects, key=lambda o: o.name):
        if PRIMITIVE not in obj:
            continue
        built = obj[PRIMITIVE].to_dict()
        world = obj.matrix_world
        rotation = world.to_3x3().normalized()
        entry = {"name": obj.name, "label": built.pop("element"), **built}
        if built["primitive"] == "cylinder":
            entry.update(center=list(world.translation), axis=list(rotation @ Vector((0.0, 0.0, 1.0))))
        elif built["primitive"] == "box":
            entry.update(center=list(world.translation), axes=[list(rotation.col[i]) for i in range(3)])
        else:
            entry.update(
                origin=list(world @ Vector(built["origin"])),
                normal=list((rotation @ Vector(built["normal"])).normalized()),
                area=built["width"] * built["height"],
            )
        elements.append(entry)
    return elements


def render_sample(
    scene_key: str,
    out: Path,
    *,
    photos: int = 24,
    size=(400, 300),
    samples: int = 8,
    seed: int = 0,
    marker_size_m: float = 0.0,
    control_size_m: float = 0.0,
    part: tuple[float, float] = (0.0, 1.0),
) -> dict:
    """Build ``scene_key`` from ``seed``, render it into ``out``; returns the manifest."""
    if scene_key not in scenes.SCENES:
        raise ValueError(f"unknown sample scene {scene_key!r}; one of {', '.join(scenes.SCENES)}")
    started = time.monotonic()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.unit_settings.system = "METRIC"
    setup_render(scene, size, samples)
    layout = scenes.SCENES[scene_key](scene.collection, random.Random(seed))
    marker_corners = _markers(scene, layout, marker_size_m) if marker_size_m > 0 else {}
    control_corners = _control_markers(scene, layout, control_size_m) if control_size_m > 0 else {}
    rig = scenes.rig_part(layout.rig, *part) if part != (0.0, 1.0) else layout.rig
    cameras = add_cameras(scene, rig, photos)
    truth = SceneTruth(*scene_mesh(bpy.context.evaluated_depsgraph_get()))
    for folder in ("images", "gt/labels", "gt/depth"):
        (out / folder).mkdir(parents=True, exist_ok=True)
    built = time.monotonic() - started
    entries, shares_e, shares_d, render_seconds = render_photos(scene, cameras, truth, size, out)
    report(len(cameras), len(cameras), "writing ground truth")
    write_truth(out / "gt", scene, truth, entries, marker_corners, marker_size_m)
    if control_corners:
        write_control(out / "gt", control_corners)
    settings = {
        "scene": scene_key,
        "seed": seed,
        "photos": photos,
        "size": list(size),
        "samples": samples,
        "marker_size_m": marker_size_m,
        "control_size_m": control_size_m,
        "part": list(part),
    }
    seconds = {"build": built, "render": render_seconds, "total": time.monotonic() - started}
    manifest = _manifest(settings, len(truth.tris), shares_e, shares_d, seconds)
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return manifest


def _manifest(settings: dict, triangles: int, shares_e, shares_d, seconds: dict) -> dict:
    """``manifest.json``: the settings, the versions, the classes' pixel shares, the times."""
    total_pixels = max(1.0, shares_e.sum())
    return {
        "schema": 1,
        **settings,
        "blender": bpy.app.version_string,
        "yingzao": engine.__version__,
        "triangles": int(triangles),
        "element_pixel_share": {
            taxonomy.ELEMENTS[i].key: round(float(v / total_pixels), 5) for i, v in enumerate(shares_e) if v
        },
        "damage_pixel_share": {
            taxonomy.DAMAGES[i].key: round(float(v / total_pixels), 5) for i, v in enumerate(shares_d) if v
        },
        "seconds": {k: round(v, 2) for k, v in seconds.items()},
    }


def _markers(scene, layout, marker_size_m: float) -> dict:
    """The scale markers on the scene's floor: {marker id: its corners}."""
    materials = {"white": bpy.data.materials["marker white"], "black": bpy.data.materials["marker black"]}
    return scenes.markers(scene.collection, materials, layout.marker_origin, marker_size_m)


def _control_markers(scene, layout, side: float) -> dict:
    """The survey control markers at the layout's control spots: {marker id: its corners}."""
    materials = {"white": bpy.data.materials["marker white"], "black": bpy.data.materials["marker black"]}
    return scenes.control_markers(scene.collection, materials, layout, side)


# The survey grid the control markers are given in: the scene turned 25 degrees about +z and moved
# to UTM-sized coordinates, so that a sample exercises the rotation and the origin offset.
SURVEY_TURN_DEG = 25.0
SURVEY_SHIFT = (500123.4, 5600567.8, 231.2)


def survey_from_scene() -> np.ndarray:
    turn = math.radians(SURVEY_TURN_DEG)
    m = np.eye(4)
    m[:2, :2] = [[math.cos(turn), -math.sin(turn)], [math.sin(turn), math.cos(turn)]]
    m[:3, 3] = SURVEY_SHIFT
    return m


def write_control(gt: Path, corners: dict) -> None:
    """``gt/control.csv`` (the markers' centres in the survey grid, the last a check point) and
    ``gt/control.json`` (the grid's transform from the scene)."""
    m = survey_from_scene()
    lines = ["id,x,y,z,role"]
    last = max(corners)
    for marker_id, quad in sorted(corners.items()):
        x, y, z = m[:3, :3] @ np.mean(np.asarray(quad, float), 0) + m[:3, 3]
        lines.append(f"{marker_id},{x:.4f},{y:.4f},{z:.4f},{'check' if marker_id == last else 'control'}")
    (gt / "control.csv").write_text("\n".join(lines) + "\n")
    payload = {"crs": "sample survey grid", "survey_from_scene": m.tolist(), "check": [last]}
    (gt / "control.json").write_text(json.dumps(payload, indent=1))


class SceneTruth:
    """The built scene as one triangle mesh: vertices, triangles, per-triangle element and damage ids,
    each triangle's object, and a BVH to cast the cameras' rays into."""

    def __init__(self, verts: np.ndarray, tris: np.ndarray, element: np.ndarray, damage: np.ndarray, owners) -> None:
        self.verts, self.tris, self.element, self.damage, self.owners = verts, tris, element, damage, owners
        self.bvh = BVHTree.FromPolygons(verts.tolist(), tris.tolist())


def render_photos(
    scene, cameras: list, truth: SceneTruth, size, out: Path
) -> tuple[list, np.ndarray, np.ndarray, float]:
    """Render every camera's photo into ``out/images`` with its true labels and depth (ray cast) in
    ``out/gt``; returns (the cameras' ground-truth entries, element and damage pixel counts, render seconds)."""
    entries = []
    shares_e = np.zeros(len(taxonomy.ELEMENTS))
    shares_d = np.zeros(len(taxonomy.DAMAGES))
    render_seconds = 0.0
    for i, camera in enumerate(cameras):
        name = f"{i:03d}"
        report(i, len(cameras), f"rendering photo {i + 1} of {len(cameras)}")
        scene.camera = camera
        scene.render.filepath = str(out / "images" / f"{name}.png")
        t0 = time.monotonic()
        bpy.ops.render.render(write_still=True)
        render_seconds += time.monotonic() - t0
        k, pose = intrinsics(camera, size), cam_from_world(camera)
        labels_e, labels_d, depth = ray_cast_labels(truth.bvh, k, pose, size, truth.element, truth.damage)
        write_png_gray(out / "gt" / "labels" / f"{name}_element.png", labels_e)
        write_png_gray(out / "gt" / "labels" / f"{name}_damage.png", labels_d)
        np.save(out / "gt" / "depth" / f"{name}.npy", depth)
        shares_e += np.bincount(labels_e.ravel(), minlength=len(shares_e))[: len(shares_e)]
        shares_d += np.bincount(labels_d.ravel(), minlength=len(shares_d))[: len(shares_d)]
        entries.append(
            {
                "name": f"{name}.png",
                "width": size[0],
                "height": size[1],
                "K": k.tolist(),
                "cam_from_world": pose.tolist(),
                "element_mask": f"labels/{name}_element.png",
                "damage_mask": f"labels/{name}_damage.png",
                "depth": f"depth/{name}.npy",
            }
        )
    return entries, shares_e, shares_d, render_seconds


def write_truth(gt: Path, scene, truth: SceneTruth, entries: list, marker_corners: dict, marker_size_m: float) -> None:
    """``gt/``: the cameras, the labelled mesh, the elements' primitives, the damage regions, the markers."""
    (gt / "cameras.json").write_text(json.dumps({"units": "metres", "images": entries}, indent=1))
    write_mesh_ply(gt / "mesh.ply", truth.verts, truth.tris, truth.element, truth.damage)
    (gt / "elements.json").write_text(json.dumps({"units": "metres", "elements": element_truth(scene)}, indent=1))
    regions = damage_regions(truth.verts, truth.tris, truth.damage, truth.owners)
    (gt / "damage.json").write_text(json.dumps({"units": "metres", "regions": regions}, indent=1))
    if marker_corners:
        (gt / "markers.json").write_text(
            json.dumps(
                {
                    "dictionary": "DICT_4X4_50",
                    "side_m": marker_size_m,
                    "corners": {str(k): v for k, v in marker_corners.items()},
                }
            )
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tools/samples.py", description="Render a Yingzao sample photo set.")
    parser.add_argument("--scene", required=True, choices=sorted(scenes.SCENES))
    parser.add_argument("--out", required=True, type=Path, help="the folder to write (images/, gt/, manifest.json)")
    parser.add_argument("--photos", type=int, default=24)
    parser.add_argument("--size", default="400x300", help="WIDTHxHEIGHT in pixels")
    parser.add_argument("--samples", type=int, default=8, help="Cycles samples per pixel (denoised)")
    parser.add_argument("--seed", type=int, default=0, help="the variant: same seed, same scene")
    parser.add_argument(
        "--variants", type=int, default=1, help="render this many seeds (seed, seed+1, ...) into OUT/<scene>-<seed>"
    )
    parser.add_argument("--marker-size-m", type=float, default=0.0, help="lay ArUco markers of this side length")
    parser.add_argument(
        "--control-size-m",
        type=float,
        default=0.0,
        help="lay survey control markers 4-8 of this side length and write gt/control.csv in a survey grid",
    )
    parser.add_argument(
        "--part",
        default="0,1",
        help="FROM,TO: the photos along this part of the rig's path only (fractions, e.g. 0,0.6 and 0.4,1 "
        "for two sets of one scene from different sides)",
    )
    args = parser.parse_args(argv)
    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        parser.error(f"--size must be WIDTHxHEIGHT, e.g. 400x300, not {args.size!r}")
    try:
        start, end = (float(v) for v in args.part.split(","))
        if not 0 <= start < end <= 1:
            raise ValueError
    except ValueError:
        parser.error(f"--part must be FROM,TO with 0 <= FROM < TO <= 1, e.g. 0,0.6, not {args.part!r}")
    for seed in range(args.seed, args.seed + args.variants):
        out = args.out if args.variants == 1 else args.out / f"{args.scene}-{seed}"
        manifest = render_sample(
            args.scene,
            out,
            photos=args.photos,
            size=(width, height),
            samples=args.samples,
            seed=seed,
            marker_size_m=args.marker_size_m,
            control_size_m=args.control_size_m,
            part=(start, end),
        )
        print(
            f"{args.scene} seed {seed}: {args.photos} photos in {manifest['seconds']['total']:.0f} s -> {out}",
            file=sys.stderr,
        )
    return 0
