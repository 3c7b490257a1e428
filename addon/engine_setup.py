"""Creating the engine environment: a venv in the extension's user folder.

"Set up engine" runs, one after the other, ``<Blender's Python> -m venv ENV`` and
``ENV/python -m pip install -r engine/requirements.txt`` as :class:`ManagedProcess`
children, so Blender stays responsive; :func:`drain` (timer, or tests) copies their
last output line into the preferences as progress.
"""

import sys
from dataclasses import dataclass, field
from pathlib import Path

import bpy

from .engine_client import env_python, managed_env_dir
from .extension import EXTENSION_ROOT, preferences
from .process import ManagedProcess, child_environment

OFFLINE_MESSAGE = (
    "Online access is off (Preferences > System > Network). Set up engine downloads the engine's "
    "packages (about 1 GB): allow online access, or set 'Engine Python' to an interpreter that "
    "already has engine/requirements.txt installed"
)


@dataclass
class Setup:
    steps: list  # argv lists still to run
    env_dir: Path
    log_path: Path
    process: ManagedProcess | None = None
    step_index: int = 0
    total_steps: int = 0
    finished: bool = False
    returncode: int | None = None
    lines: list = field(default_factory=list)


_setup: Setup | None = None


def setup_steps(env_dir: Path, requirements: Path, base_python: str | None = None) -> list[list[str]]:
    python = str(env_python(env_dir))
    return [
        [base_python or sys.executable, "-m", "venv", str(env_dir)],
        [python, "-m", "pip", "install", "--progress-bar", "off", "-r", str(requirements)],
    ]


def start(env_dir: Path | None = None, requirements: Path | None = None) -> Setup:
    """Start creating the engine environment (online access must have been checked)."""
    global _setup
    if is_running():
        raise RuntimeError("the engine set-up is already running")
    env_dir = env_dir or managed_env_dir()
    requirements = requirements or EXTENSION_ROOT / "engine" / "requirements.txt"
    env_dir.parent.mkdir(parents=True, exist_ok=True)
    steps = setup_steps(env_dir, requirements)
    _setup = Setup(steps=steps, env_dir=env_dir, log_path=env_dir.parent / "engine-setup.log",
                   total_steps=len(steps))
    _next_step(_setup)
    if not bpy.app.timers.is_registered(_timer):
        bpy.app.timers.register(_timer, first_interval=0.2, persistent=True)
    _report(f"Setting up the engine in {env_dir}")
    return _setup


def is_running() -> bool:
    return _setup is not None and not _setup.finished


def current() -> Setup | None:
    return _setup


def _next_step(setup: Setup) -> None:
    argv = setup.steps.pop(0)
    setup.step_index += 1
    setup.process = ManagedProcess(argv, cwd=setup.env_dir.parent, env=child_environment(),
                                   log_path=setup.log_path)


def drain() -> float | None:
    """Advance the set-up; returns the next interval, or None when it has ended."""
    setup = _setup
    if setup is None or setup.finished or setup.process is None:
        return None
    for kind, value in setup.process.poll():
        if kind == "line":
            text = str(value).strip()
            if text:
                setup.lines.append(text)
                _report(f"Step {setup.step_index}/{setup.total_steps}: {text[:120]}")
        else:
            code = int(value)
            if code != 0:
                setup.finished, setup.returncode = True, code
                _report(f"Engine set-up failed at step {setup.step_index} (exit code {code}); see {setup.log_path}")
                return None
            if setup.steps:
                _next_step(setup)
            else:
                setup.finished, setup.returncode = True, 0
                _report(f"Engine ready: {env_python(setup.env_dir)}")
                return None
    return 0.2


def cancel() -> None:
    if is_running() and _setup.process is not None:
        _setup.process.stop(2.0)
        _setup.finished, _setup.returncode = True, -1
        _report("Engine set-up cancelled")


def _report(text: str) -> None:
    prefs = preferences()
    if prefs is not None:
        prefs.setup_status = text


def _timer() -> float | None:
    try:
        return drain()
    except Exception as exc:
        _report(f"Engine set-up stopped: {exc!r}")
        return None
