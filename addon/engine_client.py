"""The one module that owns the engine process.

:func:`start` launches ``python -m engine run ... --json`` with the engine
interpreter (never Blender's Python), in its own process group, from the engine
bundled in this extension. A reader thread queues its stdout lines; :func:`drain`
runs on the main thread (from a ``bpy.app.timers`` callback, or called directly by
tests, since the bpy module runs no timers), decodes the protocol messages and writes
them into ``scene.yingzao``. Cancel is cooperative with a grace period, then the
process group is killed; an engine that dies becomes a clear message with a hint.
"""

import json
import re
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import bpy

from ..engine.core import portable, protocol
from ..engine.core.names import (
    INGEST_RECORD,
    STAGES,
    job_folder_problem,
    parse_scale_bar,
    proposed_job_folder,
    set_name_problem,
)
from .engine_setup import env_python, environment_problem, managed_env_dir
from .extension import ADDON_PACKAGE, EXTENSION_ROOT, forget_files, preferences, tag_redraw
from .process import ManagedProcess, child_environment

DRAIN_INTERVAL_S = 0.2
DEFAULT_GRACE_S = 10.0
RESERVED_OPTIONS = {
    "--job",
    "--json",
    "--stop-with-parent",
    "--preset",
    "--device",
    "--workers",
    "--cluster",
    "--until",
    "--photos",
    "--labels",
    "--export.typed-scale",
}


class StartRefused(Exception):
    """The run cannot start; the message says why and what to do."""


@dataclass
class EngineRun:
    """A running (or just finished) engine process and what it has said."""

    scene_name: str
    job_dir: Path
    process: ManagedProcess
    started_at: float = field(default_factory=time.monotonic)
    got_error: bool = False
    got_result: bool = False
    got_cancelled: bool = False
    finished: bool = False
    messages: list = field(default_factory=list)  # every decoded message, for callers and tests


_active: EngineRun | None = None

# Called as handler(run, state) on the main thread when a run finishes well; the add-on
# registers the importer's here, so this module never imports the importer.
FINISHED_HANDLERS: list[Callable[[EngineRun, Any], None]] = []


# --------------------------------------------------------------- engine interpreter


def engine_python() -> Path | None:
    """The interpreter the engine runs with: the preference, else the set-up environment."""
    prefs = preferences()
    chosen = bpy.path.abspath(prefs.engine_python).strip() if prefs is not None else ""
    if chosen:
        return Path(chosen)
    candidate = env_python(managed_env_dir())
    return candidate if candidate.is_file() else None


# ------------------------------------------------------------------------- start


def default_job_dir(scene) -> Path:
    """Next to the saved .blend (``<name>_yingzao/<scene>``), else in the user folder."""
    scene_slug = re.sub(r"[^A-Za-z0-9_-]+", "_", scene.name).strip("_") or "scene"
    if bpy.data.filepath:
        blend = Path(bpy.data.filepath)
        return blend.parent / f"{blend.stem}_yingzao" / scene_slug
    return Path(bpy.utils.extension_path_user(ADDON_PACKAGE, path="jobs", create=True)) / scene_slug


def active_run() -> EngineRun | None:
    return _active


def is_running() -> bool:
    return _active is not None and not _active.finished


def build_command(python: Path, job_dir: Path, state) -> list[str]:
    argv = [
        str(python),
        "-m",
        "engine",
        "run",
        "--job",
        str(job_dir),
        "--json",
        "--stop-with-parent",
        "--preset",
        state.preset,
        "--device",
        state.device,
        # always given: the job keeps them, so going back to 1 worker or to no cluster must be said
        "--workers",
        str(state.workers),
        "--cluster",
        ray_cluster(),
    ]
    if state.run_until != "all":
        argv += ["--until", state.run_until]
    if state.scale_source == "MARKERS":
        argv += ["--sfm.marker-size-m", f"{state.marker_size_mm / 1000.0:g}"]
    elif state.scale_source == "SCALE_BAR":
        argv += [
            "--sfm.scale-bar-ids",
            state.scale_bar_ids.replace(" ", ""),
            "--sfm.scale-bar-m",
            f"{state.scale_bar_mm / 1000.0:g}",
        ]
    elif (
        state.scale_source == "DISTANCE" and state.typed_scale and state.typed_scale_job == str(Path(job_dir).resolve())
    ):  # typed for this job's sets
        argv += ["--export.typed-scale", state.typed_scale]
    if state.control_points.strip():
        argv += ["--sfm.control-points", bpy.path.abspath(state.control_points.strip())]
        if state.control_crs.strip():
            argv += ["--sfm.control-crs", state.control_crs.strip()]
    from . import labels

    corrections = labels.request_file(state, job_dir)  # Set Label's, not yet in the job
    if corrections is not None:
        argv += ["--corrections", str(corrections)]
    argv += engine_options(state)
    for photo_set in state.photo_sets:
        argv += ["--photos", f"{photo_set.name.strip()}={bpy.path.abspath(photo_set.path)}"]
    for photo_set in state.photo_sets:
        if photo_set.labels.strip():
            argv += ["--labels", f"{photo_set.name.strip()}={bpy.path.abspath(photo_set.labels)}"]
    return argv


def ray_cluster() -> str:
    """The preferences' Ray Cluster address ('' for none)."""
    prefs = preferences()
    return prefs.ray_cluster.strip() if prefs is not None else ""


def engine_options(state) -> list[str]:
    """The panel's extra engine options (e.g. ``--field.steps 3000``) as arguments."""
    try:
        options = portable.split_options(state.engine_options)
    except ValueError as exc:
        raise StartRefused(
            f"Engine Options '{state.engine_options}' cannot be read ({exc}); check the quotes"
        ) from None
    bad = [o for o in options if o.startswith("--") and o.split("=")[0] in RESERVED_OPTIONS]
    if bad:
        raise StartRefused(f"Engine Options: {bad[0]} is set by the panel; remove it from Engine Options")
    if options and not options[0].startswith("--"):
        raise StartRefused(
            f"Engine Options must be --name value pairs, e.g. --field.steps 3000; '{options[0]}' is not an option"
        )
    index = 0
    while index < len(options):  # --name value or --name=value pairs; a value may be negative
        option = options[index].split("=")[0]
        stage, dot, name = option[2:].partition(".")
        if not option.startswith("--") or not dot or stage not in STAGES or not name:
            raise StartRefused(
                f"Engine Options: {option} is not a stage option; they are written "
                "--<stage>.<option> in full, e.g. --field.steps 3000 (python -m engine run --help)"
            )
        if "=" not in options[index] and index + 1 >= len(options):
            raise StartRefused(f"Engine Options: {option} has no value, e.g. {option} 3000")
        index += 1 if "=" in options[index] else 2
    return options


def check_job_dir(job_dir: Path, state) -> None:
    """Refuse a job folder the engine would refuse: a file, a folder of the user's, the photos' own."""
    problem = job_folder_problem(job_dir)
    if problem is not None:
        if job_dir.is_dir():
            problem += f"; choose an empty folder, e.g. {proposed_job_folder(job_dir)}"
        raise StartRefused(f"Job Folder: {problem}")
    resolved = job_dir.resolve()
    for photo_set in state.photo_sets:
        folder = Path(bpy.path.abspath(photo_set.path)).resolve()
        if resolved == folder or folder.is_relative_to(resolved):
            raise StartRefused(
                f"Job Folder: {job_dir} holds the photos of set '{photo_set.name.strip()}'; "
                "choose a job folder outside the photos"
            )


def check_scale(state) -> None:
    if state.scale_source == "MARKERS" and state.marker_size_mm <= 0:
        raise StartRefused("Set the side length of the ArUco markers (Marker Size), or choose Scale: Unscaled")
    if state.scale_source == "SCALE_BAR":
        if parse_scale_bar(state.scale_bar_ids) is None:
            raise StartRefused(f"Scale bar marker IDs '{state.scale_bar_ids}' must be two different numbers, e.g. 0,1")
        if state.scale_bar_mm <= 0:
            raise StartRefused("Set the distance between the scale-bar markers, or choose Scale: Unscaled")
    control = state.control_points.strip()
    if control and not Path(bpy.path.abspath(control)).is_file():
        raise StartRefused(
            f"Control Points: {bpy.path.abspath(control)} is not a file; choose the survey's CSV, or clear the field"
        )


def check_photo_sets(state) -> None:
    if not len(state.photo_sets):
        raise StartRefused("Add at least one photo set (a folder of overlapping photos) before starting")
    names = set()
    for photo_set in state.photo_sets:
        name = photo_set.name.strip()
        problem = set_name_problem(photo_set.name)
        if problem is not None:  # the engine's own rule (engine/core/names.py)
            raise StartRefused(problem[0].upper() + problem[1:])
        if name.lower() in names:
            raise StartRefused(f"Two photo sets are named '{name}'; give each set its own name")
        names.add(name.lower())
        folder = Path(bpy.path.abspath(photo_set.path)) if photo_set.path else None
        if folder is None or not folder.is_dir():
            raise StartRefused(
                f"Photo set '{name}': the folder {folder or '(none)'} does not exist; choose the folder of its photos"
            )
        labels = Path(bpy.path.abspath(photo_set.labels)) if photo_set.labels.strip() else None
        if labels is not None and not labels.is_dir():
            raise StartRefused(
                f"Photo set '{name}': the label folder {labels} does not exist; choose the folder "
                "of its label masks, or clear the field"
            )


def start(scene) -> EngineRun:
    """Start the engine on ``scene``'s photo sets; raises StartRefused with the reason."""
    global _active
    if is_running():
        raise StartRefused("An engine run is already in progress; wait for it or cancel it first")
    state = scene.yingzao
    check_photo_sets(state)
    check_scale(state)
    engine_options(state)
    python = engine_python()
    if python is None or not python.is_file():
        where = f" ({python} does not exist)" if python is not None else ""
        raise StartRefused(
            f"The engine is not set up{where}. Open Preferences > Add-ons > Yingzao and press "
            "'Set up engine', or set 'Engine Python' to an interpreter with engine/requirements.txt installed"
        )
    if python == env_python(managed_env_dir()):  # the set-up's own environment: it knows what it installed
        problem = environment_problem(managed_env_dir())
        if problem is not None:
            raise StartRefused(problem)
    job_dir = Path(bpy.path.abspath(state.job_dir)) if state.job_dir.strip() else default_job_dir(scene)
    check_job_dir(job_dir, state)
    try:
        job_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise StartRefused(f"Cannot create the job folder {job_dir} ({exc.strerror}); choose another") from None
    env = child_environment(PYTHONPATH=str(EXTENSION_ROOT), PYTHONUNBUFFERED="1")
    log_path = job_dir / "engine-stderr.log"
    try:
        process = ManagedProcess(build_command(python, job_dir, state), cwd=EXTENSION_ROOT, env=env, log_path=log_path)
    except OSError as exc:
        raise StartRefused(f"Cannot start the engine with {python} ({exc.strerror}); check 'Engine Python'") from None
    _active = EngineRun(scene.name, job_dir, process)
    _reset_state(state, job_dir, log_path)
    if not bpy.app.timers.is_registered(_timer):
        bpy.app.timers.register(_timer, first_interval=DRAIN_INTERVAL_S, persistent=True)
    return _active


def _reset_state(state, job_dir: Path, log_path: Path) -> None:
    state.status = "RUNNING"
    state.job_dir_used = str(job_dir)
    state.log_path = str(log_path)
    state.stage, state.status_text = "", "Starting the engine"
    state.done = state.total = 0
    state.progress, state.eta_s = 0.0, -1.0
    state.error_code = state.error_message = state.error_hint = ""
    state.result_path = ""
    state.messages.clear()


# ------------------------------------------------------------------------ cancel


def cancel() -> bool:
    """Ask the running engine to stop; it saves its state. False if none is running."""
    if not is_running():
        return False
    _active.process.request_stop()
    state = _scene_state(_active)
    if state is not None:
        state.status = "CANCELLING"
        state.status_text = "Cancelling: the engine is saving its state"
    return True


def shutdown(grace_s: float = 2.0) -> None:
    """End any running engine now (unregister, quitting Blender); blocks at most ~grace_s."""
    global _active
    run = _active
    if run is not None and not run.finished:
        run.process.stop(grace_s)
        drain()
    _active = None
    if bpy.app.timers.is_registered(_timer):
        bpy.app.timers.unregister(_timer)


# ------------------------------------------------------------------------- drain


def drain() -> float | None:
    """Apply what the engine said since the last call to its scene; main thread only.

    Returns the interval until the next call, or None once the run has ended (the
    timer's convention).
    """
    run = _active
    if run is None:
        return None
    state = _scene_state(run)
    prefs = preferences()
    grace = prefs.cancel_grace_s if prefs is not None else DEFAULT_GRACE_S
    if run.process.enforce_grace(grace) and state is not None:
        state.push_message(f"The engine did not stop within {grace:.0f} s and was ended", "WARNING")
    for kind, value in run.process.poll():
        if kind == "line":
            _apply_line(run, state, str(value))
        else:
            _apply_exit(run, state, int(value))
    return None if run.finished else DRAIN_INTERVAL_S


def _scene_state(run: EngineRun):
    scene = bpy.data.scenes.get(run.scene_name)
    return scene.yingzao if scene is not None else None


def _apply_line(run: EngineRun, state, line: str) -> None:
    if not line.strip():
        return
    try:
        message = protocol.decode(line)
    except protocol.ProtocolError as exc:
        if state is not None:
            state.push_message(f"Unreadable engine output ({exc})", "WARNING")
        return
    run.messages.append(message)
    if state is None:  # the scene was deleted; the run goes on, nothing to show
        return
    if isinstance(message, protocol.Hello):
        state.device_found = message.device
        state.push_message(f"Engine {message.engine_version} on {message.device}")
    elif isinstance(message, protocol.Stage):
        state.stage = message.name
        if message.state == "started":
            state.done = state.total = 0
            state.progress, state.eta_s = 0.0, -1.0
            state.status_text = f"{message.name}: starting"
        elif message.state == "skipped":
            state.progress = 1.0
            state.push_message(f"{message.name}: already done, skipped")
        else:
            state.progress = 1.0
            state.push_message(f"{message.name}: finished in {message.seconds or 0:.1f} s")
        if message.name == "ingest" and message.state in ("skipped", "finished"):
            read_ingest(state, run.job_dir)
    elif isinstance(message, protocol.Progress):
        state.stage = message.stage
        state.done, state.total = message.done, message.total
        state.progress = message.done / message.total if message.total else 0.0
        state.eta_s = -1.0 if message.eta_s is None else message.eta_s
        state.status_text = message.message
    elif isinstance(message, protocol.Metric):
        if message.name.startswith("seconds_"):
            return  # step timings are for the log and the stage's report, not the panel
        unit = f" {message.unit}" if message.unit else ""
        value = f"{message.value:.4g}" if isinstance(message.value, float) else str(message.value)
        state.push_message(f"{message.stage}: {message.name.replace('_', ' ')} {value}{unit}")
    elif isinstance(message, protocol.WarningMessage):
        state.push_message(message.message, "WARNING")
    elif isinstance(message, protocol.Error):
        run.got_error = True
        state.error_code, state.error_message, state.error_hint = message.code, message.message, message.hint
        state.push_message(message.message, "ERROR")
    elif isinstance(message, protocol.Result):
        run.got_result = True
        state.result_path = message.path
    elif isinstance(message, protocol.Cancelled):
        run.got_cancelled = True


def _apply_exit(run: EngineRun, state, code: int) -> None:
    run.finished = True
    forget_files()
    if state is None:
        return
    from . import labels

    labels.settle(state, run.job_dir)  # Set Label's corrections the job now holds (even if a later stage failed)
    log = run.process.log_path
    if code == protocol.EXIT_OK:
        state.status = "FINISHED"
        state.status_text = f"Finished in {time.monotonic() - run.started_at:.0f} s"
        _finished(run, state)
    elif code == protocol.EXIT_CANCELLED or (run.got_cancelled and code >= 0):
        state.status = "CANCELLED"
        state.status_text = f"Cancelled during {state.stage or 'start-up'}; Start resumes from there"
    else:
        state.status = "FAILED"
        if not run.got_error:
            state.error_code, state.error_message, state.error_hint = explain_exit(code, run.process.killed, log)
            state.push_message(state.error_message, "ERROR")
        state.status_text = f"Failed: {state.error_code}"


def read_ingest(state, job_dir: Path) -> None:
    """Each photo set's used and rejected photo counts (and why) from the job's ingest record."""
    try:
        sets = json.loads((Path(job_dir) / "ingest" / INGEST_RECORD).read_text(encoding="utf-8"))["sets"]
    except (OSError, ValueError, KeyError, TypeError):
        return  # the panel goes without the counts; the run itself reports what matters
    by_name = {entry.get("name"): entry for entry in sets if isinstance(entry, dict)}
    for item in state.photo_sets:
        entry = by_name.get(item.name.strip())
        if entry is None:
            continue
        rejected = entry.get("rejected") or []
        photos = entry.get("photos")
        item.photos_used = len(photos) if isinstance(photos, list) else int(photos or 0)
        item.photos_rejected = len(rejected) if isinstance(rejected, list) else int(rejected)
        reasons: dict[str, int] = {}
        for r in rejected if isinstance(rejected, list) else []:
            code = str(r.get("code", "unreadable")).lower().replace("_", " ")
            reasons[code] = reasons.get(code, 0) + 1
        item.rejected_reasons = ", ".join(f"{n} {code}" for code, n in sorted(reasons.items()))


def _finished(run: EngineRun, state) -> None:
    """Tell whoever listens (the importer, registered by the add-on) that a run finished."""
    for handler in list(FINISHED_HANDLERS):
        handler(run, state)


def explain_exit(code: int, killed_by_us: bool, log: Path) -> tuple[str, str, str]:
    """(code, message, hint) for an engine that ended without saying why."""
    resume = "The job keeps every finished step; press Start to resume."
    name = portable.how_it_ended(code)  # "killed by SIGKILL", "crashed with ...", or None
    if killed_by_us and code != 0:  # on Windows, taskkill leaves exit code 1
        return (
            "ENGINE_KILLED",
            f"The engine did not stop in time after Cancel and was ended ({name or f'exit code {code}'})",
            resume,
        )
    if name is not None:
        return (
            "ENGINE_CRASHED",
            f"The engine stopped unexpectedly ({name})",
            f"It may have run out of memory, or something ended it. {resume} Log: {log}",
        )
    if code == protocol.EXIT_USAGE:
        return (
            "ENGINE_MISMATCH",
            "The engine refused the add-on's command line (exit code 2)",
            f"The engine and the add-on versions may differ: reinstall Yingzao. Log: {log}",
        )
    return (
        "ENGINE_CRASHED",
        f"The engine stopped unexpectedly (exit code {code})",
        f"{resume} If it happens again, see the log: {log}",
    )


def _timer() -> float | None:
    try:
        interval = drain()
    except Exception as exc:  # never let an exception kill the timer silently
        print(f"Yingzao: could not read the engine's progress: {exc!r}", file=sys.stderr)
        interval = DRAIN_INTERVAL_S if is_running() else None
    tag_redraw()
    return interval


@bpy.app.handlers.persistent
def on_load_post(*_args) -> None:
    """A file saved mid-run says RUNNING; say what really happened."""
    for scene in bpy.data.scenes:
        state = scene.yingzao
        if state.status in ("RUNNING", "CANCELLING") and not (
            is_running() and _active is not None and _active.scene_name == scene.name
        ):
            state.status = "CANCELLED"
            state.status_text = "The engine is not running (the file was saved mid-run); Start resumes the job"
