"""``python -m engine``: the engine's command line.

    python -m engine run --job DIR --photos [NAME=]PATH [--photos ...]
                         [--preset draft|standard|high] [--device auto|cpu|cuda]
                         [--workers N] [--cluster ADDRESS]
                         [--until STAGE] [--json] [--<stage>.<option> VALUE ...]
    python -m engine <stage> --job DIR [--force] [--json] [--workers N] [--cluster ADDRESS]
                         [--<stage>.<option> VALUE ...]

``run`` creates or updates the job and runs every stage that is not already done;
``<stage>`` runs one stage of an existing job. With ``--json`` stdout carries only
protocol lines (engine/core/protocol.py); without it a person sees progress on stderr.
Exit codes: 0 done, 1 failed (an ``error`` was sent), 2 bad command line,
3 cancelled (SIGTERM, SIGINT or ``cancel`` on stdin; run again to resume).
"""

import argparse
import logging
import sys
import traceback
from pathlib import Path

from . import __version__, workers
from .cancel import CancelToken
from .config import DEVICES, PRESETS, add_config_arguments, overrides_from_args
from .core import protocol
from .core.names import JOB_FILE
from .device import detect_device
from .errors import CancelledRun, EngineError
from .files import os_error
from .job import Job, attach_labels, claim_folder, job_lock, parse_photos_argument
from .reporting import Reporter
from .runner import run_pipeline
from .stages import BY_NAME

log = logging.getLogger("engine")


class CommandLineError(Exception):
    """argparse's refusal of the command line, raised instead of printing usage and exiting."""

    def __init__(self, message: str, prog: str) -> None:
        super().__init__(message)
        self.prog = prog


class Parser(argparse.ArgumentParser):
    def error(self, message: str):  # type: ignore[override]
        raise CommandLineError(message, self.prog)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="python -m engine",
        allow_abbrev=False,  # '--pres' is an unknown option, not --preset
        description="Yingzao's INeRF-IPSA engine: photo sets to labelled, textured heritage models.",
    )
    parser.add_argument("--version", action="version", version=f"yingzao engine {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    run = commands.add_parser(
        "run",
        help="run the whole pipeline, skipping what is done",
        allow_abbrev=False,
        description="Run the whole pipeline, skipping stages already done.",
    )
    _common_arguments(run)
    _run_arguments(run)
    for name, module in BY_NAME.items():
        summary = (module.__doc__ or name).strip().splitlines()[0]
        stage = commands.add_parser(
            name,
            help=summary,
            description=module.__doc__,
            allow_abbrev=False,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        _common_arguments(stage)
        stage.add_argument("--force", action="store_true", help="redo the stage even if it is current")
    return parser


def _common_arguments(sub: argparse.ArgumentParser) -> None:
    """The job, the output mode and every stage's options: what ``run`` and each stage command take."""
    sub.add_argument("--job", required=True, type=Path, help="the job folder (created if needed)")
    sub.add_argument("--json", action="store_true", help="print only protocol lines (JSON, one per line) on stdout")
    sub.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="photos worked on at once, on a local Ray instance when over 1 (default: the job's, or 1: "
        "in this process); the results are the same",
    )
    sub.add_argument(
        "--cluster",
        default=None,
        metavar="ADDRESS",
        help="run the per-photo work on this Ray cluster ('ray start --head' prints it; '' for none)",
    )
    sub.add_argument(
        "--stop-with-parent",
        action="store_true",
        help="cancel when the process that started the engine exits (used by the add-on)",
    )
    add_config_arguments(sub)


def _run_arguments(run: argparse.ArgumentParser) -> None:
    """``run``'s own options: the photo sets, their labels, the preset, the device, where to stop, corrections."""
    run.add_argument(
        "--photos",
        action="append",
        default=None,
        metavar="[NAME=]PATH",
        help="a photo-set folder, optionally named (repeat for several sets)",
    )
    run.add_argument(
        "--labels",
        action="append",
        default=None,
        metavar="[NAME=]FOLDER",
        help="a folder of label masks for the photo set NAME (<photo>_element.png / _damage.png "
        "in taxonomy ids, or LabelMe <photo>.json); IPSA adapts to them",
    )
    run.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default=None,
        help="the configuration preset (default: the job's, or draft for a new job)",
    )
    run.add_argument("--device", choices=DEVICES, default=None, help="compute device (default: the job's, or auto)")
    run.add_argument("--until", choices=list(BY_NAME), default=None, help="stop after this stage")
    run.add_argument(
        "--corrections",
        type=Path,
        default=None,
        metavar="FILE",
        help="label corrections to record in the job first (JSON from the add-on's Set Label: "
        "engine/corrections.py); the mesh stage and those after it follow them",
    )


def _setup_logging(json_mode: bool) -> None:
    root = logging.getLogger("engine")
    root.setLevel(logging.DEBUG)
    root.propagate = False
    handler = logging.StreamHandler(sys.stderr)
    handler.setLevel(logging.INFO if json_mode else logging.CRITICAL + 1)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    root.addHandler(handler)


def _attach_log_file(path: Path) -> None:
    """Log to the job's engine.log; a log that cannot be opened (a full disk) is done without."""
    logging.raiseExceptions = False  # a failed log write is dropped, never a traceback on stderr
    try:
        handler = logging.FileHandler(path, encoding="utf-8")
    except OSError:
        return
    handler.setLevel(logging.DEBUG)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    logging.getLogger("engine").addHandler(handler)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        args = build_parser().parse_args(argv)
    except CommandLineError as refused:
        hint = f"{refused.prog} --help lists the options and the values they take"
        if "--json" in argv:  # stdout carries protocol lines only, this refusal included
            print(protocol.encode(protocol.Error("BAD_COMMAND_LINE", f"{refused.prog}: {refused}", hint)), flush=True)
        else:
            sys.stderr.write(f"{refused.prog}: error: {refused}\n{hint}\n")
        return protocol.EXIT_USAGE
    cancel = CancelToken()
    cancel.install(watch_stdin=True, stop_with_parent=args.stop_with_parent)
    _setup_logging(args.json)
    reporter = Reporter(json_mode=args.json, cancel=cancel)
    try:
        return _main(args, reporter)
    finally:
        workers.stop()  # a local Ray instance ends with the engine
        reporter.close()


def _main(args: argparse.Namespace, reporter: Reporter) -> int:
    try:
        root = args.job.expanduser().resolve()
        photo_sets = None
        if args.command == "run" and args.photos:
            photo_sets = [parse_photos_argument(p) for p in args.photos]
        if args.command != "run" and not (root / JOB_FILE).is_file():
            Job.open(root)  # JOB_INVALID naming the missing job.json; creates nothing
        claim_folder(root, photo_sets)
        # The lock comes first: a refused second start changes nothing in the folder.
        with job_lock(root):
            job = _prepare_job(args, root, photo_sets)
            reporter.attach_events(job.events_file)
            _attach_log_file(job.log_file)
            reporter.send(protocol.Hello(__version__, protocol.PROTOCOL_VERSION, detect_device(job.spec.device)))
            if args.command == "run":
                if args.corrections is not None:
                    record_corrections(job, args.corrections)
                run_pipeline(job, reporter, until=args.until)
            else:
                run_pipeline(job, reporter, only=args.command, force=args.force)
        return protocol.EXIT_OK
    except CancelledRun as cancelled:
        log.info("cancelled: %s", cancelled)
        reporter.send(protocol.Cancelled(reporter.current_stage or "start"))
        return protocol.EXIT_CANCELLED
    except EngineError as error:
        reporter.send(protocol.Error(error.code, error.message, error.hint))
        return protocol.EXIT_FAILED
    except ModuleNotFoundError as exc:
        reporter.send(
            protocol.Error(
                "ENGINE_ENV_INCOMPLETE",
                f"the engine's Python environment ({sys.executable}) lacks the module {exc.name!r}",
                "run 'Set up engine' in the add-on's preferences, or "
                "pip install -r engine/requirements.txt into that environment",
                traceback.format_exc(),
            )
        )
        return protocol.EXIT_FAILED
    except OSError as exc:
        if exc.filename is None:  # not a path of the user's: a bug
            return _internal(reporter, exc)
        refused = os_error(exc)
        reporter.send(protocol.Error(refused.code, refused.message, refused.hint, traceback.format_exc()))
        return protocol.EXIT_FAILED
    except Exception as exc:  # a bug: say so, with the traceback, never silently
        return _internal(reporter, exc)


def record_corrections(job: Job, path: Path) -> None:
    """Resolve the request file's label corrections against the job's surfaces and keep them."""
    from . import corrections

    resolved = corrections.resolve(job, corrections.read_request(path.expanduser()))
    corrections.record(job, resolved)
    log.info(
        "recorded %d label corrections (%d faces) from %s",
        len(resolved),
        sum(len(r["centroids"]) for r in resolved),
        path,
    )


def _prepare_job(args: argparse.Namespace, root: Path, photo_sets: list | None) -> Job:
    """The job the command line asks for, created or updated (inside the job's lock)."""
    if args.command == "run":
        if args.labels:
            if photo_sets is None:
                photo_sets = Job.open(root).spec.photo_sets
            attach_labels(photo_sets, args.labels)
        job = Job.create_or_update(
            root,
            photo_sets,
            args.preset,
            getattr(args, "device", None),
            overrides_from_args(args),
            workers=args.workers,
            cluster=args.cluster,
        )
    else:
        job = Job.open(root)
        overrides = overrides_from_args(args)
        if overrides or args.workers is not None or args.cluster is not None:
            job = Job.create_or_update(root, None, None, None, overrides, workers=args.workers, cluster=args.cluster)
    workers.require_ray(job.spec.pool_workers)
    return job


def _internal(reporter: Reporter, exc: BaseException) -> int:
    reporter.send(
        protocol.Error(
            "INTERNAL",
            f"the engine failed unexpectedly: {type(exc).__name__}: {exc}",
            "this is a bug in Yingzao; please report it with the job's engine.log. "
            "Running again resumes from the last finished step.",
            traceback.format_exc(),
        )
    )
    return protocol.EXIT_FAILED
