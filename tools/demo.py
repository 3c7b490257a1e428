"""The demo: photos of the sample bracket set to a saved .blend and two renders, headless,
through the add-on exactly as a modeler uses it (`make demo` runs this).

    .venv-blender/bin/python tools/demo.py [--out demo/out] [--photos 24] [--preset draft]
    .venv-blender/bin/python tools/demo.py --images ~/photos/east-wall --out /tmp/east   # your own photos

1. renders the procedural bracket set (Cycles, 24 photos of 400 x 300; cached in
   demo/cache, so a second run skips it);
2. installs the extension zip into a private Blender user folder, adds the photos as a
   photo set and presses Start (draft preset, CPU), printing the engine's progress;
   the add-on imports the result when the run finishes (its default preference);
3. adds a ground, a sun and a camera, saves ``demo/out/yingzao_demo.blend`` and renders
   ``demo/out/preview.png`` (Cycles, the baked textures) and ``demo/out/labels.png``
   (Workbench, each object in its label's colour);
4. draws the elevation of the largest object with a fitted plane (a wall, else the ground)
   at ``--mm-per-pixel`` into ``demo/out/elevations/`` (``--scene wall`` for the wall sample).

Ctrl-C cancels the engine cooperatively; running the command again resumes the job.
"""

import argparse
import importlib
import json
import math
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import blender_session  # noqa: E402

ROOT = blender_session.ROOT
parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
parser.add_argument("--out", type=Path, default=ROOT / "demo" / "out")
parser.add_argument("--cache", type=Path, default=ROOT / "demo" / "cache")
parser.add_argument("--photos", type=int, default=24)
parser.add_argument(
    "--scene",
    default="bracket",
    choices=["bracket", "wall", "stele", "street", "portal"],
    help="the sample scene to render (default: the bracket set)",
)
parser.add_argument("--mm-per-pixel", type=float, default=5.0, help="scale of the elevation drawing")
parser.add_argument("--images", type=Path, help="your own photo folder instead of the rendered sample")
parser.add_argument("--name", default="", help="the photo set's name (default: bracket, or the folder's name)")
parser.add_argument("--preset", default="draft", choices=["draft", "standard", "high"])  # engine/core/names.py
parser.add_argument("--device", default="cpu", choices=["cpu", "cuda", "auto"])
parser.add_argument("--samples", type=int, default=48, help="Cycles samples of the preview render")
parser.add_argument("--size", default="960x720", help="size of the two renders")
parser.add_argument("--engine-python", type=Path, default=ROOT / ".venv-engine" / "bin" / "python")
parser.add_argument("--engine-options", default="", help="extra engine options, e.g. '--field.steps 500'")
parser.add_argument("--docs", type=Path, help="also write small copies of the pictures here (the README's)")
args = parser.parse_args()
timings: dict[str, float] = {}
began = time.monotonic()


def say(text: str) -> None:
    print(f"[{time.monotonic() - began:6.0f} s] {text}", flush=True)


def fail(text: str) -> None:
    print(f"demo failed: {text}", file=sys.stderr, flush=True)
    sys.exit(1)


if not args.engine_python.is_file():
    fail(f"no engine environment at {args.engine_python}; run `make env` (make demo does) or pass --engine-python")
args.out.mkdir(parents=True, exist_ok=True)
blender_session.prepare(args.cache / "blender-user")
import bpy  # noqa: E402

# ------------------------------------------------------------------ 1. the photos
started = time.monotonic()
sample = args.cache / (
    f"bracket-{args.photos}-400x300" if args.scene == "bracket" else f"{args.scene}-{args.photos}-400x300"
)
images = sample / "images"
if args.images is not None:
    images = args.images.resolve()
    if not images.is_dir():
        fail(f"{images} is not a folder; pass the folder that holds the photos")
    say(f"photos: {images}")
elif (sample / "manifest.json").is_file():
    say(f"photos: using the cached render in {sample}")
else:
    say(f"photos: rendering {args.photos} photos of the {args.scene} sample into {sample} (about a minute)")
    done = subprocess.run(
        [
            sys.executable,
            str(ROOT / "tools" / "samples.py"),
            "--scene",
            args.scene,
            "--photos",
            str(args.photos),
            "--size",
            "400x300",
            "--samples",
            "8",
            "--out",
            str(sample),
        ],
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        fail(f"rendering the sample failed:\n{done.stderr[-2000:]}")
timings["photos_s"] = time.monotonic() - started

# ------------------------------------------------------------------ 2. the engine
addon = blender_session.load_addon(args.cache / "blender-user", engine_python=args.engine_python.absolute())
scene = bpy.context.scene
for obj in list(scene.objects):  # the startup file's cube, light and camera
    bpy.data.objects.remove(obj)
state = scene.yingzao
state.preset, state.device, state.run_until = args.preset, args.device, "all"
state.job_dir = str((args.out / "job").resolve())
state.engine_options = args.engine_options
set_name = args.name or (args.scene if args.images is None else "")
if bpy.ops.yingzao.photo_set_add(directory=str(images.resolve()), name=set_name) != {"FINISHED"}:
    fail("could not add the photo set")
started = time.monotonic()
say(f"engine: Start ({args.preset} preset on {args.device}); job folder {state.job_dir}")
if bpy.ops.yingzao.start() != {"FINISHED"}:
    fail(f"{state.error_message} {state.error_hint}")
last = ("", -1)
try:
    while state.status in ("RUNNING", "CANCELLING"):
        addon.engine_client.drain()
        step = int(20 * state.progress)
        if (state.stage, step) != last and state.status_text:
            last = (state.stage, step)
            eta = f", about {state.eta_s:.0f} s left" if state.eta_s >= 0 else ""
            text = (
                state.status_text
                if state.status_text.startswith(state.stage)
                else f"{state.stage}: {state.status_text}"
            )
            say(f"  {text}{eta}")
        time.sleep(0.2)
except KeyboardInterrupt:
    say("cancelling: the engine saves its state; run the demo again to resume")
    addon.engine_client.cancel()
    while addon.engine_client.is_running():
        addon.engine_client.drain()
        time.sleep(0.2)
    sys.exit(3)
for message in state.messages:
    say(f"  {message.text}")
if state.status != "FINISHED":
    fail(f"{state.status}: {state.error_code} {state.error_message}\n  {state.error_hint}")
timings["engine_s"] = time.monotonic() - started

# ------------------------------------------------------------------ 3. import (the add-on started it)
started = time.monotonic()
job = addon.importer.finish()
if job is None or job.failed:
    fail(job.failed if job is not None else "the add-on did not import the result")
root = state.imported_collection
meshes = [o for o in root.all_objects if o.type == "MESH" and o.get("kind") in ("element", "damage")]  # no points
timings["import_s"] = time.monotonic() - started
say(f"import: {job.message}")
for row in state.results:
    unit = "m²" if state.imported_units == "metres" else "units²"
    say(f"  {row.name}: {row.count} {'object' if row.kind == 'element' else 'region'}(s), {row.area:.3g} {unit}")

# ------------------------------------------------------------------ 4. stage, save, render
started = time.monotonic()
from mathutils import Vector  # noqa: E402

corners = [o.matrix_world @ Vector(c) for o in meshes for c in o.bound_box]
low = Vector([min(c[i] for c in corners) for i in range(3)])
high = Vector([max(c[i] for c in corners) for i in range(3)])
centre, extent = (low + high) / 2, (high - low)
radius = extent.length / 2

ground = bpy.data.meshes.new("Ground")
side = 6 * radius
ground.from_pydata([(-side, -side, 0), (side, -side, 0), (side, side, 0), (-side, side, 0)], [], [(0, 1, 2, 3)])
ground_obj = bpy.data.objects.new("Ground", ground)
stone = bpy.data.materials.new("Ground")
bsdf = next(n for n in stone.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
bsdf.inputs["Base Color"].default_value = (0.32, 0.31, 0.29, 1.0)
bsdf.inputs["Roughness"].default_value = 0.9
ground.materials.append(stone)
ground_obj.location.z = low.z
ground_obj.color = (0.5, 0.5, 0.5, 1.0)
scene.collection.objects.link(ground_obj)

sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
sun.data.energy, sun.data.angle = 3.5, math.radians(3)
sun.rotation_euler = (math.radians(35), 0, math.radians(35))
scene.collection.objects.link(sun)
world = bpy.data.worlds.new("Sky") if scene.world is None else scene.world
scene.world = world
background = next(n for n in world.node_tree.nodes if n.type == "BACKGROUND")
background.inputs["Color"].default_value = (0.55, 0.62, 0.72, 1.0)
background.inputs["Strength"].default_value = 0.8

# a three-quarter view: the first photo's side, turned a little, framing the objects
photos = sorted((o for o in root.all_objects if o.type == "CAMERA"), key=lambda o: o["photo"])
toward = photos[0].matrix_world.translation - centre if photos else Vector((1, -1, 0))
toward.z = 0
toward = toward.normalized() if toward.length > 1e-9 else Vector((1, -1, 0)).normalized()
azimuth = math.atan2(toward.y, toward.x) + math.radians(25)
camera = bpy.data.objects.new("Exhibition camera", bpy.data.cameras.new("Exhibition camera"))
camera.data.lens = 50
width, height = (int(v) for v in args.size.lower().split("x"))
half_fov = math.atan(camera.data.sensor_width / 2 / camera.data.lens) * min(1.0, height / width)
distance = 0.9 * radius / math.sin(half_fov)
elevation = math.radians(18)
camera.location = centre + distance * Vector(
    (math.cos(azimuth) * math.cos(elevation), math.sin(azimuth) * math.cos(elevation), math.sin(elevation))
)
camera.rotation_euler = (centre - camera.location).to_track_quat("-Z", "Y").to_euler()
camera.data.clip_end = 10 * distance
scene.collection.objects.link(camera)
scene.camera = camera
scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = width, height, 100
scene.render.image_settings.file_format = "PNG"

state.color_by_label = False
blend = (args.out / "yingzao_demo.blend").resolve()
bpy.ops.wm.save_as_mainfile(filepath=str(blend), relative_remap=True)
say(f"saved {blend}")

scene.render.engine = "CYCLES"
scene.cycles.device = "CPU"
scene.cycles.samples = args.samples
scene.cycles.use_denoising = True
scene.render.filepath = str((args.out / "preview.png").resolve())
say(f"render: preview.png (Cycles, {args.samples} samples, {width} x {height})")
try:
    bpy.ops.render.render(write_still=True)
except RuntimeError:  # a build without OpenImageDenoise
    scene.cycles.use_denoising = False
    bpy.ops.render.render(write_still=True)

scene.render.engine = "BLENDER_WORKBENCH"
state.color_by_label = True
shading = scene.display.shading
# no shadows: Workbench casts them with shadow volumes, which streak thin lines across the
# ground from the open edges of a scanned (non-manifold) mesh; cavity shading shows the shape
shading.light, shading.show_shadows, shading.show_cavity = "STUDIO", False, True
scene.render.filepath = str((args.out / "labels.png").resolve())
say("render: labels.png (Workbench, colour by label)")
bpy.ops.render.render(write_still=True)
state.color_by_label = False
timings["render_s"] = time.monotonic() - started

# ------------------------------------------------------------------ 5. an elevation drawing
planes = [o for o in meshes if o.get("kind") == "element" and '"primitive": "plane"' in o.get("yz_draft", "")]
planes.sort(key=lambda o: (o.get("label") != "wall", -o.get("area", 0.0)))  # the largest wall, else the ground
if planes:
    elevation = importlib.import_module(f"{blender_session.PACKAGE}.addon.elevation")
    try:
        drawn = elevation.render_elevation(scene, planes[0], args.mm_per_pixel, args.out / "elevations")
        say(f"elevation: {drawn} ({planes[0].name}, {args.mm_per_pixel:g} mm per pixel)")
    except elevation.ElevationError as exc:
        say(f"elevation: skipped ({exc})")
else:
    say("elevation: skipped (no object with a fitted plane)")

if args.docs is not None:  # the README's pictures: each step of the run, small
    args.docs.mkdir(parents=True, exist_ok=True)
    job_dir = args.out / "job"
    set_id = next(p for p in sorted((job_dir / "mesh").iterdir()) if p.is_dir()).name  # the set's folder
    steps = {
        "photo": sorted(p for p in images.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))[:1],
        "ipsa": sorted((job_dir / "ipsa" / set_id / "previews").glob("*.png"))[:1],
        "depth": sorted((job_dir / "depth" / set_id / "previews").glob("*.png"))[:1],
        "field": sorted((job_dir / "field" / set_id / "renders").glob("*.png"))[:1],
        "mesh": [job_dir / "mesh" / set_id / "preview.png"],
        "preview": [args.out / "preview.png"],
        "labels": [args.out / "labels.png"],
        "elevation": sorted((args.out / "elevations").glob("*.png"))[:1],
    }
    for name, found in steps.items():
        if not found or not found[0].is_file():
            say(f"docs: no {name} picture found, skipped")
            continue
        image = bpy.data.images.load(str(found[0]))
        width = 960 if name in ("ipsa", "depth", "field", "mesh") else 480
        scale = min(1.0, width / image.size[0])
        image.scale(max(1, int(image.size[0] * scale)), max(1, int(image.size[1] * scale)))
        image.filepath_raw = str((args.docs / f"demo-{name}.png").resolve())
        image.file_format = "PNG"
        image.save()
        say(f"docs: {args.docs / f'demo-{name}.png'}")
timings["total_s"] = time.monotonic() - began
summary = {
    "photos": args.photos,
    "preset": args.preset,
    "device": args.device,
    "objects": len(meshes),
    "results": [{"kind": r.kind, "label": r.key, "count": r.count, "area": r.area} for r in state.results],
    "units": state.imported_units,
    **{k: round(v, 1) for k, v in timings.items()},
}
(args.out / "demo.json").write_text(json.dumps(summary, indent=2))
say(f"done in {timings['total_s']:.0f} s: {blend}, {args.out / 'preview.png'}, {args.out / 'labels.png'}")
