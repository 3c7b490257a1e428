"""The result package's files as Blender reads them: the engine's own .glb files open
with Blender's glTF importer (upright, UVs, the baked texture, extras as custom
properties), and the package check runs in Blender's Python (no torch, numpy < 2)."""

import json

import bpy
import numpy as np
import pytest


def test_engine_glb_opens_in_blender_upright_with_texture_and_extras(addon, tmp_path):
    from bl_ext.user_default.yingzao.engine.core import gltf, package

    # a 2 x 1 m wall standing on the ground (z up), textured by a 4 x 2 image
    vertices = np.array([[0, 0, 0], [2, 0, 0], [2, 0, 1], [0, 0, 1]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uvs = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], float)  # glTF: v = 0 is the image's top row
    (tmp_path / "textures").mkdir()
    (tmp_path / "objects").mkdir()
    image = bpy.data.images.new("wall", 4, 2)
    pixels = np.zeros((2, 4, 4), np.float32)
    pixels[..., 3] = 1.0
    pixels[1, :, 0] = 1.0  # Blender's first row is the bottom: the top row is green, the bottom red
    pixels[0, :, 1] = 1.0
    image.pixels.foreach_set(pixels[::-1].ravel())
    image.filepath_raw = str(tmp_path / "textures" / "wall_01_color.png")
    image.file_format = "PNG"
    image.save()
    bpy.data.images.remove(image)
    gltf.write_glb(
        tmp_path / "objects" / "wall_01.glb",
        "set-wall_01",
        vertices,
        faces,
        uvs,
        texture_uri="../textures/wall_01_color.png",
        extras={"label": "wall", "area": 2.0},
    )
    (tmp_path / "manifest.json").write_text(
        json.dumps(
            {
                "schema": package.SCHEMA,
                "objects": [
                    {
                        "name": "wall_01",
                        "glb": "objects/wall_01.glb",
                        "textures": {"color": "textures/wall_01_color.png"},
                    }
                ],
            }
        )
    )
    assert package.read_manifest(tmp_path)["objects"][0]["name"] == "wall_01"

    before = set(bpy.data.objects)
    assert bpy.ops.import_scene.gltf(filepath=str(tmp_path / "objects" / "wall_01.glb")) == {"FINISHED"}
    (obj,) = [o for o in set(bpy.data.objects) - before if o.type == "MESH"]
    world = np.array([obj.matrix_world @ v.co for v in obj.data.vertices])
    assert world.min(0) == pytest.approx([0, 0, 0], abs=1e-6) and world.max(0) == pytest.approx([2, 0, 1], abs=1e-6)
    assert obj["label"] == "wall" and obj["area"] == pytest.approx(2.0)
    # the texture's top row (green) is on the wall's top edge
    uv = obj.data.uv_layers.active.data
    top = [uv[i].uv[1] for i, loop in enumerate(obj.data.loops) if world[loop.vertex_index][2] > 0.5]
    assert top and all(v == pytest.approx(1.0) for v in top)  # Blender's v = 1: the image's top
    (texture,) = [n for n in obj.active_material.node_tree.nodes if n.type == "TEX_IMAGE"]
    assert tuple(texture.image.size) == (4, 2)
    loaded = np.array(texture.image.pixels[:]).reshape(2, 4, 4)
    assert loaded[1, 0, 1] == pytest.approx(1.0) and loaded[0, 0, 0] == pytest.approx(1.0)  # top green, bottom red
