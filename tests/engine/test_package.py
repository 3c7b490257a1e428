"""Boundaries of the engine package: what importing it loads, and version agreement."""

import json
import subprocess
import sys
import tomllib

from conftest import REPO

import engine


def _modules_after(code: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", f"{code}\nimport sys, json; print(json.dumps(sorted(sys.modules)))"],
                         cwd=REPO, capture_output=True, text=True, check=True)
    return set(json.loads(out.stdout))


def test_engine_never_loads_bpy():
    loaded = _modules_after("import engine, engine.cli, engine.runner, engine.stages, engine.stages.ingest")
    assert "bpy" not in loaded and "addon" not in loaded


def test_the_protocol_module_is_standard_library_only():
    # The add-on imports engine.protocol inside Blender, where none of these exist.
    loaded = _modules_after("import engine.protocol")
    assert not loaded & {"numpy", "torch", "cv2", "PIL", "pycolmap"}


def test_manifest_version_matches_the_engine():
    manifest = tomllib.loads((REPO / "blender_manifest.toml").read_text())
    assert manifest["version"] == engine.__version__
    assert manifest["id"] == "yingzao" and manifest["license"] == ["SPDX:GPL-3.0-or-later"]
    assert "files" in manifest["permissions"]


def test_requirements_pin_the_cpu_torch_and_numpy_2():
    lines = (REPO / "engine" / "requirements.txt").read_text().splitlines()
    pins = [line for line in lines if line and not line.startswith("#")]
    assert "torch==2.13.0" in pins and "pycolmap==4.2.1" in pins
    assert any(line.startswith(("numpy>=2", "numpy==2.")) for line in pins)
