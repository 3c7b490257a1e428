"""Boundaries of the engine package: what importing it loads, and version agreement."""

import json
import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

from conftest import REPO

import engine


def _modules_after(code: str) -> set[str]:
    out = subprocess.run(
        [sys.executable, "-c", f"{code}\nimport sys, json; print(json.dumps(sorted(sys.modules)))"],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    )
    return set(json.loads(out.stdout))


def test_engine_never_loads_bpy():
    loaded = _modules_after("import engine, engine.cli, engine.runner, engine.stages, engine.stages.ingest")
    assert "bpy" not in loaded and "addon" not in loaded


def test_the_protocol_module_is_standard_library_only():
    # The add-on imports engine.core.protocol inside Blender, where none of these exist.
    loaded = _modules_after("import engine.core.protocol")
    assert not loaded & {"numpy", "torch", "cv2", "PIL", "pycolmap"}


def test_the_engine_starts_with_numpy_alone():
    # the command line, the runner and every stage module load before the engine knows what it runs: the
    # libraries (torch, OpenCV, pycolmap, laspy, ...) come with the stage that runs
    loaded = _modules_after("import engine.cli, engine.runner, engine.stages")
    heavy = {"torch", "cv2", "PIL", "pycolmap", "scipy", "skimage", "trimesh", "xatlas", "laspy", "maxflow", "ray"}
    assert "numpy" in loaded and not loaded & heavy


def test_the_core_loads_no_heavy_package():
    # every module of engine/core/ together: Blender's Python has numpy (< 2) and nothing heavier
    core = sorted(p.stem for p in (REPO / "engine" / "core").glob("*.py") if p.stem != "__init__")
    assert {"camera", "gltf", "package", "primitives", "protocol", "taxonomy"} <= set(core)
    loaded = _modules_after("import " + ", ".join(f"engine.core.{name}" for name in core))
    assert {f"engine.core.{name}" for name in core} <= loaded
    assert not loaded & {"torch", "cv2", "PIL", "pycolmap", "scipy", "skimage", "trimesh", "xatlas", "laspy"}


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


def test_the_engine_builds_as_a_wheel_that_runs_on_its_own(tmp_path):
    """A workstation installs the engine with pip (pyproject.toml): the wheel holds the engine
    and its weights, not the add-on, the tests or the benchmarks, and its command runs."""
    source = tmp_path / "source"
    shutil.copytree(REPO / "engine", source / "engine", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(REPO / "pyproject.toml", source)
    built = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            str(source),
            "-w",
            str(tmp_path / "dist"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert built.returncode == 0, built.stderr[-2000:]
    (wheel,) = (tmp_path / "dist").glob("yingzao_engine-0.1.0-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "engine/weights/ipsa.pt" in names and "engine/cli.py" in names and "engine/requirements.txt" in names
    assert not [n for n in names if n.startswith(("addon/", "tests/", "engine/bench/"))]
    metadata = zipfile.ZipFile(wheel).read("yingzao_engine-0.1.0.dist-info/METADATA").decode()
    pins = [line.split("#")[0].strip() for line in (REPO / "engine" / "requirements.txt").read_text().splitlines()]
    assert {f"Requires-Dist: {p}" for p in pins if p} <= set(metadata.splitlines())
    installed = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(installed), str(wheel)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    script = (installed / "bin" / "yingzao-engine").read_text()
    assert "from engine.cli import main" in script
    run = subprocess.run(
        [
            sys.executable,
            "-c",
            "import engine, sys; print(engine.__file__); from engine.cli import main; sys.exit(main(['--version']))",
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(installed)},
        timeout=120,
    )
    where, version = run.stdout.strip().splitlines()
    assert run.returncode == 0 and version.endswith("0.1.0"), run.stderr[-2000:]
    assert Path(where).is_relative_to(installed)  # the wheel's engine, not the checkout's
