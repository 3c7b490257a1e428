"""Elevation drawings: a true orthographic image of a wall (any object with a fitted plane) at
a scale the user types, with a scale bar and the object's name.

The camera faces the fitted plane (it looks along -normal, its x along the plane's u axis,
horizontal for a wall, its y up the wall), frames the plane's outline with a margin, and
its orthographic scale is the image's larger side times the typed millimetres per pixel,
so one pixel is exactly that many millimetres on the plane. The render is Workbench, flat
light, textures, on white: the baked photos as they are, no shading, and only the survey (the
import's scanned objects and damage regions; its drafts and the rest of the scene are hidden
for the render). The scale bar (five
black and white segments of a round length) and the caption are real geometry in front of
everything, made for the render and removed after it; the camera stays, in the import's
``Elevations`` collection, for the modeler to render again.
"""

import json
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix, Vector

MARGIN = 0.06  # of the outline's size, on every side
FOOTER = 0.14  # of the height, below the outline: the scale bar and the caption
MAX_PIXELS = 16000  # per side


class ElevationError(Exception):
    """Why an elevation cannot be drawn, said to the user."""


def plane_draft(obj) -> dict:
    """The plane draft of ``obj`` (a scanned object or its draft), or ElevationError."""
    raw = obj.get("yz_draft") if obj is not None else None
    if raw is None:
        raise ElevationError(
            f"'{obj.name if obj else 'nothing'}' has no restoration draft: select an imported wall "
            "(or its draft); run the engine to the end so its drafts are fitted"
        )
    draft = json.loads(raw)
    if draft.get("primitive") != "plane":
        raise ElevationError(
            f"'{obj.name}' is drafted as a {draft.get('primitive')}, not a plane: elevations are "
            "drawn of walls, roofs and ground (objects with a fitted plane)"
        )
    return draft


def nice_length(limit: float) -> float:
    """The largest 1, 2 or 5 x 10^k not above ``limit``."""
    exponent = np.floor(np.log10(limit))
    for step in (5.0, 2.0, 1.0):
        if step * 10**exponent <= limit:
            return float(step * 10**exponent)
    return float(10 ** (exponent - 1) * 5)


def frame_of(draft: dict, mm_per_pixel: float, units_per_mm: float) -> dict:
    """Camera placement and image size for the plane's outline at ``mm_per_pixel``."""
    origin, normal = np.asarray(draft["origin"], float), np.asarray(draft["normal"], float)
    u, v = np.asarray(draft["u_axis"], float), np.asarray(draft["v_axis"], float)
    outline = np.asarray(draft["outline_uv"], float)
    lo, hi = outline.min(0), outline.max(0)
    size = hi - lo
    lo, hi = lo - MARGIN * size, hi + MARGIN * size
    lo[1] -= FOOTER * (hi[1] - lo[1])
    width, height = hi - lo
    pixel = mm_per_pixel * units_per_mm
    resolution = np.maximum(1, np.round(np.array([width, height]) / pixel)).astype(int)
    if resolution.max() > MAX_PIXELS:
        raise ElevationError(
            f"{mm_per_pixel:g} mm per pixel makes a {resolution[0]} x {resolution[1]} image; "
            f"choose at least {mm_per_pixel * resolution.max() / MAX_PIXELS:.2g} mm per pixel"
        )
    centre_uv = (lo + hi) / 2
    centre = origin + centre_uv[0] * u + centre_uv[1] * v
    return {
        "centre": centre,
        "u": u,
        "v": v,
        "normal": normal,
        "resolution": resolution,
        "ortho_scale": float(resolution.max() * pixel),
        "lo": lo,
        "hi": hi,
        "origin": origin,
        "pixel": pixel,
    }


def _camera(name: str, frame: dict, depth: float, collection) -> bpy.types.Object:
    data = bpy.data.cameras.get(name) or bpy.data.cameras.new(name)
    data.type = "ORTHO"
    data.ortho_scale = frame["ortho_scale"]
    data.sensor_fit = "AUTO"
    data.shift_x = data.shift_y = 0.0
    data.clip_start, data.clip_end = 0.001 * depth, 3.0 * depth
    obj = bpy.data.objects.get(name)
    if obj is None:
        obj = bpy.data.objects.new(name, data)
        collection.objects.link(obj)
    u, v, n = (Vector(frame[k].tolist()) for k in ("u", "v", "normal"))
    rotation = Matrix((u, v, n)).transposed()  # columns: the camera's x, y and z (it looks along -z)
    obj.matrix_world = Matrix.Translation(Vector(frame["centre"].tolist()) + n * depth) @ rotation.to_4x4()
    return obj


def _flat(name: str, corners: list, colour, collection) -> bpy.types.Object:
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata([tuple(c) for c in corners], [], [(0, 1, 2, 3)])
    material = bpy.data.materials.new(name)
    material.diffuse_color = colour
    mesh.materials.append(material)
    obj = bpy.data.objects.new(name, mesh)
    collection.objects.link(obj)
    return obj


def _caption(body: str, size: float, colour: tuple, collection):
    """A line of text as a mesh object with a flat ``colour`` material (Workbench draws a text curve in
    grey whatever its material), linked to ``collection``."""
    text = bpy.data.curves.new("yz elevation caption", "FONT")
    text.body = body
    text.size = size
    letters = bpy.data.objects.new("yz elevation caption letters", text)
    collection.objects.link(letters)
    glyphs = bpy.data.meshes.new_from_object(letters.evaluated_get(bpy.context.evaluated_depsgraph_get()))
    bpy.data.objects.remove(letters)
    bpy.data.curves.remove(text)
    material = bpy.data.materials.new("yz elevation caption")
    material.diffuse_color = colour
    glyphs.materials.clear()
    glyphs.materials.append(material)
    caption = bpy.data.objects.new("yz elevation caption", glyphs)
    collection.objects.link(caption)
    return caption


def _survey_heights(draft: dict, root) -> str:
    """For an import placed by survey control points: the heights of the lowest and highest point
    of the plane's outline in the survey's coordinates, for the caption; else nothing."""
    if root is None or "crs_origin" not in root:
        return ""
    origin = [float(v) for v in root["crs_origin"]]
    outline = np.asarray(draft["outline_uv"], float)
    points = np.asarray(draft["origin"], float) + outline @ np.array([draft["u_axis"], draft["v_axis"]], float)
    low, high = float(points[:, 2].min()) + origin[2], float(points[:, 2].max()) + origin[2]
    return f"from {low:.3f} to {high:.3f} m high ({root.get('crs', 'survey grid')})"


def _annotations(frame: dict, title: str, units: str, lift: float, collection, survey: str = "") -> list:
    """Scale bar and caption in the footer, ``lift`` in front of the plane; their datablocks. ``survey``
    (the drawing's heights in survey coordinates) is the caption's second line."""
    u, v, n, origin = frame["u"], frame["v"], frame["normal"], frame["origin"]
    lo, hi = frame["lo"], frame["hi"]
    width, height = hi - lo
    bar = nice_length(0.3 * width)
    x0, y0 = lo[0] + 0.04 * width, lo[1] + 0.035 * height
    thickness = 0.018 * height
    made = []

    def at(x: float, y: float) -> np.ndarray:
        return origin + x * u + y * v + lift * n

    border = 0.15 * thickness
    black, white = (0.0, 0.0, 0.0, 1.0), (1.0, 1.0, 1.0, 1.0)
    made.append(
        _flat(
            "yz elevation bar",
            [
                at(x0 - border, y0 - border),
                at(x0 + bar + border, y0 - border),
                at(x0 + bar + border, y0 + thickness + border),
                at(x0 - border, y0 + thickness + border),
            ],
            black,
            collection,
        )
    )
    lift_white = lift + 0.01 * thickness  # the white segments just in front of the black bar
    for k in (1, 3):
        a, b = x0 + k * bar / 5, x0 + (k + 1) * bar / 5
        corners = [
            at(a, y0 + border),
            at(b, y0 + border),
            at(b, y0 + thickness - border),
            at(a, y0 + thickness - border),
        ]
        made.append(_flat(f"yz elevation bar {k}", [c + (lift_white - lift) * n for c in corners], white, collection))
    label = f"{bar:g} m" if units == "metres" else f"{bar:g} units"
    text = (
        f"{title}    scale bar {label}    {frame['pixel'] * (1000 if units == 'metres' else 1):g} "
        f"{'mm' if units == 'metres' else 'units'} per pixel"
    )
    # one line beside the bar; with the survey's heights, two smaller ones
    lines = [(text, 0.045, 0.0)] if not survey else [(text, 0.032, 0.024), (survey, 0.032, -0.014)]
    rotation = Matrix((Vector(u.tolist()), Vector(v.tolist()), Vector(n.tolist()))).transposed().to_4x4()
    for body, size, rise in lines:
        caption = _caption(body, size * height, black, collection)
        where = at(x0 + bar + 0.04 * width, y0 + rise * height)
        caption.matrix_world = Matrix.Translation(Vector(where.tolist())) @ rotation
        made.append(caption)
    return made


def render_elevation(scene, obj, mm_per_pixel: float, out_dir: Path) -> Path:
    """Render the elevation of ``obj``'s fitted plane to ``out_dir/<object>.png``; returns the path.
    The scene's render settings are put back afterwards."""
    if not mm_per_pixel > 0:
        raise ElevationError(f"{mm_per_pixel} mm per pixel: type a positive scale, e.g. 5")
    draft = plane_draft(obj)
    if "outline_uv" not in draft:
        raise ElevationError(f"'{obj.name}' has a fitted plane but no outline (too little of it was seen)")
    units = obj.get("units", "metres")
    frame = frame_of(draft, mm_per_pixel, 0.001)  # an unscaled model: thousandths of a unit per pixel
    root = scene.yingzao.imported_collection or scene.collection
    name = obj.name.removesuffix(" draft")
    extent = float(np.linalg.norm(frame["hi"] - frame["lo"]))
    camera = _camera(f"Elevation {name}", frame, 2.0 * extent, _elevations_collection(root))
    temporary = bpy.data.collections.new("yz elevation annotations")
    scene.collection.children.link(temporary)
    made = _annotations(frame, name, units, 0.5 * extent, temporary, _survey_heights(draft, root))
    # the survey alone: the import's scanned objects and damage regions, not its drafts, not the rest of the scene
    survey = {o.name for o in root.all_objects if o.get("kind") in ("element", "damage")}
    hidden = [(o, o.hide_render) for o in scene.objects if o.name not in survey and o not in made]
    saved = _render_settings(scene)
    made_world = None
    out = Path(out_dir) / f"{bpy.path.clean_name(name)}.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        for o, _ in hidden:
            o.hide_render = True
        scene.camera = camera
        made_world = _white_workbench(scene, frame["resolution"])
        scene.render.filepath = str(out)
        bpy.ops.render.render(write_still=True)
    finally:
        _restore(scene, saved)
        if made_world is not None:
            scene.world = None
            bpy.data.worlds.remove(made_world)
        for o, was in hidden:
            o.hide_render = was
        _remove(made, temporary)
    camera["mm_per_pixel"] = float(mm_per_pixel)
    camera["elevation"] = str(out)
    return out


def _elevations_collection(root):
    """The import's collection of elevation cameras (made the first time)."""
    holder = next((c for c in root.children if c.get("yingzao_role") == "elevations"), None)
    if holder is None:
        holder = bpy.data.collections.new(f"{root.name.removeprefix('Yingzao ')} · Elevations")
        holder["yingzao_role"] = "elevations"
        root.children.link(holder)
    return holder


def _white_workbench(scene, resolution):
    """Workbench, flat texture colours on white, at ``resolution`` (x, y) pixels, sRGB as is; returns the
    world made for it when the scene had none (the caller removes it)."""
    render = scene.render
    render.engine = "BLENDER_WORKBENCH"
    render.resolution_x, render.resolution_y = (int(x) for x in resolution)
    render.resolution_percentage = 100
    render.film_transparent = False
    render.image_settings.file_format = "PNG"
    render.image_settings.color_mode = "RGB"
    shading = scene.display.shading
    shading.light, shading.color_type = "FLAT", "TEXTURE"
    shading.background_type = "VIEWPORT"
    shading.background_color = (1.0, 1.0, 1.0)
    made_world = None
    if scene.world is None:
        scene.world = made_world = bpy.data.worlds.new("yz elevation white")
    scene.world.color = (1.0, 1.0, 1.0)
    scene.display_settings.display_device = "sRGB"
    scene.view_settings.view_transform = "Standard"
    return made_world


def _remove(made, temporary) -> None:
    """The annotation objects, their meshes and materials, and their collection."""
    data = [o.data for o in made]
    materials = [m for d in data for m in d.materials if m is not None]
    for o in made:
        bpy.data.objects.remove(o)
    for d in data:
        bpy.data.meshes.remove(d)
    for m in materials:
        bpy.data.materials.remove(m)
    bpy.data.collections.remove(temporary)
    bpy.context.view_layer.update()


def _render_settings(scene) -> dict:
    r, s = scene.render, scene.display.shading
    return {
        "camera": scene.camera,
        "engine": r.engine,
        "x": r.resolution_x,
        "y": r.resolution_y,
        "pct": r.resolution_percentage,
        "transparent": r.film_transparent,
        "format": r.image_settings.file_format,
        "mode": r.image_settings.color_mode,
        "path": r.filepath,
        "light": s.light,
        "colour": s.color_type,
        "bg_type": s.background_type,
        "bg": tuple(s.background_color),
        "view": scene.view_settings.view_transform,
        "world": tuple(scene.world.color) if scene.world is not None else None,
    }


def _restore(scene, saved: dict) -> None:
    r, s = scene.render, scene.display.shading
    scene.camera = saved["camera"]
    r.engine, r.resolution_x, r.resolution_y = saved["engine"], saved["x"], saved["y"]
    r.resolution_percentage, r.film_transparent = saved["pct"], saved["transparent"]
    r.image_settings.file_format, r.image_settings.color_mode = saved["format"], saved["mode"]
    r.filepath = saved["path"]
    s.light, s.color_type, s.background_type, s.background_color = (
        saved["light"],
        saved["colour"],
        saved["bg_type"],
        saved["bg"],
    )
    scene.view_settings.view_transform = saved["view"]
    if scene.world is not None and saved["world"] is not None:
        scene.world.color = saved["world"]
