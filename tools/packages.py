"""Hand-made result packages, for the add-on's tests and the import benchmark.

``write_package(root, ...)`` writes what the engine's export stage writes (manifest,
report, one .glb and three PNG maps per object, cameras) for a grid of boxes: element
objects of a few labels and damage regions on them, with exactly known areas. It runs
in Blender's Python (numpy, bpy for the PNGs) and uses the engine's own package and
glTF modules, loaded from the checkout.
"""

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _engine_module(name: str):
    """engine/<name>.py from the checkout, standalone (standard library + numpy only)."""
    key = f"_yingzao_{name.replace('/', '_')}"
    if key not in sys.modules:
        spec = importlib.util.spec_from_file_location(key, ROOT / "engine" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[key] = module
        spec.loader.exec_module(module)
    return sys.modules[key]


def box(size: float, subdivisions: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A closed cube of side ``size`` on z = 0, each side a grid of 2 n^2 triangles, and
    per-vertex uvs (each side in its own cell of a 3 x 2 atlas)."""
    n = subdivisions
    g = np.linspace(0.0, 1.0, n + 1)
    uu, vv = np.meshgrid(g, g, indexing="xy")
    quad = np.array([[0, 1, n + 2], [0, n + 2, n + 1]])
    cell = np.array([[i + j * (n + 1) for i in range(n)] for j in range(n)]).ravel()
    grid_faces = (cell[:, None, None] + quad[None]).reshape(-1, 3)
    vertices, faces, uvs = [], [], []
    sides = [  # (origin, u axis, v axis) of each side, outward winding
        ((0, 0, 0), (0, 1, 0), (1, 0, 0)),
        ((0, 0, 1), (1, 0, 0), (0, 1, 0)),
        ((0, 0, 0), (1, 0, 0), (0, 0, 1)),
        ((0, 1, 0), (0, 0, 1), (1, 0, 0)),
        ((0, 0, 0), (0, 0, 1), (0, 1, 0)),
        ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    ]
    for k, (origin, u_axis, v_axis) in enumerate(sides):
        o, a, b = (np.array(x, float) for x in (origin, u_axis, v_axis))
        points = o + uu.ravel()[:, None] * a + vv.ravel()[:, None] * b
        faces.append(grid_faces + sum(len(v) for v in vertices))
        vertices.append(points * size)
        uvs.append(np.stack([(k % 3 + uu.ravel()) / 3.0, (k // 3 + vv.ravel()) / 2.0], 1))
    return np.concatenate(vertices), np.concatenate(faces), np.concatenate(uvs)


def write_png(path: Path, rgb: np.ndarray) -> None:
    """An 8-bit PNG of ``rgb`` (rows top first, 0-255) through Blender's image writer."""
    import bpy

    height, width = rgb.shape[:2]
    image = bpy.data.images.new(path.stem, width, height, alpha=False)
    pixels = np.ones((height, width, 4), np.float32)
    pixels[..., :3] = rgb[::-1] / 255.0
    image.pixels.foreach_set(pixels.ravel())
    image.filepath_raw = str(path)
    image.file_format = "PNG"
    image.save()
    bpy.data.images.remove(image)


def box_draft(label: str, vertices: np.ndarray) -> dict:
    """A draft near the box ``vertices`` span: its front (-y) face plane for a wall, the upright
    cylinder inside it for a column, the box 2 % smaller for a beam; deviation figures made up."""
    lo, hi = vertices.min(0), vertices.max(0)
    centre, size = (lo + hi) / 2, hi - lo
    stats = {"deviation": {"rms": 0.004, "max": 0.012, "within_share": 0.9, "tolerance": 0.005}, "outlier_share": 0.1}
    if label == "wall":
        return {
            "primitive": "plane",
            "origin": [float(centre[0]), float(lo[1]), float(centre[2])],
            "normal": [0.0, -1.0, 0.0],
            "u_axis": [1.0, 0.0, 0.0],
            "v_axis": [0.0, 0.0, 1.0],
            "outline_uv": [
                [-size[0] / 2, -size[2] / 2],
                [size[0] / 2, -size[2] / 2],
                [size[0] / 2, size[2] / 2],
                [-size[0] / 2, size[2] / 2],
            ],
            "outline_area": float(size[0] * size[2]),
            "thickness": float(size[1]),
            **stats,
        }
    if label == "column":
        return {
            "primitive": "cylinder",
            "center": centre.tolist(),
            "axis": [0.0, 0.0, 1.0],
            "radius": float(size[0] / 2),
            "height": float(size[2]),
            "lean_deg": 0.0,
            **stats,
        }
    return {
        "primitive": "box",
        "center": centre.tolist(),
        "axes": np.eye(3).tolist(),
        "size": (0.98 * size).tolist(),
        **stats,
    }


def write_package(
    root: Path,
    *,
    elements: int = 3,
    damage_every: int = 2,
    subdivisions: int = 4,
    texture_size: int = 64,
    cameras: int = 2,
    units: str = "metres",
    drafts: bool = False,
    crs: dict | None = None,
) -> dict:
    """A result package of ``elements`` boxes (labels wall, column, beam in turn, 1 m
    apart) and a crack region on every ``damage_every``-th one; returns the manifest.
    With ``drafts`` every element carries a restoration draft that is close to its box but
    not equal to it (``box_draft``): a plane for a wall, a cylinder for a column, a box for a beam.
    ``crs`` is the manifest's entry of a package placed by survey control points."""
    package = _engine_module("core/package")
    gltf = _engine_module("core/gltf")
    camera_type = _engine_module("core/camera").PinholeCamera
    root = Path(root)
    (root / "objects").mkdir(parents=True, exist_ok=True)
    (root / "textures").mkdir(exist_ok=True)
    labels = [("wall", 2), ("column", 4), ("beam", 6)]
    rng = np.random.default_rng(0)
    objects, report_objects = [], []
    counts: dict[str, int] = {}
    for index in range(elements):
        label, label_id = labels[index % len(labels)]
        counts[label] = counts.get(label, 0) + 1
        size = 0.5 + 0.1 * (index % 3)
        vertices, faces, uvs = box(size, subdivisions)
        vertices = vertices + [1.5 * (index % 10), 1.5 * (index // 10), 0.0]
        entries = [("element", label, label_id, f"{label}_{counts[label]:02d}", vertices, faces, uvs, "")]
        if damage_every and index % damage_every == 0:
            top = faces[len(faces) // 6 : len(faces) // 3]  # the top side
            used, inverse = np.unique(top, return_inverse=True)
            patch = vertices[used] + [0.0, 0.0, 0.002]
            entries.append(
                (
                    "damage",
                    "crack",
                    1,
                    f"crack_{index + 1:02d}",
                    patch,
                    inverse.reshape(-1, 3),
                    uvs[used],
                    f"set-{label}_{counts[label]:02d}",
                )
            )
        for kind, key, key_id, name, v, f, uv, parent in entries:
            object_id = f"set-{name}"
            area = float(0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum())
            textures = {}
            for role in ("color", "label", "damage"):
                rgb = rng.integers(0, 256, (texture_size, texture_size, 3)).astype(np.float32)
                target = f"textures/{object_id}_{role}.png"
                write_png(root / target, rgb)
                textures[role] = target
            row = {
                "id": object_id,
                "name": name,
                "set": "set",
                "set_name": "site",
                "kind": kind,
                "label": key,
                "label_id": key_id,
                "instance": int(name.rsplit("_", 1)[1]),
                "parent": parent,
                "area": round(area, 6),
                "centroid": np.round(v.mean(0), 5).tolist(),
                "bbox_min": np.round(v.min(0), 5).tolist(),
                "bbox_max": np.round(v.max(0), 5).tolist(),
                "faces": int(len(f)),
                "confidence": 0.9,
            }
            if kind == "element":
                row["damage"] = {"crack": {"area": 0.0, "share": 0.0}}
                row["damage_regions"] = 0
                if drafts:
                    row["draft"] = box_draft(key, v)
            glb = f"objects/{object_id}.glb"
            gltf.write_glb(
                root / glb,
                object_id,
                v,
                f,
                uv,
                texture_uri=f"../{textures['color']}",
                extras={"label": key, "kind": kind},
            )
            objects.append({**row, "glb": glb, "textures": textures})
            report_objects.append(row)
    for row in objects:
        if row["kind"] == "damage":
            parent = next(o for o in objects if o["id"] == row["parent"])
            parent["damage"]["crack"] = {"area": row["area"], "share": round(row["area"] / parent["area"], 6)}
            parent["damage_regions"] = 1
    element_area = sum(o["area"] for o in objects if o["kind"] == "element")
    crack_area = sum(o["area"] for o in objects if o["kind"] == "damage")
    report = {
        "schema": package.SCHEMA,
        "units": units,
        "damage_classes": ["crack"],
        "objects": report_objects,
        "damage": {
            "set": {
                "crack": {
                    "area": crack_area,
                    "regions": sum(o["kind"] == "damage" for o in objects),
                    "share": crack_area / element_area,
                    "centroids": [],
                }
            }
        },
        "quality": [],
    }
    package.write_json(root / "report.json", report)
    (root / "report.csv").write_text("set,object\n", encoding="utf-8")
    camera_rows = []
    for n in range(cameras):
        angle = 2 * np.pi * n / max(cameras, 1)
        centre = np.array([6 * np.cos(angle), 6 * np.sin(angle), 1.5])
        k = np.array([[350.0, 0, 210.0], [0, 350.0, 140.0], [0, 0, 1]])
        camera = camera_type.look_at(centre, np.zeros(3), k, 400, 300)
        camera_rows.append({"set": "set", "name": f"{n:03d}.jpg", **camera.to_record()})
    manifest = {
        "schema": package.SCHEMA,
        "engine_version": "test",
        "units": units,
        "up": "+Z",
        "sets": [{"id": "set", "name": "site", "units": units}],
        "cameras": camera_rows,
        "objects": objects,
        "report": "report.json",
        "report_csv": "report.csv",
        **({"crs": crs} if crs else {}),
    }
    (root / "manifest.json").write_text(json.dumps(manifest, indent=1), encoding="utf-8")
    return manifest
