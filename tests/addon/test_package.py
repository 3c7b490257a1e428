"""The extension package: what the zip holds, what Blender loads, and what it does not."""

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import bpy
from conftest import BLENDER_EXT, PACKAGE, REPO


def test_zip_ships_the_engine_and_not_the_tests(extension_zip):
    names = set(zipfile.ZipFile(extension_zip).namelist())
    for required in (
        "blender_manifest.toml",
        "__init__.py",
        "addon/__init__.py",
        "addon/engine_client.py",
        "engine/__init__.py",
        "engine/core/protocol.py",
        "engine/stages/ingest.py",
        "engine/requirements.txt",
        "engine/stages/ipsa.py",
        "engine/weights/ipsa.pt",
        "engine/weights/ipsa.md",
    ):
        assert required in names
    assert not [
        n
        for n in names
        if n.startswith(("tests/", ".venv", "dist/", ".git", "bench/", "engine/bench/", ".mypy_cache", ".ruff_cache"))
        or "__pycache__" in n
        or n.endswith(".partial.pt")
        or Path(n).name.startswith("test_")
    ]


def test_manifest_validates_with_blenders_tool():
    done = subprocess.run([sys.executable, str(BLENDER_EXT), "validate", str(REPO)], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr


def test_installed_as_an_extension(addon):
    assert addon.__name__ == PACKAGE + ".addon"
    assert PACKAGE in bpy.context.preferences.addons
    assert hasattr(bpy.types.Scene, "yingzao")
    for op in ("start", "cancel", "photo_set_add", "photo_set_remove", "setup_engine", "open_job_folder"):
        assert hasattr(bpy.ops.yingzao, op)
    assert "YINGZAO_PT_main" in dir(bpy.types)


def test_blender_side_loads_no_engine_stack(extension_zip, tmp_path):
    # A fresh Blender process: install, enable, and list what got imported.
    script = f"""
import bpy, sys, json
bpy.ops.extensions.package_install_files(filepath={str(extension_zip)!r}, repo="user_default",
                                         enable_on_install=True)
print(json.dumps(sorted(sys.modules)))
"""
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path))
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, check=True)
    loaded = set(json.loads(done.stdout.strip().splitlines()[-1]))
    assert PACKAGE + ".addon.engine_client" in loaded
    assert not loaded & {
        "torch",
        "cv2",
        "pycolmap",
        "PIL",
        "scipy",
        "skimage",
        "trimesh",
        "xatlas",
        "laspy",
        "fast_simplification",
    }
    # only the engine's light core (standard library and numpy, engine/core/): the protocol, the names
    # both sides share, the taxonomy, the result package's and glTF's readers, the drafts' primitives
    # (the deviation map's signed distance), the point-cloud readers and the operating-system layer
    engine_modules = {m.removeprefix(PACKAGE + ".") for m in loaded if m.startswith(PACKAGE + ".engine")}
    assert engine_modules == {
        "engine",
        "engine.core",
        "engine.core.protocol",
        "engine.core.names",
        "engine.core.taxonomy",
        "engine.core.portable",
        "engine.core.gltf",
        "engine.core.package",
        "engine.core.primitives",
        "engine.core.points",
        "engine.core.camera",
    }


def test_the_panel_is_sub_panels_and_every_name_has_its_chinese(addon):
    panels = {
        name: getattr(bpy.types, name)
        for name in (
            "YINGZAO_PT_photo_sets",
            "YINGZAO_PT_options",
            "YINGZAO_PT_result",
            "YINGZAO_PT_log",
            "YINGZAO_PT_advanced",
        )
    }
    assert {cls.bl_parent_id for cls in panels.values()} == {"YINGZAO_PT_main"}
    closed = {name for name, cls in panels.items() if "DEFAULT_CLOSED" in getattr(cls, "bl_options", set())}
    assert closed == {"YINGZAO_PT_log", "YINGZAO_PT_advanced"}
    # Simplified Chinese: every operator's and panel's name (the bpy module has no locales to show them in,
    # so the table is what can be checked here), and every class of the taxonomy
    entries = addon.translations.table()["zh_HANS"]
    labels = {cls.__dict__["bl_label"] for cls in addon.CLASSES if cls.__dict__.get("bl_label")}
    assert labels and [label for label in labels if ("Operator", label) not in entries] == []
    assert [label for label in labels if ("*", label) not in entries] == []
    from importlib import import_module

    taxonomy = import_module(PACKAGE + ".engine.core.taxonomy")
    names = [c.name for c in (*taxonomy.ELEMENTS, *taxonomy.DAMAGES)]
    assert [n for n in names if ("*", n) not in entries] == [] and entries[("*", "Bracket set (dougong)")] == "斗拱"
    assert all(any("\u4e00" <= ch <= "\u9fff" for ch in text) for key, text in entries.items() if key[1] != "PyTorch")
