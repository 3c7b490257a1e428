"""The engine environment: a venv in the extension's user folder, made, checked, repaired
and removed from the preferences.

"Set up engine" runs, one after the other, ``<Blender's Python> -m venv ENV``, ``pip
install torch`` from PyTorch's index for the build the user chose (CPU, or CUDA 12.8 for
an NVIDIA GPU) and ``pip install -r engine/requirements.txt``, each a :class:`ManagedProcess`
child, so Blender stays responsive; :func:`drain` (timer, or tests) turns their output
into the preferences' status line and progress, and repaints them. When every step has
succeeded it writes ``ENV/yingzao-environment.json``: the hash of the requirements it
installed, the torch build and the time. Before a run, :func:`environment_problem` compares
that hash with this release's requirements, so an environment from another release is
named before the engine fails on an import (**Repair** installs the requirements again
into it; **Remove** deletes it).
"""

import functools
import hashlib
import json
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import bpy

from ..engine.core import portable
from .extension import ADDON_PACKAGE, EXTENSION_ROOT, preferences, tag_redraw
from .process import ManagedProcess, child_environment

RECORD = "yingzao-environment.json"
RAY_REQUIREMENTS = "requirements-ray.txt"  # optional, beside requirements.txt: the engine's --workers N on Ray
TORCH = "torch==2.13.0"
# (label, PyTorch's wheel index, what it costs): the CPU figures measured on Linux x86-64
# (.venv-engine: 1.5 GB installed, torch 754 MB of it); the CUDA wheels bring NVIDIA's
# libraries (cuDNN, cuBLAS, ...), PyTorch's own published sizes, not measured here.
TORCH_BUILDS = {
    "CPU": ("CPU only", "https://download.pytorch.org/whl/cpu", "about 0.6 GB to download, 1.5 GB on disk"),
    "CUDA": (
        "NVIDIA GPU (CUDA 12.8)",
        "https://download.pytorch.org/whl/cu128",
        "about 3 GB to download, 6 GB on disk",
    ),
}
OFFLINE_MESSAGE = (
    "Online access is off (Preferences > System > Network). Set up engine downloads the engine's "
    "packages (about 0.6 GB for CPU, 3 GB for CUDA): allow online access, or set 'Engine Python' to an "
    "interpreter that already has engine/requirements.txt installed"
)


def managed_env_dir() -> Path:
    """The engine environment that "Set up engine" creates, in the extension's user folder."""
    return Path(bpy.utils.extension_path_user(ADDON_PACKAGE, path="engine-env", create=False))


def env_python(env_dir: Path) -> Path:
    return portable.venv_python(env_dir)


def requirements_file() -> Path:
    return EXTENSION_ROOT / "engine" / "requirements.txt"


def requirements_hash(requirements: Path) -> str:
    """SHA-256 of the requirements' lines that name a package (comments and blanks do not count);
    read again only when the file changes (the preferences ask on every redraw)."""
    stat = Path(requirements).stat()
    return _hash_of(Path(requirements), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=8)
def _hash_of(requirements: Path, _mtime_ns: int, _size: int) -> str:
    lines = [line.split("#", 1)[0].strip() for line in requirements.read_text(encoding="utf-8").splitlines()]
    return hashlib.sha256("\n".join(sorted(line for line in lines if line)).encode("utf-8")).hexdigest()


def read_record(env_dir: Path) -> dict | None:
    try:
        record = json.loads((env_dir / RECORD).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) else None


def environment_problem(env_dir: Path, requirements: Path | None = None) -> str | None:
    """Why the set-up's environment at ``env_dir`` cannot run this release's engine, or None."""
    requirements = requirements or requirements_file()
    if not env_python(env_dir).is_file():
        return (
            f"The engine is not set up ({env_python(env_dir)} does not exist). Open Preferences > Add-ons > "
            "Yingzao and press 'Set up engine'"
        )
    record = read_record(env_dir)
    if record is None:
        return (
            f"The engine environment {env_dir} has no record of a finished set-up (it was interrupted, or "
            "made by another release): press 'Repair' in Preferences > Add-ons > Yingzao"
        )
    if record.get("requirements_sha256") != requirements_hash(requirements):
        return (
            f"The engine environment {env_dir} was set up for other packages than this release of Yingzao "
            "needs: press 'Repair' in Preferences > Add-ons > Yingzao (it installs what changed)"
        )
    return None


@dataclass
class Setup:
    steps: list  # argv lists still to run
    env_dir: Path
    log_path: Path
    requirements: Path
    torch_build: str
    process: ManagedProcess | None = None
    step_index: int = 0
    total_steps: int = 0
    finished: bool = False
    returncode: int | None = None
    packages: int = 0  # packages pip has collected so far
    lines: list = field(default_factory=list)


_setup: Setup | None = None


def setup_steps(
    env_dir: Path,
    requirements: Path,
    torch_build: str | None = "CPU",
    *,
    create: bool = True,
    base_python: str | None = None,
    ray: bool = False,
) -> list[list[str]]:
    """The commands of a set-up (``create``: the venv too; ``torch_build`` None: no torch step;
    ``ray``: the optional ``requirements-ray.txt`` beside the requirements too, for Workers over 1)."""
    python = str(env_python(env_dir))
    pip = [python, "-m", "pip", "install", "--progress-bar", "off", "--disable-pip-version-check"]
    steps = [[base_python or sys.executable, "-m", "venv", str(env_dir)]] if create else []
    if torch_build is not None:
        steps.append([*pip, TORCH, "--index-url", TORCH_BUILDS[torch_build][1]])
    steps.append([*pip, "-r", str(requirements)])
    if ray:
        steps.append([*pip, "-r", str(Path(requirements).parent / RAY_REQUIREMENTS)])
    return steps


def start(
    env_dir: Path | None = None,
    requirements: Path | None = None,
    torch_build: str | None = "CPU",
    *,
    repair: bool = False,
    ray: bool = False,
) -> Setup:
    """Start creating (or, ``repair``, re-installing into) the engine environment; online
    access must have been checked. ``torch_build`` None leaves torch to the requirements."""
    global _setup
    if is_running():
        raise RuntimeError("the engine set-up is already running")
    env_dir = env_dir or managed_env_dir()
    requirements = requirements or requirements_file()
    env_dir.parent.mkdir(parents=True, exist_ok=True)
    create = not (repair and env_python(env_dir).is_file())
    steps = setup_steps(env_dir, requirements, torch_build, create=create, ray=ray)
    if env_dir.is_dir():
        (env_dir / RECORD).unlink(missing_ok=True)  # a record only once every step has succeeded
    _setup = Setup(
        steps=steps,
        env_dir=env_dir,
        log_path=env_dir.parent / "engine-setup.log",
        requirements=requirements,
        torch_build=torch_build or "requirements",
        total_steps=len(steps),
    )
    _next_step(_setup)
    if not bpy.app.timers.is_registered(_timer):
        bpy.app.timers.register(_timer, first_interval=0.2, persistent=True)
    _report(f"{'Repairing' if repair else 'Setting up'} the engine in {env_dir}", 0.0)
    return _setup


def remove(env_dir: Path | None = None) -> str:
    """Delete the set-up's environment (never while it is being set up); what was done."""
    env_dir = env_dir or managed_env_dir()
    if is_running():
        raise RuntimeError("the engine set-up is running; cancel it first")
    if not env_dir.exists():
        return f"No engine environment at {env_dir}"
    shutil.rmtree(env_dir)
    _report(f"Removed the engine environment {env_dir}", 0.0)
    return f"Removed {env_dir}"


def is_running() -> bool:
    return _setup is not None and not _setup.finished


def current() -> Setup | None:
    return _setup


def _next_step(setup: Setup) -> None:
    argv = setup.steps.pop(0)
    setup.step_index += 1
    setup.process = ManagedProcess(argv, cwd=setup.env_dir.parent, env=child_environment(), log_path=setup.log_path)


def drain() -> float | None:
    """Advance the set-up; returns the next interval, or None when it has ended."""
    setup = _setup
    if setup is None or setup.finished or setup.process is None:
        return None
    for kind, value in setup.process.poll():
        if kind == "line":
            _progress_line(setup, str(value).strip())
            continue
        code = int(value)
        if code != 0:
            setup.finished, setup.returncode = True, code
            _report(
                f"Engine set-up failed at step {setup.step_index} of {setup.total_steps} (exit code {code}); "
                f"see {setup.log_path}",
                0.0,
            )
            return None
        if setup.steps:
            _next_step(setup)
        else:
            _finish(setup)
            return None
    return 0.2


def _progress_line(setup: Setup, text: str) -> None:
    if not text:
        return
    setup.lines.append(text)
    if text.startswith("Collecting "):
        setup.packages += 1
    done = (setup.step_index - 1) / setup.total_steps
    _report(f"Step {setup.step_index}/{setup.total_steps} ({setup.packages} packages): {text[:110]}", done)


def _finish(setup: Setup) -> None:
    record = {
        "requirements_sha256": requirements_hash(setup.requirements),
        "torch": setup.torch_build,
        "installed": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "python": str(env_python(setup.env_dir)),
    }
    (setup.env_dir / RECORD).write_text(json.dumps(record, indent=2), encoding="utf-8")
    setup.finished, setup.returncode = True, 0
    _report(f"Engine ready: {env_python(setup.env_dir)}", 1.0)


def cancel() -> None:
    if is_running() and _setup.process is not None:
        _setup.process.stop(2.0)
        _setup.finished, _setup.returncode = True, -1
        _report("Engine set-up cancelled; press Set up engine or Repair to try again", 0.0)


def _report(text: str, progress: float) -> None:
    prefs = preferences()
    if prefs is not None:
        prefs.setup_status = text
        prefs.setup_progress = progress
    tag_redraw("PREFERENCES")


def _timer() -> float | None:
    try:
        return drain()
    except Exception as exc:
        _report(f"Engine set-up stopped: {exc!r}", 0.0)
        return None
