"""Reading the point clouds of a result package (numpy only: the add-on reads them in
Blender's Python): the dense cloud's binary PLY that ``engine.extract.exchange.write_ply``
writes, and the sparse points of the COLMAP text model (``points3D.txt``).
"""

from pathlib import Path

import numpy as np


def read_ply_points(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(points [N, 3] float64, colours [N, 3] uint8) of a cloud ``engine.extract.exchange.write_ply`` wrote
    (numpy only: the add-on reads it in Blender's Python). ValueError naming the file."""
    raw = Path(path).read_bytes()
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply\n") or end < 0:
        raise ValueError(f"{path} is not a PLY file")
    lines = raw[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        raise ValueError(f"{path}: not a binary little-endian PLY as Yingzao writes them")
    kinds = {"double": "<f8", "float": "<f4", "uchar": "u1", "ushort": "<u2", "int": "<i4", "uint": "<u4"}
    fields, count = [], 0
    for line in lines:
        words = line.split()
        if words[:2] == ["element", "vertex"]:
            count = int(words[2])
        elif words[:1] == ["property"] and len(words) == 3 and words[1] in kinds:
            fields.append((words[2], kinds[words[1]]))
    rows = np.frombuffer(raw, np.dtype(fields), count, end + len(b"end_header\n"))
    try:
        points = np.stack([rows["x"], rows["y"], rows["z"]], 1).astype(float)
        colours = np.stack([rows["red"], rows["green"], rows["blue"]], 1).astype(np.uint8)
    except (KeyError, ValueError) as exc:
        raise ValueError(f"{path}: a point cloud without {exc}") from None
    return points, colours


def read_colmap_points(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(points [N, 3], colours [N, 3] uint8) of a COLMAP ``points3D.txt``."""
    points, colours = [], []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        words = line.split()
        points.append([float(v) for v in words[1:4]])
        colours.append([int(v) for v in words[4:7]])
    return np.asarray(points, float).reshape(-1, 3), np.asarray(colours, np.uint8).reshape(-1, 3)
