"""The shipped add-on in a headless Blender (the bpy module), for the demo and benchmarks.

``load_addon(user_dir)`` builds the extension zip from the checkout with Blender's own
tool, installs it into ``user_dir`` (BLENDER_USER_RESOURCES, so the user's own Blender
is untouched) and enables it: what runs is what ships, ``bl_ext.user_default.yingzao``.
Call :func:`prepare` before ``import bpy``.
"""

import importlib
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "bl_ext.user_default.yingzao"


def prepare(user_dir: Path) -> None:
    """Point Blender's user folder at ``user_dir``; must run before bpy is imported."""
    if "bpy" in sys.modules:
        raise RuntimeError("prepare() must run before bpy is imported")
    Path(user_dir).mkdir(parents=True, exist_ok=True)
    os.environ["BLENDER_USER_RESOURCES"] = str(Path(user_dir).resolve())


def build_zip(out_dir: Path) -> Path:
    import bpy

    tool = Path(bpy.utils.system_resource("SCRIPTS")) / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"
    version = next(
        line.split('"')[1]
        for line in (ROOT / "blender_manifest.toml").read_text().splitlines()
        if line.startswith("version =")
    )
    target = Path(out_dir) / f"yingzao-{version}.zip"
    target.parent.mkdir(parents=True, exist_ok=True)
    subprocess.run(
        [sys.executable, str(tool), "build", "--source-dir", str(ROOT), "--output-filepath", str(target)],
        check=True,
        capture_output=True,
        text=True,
    )
    return target


def load_addon(user_dir: Path, engine_python: Path | None = None):
    """Install and enable the extension; returns its ``addon`` subpackage."""
    import bpy

    zip_path = build_zip(Path(user_dir) / "dist")
    result = bpy.ops.extensions.package_install_files(
        filepath=str(zip_path), repo="user_default", enable_on_install=True
    )
    if result != {"FINISHED"}:
        raise RuntimeError(f"installing {zip_path} failed: {result}")
    module = importlib.import_module(PACKAGE + ".addon")
    if engine_python is not None:
        module.extension.preferences().engine_python = str(engine_python)
    return module
