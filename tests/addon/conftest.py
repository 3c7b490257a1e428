"""Add-on tests: the real bpy module, the built extension zip, the real engine process.

The extension is built with Blender's own tool and installed with
``bpy.ops.extensions.package_install_files`` into a throw-away user folder
(BLENDER_USER_RESOURCES, set before bpy is imported), so what is tested is what
ships: the package ``bl_ext.user_default.yingzao``. The engine runs with the engine
environment's interpreter (YINGZAO_ENGINE_PYTHON, default ``.venv-engine``).
"""

import importlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
USER_RESOURCES = Path(tempfile.mkdtemp(prefix="yingzao-blender-user-"))
os.environ["BLENDER_USER_RESOURCES"] = str(USER_RESOURCES)

import bpy  # noqa: E402  (must come after BLENDER_USER_RESOURCES is set)

PACKAGE = "bl_ext.user_default.yingzao"
FOUNTAIN = REPO.parent / "shared" / "data" / "strecha" / "fountain-P11" / "images"
BLENDER_EXT = Path(bpy.utils.system_resource("SCRIPTS")) / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"


def engine_python() -> Path:
    return Path(os.environ.get("YINGZAO_ENGINE_PYTHON", REPO / ".venv-engine" / "bin" / "python"))


def build_zip(out_dir: Path) -> Path:
    """Build the extension zip from the checkout with Blender's extension tool."""
    manifest = (REPO / "blender_manifest.toml").read_text()
    version = next(line.split('"')[1] for line in manifest.splitlines() if line.startswith("version ="))
    target = out_dir / f"yingzao-{version}.zip"
    subprocess.run(
        [sys.executable, str(BLENDER_EXT), "build", "--source-dir", str(REPO), "--output-filepath", str(target)],
        check=True,
        capture_output=True,
        text=True,
    )
    return target


@pytest.fixture(scope="session")
def extension_zip(tmp_path_factory) -> Path:
    return build_zip(tmp_path_factory.mktemp("dist"))


@pytest.fixture(scope="session")
def addon(extension_zip):
    """The installed and enabled extension; returns its ``addon`` subpackage."""
    python = engine_python()
    if not python.is_file():
        pytest.skip(f"engine environment not found at {python}; run `make env-engine` (make test does)")
    result = bpy.ops.extensions.package_install_files(
        filepath=str(extension_zip), repo="user_default", enable_on_install=True
    )
    assert result == {"FINISHED"}
    module = importlib.import_module(PACKAGE + ".addon")
    configure(module)
    yield module
    module.engine_client.shutdown()


def configure(module) -> None:
    prefs = module.extension.preferences()
    prefs.engine_python = str(engine_python())
    prefs.cancel_grace_s = 5.0


@pytest.fixture
def state(addon, tmp_path):
    """A clean ``scene.yingzao`` with a job folder of its own."""
    addon.engine_client.shutdown()
    scene_state = bpy.context.scene.yingzao
    scene_state.photo_sets.clear()
    scene_state.messages.clear()
    scene_state.status = "IDLE"
    scene_state.run_until = "all"
    scene_state.preset = "draft"
    scene_state.scale_source = "NONE"
    scene_state.control_points = ""
    scene_state.control_crs = ""
    scene_state.job_dir = str(tmp_path / "job")
    scene_state.job_dir_used = ""
    scene_state.engine_options = ""
    scene_state.error_code = scene_state.error_message = scene_state.error_hint = ""
    yield scene_state
    addon.engine_client.shutdown()


def drain_until(addon, predicate, timeout: float = 120.0, on_drain=None) -> float:
    """Call the add-on's drain() as the timer would until ``predicate()``; returns seconds."""
    start = time.monotonic()
    while time.monotonic() - start < timeout:
        addon.engine_client.drain()
        if on_drain is not None:
            on_drain()
        if predicate():
            return time.monotonic() - start
        time.sleep(0.02)
    raise AssertionError(f"condition not reached in {timeout} s; scene state: {describe(bpy.context.scene.yingzao)}")


def describe(state) -> str:
    return (
        f"status={state.status} stage={state.stage} {state.done}/{state.total} "
        f"error={state.error_code}: {state.error_message} messages={[m.text for m in state.messages]}"
    )


def make_photos(folder: Path, count: int, width: int = 640, height: int = 480) -> Path:
    """Photos made by the engine interpreter (Blender's side has no OpenCV)."""
    subprocess.run(
        [str(engine_python()), "-m", "tests.photos", str(folder), str(count), str(width), str(height)],
        cwd=REPO,
        check=True,
    )
    return folder


@pytest.fixture(scope="session")
def slow_set(tmp_path_factory) -> Path:
    return make_photos(tmp_path_factory.mktemp("slow") / "many", 40, 1600, 1200)


def render_sample(out: Path, scene: str, *, photos=3, size=(160, 120), samples=1, seed=0, markers=0.0) -> dict:
    """A sample photo set rendered by tools/samples.py in a Blender process of its own."""
    subprocess.run(
        [
            sys.executable,
            str(REPO / "tools" / "samples.py"),
            "--scene",
            scene,
            "--out",
            str(out),
            "--photos",
            str(photos),
            "--size",
            f"{size[0]}x{size[1]}",
            "--samples",
            str(samples),
            "--seed",
            str(seed),
            "--marker-size-m",
            str(markers),
        ],
        check=True,
        capture_output=True,
    )
    return json.loads((out / "manifest.json").read_text())


@pytest.fixture(scope="session")
def bracket_sample(tmp_path_factory) -> Path:
    """The default bracket sample, 24 photos of 400 x 300 (read-only): SfM places all of them."""
    out = tmp_path_factory.mktemp("bracket") / "set"
    render_sample(out, "bracket", photos=24, size=(400, 300), samples=8)
    return out


@pytest.fixture(scope="session")
def bracket_photos(bracket_sample) -> Path:
    return bracket_sample / "images"


@pytest.fixture
def fountain() -> Path:
    if not FOUNTAIN.is_dir():
        pytest.skip(f"real data not found: {FOUNTAIN} (../shared/data is absent on this machine)")
    return FOUNTAIN


def edit_mode(obj):
    """Edit Mode on ``obj`` alone (active, the only object selected); its bmesh."""
    import bmesh

    for other in bpy.context.scene.objects:
        other.select_set(False)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    bpy.ops.object.mode_set(mode="EDIT")
    return bmesh.from_edit_mesh(obj.data)
