"""The "Add sample photo set" job: renders a sample scene in a Blender process of its own.

Rendering resets Blender's data, so it cannot run in the user's session; like the
engine, it is a :class:`ManagedProcess` whose ``YZ_PROGRESS`` lines :func:`drain`
turns into progress on the main thread. When it finishes, the rendered photos are
added to the scene's photo-set list.
"""

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import bpy

from .extension import ADDON_PACKAGE, EXTENSION_ROOT, tag_redraw
from .process import ManagedProcess, child_environment
from .samples import LAUNCH_CODE

PROGRESS_PREFIX = "YZ_PROGRESS "


@dataclass
class SampleJob:
    scene_name: str
    sample: str
    out: Path
    process: ManagedProcess
    done: int = 0
    total: int = 0
    message: str = ""
    finished: bool = False
    returncode: int | None = None


_job: SampleJob | None = None


def default_out(sample: str, seed: int) -> Path:
    if bpy.data.filepath:
        blend = Path(bpy.data.filepath)
        return blend.parent / f"{blend.stem}_yingzao" / "samples" / f"{sample}-{seed}"
    return Path(bpy.utils.extension_path_user(ADDON_PACKAGE, path="samples", create=True)) / f"{sample}-{seed}"


def command(args: list[str]) -> list[str]:
    """A Blender process that renders: the Blender binary, or this Python when bpy is a module."""
    binary = bpy.app.binary_path
    tail = ["--", str(EXTENSION_ROOT), *args]
    if binary and Path(binary).name.lower().startswith("blender"):
        return [
            binary,
            "--background",
            "--factory-startup",
            "--python-exit-code",
            "1",
            "--python-expr",
            LAUNCH_CODE,
            *tail,
        ]
    return [sys.executable, "-c", LAUNCH_CODE, *tail]


def start(
    scene,
    sample: str,
    *,
    photos: int,
    size: tuple[int, int],
    samples: int,
    seed: int,
    marker_size_m: float,
    out: Path | None = None,
) -> SampleJob:
    global _job
    if is_running():
        raise RuntimeError("a sample photo set is already being rendered")
    out = out or default_out(sample, seed)
    out.mkdir(parents=True, exist_ok=True)
    args = [
        "--scene",
        sample,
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
        str(marker_size_m),
    ]
    process = ManagedProcess(command(args), cwd=out, env=child_environment(), log_path=out / "render.log")
    _job = SampleJob(scene.name, sample, out, process, total=photos)
    if not bpy.app.timers.is_registered(_timer):
        bpy.app.timers.register(_timer, first_interval=0.5, persistent=True)
    return _job


def is_running() -> bool:
    return _job is not None and not _job.finished


def current() -> SampleJob | None:
    return _job


def drain() -> float | None:
    """Advance the render job; on success add its photos as a photo set. None when ended."""
    job = _job
    if job is None or job.finished:
        return None
    for kind, value in job.process.poll():
        if kind == "line" and str(value).startswith(PROGRESS_PREFIX):
            update = json.loads(str(value)[len(PROGRESS_PREFIX) :])
            job.done, job.total, job.message = update["done"], update["total"], update["message"]
        elif kind == "exit":
            job.finished, job.returncode = True, int(value)
            _finish(job)
            return None
    return 0.5


def _finish(job: SampleJob) -> None:
    scene = bpy.data.scenes.get(job.scene_name)
    if scene is None:
        return
    state = scene.yingzao
    if job.returncode == 0 and (job.out / "manifest.json").is_file():
        item = state.photo_sets.add()
        names = {s.name for s in state.photo_sets}
        name, n = f"sample {job.sample}", 2
        while name in names:
            name, n = f"sample {job.sample} {n}", n + 1
        item.name, item.path = name, str(job.out / "images")
        state.active_photo_set = len(state.photo_sets) - 1
        state.push_message(f"Sample '{job.sample}' rendered to {job.out}")
    else:
        state.push_message(
            f"Rendering the sample '{job.sample}' failed (exit code {job.returncode}); see {job.out / 'render.log'}",
            "ERROR",
        )


def cancel() -> None:
    if is_running():
        _job.process.stop(2.0)
        _job.finished, _job.returncode = True, -1


def _timer() -> float | None:
    try:
        interval = drain()
    except Exception as exc:
        print(f"Yingzao: sample render: {exc!r}", file=sys.stderr)
        interval = None
    tag_redraw()  # the panel's sample progress bar repaints with every line
    return interval
