"""The engine's wire protocol: versioned JSON lines on stdout.

Standard library only: the add-on imports this module inside Blender (``from ..engine
import protocol``) and nothing else of the engine. One message is one JSON object on
one line; every object carries ``v`` (the protocol version) and ``type``. Messages are
dataclasses; :func:`encode` and :func:`decode` are the only way in and out, and
:func:`decode` refuses anything it does not fully understand with a
:class:`ProtocolError` that says what was wrong with the line.
"""

import dataclasses
import json
import typing
from dataclasses import dataclass
from typing import ClassVar, Optional, Union

PROTOCOL_VERSION = 1

# Exit codes of ``python -m engine``. The add-on maps them to messages; a negative
# return code from the operating system means the engine was killed by a signal.
EXIT_OK = 0
EXIT_FAILED = 1  # an ``error`` message was sent before exiting
EXIT_USAGE = 2  # bad command line (argparse's convention)
EXIT_CANCELLED = 3  # cancelled cooperatively; state saved, ``cancelled`` was sent

# Stable error codes. The engine sends them in ``error`` messages with a message that
# names the file concerned and a hint; the add-on may key its own help text on them.
ERROR_CODES: dict[str, str] = {
    "PHOTOS_NOT_FOUND": "a photo-set folder does not exist or is not a folder",
    "NO_IMAGES": "a photo-set folder holds no files at all",
    "TOO_FEW_IMAGES": "a photo set has fewer usable photos than reconstruction needs",
    "DUPLICATE_SET_NAME": "two photo sets of one job have the same name",
    "JOB_INVALID": "the job folder or its job.json is unreadable or inconsistent",
    "JOB_FOLDER_NOT_EMPTY": "the job folder holds files that are not a Yingzao job (the engine never writes there)",
    "JOB_FOLDER_CONFLICT": "a folder or file of the user stands where a stage of the job writes its outputs",
    "JOB_BUSY": "another engine process is working on the same job folder",
    "STAGE_NOT_READY": "a stage was asked to run before the stages it depends on",
    "SFM_TOO_FEW_REGISTERED": "structure-from-motion placed too few photos of a set",
    "SFM_BAD_SCALE": "the markers or scale bar given for metric scale were not found or disagree",
    "IPSA_BAD_WEIGHTS": "the IPSA weights file is missing or not IPSA weights",
    "IPSA_BAD_LABELS": "a set's own label masks are unreadable, the wrong size or outside the taxonomy",
    "FIELD_BAD_LABELS": "a label mask given to the field stage is missing, unreadable or not an index mask",
    "FIELD_BAD_INPUT": "a photo or camera the field stage reads is unreadable",
    "FIELD_DIVERGED": "a field's training ended in numbers that are not finite",
    "DEPTH_TOO_FEW_MAPS": "multi-view stereo found depth for fewer than three photos of a set",
    "MESH_BAD_INPUT": "the field or cameras the mesh stage reads are unreadable",
    "MESH_EMPTY": "a field holds no surface to extract in the region its photos cover",
    "CORRECTIONS_INVALID": "a label corrections file is unreadable, or names a set, object or label the job lacks",
    "TEXTURE_FAILED": "unwrapping or baking an object's texture failed",
    "PACKAGE_INVALID": "a result package's manifest is unreadable, or names paths outside the package or missing",
    "ENGINE_ENV_INCOMPLETE": "the engine's Python environment lacks a required package",
    "DEVICE_UNAVAILABLE": "the requested compute device (e.g. CUDA) is not available",
    "WORKERS_UNAVAILABLE": "the Ray cluster given with --cluster does not answer, or Ray could not start its workers",
    "WORKER_LOST": "a worker process computing part of a stage died (out of memory, a cluster node gone)",
    "DISK_FULL": "writing to the job folder failed for lack of disk space",
    "NO_WRITE_ACCESS": "the job folder, or a file in it, may not be written (permissions, a read-only disk)",
    "PATH_WRONG_KIND": "a path is a file where a folder is needed, or a folder where a file is needed",
    "PATH_TOO_LONG": "a path is longer than the file system allows",
    "PATH_MISSING": (
        "a file or folder the engine works with was moved or deleted while it worked, "
        "or a folder to write into does not exist"
    ),
    "FILE_ERROR": "reading or writing a file failed for another reason (a failing disk, a network drive gone)",
    "OUTPUT_DAMAGED": "a stage's output file is damaged or missing; running again redoes that stage",
    "BAD_COMMAND_LINE": "the command line names an unknown option or gives an option a value it does not take",
    "INTERNAL": "a bug in the engine; the traceback says where",
}

# What the add-on itself reports when the engine could not say why (never sent by the engine).
CLIENT_ERROR_CODES: dict[str, str] = {
    "NOT_STARTED": "Start was refused before the engine ran (no photo set, a bad option, a scale left unset)",
    "ENGINE_KILLED": "the engine did not stop within the grace period after Cancel and was ended",
    "ENGINE_CRASHED": "the engine ended without an error message (a signal, out of memory, a crash)",
    "ENGINE_MISMATCH": "the engine refused the add-on's command line: the two are of different versions",
}

STAGE_STATES = ("started", "skipped", "finished")


class ProtocolError(ValueError):
    """A line that is not a valid message of this protocol version."""


@dataclass(frozen=True)
class Hello:
    """First message of every run: who is speaking and what it will compute on."""

    type: ClassVar[str] = "hello"
    engine_version: str
    protocol: int
    device: str  # "cpu" or "cuda:<name>"


@dataclass(frozen=True)
class Stage:
    """A pipeline stage changed state; ``seconds`` is set when it finished."""

    type: ClassVar[str] = "stage"
    name: str
    state: str  # one of STAGE_STATES
    seconds: Optional[float] = None


@dataclass(frozen=True)
class Progress:
    """``done`` of ``total`` work items of a stage; ``eta_s`` in seconds when known."""

    type: ClassVar[str] = "progress"
    stage: str
    done: int
    total: int
    message: str = ""
    eta_s: Optional[float] = None


@dataclass(frozen=True)
class Metric:
    """A measured quantity (reprojection error in px, PSNR in dB, counts, ...)."""

    type: ClassVar[str] = "metric"
    stage: str
    name: str
    value: float
    unit: str = ""


@dataclass(frozen=True)
class WarningMessage:
    """Something the user should know; the run goes on."""

    type: ClassVar[str] = "warning"
    code: str
    message: str


@dataclass(frozen=True)
class Error:
    """The run cannot go on; the engine exits with EXIT_FAILED right after."""

    type: ClassVar[str] = "error"
    code: str
    message: str
    hint: str = ""
    traceback: str = ""


@dataclass(frozen=True)
class Result:
    """The run finished; ``path`` is the manifest of the furthest stage it produced."""

    type: ClassVar[str] = "result"
    path: str
    stage: str = ""


@dataclass(frozen=True)
class Cancelled:
    """The run stopped on request at ``stage``; its state is saved for a resume."""

    type: ClassVar[str] = "cancelled"
    stage: str


Message = Union[Hello, Stage, Progress, Metric, WarningMessage, Error, Result, Cancelled]

MESSAGE_TYPES: dict[str, type] = {
    cls.type: cls for cls in (Hello, Stage, Progress, Metric, WarningMessage, Error, Result, Cancelled)
}


def _allowed_types(annotation: object) -> tuple[type, ...]:
    """The JSON value types a field annotated with ``annotation`` accepts."""
    if typing.get_origin(annotation) is Union:
        types: tuple[type, ...] = ()
        for arg in typing.get_args(annotation):
            types += _allowed_types(arg)
        return types
    if annotation is type(None):
        return (type(None),)
    if annotation is float:
        return (int, float)
    return (annotation,)  # type: ignore[return-value]


_FIELD_TYPES: dict[str, dict[str, tuple[type, ...]]] = {
    name: {f: _allowed_types(t) for f, t in typing.get_type_hints(cls).items() if f != "type"}
    for name, cls in MESSAGE_TYPES.items()
}


def encode(message: Message) -> str:
    """One protocol line for ``message``, without the trailing newline."""
    if type(message) not in MESSAGE_TYPES.values():
        raise TypeError(f"not a protocol message: {message!r}")
    payload = {"v": PROTOCOL_VERSION, "type": message.type}
    payload.update(dataclasses.asdict(message))
    return json.dumps(payload, ensure_ascii=False, separators=(",", ":"), allow_nan=False)


def decode(line: Union[str, bytes]) -> Message:
    """The message on one protocol line; raises ProtocolError for anything else."""
    if isinstance(line, bytes):
        try:
            line = line.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ProtocolError(f"line is not UTF-8: {exc}") from None
    text = line.strip()
    if not text:
        raise ProtocolError("empty line")
    try:
        payload = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ProtocolError(f"not JSON ({exc.msg}): {_excerpt(text)}") from None
    if not isinstance(payload, dict):
        raise ProtocolError(f"not a JSON object: {_excerpt(text)}")
    version = payload.pop("v", None)
    if version != PROTOCOL_VERSION:
        raise ProtocolError(
            f"protocol version {version!r} is not supported (this side speaks "
            f"version {PROTOCOL_VERSION}); install matching engine and add-on versions"
        )
    kind = payload.pop("type", None)
    cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise ProtocolError(f"unknown message type {kind!r}: {_excerpt(text)}")
    fields = _FIELD_TYPES[kind]
    unknown = sorted(set(payload) - set(fields))
    if unknown:
        raise ProtocolError(f"{kind} message has unknown fields {unknown}")
    required = {f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING}
    missing = sorted(required - set(payload))
    if missing:
        raise ProtocolError(f"{kind} message lacks fields {missing}")
    for name, value in payload.items():
        allowed = fields[name]
        if isinstance(value, bool) and bool not in allowed or not isinstance(value, allowed):
            raise ProtocolError(
                f"{kind}.{name} must be {' or '.join(t.__name__ for t in allowed)}, "
                f"got {type(value).__name__} {value!r}"
            )
    if kind == "stage" and payload["state"] not in STAGE_STATES:
        raise ProtocolError(f"stage.state must be one of {STAGE_STATES}, got {payload['state']!r}")
    return cls(**payload)


def _excerpt(text: str, limit: int = 80) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."
