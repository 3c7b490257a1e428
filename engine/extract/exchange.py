"""Files other tools open, one set at a time (issue 35): beside the package's per-object
.glb files, each photo set gets ``sets/<set id>/`` with

- ``<set id>.glb``: every object of the set in one self-contained file (textures embedded,
  a node per object, node extras with label, instance and metrics), as Blender, three.js
  or a glTF viewer open it;
- ``<set id>.obj`` + ``<set id>.mtl`` + ``textures/``: the same objects as OBJ groups with
  their colour textures, for MeshLab, CloudCompare and older tools;
- ``<set id>-points.ply`` and ``<set id>-points.laz``: the dense coloured point cloud fused
  from the depth maps (engine/mvs/fusion.py), binary PLY with normals and the number of
  photos that saw each point, LAZ (LAS 1.4, point format 7, 16-bit RGB);
- ``colmap/``: the structure-from-motion model as COLMAP text (``cameras.txt``,
  ``images.txt``, ``points3D.txt``) in the package's frame, at the photos' own pixel size
  and with their own file names, so COLMAP, nerfstudio or a splatting trainer can take it
  with the user's photo folder.

Everything is in the package's frame: z up, metres when the set is scaled (manifest
``units``). OBJ has no agreed up axis; these are z-up like the rest (Blender's OBJ import
asks for "Up: Z").
"""

import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import laspy
import numpy as np

from .. import files
from ..core.gltf import GltfMesh, vertex_normals, write_scene_glb

if TYPE_CHECKING:
    from ..mvs.fusion import PointCloud


@dataclass
class ExchangeObject:
    """One object of a set as the exchange files take it (package frame)."""

    name: str  # the package's object id, e.g. "east-wall-column_01"
    vertices: np.ndarray  # [V, 3]
    faces: np.ndarray  # [F, 3]
    uvs: np.ndarray  # [V, 2], glTF's: (0, 0) is the image's top-left corner
    color_texture: Path  # the colour PNG
    extras: dict[str, Any] = field(default_factory=dict)


def write_set_glb(path: Path, set_name: str, objects: list[ExchangeObject], extras: dict[str, Any]) -> None:
    meshes = [
        GltfMesh(o.name, o.vertices, o.faces, o.uvs, texture_png=o.color_texture.read_bytes(), extras=o.extras)
        for o in objects
    ]
    write_scene_glb(path, meshes, scene_name=set_name, extras=extras)


def write_obj(folder: Path, stem: str, objects: list[ExchangeObject], header: str) -> list[str]:
    """``stem.obj`` and ``stem.mtl`` in ``folder``, the colour textures copied to
    ``folder/textures/``; the file names written, relative to ``folder``."""
    (folder / "textures").mkdir(parents=True, exist_ok=True)
    obj, mtl, written = [f"# {line}" for line in header.splitlines()], [], [f"{stem}.obj", f"{stem}.mtl"]
    obj.append(f"mtllib {stem}.mtl")
    base = 0
    for item in objects:
        texture = f"textures/{item.color_texture.name}"
        shutil.copyfile(item.color_texture, folder / texture)
        written.append(texture)
        mtl += [f"newmtl {item.name}", "Ka 1 1 1", "Kd 1 1 1", "Ks 0 0 0", "d 1", "illum 1", f"map_Kd {texture}", ""]
        normals = vertex_normals(np.asarray(item.vertices, float), item.faces)
        obj += [f"o {item.name}", f"usemtl {item.name}"]
        obj += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in item.vertices]
        obj += [f"vt {u:.6f} {1.0 - v:.6f}" for u, v in item.uvs]  # OBJ's v runs up the image
        obj += [f"vn {x:.5f} {y:.5f} {z:.5f}" for x, y, z in normals]
        corners = np.asarray(item.faces, np.int64) + base + 1
        obj += [f"f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}" for a, b, c in corners]
        base += len(item.vertices)
    files.write_text(folder / f"{stem}.obj", "\n".join(obj) + "\n")
    files.write_text(folder / f"{stem}.mtl", "\n".join(mtl))
    return written


def write_ply(path: Path, cloud: "PointCloud", comment: str) -> None:
    """Binary little-endian PLY: x y z (float64), nx ny nz (float32), red green blue (uchar), views (ushort)."""
    record = np.dtype(
        [
            ("x", "<f8"),
            ("y", "<f8"),
            ("z", "<f8"),
            ("nx", "<f4"),
            ("ny", "<f4"),
            ("nz", "<f4"),
            ("red", "u1"),
            ("green", "u1"),
            ("blue", "u1"),
            ("views", "<u2"),
        ]
    )
    rows = np.zeros(len(cloud), record)
    for k, axis in enumerate("xyz"):
        rows[axis] = cloud.points[:, k]
        rows[f"n{axis}"] = cloud.normals[:, k]
    for k, channel in enumerate(("red", "green", "blue")):
        rows[channel] = cloud.colours[:, k]
    rows["views"] = cloud.views
    ascii_lines = comment.encode("ascii", "backslashreplace").decode("ascii").splitlines()  # PLY headers are ASCII
    header = [
        "ply",
        "format binary_little_endian 1.0",
        *(f"comment {line}" for line in ascii_lines),
        f"element vertex {len(cloud)}",
        "property double x",
        "property double y",
        "property double z",
        "property float nx",
        "property float ny",
        "property float nz",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
        "property ushort views",
        "end_header",
    ]
    files.write_bytes(path, ("\n".join(header) + "\n").encode("ascii") + rows.tobytes())


def write_laz(path: Path, cloud: "PointCloud", metres: bool) -> None:
    """LAZ (LAS 1.4, point format 7: xyz, RGB) at 0.1 mm resolution in metres, else a
    millionth of the cloud's extent; written whole or not at all."""
    header = laspy.LasHeader(point_format=7, version="1.4")
    low = cloud.points.min(0) if len(cloud) else np.zeros(3)
    extent = float(np.ptp(cloud.points, axis=0).max()) if len(cloud) else 1.0
    header.offsets = np.floor(low)
    header.scales = np.full(3, 1e-4 if metres else max(extent, 1e-9) * 1e-6)
    header.generating_software = "Yingzao engine"
    data = laspy.LasData(header)
    data.x, data.y, data.z = cloud.points[:, 0], cloud.points[:, 1], cloud.points[:, 2]
    rgb = cloud.colours.astype(np.uint16) * 257  # 8-bit to LAS's 16-bit colour
    data.red, data.green, data.blue = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    temporary = path.with_name(f".{path.name}.tmp.laz")
    try:
        data.write(str(temporary), do_compress=True)
        temporary.replace(path)
    finally:
        temporary.unlink(missing_ok=True)
