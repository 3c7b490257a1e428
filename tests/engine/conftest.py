"""Engine test helpers: run the real engine CLI as a subprocess and read its protocol."""

import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from engine.core import protocol
from tests.photos import FOUNTAIN, make_photos

REPO = Path(__file__).resolve().parents[2]
INGEST = ("run", "--until", "ingest")  # the pipeline up to ingest, for tests of ingest and the runner


@dataclass
class EngineRun:
    returncode: int
    messages: list = field(default_factory=list)
    stderr: str = ""
    stdout: str = ""

    def of_type(self, cls):
        return [m for m in self.messages if isinstance(m, cls)]

    @property
    def error(self):
        errors = self.of_type(protocol.Error)
        return errors[-1] if errors else None


def engine_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "engine", *args]


def run_engine(*args: str, timeout: float = 120, json_mode: bool = True) -> EngineRun:
    """Run ``python -m engine ARGS`` to the end; decode every stdout line."""
    argv = engine_command(*args, *(["--json"] if json_mode else []))
    done = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)
    messages = [protocol.decode(line) for line in done.stdout.splitlines()] if json_mode else []
    return EngineRun(done.returncode, messages, done.stderr, done.stdout)


def start_engine(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        engine_command(*args, "--json"),
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        bufsize=1,
    )


def read_until(process: subprocess.Popen, predicate, timeout: float = 60) -> list:
    """Read protocol messages until ``predicate(message)``; returns all read so far."""
    messages = []
    deadline = time.monotonic() + timeout
    for line in process.stdout:
        message = protocol.decode(line)
        messages.append(message)
        if predicate(message):
            return messages
        if time.monotonic() > deadline:
            break
    raise AssertionError(f"engine ended or timed out before the expected message; got {messages}")


@pytest.fixture
def fountain() -> Path:
    if not FOUNTAIN.is_dir():
        pytest.skip(f"real data not found: {FOUNTAIN} (../shared/data is absent on this machine)")
    return FOUNTAIN


@pytest.fixture
def photo_factory():
    return make_photos


@pytest.fixture(scope="session")
def slow_set(tmp_path_factory) -> Path:
    """Enough full-size photos that ingest takes several seconds (read-only: copy to change)."""
    folder = tmp_path_factory.mktemp("slow") / "many"
    make_photos(folder, 40, size=(1600, 1200))
    return folder


@pytest.fixture(scope="session")
def sfm_job(tmp_path_factory):
    """A job of 12 synthetic photos (floor and wall) taken through ingest, sfm and ipsa
    once per session (read-only: tests copy it)."""
    from tests.synthetic import render_scene

    root = tmp_path_factory.mktemp("field")
    scene = render_scene(root / "floor", views=12, size=(400, 300), focal=350.0)
    job = root / "job"
    run = run_engine(
        "run",
        "--job",
        str(job),
        "--photos",
        f"floor={scene.images['view00.png'].parent}",
        "--until",
        "ipsa",
        timeout=300,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    return job
