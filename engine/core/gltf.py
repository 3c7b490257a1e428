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
from dataclasses import dataclass, field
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


@dataclass
class GltfMesh:
    """One node of a .glb: a z-up mesh with its material's base colour, a texture or a flat colour."""

    name: str
    vertices: np.ndarray  # [V, 3] z-up
    faces: np.ndarray  # [F, 3]
    uvs: Optional[np.ndarray] = None  # [V, 2], glTF's: (0, 0) is the image's top-left corner
    texture_uri: Optional[str] = None  # an image beside the file (relative to the .glb) ...
    texture_png: Optional[bytes] = None  # ... or a PNG carried inside it
    extras: dict[str, Any] = field(default_factory=dict)
    colour: tuple[float, float, float] = (0.8, 0.8, 0.8)
    roughness: float = 0.85


def write_glb(
    path: Path,
    name: str,
    vertices: np.ndarray,
    faces: np.ndarray,
    uvs: Optional[np.ndarray] = None,
    texture_uri: Optional[str] = None,
    extras: Optional[dict[str, Any]] = None,
    colour: tuple[float, float, float] = (0.8, 0.8, 0.8),
    roughness: float = 0.85,
) -> None:
    """One mesh (z-up ``vertices`` [V, 3], ``faces`` [F, 3], optional ``uvs`` [V, 2]) with
    a material whose base colour is ``texture_uri`` (relative to the .glb) or ``colour``."""
    write_scene_glb(path, [GltfMesh(name, vertices, faces, uvs, texture_uri, None, extras or {}, colour, roughness)])


def write_scene_glb(path: Path, meshes: list[GltfMesh], scene_name: str = "", extras: Optional[dict] = None) -> None:
    """Every mesh as a node of one scene in one .glb; a mesh's ``texture_png`` is embedded,
    so a scene whose meshes all carry theirs is one self-contained file."""
    builder = _GlbBuilder()
    for mesh in meshes:
        builder.add_mesh(mesh)
    text, binary = builder.chunks(scene_name, extras or {})
    total = 12 + 8 + len(text) + 8 + len(binary)
    _write_whole(
        Path(path),
        [
            struct.pack("<III", GLB_MAGIC, 2, total),
            struct.pack("<II", len(text), CHUNK_JSON) + text,
            struct.pack("<II", len(binary), CHUNK_BIN) + binary,
        ],
    )


class _GlbBuilder:
    """The JSON document and the binary chunk of a .glb, one mesh at a time."""

    def __init__(self) -> None:
        self.blobs: list[bytes] = []
        self.doc: dict[str, Any] = {
            "asset": {"version": "2.0", "generator": "Yingzao engine"},
            "scene": 0,
            "nodes": [],
            "meshes": [],
            "materials": [],
            "textures": [],
            "images": [],
            "accessors": [],
            "bufferViews": [],
        }

    def view(self, data: bytes, target: Optional[int]) -> int:
        view = {"buffer": 0, "byteOffset": sum(len(b) for b in self.blobs), "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        self.blobs.append(data + b"\0" * (-len(data) % 4))
        self.doc["bufferViews"].append(view)
        return len(self.doc["bufferViews"]) - 1

    def accessor(self, array: np.ndarray, kind: str, component: int, target: int, bounds: bool = False) -> int:
        accessor = {
            "bufferView": self.view(array.tobytes(), target),
            "componentType": component,
            "count": int(len(array)),
            "type": kind,
        }
        if bounds:
            accessor["min"] = [float(v) for v in array.min(0)]
            accessor["max"] = [float(v) for v in array.max(0)]
        self.doc["accessors"].append(accessor)
        return len(self.doc["accessors"]) - 1

    def add_mesh(self, mesh: GltfMesh) -> None:
        vertices = np.asarray(mesh.vertices, float)
        attributes = {
            "POSITION": self.accessor(
                (vertices @ Z_UP_TO_Y_UP.T).astype(np.float32), "VEC3", FLOAT, ARRAY_BUFFER, bounds=True
            ),
            "NORMAL": self.accessor(
                (vertex_normals(vertices, mesh.faces) @ Z_UP_TO_Y_UP.T).astype(np.float32), "VEC3", FLOAT, ARRAY_BUFFER
            ),
        }
        if mesh.uvs is not None:
            attributes["TEXCOORD_0"] = self.accessor(np.asarray(mesh.uvs, np.float32), "VEC2", FLOAT, ARRAY_BUFFER)
        indices = self.accessor(np.asarray(mesh.faces, np.uint32).reshape(-1), "SCALAR", UINT32, ELEMENT_ARRAY_BUFFER)
        pbr: dict[str, Any] = {"metallicFactor": 0.0, "roughnessFactor": mesh.roughness}
        if mesh.texture_uri is not None or mesh.texture_png is not None:
            image: dict[str, Any] = {"name": mesh.name, "mimeType": "image/png"}
            if mesh.texture_png is not None:
                image["bufferView"] = self.view(mesh.texture_png, None)
            else:
                image["uri"] = mesh.texture_uri
            self.doc["images"].append(image)
            self.doc["textures"].append({"source": len(self.doc["images"]) - 1, "sampler": 0})
            pbr["baseColorTexture"] = {"index": len(self.doc["textures"]) - 1, "texCoord": 0}
        else:
            pbr["baseColorFactor"] = [*mesh.colour, 1.0]
        n = len(self.doc["meshes"])
        self.doc["materials"].append({"name": mesh.name, "doubleSided": False, "pbrMetallicRoughness": pbr})
        self.doc["meshes"].append(
            {
                "name": mesh.name,
                "primitives": [{"attributes": attributes, "indices": indices, "material": n, "mode": 4}],
            }
        )
        self.doc["nodes"].append({"name": mesh.name, "mesh": n, "extras": mesh.extras})

    def chunks(self, scene_name: str, extras: dict[str, Any]) -> tuple[bytes, bytes]:
        """(the JSON chunk, the binary chunk), each padded to 4 bytes."""
        doc = dict(self.doc)
        doc["scenes"] = [{"name": scene_name, "nodes": list(range(len(doc["nodes"]))), "extras": extras}]
        if doc["textures"]:
            doc["samplers"] = [{"magFilter": 9729, "minFilter": 9987, "wrapS": 33071, "wrapT": 33071}]
        else:
            del doc["textures"], doc["images"]
        doc["buffers"] = [{"byteLength": sum(len(b) for b in self.blobs)}]
        text = json.dumps(doc, separators=(",", ":")).encode("utf-8")
        return text + b" " * (-len(text) % 4), b"".join(self.blobs)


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
    document = json.loads(raw[20 : 20 + length])
    offset = 20 + length
    binary = b""
    if offset + 8 <= len(raw):
        bin_length, bin_kind = struct.unpack_from("<II", raw, offset)
        if bin_kind == CHUNK_BIN:
            binary = raw[offset + 8 : offset + 8 + bin_length]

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
            "name": node.get("name", ""),
            "extras": node.get("extras", {}),
            "vertices": accessor(attributes["POSITION"]).astype(float) @ y_up_to_z_up.T,
            "normals": accessor(attributes["NORMAL"]).astype(float) @ y_up_to_z_up.T
            if "NORMAL" in attributes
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
