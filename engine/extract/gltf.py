"""glTF 2.0 binary (.glb) files of one textured mesh each: written here, read back by
the tests and by the add-on's importer (which has no glTF library of its own to rely on).

The package's frame is z-up (Blender's); glTF is y-up, so positions and normals are
written as (x, z, -y) and read back the other way. UVs follow glTF: (0, 0) is the
texture image's top-left corner. Node ``extras`` carry the object's label and metrics.
"""

import json
import os
import struct
import tempfile
from pathlib import Path
from typing import Any, Optional

import numpy as np

GLB_MAGIC = 0x46546C67  # "glTF"
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942
FLOAT, UINT32 = 5126, 5125
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963
Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals [V, 3]."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    n = np.cross(b - a, c - a)
    normals = np.zeros_like(vertices)
    for i in range(3):
        np.add.at(normals, faces[:, i], n)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return normals / np.where(length > 0, length, 1.0)


def write_glb(path: Path, name: str, vertices: np.ndarray, faces: np.ndarray, uvs: Optional[np.ndarray] = None,
              texture_uri: Optional[str] = None, extras: Optional[dict[str, Any]] = None,
              colour: tuple[float, float, float] = (0.8, 0.8, 0.8), roughness: float = 0.85) -> None:
    """One mesh (z-up ``vertices`` [V, 3], ``faces`` [F, 3], optional ``uvs`` [V, 2]) with
    a material whose base colour is ``texture_uri`` (relative to the .glb) or ``colour``."""
    positions = (np.asarray(vertices, float) @ Z_UP_TO_Y_UP.T).astype(np.float32)
    normals = (vertex_normals(np.asarray(vertices, float), faces) @ Z_UP_TO_Y_UP.T).astype(np.float32)
    indices = np.asarray(faces, np.uint32).reshape(-1)
    blobs: list[bytes] = []
    views: list[dict] = []
    accessors: list[dict] = []

    def add(array: np.ndarray, kind: str, component: int, target: int, bounds: bool = False) -> int:
        offset = sum(len(b) for b in blobs)
        data = array.tobytes()
        blobs.append(data + b"\0" * (-len(data) % 4))
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(data), "target": target})
        accessor = {"bufferView": len(views) - 1, "componentType": component, "count": int(len(array)),
                    "type": kind}
        if bounds:
            accessor["min"] = [float(v) for v in array.min(0)]
            accessor["max"] = [float(v) for v in array.max(0)]
        accessors.append(accessor)
        return len(accessors) - 1

    attributes = {"POSITION": add(positions, "VEC3", FLOAT, ARRAY_BUFFER, bounds=True),
                  "NORMAL": add(normals, "VEC3", FLOAT, ARRAY_BUFFER)}
    if uvs is not None:
        attributes["TEXCOORD_0"] = add(np.asarray(uvs, np.float32), "VEC2", FLOAT, ARRAY_BUFFER)
    index_accessor = add(indices, "SCALAR", UINT32, ELEMENT_ARRAY_BUFFER)
    material: dict[str, Any] = {"name": name, "doubleSided": False,
                                "pbrMetallicRoughness": {"metallicFactor": 0.0, "roughnessFactor": roughness}}
    document: dict[str, Any] = {
        "asset": {"version": "2.0", "generator": "Yingzao engine"},
        "scene": 0, "scenes": [{"nodes": [0]}],
        "nodes": [{"name": name, "mesh": 0, "extras": extras or {}}],
        "meshes": [{"name": name, "primitives": [{"attributes": attributes, "indices": index_accessor,
                                                  "material": 0, "mode": 4}]}],
        "materials": [material],
        "accessors": accessors, "bufferViews": views,
        "buffers": [{"byteLength": sum(len(b) for b in blobs)}],
    }
    if texture_uri is not None:
        material["pbrMetallicRoughness"]["baseColorTexture"] = {"index": 0, "texCoord": 0}
        document["textures"] = [{"source": 0, "sampler": 0}]
        document["images"] = [{"uri": texture_uri, "mimeType": "image/png"}]
        document["samplers"] = [{"magFilter": 9729, "minFilter": 9987, "wrapS": 33071, "wrapT": 33071}]
    else:
        material["pbrMetallicRoughness"]["baseColorFactor"] = [*colour, 1.0]
    text = json.dumps(document, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 4)
    binary = b"".join(blobs)
    total = 12 + 8 + len(text) + 8 + len(binary)
    _write_whole(Path(path), [struct.pack("<III", GLB_MAGIC, 2, total),
                              struct.pack("<II", len(text), CHUNK_JSON) + text,
                              struct.pack("<II", len(binary), CHUNK_BIN) + binary])


def _write_whole(path: Path, chunks: list[bytes]) -> None:
    """Whole or absent: a uniquely named temporary beside ``path``, renamed over it (as
    engine/files.py does; this module stays standalone, standard library and numpy)."""
    fd, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as stream:
            for chunk in chunks:
                stream.write(chunk)
        os.replace(temporary, path)
    except BaseException:
        if os.path.exists(temporary):
            os.unlink(temporary)
        raise


def read_glb(path: Path) -> dict[str, Any]:
    """The first mesh of a .glb written by ``write_glb``: vertices (z-up), faces, uvs,
    normals, texture uri, node name and extras. ValueError naming the file otherwise."""
    raw = Path(path).read_bytes()
    if len(raw) < 20 or struct.unpack_from("<I", raw, 0)[0] != GLB_MAGIC:
        raise ValueError(f"{path} is not a glTF binary (.glb) file")
    length, kind = struct.unpack_from("<II", raw, 12)
    if kind != CHUNK_JSON:
        raise ValueError(f"{path}: the first chunk is not glTF JSON")
    document = json.loads(raw[20:20 + length])
    offset = 20 + length
    binary = b""
    if offset + 8 <= len(raw):
        bin_length, bin_kind = struct.unpack_from("<II", raw, offset)
        if bin_kind == CHUNK_BIN:
            binary = raw[offset + 8:offset + 8 + bin_length]

    def accessor(index: int) -> np.ndarray:
        spec = document["accessors"][index]
        view = document["bufferViews"][spec["bufferView"]]
        dtype = {FLOAT: np.float32, UINT32: np.uint32}[spec["componentType"]]
        width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3}[spec["type"]]
        start = view.get("byteOffset", 0) + spec.get("byteOffset", 0)
        data = np.frombuffer(binary, dtype, spec["count"] * width, start)
        return data.reshape(spec["count"], width) if width > 1 else data

    try:
        node = document["nodes"][0]
        primitive = document["meshes"][node["mesh"]]["primitives"][0]
        attributes = primitive["attributes"]
        y_up_to_z_up = Z_UP_TO_Y_UP.T
        result: dict[str, Any] = {
            "name": node.get("name", ""), "extras": node.get("extras", {}),
            "vertices": accessor(attributes["POSITION"]).astype(float) @ y_up_to_z_up.T,
            "normals": accessor(attributes["NORMAL"]).astype(float) @ y_up_to_z_up.T if "NORMAL" in attributes
            else None,
            "uvs": accessor(attributes["TEXCOORD_0"]).astype(float) if "TEXCOORD_0" in attributes else None,
            "faces": accessor(primitive["indices"]).astype(np.int64).reshape(-1, 3),
            "texture": None,
        }
        material = document["materials"][primitive["material"]]
        texture = material.get("pbrMetallicRoughness", {}).get("baseColorTexture")
        if texture is not None:
            image = document["images"][document["textures"][texture["index"]]["source"]]
            result["texture"] = image.get("uri")
    except (KeyError, IndexError, ValueError) as exc:
        raise ValueError(f"{path}: not a mesh as Yingzao writes them ({exc})") from None
    return result
