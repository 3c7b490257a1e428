"""Import a result package (``<job>/export``) into the scene, in steps.

The package is checked first (``engine.core.package.read_manifest``: schema, every
path relative, inside the package and present), then built into a collection that is
not yet in the scene: one child collection per label (and per photo set when a job has
several), one for the damage regions, one for the cameras; one object per manifest
object, its mesh made directly from the .glb's arrays (``engine.core.gltf.read_glb``,
numpy only), a Principled BSDF material on the baked colour texture, custom properties
from the manifest. Only when every object is built is the new collection linked to the
scene and an earlier import of the same job removed, so a failed or cancelled import
leaves the scene as it was, and the whole import is one undo step.

:class:`ImportJob` builds each object in a few steps (the .glb read, the mesh's vertices,
loops, faces and UVs, the material); :func:`start` runs the steps from a timer
with a time budget per tick, so a large package (hundreds of objects, a million
triangles) never holds the interface for more than about a frame. The bpy module runs
no timers: tests and the demo call :func:`finish` (or :func:`step`) directly.
"""

import json
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import bpy
import numpy as np
from mathutils import Matrix

from ..engine.core import gltf, package, taxonomy
from . import drafts, photo_planes, points, scale
from .extension import preferences, tag_redraw

JOB_KEY = "yingzao_job"  # custom property on every datablock an import creates: the job folder
ROLE_KEY = "yingzao_role"  # on collections: root, set, label, damage, cameras
TOKEN_KEY = "yingzao_import"  # which import made it: an earlier import of the job is what a new one replaces
TICK_BUDGET_S = 0.014  # work per timer tick; a frame at 60 Hz is 16 ms
TICK_INTERVAL_S = 0.01
OPENCV_TO_BLENDER_CAMERA = Matrix.Diagonal((1.0, -1.0, -1.0, 1.0))
SENSOR_WIDTH_MM = 36.0


LABEL_ORDER = {c.key: c.id for c in taxonomy.ELEMENTS}  # collections and result rows in taxonomy order


class ImportFailed(Exception):
    """The package cannot be imported; the message names the file and the fix."""


def package_dir(job_dir: Path) -> Path:
    return Path(job_dir) / "export"


def package_manifest(job_dir: Path) -> Path:
    """The manifest of a job's result package (there once its export stage has run)."""
    return package_dir(job_dir) / package.MANIFEST


def job_key(job_dir: Path) -> str:
    return str(Path(job_dir).resolve())


def locate_package(path: Path) -> tuple[Path, Path]:
    """(job folder, package folder) of a package picked by its ``manifest.json`` (or its
    folder), wherever it lies: a job's ``export/``, or a package copied anywhere (then it is
    its own "job", and corrections made on it stay with it). ImportFailed naming the fix."""
    path = Path(path)
    if path.is_dir():
        path = path / package.MANIFEST
    if path.name != package.MANIFEST:
        raise ImportFailed(
            f"{path} is not a Yingzao package: pick the manifest.json of a result package (a job's export folder)"
        )
    if not path.is_file():
        raise ImportFailed(f"{path} does not exist: pick the manifest.json of a result package")
    root = path.parent
    in_job = root.name == "export" and (root.parent / "job.json").is_file()
    return (root.parent if in_job else root), root


def srgb_to_linear(colour: tuple[int, int, int]) -> tuple[float, float, float, float]:
    def one(c: float) -> float:
        c = c / 255.0
        return c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4

    return (*(one(c) for c in colour), 1.0)


def label_colour(kind: str, label: str) -> tuple[float, float, float, float]:
    table = taxonomy.DAMAGE_BY_KEY if kind == "damage" else taxonomy.ELEMENT_BY_KEY
    entry = table.get(label)
    return srgb_to_linear(entry.colour) if entry is not None else (0.8, 0.8, 0.8, 1.0)


def label_name(kind: str, label: str) -> str:
    table = taxonomy.DAMAGE_BY_KEY if kind == "damage" else taxonomy.ELEMENT_BY_KEY
    entry = table.get(label)
    return entry.name if entry is not None else label.replace("_", " ").title()


def object_properties(entry: dict[str, Any], units: str) -> dict[str, Any]:
    """The custom properties an imported object carries, straight from its manifest entry."""
    props: dict[str, Any] = {
        "yingzao_id": entry["id"],
        "set": entry["set"],
        "kind": entry["kind"],
        "label": entry["label"],
        "label_id": int(entry["label_id"]),
        "instance": int(entry["instance"]),
        "parent": entry.get("parent", ""),
        "area": float(entry["area"]),
        "confidence": float(entry.get("confidence", 0.0)),
        "units": units,
        "faces": int(entry["faces"]),
        "centroid": [float(v) for v in entry["centroid"]],
        "bbox_min": [float(v) for v in entry["bbox_min"]],
        "bbox_max": [float(v) for v in entry["bbox_max"]],
    }
    if entry["kind"] == "element":
        props["damage_regions"] = int(entry.get("damage_regions", 0))
        for key, value in (entry.get("damage") or {}).items():
            props[f"damage_{key}_area"] = float(value["area"])
            props[f"damage_{key}_share"] = float(value["share"])
    return props


def camera_matrices(entry: dict[str, Any]) -> tuple[Matrix, dict[str, float]]:
    """A manifest camera (OpenCV: x right, y down, looking along +z; K in pixels) as a
    Blender camera's world matrix and lens settings (horizontal sensor fit)."""
    cam_from_world = Matrix([list(map(float, row)) for row in entry["cam_from_world"]])
    world = cam_from_world.inverted() @ OPENCV_TO_BLENDER_CAMERA
    k = entry["K"]
    width, height = float(entry["width"]), float(entry["height"])
    longest = max(width, height)
    lens = {
        "lens": float(k[0][0]) * SENSOR_WIDTH_MM / longest,
        "shift_x": (width / 2.0 - float(k[0][2])) / longest,
        "shift_y": (float(k[1][2]) - height / 2.0) / longest,
    }
    return world, lens


@dataclass
class ImportJob:
    """One import of one job's package into one scene, done in :meth:`step` calls."""

    scene_name: str
    job_dir: Path
    package_root: Path | None = None  # where the package is when it is not ``job_dir/export``
    pack_textures: bool = False
    with_cameras: bool = True
    with_points: bool = True
    with_planes: bool = False  # each camera's photo as a plane in the scene, too (addon/photo_planes.py)
    manifest_objects: list = field(default_factory=list)
    done: int = 0
    total: int = 0
    message: str = ""
    finished: bool = False
    failed: str = ""
    created: list = field(default_factory=list)  # every datablock made so far, for clean-up on failure
    token: str = field(default_factory=lambda: f"{time.time_ns():x}")
    resolved_root: Path | None = None
    files: dict = field(default_factory=dict)  # the current object's checked files
    started_at: float = field(default_factory=time.monotonic)
    key: str = ""  # job_key(job_dir), on every datablock this import makes
    units: str = "unscaled"
    deviation_range: float = 0.02  # package units at full deviation colour
    _steps: Iterator[None] | None = None

    def __post_init__(self) -> None:
        self.key = job_key(self.job_dir)

    @property
    def root(self) -> Path:
        return self.package_root if self.package_root is not None else package_dir(self.job_dir)

    def step(self, budget_s: float = TICK_BUDGET_S) -> bool:
        """Work for at most about ``budget_s`` (at least one step, one object); True once
        finished or failed."""
        if self.finished:
            return True
        if self._steps is None:
            self._steps = self._run()
        started = time.perf_counter()
        try:
            while True:
                before = time.perf_counter()
                next(self._steps)
                now = time.perf_counter()
                if now + (now - before) - started >= budget_s:  # another step like this one would overrun
                    return False
        except StopIteration:
            self.finished = True
        except (ImportFailed, package.PackageError) as exc:
            self._fail(str(exc))
        except (ReferenceError, OSError, RuntimeError, ValueError, KeyError, TypeError) as exc:
            self._fail(f"Cannot import {self.root}: {exc!r}; export the job again (Start with Run: Everything)")
        return True

    def cancel(self) -> None:
        if not self.finished:
            self._fail("Import cancelled; the scene is as it was")

    # ---------------------------------------------------------------- the steps

    def _run(self) -> Iterator[None]:
        scene = bpy.data.scenes.get(self.scene_name)
        if scene is None:
            raise ImportFailed(f"The scene '{self.scene_name}' no longer exists")
        manifest = package.read_manifest(self.root, check_objects=False)  # each object's files: at its turn
        self.resolved_root = self.root.resolve()
        report = self._read_report(manifest)
        objects = self.manifest_objects = manifest["objects"]
        cameras = manifest.get("cameras", []) if self.with_cameras else []
        drafted = [o for o in objects if isinstance(o.get("draft"), dict) and "failed" not in o["draft"]]
        clouds = self._clouds(manifest) if self.with_points else []
        self.total = len(objects) + (1 if cameras else 0) + (1 if drafted else 0) + len(clouds)
        self.deviation_range = scene.yingzao.deviation_range_mm / 1000.0
        job_name = (
            " + ".join(s.get("name") or s["id"] for s in manifest.get("sets", [])) or Path(self.job_dir).resolve().name
        )
        units = self.units = manifest.get("units", "unscaled")
        sets = {s["id"]: s for s in manifest.get("sets", [])}
        several_sets = len({o["set"] for o in objects}) > 1

        root = self._root_collection(manifest, job_name)
        groups: dict[tuple, bpy.types.Collection] = {}

        def group(set_id: str, kind: str, label: str) -> bpy.types.Collection:
            parent = root
            if several_sets:
                if (set_id,) not in groups:
                    name = sets.get(set_id, {}).get("name", set_id)
                    groups[(set_id,)] = self._collection(f"{job_name} · {name}", "set", parent=root)
                parent = groups[(set_id,)]
            where = (set_id if several_sets else "", kind, label if kind == "element" else "")
            if where not in groups:
                title = label_name(kind, label) if kind == "element" else "Damage"
                prefix = f"{job_name} · {sets.get(set_id, {}).get('name', set_id)}" if several_sets else job_name
                groups[where] = self._collection(
                    f"{prefix} · {title}", "label" if kind == "element" else "damage", parent=parent
                )
                groups[where]["label"] = label if kind == "element" else ""
            return groups[where]

        # elements first, grouped by label in taxonomy order, then damage regions
        ordered = sorted(objects, key=lambda o: (o["kind"] != "element", LABEL_ORDER.get(o["label"], 99), o["id"]))
        for entry in ordered:
            self.message = f"Importing {entry['id']}"
            obj = yield from self._object(entry, units, several_sets)
            group(entry["set"], entry["kind"], entry["label"]).objects.link(obj)
            self.done += 1
            yield
        yield from self._aids(root, job_name, drafted, cameras, clouds, several_sets)
        yield from self._swap_in(scene, root, manifest, report, job_name)

    def _root_collection(self, manifest: dict[str, Any], job_name: str) -> bpy.types.Collection:
        root = self._collection(f"Yingzao {job_name}", "root")
        root["units"] = self.units
        root["engine_version"] = manifest.get("engine_version", "")
        root["package"] = str(self.root)
        crs = manifest.get("crs")
        if isinstance(crs, dict):
            # placed by survey control points: the objects are in the survey's coordinates less this
            # origin, so that Blender works near its own origin; add it back for the survey's
            root["crs"] = str(crs.get("code") or "local grid")
            root["crs_origin"] = [float(v) for v in crs.get("origin", (0.0, 0.0, 0.0))]
        root["yz_set_scales"] = json.dumps(
            {
                s["id"]: {"source": s.get("scale_source", "unscaled"), "metres_per_unit": s.get("metres_per_unit")}
                for s in manifest.get("sets", [])
            }
        )
        return root

    def _swap_in(self, scene, root, manifest: dict[str, Any], report: dict[str, Any], job_name: str) -> Iterator[None]:
        """The swap, each part its own tick: the earlier import goes, the new one comes in."""
        self.message = "Replacing the earlier import"
        yield
        remove_import(self.key, keep_token=self.token)
        yield
        scene.collection.children.link(root)
        hide_points(scene, self.token)
        root.name = f"Yingzao {job_name}"  # free again now that the earlier import is gone
        self.created.clear()  # the scene owns them now
        yield
        apply_view(scene)
        store_results(scene, manifest, report, root)
        rescaled = scale.apply_typed_scale(scene, root, self.key, self.deviation_range)  # the modeler's scale
        self.message = f"Imported {len(manifest['objects'])} objects in {time.monotonic() - self.started_at:.1f} s" + (
            f"; the typed scale applied to {', '.join(rescaled)}" if rescaled else ""
        )
        yield
        push_undo(f"Import Yingzao result {job_name}")

    def _aids(
        self, root, job_name: str, drafted: list, cameras: list, clouds: list, several_sets: bool
    ) -> Iterator[None]:
        """The drafts, the cameras and the point clouds, each in its collection (hidden in renders)."""
        if drafted:
            self.message = "Importing the restoration drafts"
            holder = self._collection(f"{job_name} · Draft", "drafts", parent=root)
            for entry in drafted:
                holder.objects.link(self._draft(entry, several_sets))
            holder.hide_render = True  # drawing aids: not in exhibition renders unless asked for
            self.done += 1
            yield
        if cameras:
            self.message = "Importing the cameras"
            holder = self._collection(f"{job_name} · Cameras", "cameras", parent=root)
            centroids = {
                s: np.array([o["centroid"] for o in self.manifest_objects if o["set"] == s and "centroid" in o])
                for s in {c["set"] for c in cameras}
            }
            for entry in cameras:
                camera = self._camera(entry)
                holder.objects.link(camera)
                if self.with_planes and camera.data.background_images:
                    plane = self._plane(entry, camera, centroids[entry["set"]])
                    holder.objects.link(plane)
            holder.hide_render = True
            self.done += 1
            yield
        if clouds:
            holder = self._collection(f"{job_name} · Points", "points", parent=root)
            holder.hide_render = True
            for set_id, kind, path, radius in clouds:
                self.message = f"Importing the {kind} points of {set_id}"
                holder.objects.link(self._cloud(set_id, kind, path, radius))
                self.done += 1
                yield

    def _plane(self, entry: dict[str, Any], camera: bpy.types.Object, centroids: np.ndarray) -> bpy.types.Object:
        image = camera.data.background_images[0].image
        plane = photo_planes.photo_plane(
            f"{camera.name} photo", entry, image, photo_planes.plane_depth(entry, centroids.reshape(-1, 3))
        )
        self._own(plane.data)
        self._own(plane.active_material)
        self._own(plane)
        plane.parent = camera  # it moves with its camera
        plane.matrix_parent_inverse = camera.matrix_world.inverted()
        return plane

    def _clouds(self, manifest: dict[str, Any]) -> list[tuple[str, str, Path, float]]:
        """(set id, "dense" | "sparse", file, point radius) of every cloud the package has."""
        clouds = []
        for entry in manifest.get("sets", []):
            exchange = entry.get("exchange") or {}
            spacing = float(exchange.get("point_spacing") or 0.01)
            if exchange.get("points_ply"):
                clouds.append(
                    (
                        entry["id"],
                        "dense",
                        package.inside(self.root, exchange["points_ply"], "points", self.resolved_root),
                        0.6 * spacing,
                    )
                )
            if exchange.get("colmap"):
                path = package.inside(self.root, exchange["colmap"], "colmap", self.resolved_root) / "points3D.txt"
                if path.is_file():
                    clouds.append((entry["id"], "sparse", path, 2.0 * spacing))
        return clouds

    def _cloud(self, set_id: str, kind: str, path: Path, radius: float) -> bpy.types.Object:
        try:
            vertices, colours = points.read_cloud(path, kind)
        except (OSError, ValueError) as exc:
            raise ImportFailed(f"{path} cannot be read ({exc}); export the job again") from None
        mesh = points.cloud_mesh(f"{set_id}-{kind} points", vertices, colours)
        self._own(mesh)
        obj = bpy.data.objects.new(mesh.name, mesh)
        self._own(obj)
        points.show_as_points(obj, radius)
        obj["set"], obj["kind"], obj["points"] = set_id, f"{kind} points", len(vertices)
        return obj

    def _read_report(self, manifest: dict[str, Any]) -> dict[str, Any]:
        if "report" not in manifest:
            return {}
        path = package.inside(self.root, manifest["report"], "report")
        try:
            return json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise ImportFailed(f"{path} is unreadable ({exc}); export the job again") from None

    def _collection(self, name: str, role: str, parent=None) -> bpy.types.Collection:
        collection = bpy.data.collections.new(name)
        self._own(collection)
        collection[ROLE_KEY] = role
        if parent is not None:
            parent.children.link(collection)
        return collection

    def _object(self, entry: dict[str, Any], units: str, several_sets: bool) -> Iterator[None]:
        """Build one object over a few steps (its mesh's parts); returns it."""
        files = package.check_object(self.root, entry, resolved_root=self.resolved_root)
        glb = files["glb"]
        self.files = files
        try:
            data = gltf.read_glb(glb)
        except ValueError as exc:
            raise ImportFailed(f"{exc}; export the job again") from None
        vertices, faces = np.asarray(data["vertices"], np.float64), np.asarray(data["faces"], np.int64)
        if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
            raise ImportFailed(f"{glb}: a face refers to a vertex that does not exist; export the job again")
        origin = np.asarray(entry["centroid"], np.float64)
        name = entry["id"] if several_sets else entry["name"]
        mesh = bpy.data.meshes.new(name)
        self._own(mesh)
        yield
        yield from fill_mesh(mesh, vertices - origin, faces, data["uvs"])
        mesh.materials.append(self._material(entry, name))
        draft = entry.get("draft")
        if isinstance(draft, dict) and "failed" not in draft:
            drafts.set_deviation(mesh, drafts.signed_deviation(draft, vertices), self.deviation_range)
        obj = bpy.data.objects.new(name, mesh)
        self._own(obj)
        obj.location = origin.tolist()
        for prop, value in object_properties(entry, units).items():
            obj[prop] = value
        if isinstance(draft, dict) and "failed" not in draft:
            obj["yz_draft"] = json.dumps(draft)
        obj.color = label_colour(entry["kind"], entry["label"])
        return obj

    def _draft(self, entry: dict[str, Any], several_sets: bool) -> bpy.types.Object:
        """The clean primitive of one fitted element, named after it, its parameters as properties."""
        draft = entry["draft"]
        vertices, faces = drafts.primitive_mesh(draft)
        origin = vertices.mean(0)
        name = f"{entry['id'] if several_sets else entry['name']} draft"
        mesh = bpy.data.meshes.new(name)
        self._own(mesh)
        mesh.from_pydata((vertices - origin).tolist(), [], faces)
        mesh.validate()
        obj = bpy.data.objects.new(name, mesh)
        self._own(obj)
        obj.location = origin.tolist()
        for prop, value in drafts.draft_properties(draft).items():
            obj[prop] = value
        obj["draft_of"], obj["label"], obj["kind"] = entry["id"], entry["label"], "draft"
        obj["units"] = self.units
        obj.display_type = "WIRE"  # the scan shows through its draft
        obj.color = label_colour("element", entry["label"])
        return obj

    def _image(self, entry: dict[str, Any], role: str, colour_space: str) -> bpy.types.Image | None:
        path = self.files.get(f"texture {role}")
        if path is None:
            return None
        try:
            image = bpy.data.images.load(str(path), check_existing=False)
        except RuntimeError as exc:
            raise ImportFailed(f"{path} is not a readable image ({exc}); export the job again") from None
        self._own(image)
        image.name = path.name
        image.colorspace_settings.name = colour_space
        if self.pack_textures:
            image.pack()
        return image

    def _material(self, entry: dict[str, Any], name: str) -> bpy.types.Material:
        material = bpy.data.materials.new(name)
        self._own(material)
        material.diffuse_color = label_colour(entry["kind"], entry["label"])
        tree = material.node_tree
        if tree is None:  # Blender < 5 makes the tree on request
            material.use_nodes = True
            tree = material.node_tree
        nodes, links = tree.nodes, tree.links
        bsdf = next((n for n in nodes if n.type == "BSDF_PRINCIPLED"), None) or nodes.new("ShaderNodeBsdfPrincipled")
        output = next((n for n in nodes if n.type == "OUTPUT_MATERIAL"), None) or nodes.new("ShaderNodeOutputMaterial")
        if not bsdf.outputs["BSDF"].links:
            links.new(bsdf.outputs["BSDF"], output.inputs["Surface"])
        bsdf.inputs["Roughness"].default_value = 0.85  # lime plaster, timber and stone are matte
        bsdf.inputs["Metallic"].default_value = 0.0
        colour = self._image(entry, "color", "sRGB")
        if colour is not None:
            node = nodes.new("ShaderNodeTexImage")
            node.name = node.label = "Baked colour"
            node.image = colour
            node.location = (bsdf.location.x - 360, bsdf.location.y)
            links.new(node.outputs["Color"], bsdf.inputs["Base Color"])
            nodes.active = node
        for n, (role, title) in enumerate((("label", "Label map"), ("damage", "Damage map"))):
            image = self._image(entry, role, "Non-Color")
            if image is not None:  # not wired: there for the modeler to use (masks, drafts)
                node = nodes.new("ShaderNodeTexImage")
                node.name = node.label = title
                node.image = image
                node.interpolation = "Closest"
                node.location = (bsdf.location.x - 360, bsdf.location.y - 300 * (n + 1))
        return material

    def _camera(self, entry: dict[str, Any]) -> bpy.types.Object:
        world, lens = camera_matrices(entry)
        data = bpy.data.cameras.new(f"{entry['set']}-{entry['name']}")
        self._own(data)
        data.sensor_fit = "HORIZONTAL" if entry["width"] >= entry["height"] else "VERTICAL"
        data.sensor_width = data.sensor_height = SENSOR_WIDTH_MM
        data.lens, data.shift_x, data.shift_y = lens["lens"], lens["shift_x"], lens["shift_y"]
        data.display_size = 0.2
        obj = bpy.data.objects.new(data.name, data)
        self._own(obj)
        obj.matrix_world = world
        obj["photo"], obj["set"] = entry["name"], entry["set"]
        obj["width"], obj["height"] = int(entry["width"]), int(entry["height"])
        obj["K"] = [float(v) for row in entry["K"] for v in row]
        if entry.get("photo"):  # the undistorted photo this camera took: seen through the camera
            path = package.inside(self.root, entry["photo"], f"camera {entry['name']!r} photo", self.resolved_root)
            try:
                image = bpy.data.images.load(str(path), check_existing=False)
            except RuntimeError as exc:
                raise ImportFailed(f"{path} is not a readable image ({exc}); export the job again") from None
            self._own(image)
            image.name = f"{entry['set']}-{path.name}"
            if self.pack_textures:
                image.pack()
            background = data.background_images.new()
            background.image, background.alpha, background.frame_method = image, 0.6, "FIT"
            data.show_background_images = True
        return obj

    def _own(self, datablock) -> None:
        datablock[JOB_KEY] = self.key
        datablock[TOKEN_KEY] = self.token
        self.created.append(datablock)

    def _fail(self, message: str) -> None:
        self.failed = message
        self.finished = True
        self.message = message
        removable = [d for d in self.created if _alive(d)]
        self.created.clear()
        if removable:
            bpy.data.batch_remove(removable)


def hide_points(scene, token: str) -> None:
    """Hide the point clouds import ``token`` made in every view layer (the eye in the
    outliner): one click away, while the textured surface is what one sees first."""

    def visit(layer) -> None:
        if layer.collection.get(ROLE_KEY) == "points" and layer.collection.get(TOKEN_KEY) == token:
            layer.hide_viewport = True
        for child in layer.children:
            visit(child)

    for view_layer in scene.view_layers:
        visit(view_layer.layer_collection)


def _alive(datablock) -> bool:
    """Whether a datablock still exists: reading anything of a removed one raises ReferenceError."""
    try:
        datablock.name  # noqa: B018 (the access is the test)
    except ReferenceError:
        return False
    return True


def fill_mesh(mesh: bpy.types.Mesh, vertices: np.ndarray, faces: np.ndarray, uvs: np.ndarray | None) -> Iterator[None]:
    """Make the empty ``mesh`` a triangle mesh from arrays (glTF uvs: v = 0 is the
    image's top row), smooth shaded; yields between its parts, so that a large mesh is
    built over several ticks."""
    loops = faces.reshape(-1).astype(np.int32)
    mesh.vertices.add(len(vertices))
    mesh.vertices.foreach_set("co", vertices.astype(np.float32).ravel())
    yield
    mesh.loops.add(len(loops))
    mesh.loops.foreach_set("vertex_index", loops)
    yield
    mesh.polygons.add(len(faces))
    mesh.polygons.foreach_set("loop_start", np.arange(0, len(loops), 3, dtype=np.int32))
    yield
    mesh.polygons.foreach_set("use_smooth", np.ones(len(faces), bool))
    yield
    if uvs is not None and len(uvs) == len(vertices):
        per_loop = np.asarray(uvs, np.float32)[loops]
        per_loop[:, 1] = 1.0 - per_loop[:, 1]  # Blender's v = 0 is the image's bottom row
        layer = mesh.uv_layers.new(name="UVMap")
        layer.data.foreach_set("uv", per_loop.ravel())
        yield
    mesh.update()
    yield


def imported_root(key: str, scene=None) -> bpy.types.Collection | None:
    """The collection of the job's import (in ``scene`` when given)."""
    for collection in bpy.data.collections:
        if collection.get(JOB_KEY) == key and collection.get(ROLE_KEY) == "root":
            if scene is None or collection.name in scene.collection.children:
                return collection
    return None


def remove_import(key: str, keep_token: str = "") -> int:
    """Remove every datablock that imports of the job made, except import ``keep_token``'s;
    returns how many objects went."""
    doomed = []
    for pool in (
        bpy.data.objects,
        bpy.data.collections,
        bpy.data.meshes,
        bpy.data.materials,
        bpy.data.images,
        bpy.data.cameras,
    ):
        doomed += [d for d in pool if d.get(JOB_KEY) == key and d.get(TOKEN_KEY) != keep_token]
    objects = sum(1 for d in doomed if isinstance(d, bpy.types.Object))
    if doomed:
        bpy.data.batch_remove(doomed)
    return objects


def push_undo(message: str) -> None:
    try:
        bpy.ops.ed.undo_push(message=message)
    except RuntimeError:  # no undo stack (some headless contexts): nothing to push to
        pass


# ----------------------------------------------------------- results, view toggles


def store_results(scene, manifest: dict[str, Any], report: dict[str, Any], root) -> None:
    """The panel's results table: objects per label, damage per class (from the report)."""
    state = scene.yingzao
    state.results.clear()
    state.imported_collection = root
    state.imported_units = manifest.get("units", "unscaled")
    state.has_drafts = any(isinstance(o.get("draft"), dict) and "failed" not in o["draft"] for o in manifest["objects"])
    per_label: dict[str, list] = {}
    for entry in manifest["objects"]:
        if entry["kind"] == "element":
            per_label.setdefault(entry["label"], []).append(entry)
    for label in sorted(per_label, key=lambda k: LABEL_ORDER.get(k, 99)):
        row = state.results.add()
        row.kind, row.key, row.name = "element", label, label_name("element", label)
        row.count = len(per_label[label])
        row.area = sum(e["area"] for e in per_label[label])
    damage: dict[str, dict[str, float]] = {}
    for per_set in (report.get("damage") or {}).values():
        for key, value in per_set.items():
            bucket = damage.setdefault(key, {"area": 0.0, "regions": 0})
            bucket["area"] += value["area"]
            bucket["regions"] += value["regions"]
    element_area = sum(r.area for r in state.results)
    for d in taxonomy.DAMAGES[1:]:
        if damage.get(d.key, {}).get("regions", 0) > 0:
            row = state.results.add()
            row.kind, row.key, row.name = "damage", d.key, d.name
            row.count = int(damage[d.key]["regions"])
            row.area = damage[d.key]["area"]
            row.share = row.area / element_area if element_area > 0 else 0.0


def result_objects(scene, kind: str, key: str) -> list:
    root = scene.yingzao.imported_collection
    if root is None:
        return []
    return [o for o in root.all_objects if o.get("kind") == kind and o.get("label") == key]


def damage_collections(scene) -> list:
    root = scene.yingzao.imported_collection
    if root is None:
        return []
    return [c for c in root.children_recursive if c.get(ROLE_KEY) == "damage"]


def apply_view(scene) -> None:
    """Show or hide the damage regions and colour by label, as the scene's toggles say."""
    state = scene.yingzao
    for collection in damage_collections(scene):
        collection.hide_viewport = not state.show_damage
        collection.hide_render = not state.show_damage
    colour_type = "VERTEX" if state.show_deviation else "OBJECT" if state.color_by_label else "TEXTURE"
    scene.display.shading.color_type = colour_type  # Workbench renders
    wm = getattr(bpy.context, "window_manager", None)
    for window in getattr(wm, "windows", ()):
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                for space in area.spaces:
                    if space.type == "VIEW_3D":
                        space.shading.color_type = colour_type
                area.tag_redraw()


# ------------------------------------------------------------ the pending import


_pending: ImportJob | None = None


def current() -> ImportJob | None:
    return _pending


def is_running() -> bool:
    return _pending is not None and not _pending.finished


def on_run_finished(run, state) -> None:
    """An engine run that ended with a result package is imported, when the preference
    says so (registered in engine_client.FINISHED_HANDLERS by the add-on)."""
    prefs = preferences()
    if prefs is not None and not prefs.auto_import:
        return
    if not state.result_path or Path(state.result_path).name != package.MANIFEST:
        return  # stopped before the export stage (Run: Cameras, Labels, ...)
    scene = bpy.data.scenes.get(run.scene_name)
    if scene is not None:
        start(scene, run.job_dir)


def start(
    scene,
    job_dir: Path,
    *,
    pack_textures: bool | None = None,
    with_cameras: bool | None = None,
    package_root: Path | None = None,
) -> ImportJob:
    """Begin importing ``job_dir``'s package (or the one at ``package_root``) into ``scene``;
    the timer does the rest. Options left None come from the add-on's preferences (Pack
    Textures, Import Cameras)."""
    global _pending
    if is_running():
        _pending.cancel()
    prefs = preferences()
    if pack_textures is None:
        pack_textures = prefs.pack_textures if prefs is not None else False
    if with_cameras is None:
        with_cameras = prefs.import_cameras if prefs is not None else True
    with_points = prefs.import_points if prefs is not None else True
    with_planes = prefs.import_photo_planes if prefs is not None else False
    _pending = ImportJob(
        scene.name,
        Path(job_dir),
        package_root,
        pack_textures=pack_textures,
        with_cameras=with_cameras,
        with_points=with_points,
        with_planes=with_planes,
    )
    state = scene.yingzao
    state.import_status, state.import_message = "IMPORTING", f"Reading {_pending.root}"
    state.import_progress = 0.0
    if not bpy.app.timers.is_registered(_timer):
        bpy.app.timers.register(_timer, first_interval=TICK_INTERVAL_S)
    return _pending


def step(budget_s: float = TICK_BUDGET_S) -> bool:
    """One tick of the pending import; True when there is nothing more to do."""
    job = _pending
    if job is None:
        return True
    done = job.step(budget_s)
    scene = bpy.data.scenes.get(job.scene_name)
    if scene is not None:
        state = scene.yingzao
        state.import_progress = job.done / job.total if job.total else 0.0
        state.import_message = job.message
        if done:
            state.import_status = "FAILED" if job.failed else "IMPORTED"
    return done


def finish(budget_s: float = TICK_BUDGET_S) -> ImportJob | None:
    """Run the pending import to its end, tick by tick (tests, the demo, headless use)."""
    while not step(budget_s):
        pass
    return _pending


def cancel() -> None:
    if is_running():
        _pending.cancel()
        step()


def _timer() -> float | None:
    try:
        done = step()
    except Exception as exc:  # never let an exception kill the timer silently
        print(f"Yingzao: the import stopped: {exc!r}", file=sys.stderr)
        if _pending is not None:
            _pending._fail(f"The import stopped: {exc!r}")
        done = True
    tag_redraw()
    return None if done else TICK_INTERVAL_S


@bpy.app.handlers.persistent
def on_load_pre(*_args) -> None:
    """Opening another file ends a pending import (its datablocks go with the old file)."""
    global _pending
    if _pending is not None and not _pending.finished:
        _pending.created.clear()
        _pending.finished, _pending.failed = True, "Import stopped: another file was opened"
    _pending = None
