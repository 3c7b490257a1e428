"""Every file the engine writes: atomic, checked, and failures named for the user.

A write goes to a uniquely named temporary file beside its target (``mkstemp``, so two
processes never share one), is flushed, and is renamed over the target only when it
is complete; an encoder that reports failure (``cv2.imencode`` returning False) is an
error, never a missing file found three stages later. Every ``OSError`` of a user's path
becomes an :class:`~engine.errors.EngineError` with a registered code that names the
path, the cause and what to do (:func:`os_error`).

Readers of stage outputs (:func:`read_json`, :func:`load_npz`) turn a damaged file into
``OUTPUT_DAMAGED`` naming it, instead of a bare ``JSONDecodeError`` or ``BadZipFile``.
"""

import contextlib
import errno
import hashlib
import json
import os
import tempfile
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np

from .core.names import STAGE_RECORD
from .errors import EngineError

# ------------------------------------------------------------------ failures


def os_error(exc: OSError, path: Any = None) -> EngineError:
    """The user-facing error for a failed file operation on ``path`` (or the exception's own).

    Every errno gets a code: a user's path is never INTERNAL.
    """
    where = path if path is not None else (exc.filename or "a file in the job folder")
    cause = exc.strerror or str(exc)
    number = exc.errno
    if number in (errno.ENOSPC, getattr(errno, "EDQUOT", -1)):
        return EngineError(
            "DISK_FULL",
            f"cannot write {where}: the disk is full",
            "free some disk space (or choose a job folder on another disk); then run again to resume",
        )
    if number in (errno.EACCES, errno.EPERM, errno.EROFS):
        return EngineError(
            "NO_WRITE_ACCESS",
            f"cannot write {where}: {cause}",
            "choose a job folder you may write to (not on a read-only disk); then run again",
        )
    if number in (errno.EEXIST, errno.ENOTDIR, errno.EISDIR, errno.ENOTEMPTY):
        return EngineError(
            "PATH_WRONG_KIND",
            f"{where}: {cause} (a file stands where a folder is needed, or the other way round)",
            "choose a folder path that is a folder, or move the file away; then run again",
        )
    if number == errno.ENAMETOOLONG:
        return EngineError(
            "PATH_TOO_LONG",
            f"{where}: the path is too long for this file system",
            "choose a job folder with a shorter path",
        )
    if number == errno.ENOENT:
        folder = Path(path).parent if isinstance(path, (str, os.PathLike)) else None
        if folder is not None and not os.path.isdir(folder):  # where a file was to be made
            return EngineError(
                "PATH_MISSING",
                f"cannot make {where}: the folder {folder} does not exist (it was never made, "
                "or it was moved or deleted while the engine worked)",
                "make the folder, or choose one that exists; then run again",
            )
        return EngineError(
            "PATH_MISSING",
            f"{where} does not exist (it was moved or deleted while the engine worked)",
            "put it back or choose it again; then run again to resume",
        )
    return EngineError(
        "FILE_ERROR",
        f"cannot use {where}: {cause} (errno {number})",
        "check the disk and the folder (a network drive that went away, a failing disk); then run again to resume",
    )


@contextlib.contextmanager
def user_paths(path: Any = None) -> Iterator[None]:
    """Turn an OSError inside the block into the EngineError that names ``path``."""
    try:
        yield
    except OSError as exc:
        raise os_error(exc, path) from None


# -------------------------------------------------------------------- writes


@contextlib.contextmanager
def atomic_file(path: Path, mode: str = "wb") -> Iterator[IO[Any]]:
    """A stream whose content replaces ``path`` when the block ends without an error."""
    path = Path(path)
    with user_paths(path):
        fd, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with user_paths(path):
            encoding = None if "b" in mode else "utf-8"
            with os.fdopen(fd, mode, encoding=encoding) as stream:
                yield stream
                stream.flush()
                os.fsync(stream.fileno())
            os.replace(temporary, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(temporary)
        raise


def write_bytes(path: Path, data: bytes) -> None:
    with atomic_file(path, "wb") as stream:
        stream.write(data)


def write_text(path: Path, text: str) -> None:
    with atomic_file(path, "w") as stream:
        stream.write(text)


def write_json(path: Path, payload: Any, *, indent: int | None = 2) -> None:
    with atomic_file(path, "w") as stream:
        json.dump(payload, stream, indent=indent, ensure_ascii=False)
        stream.write("\n")


def save_npz(path: Path, *, compressed: bool = True, **arrays: Any) -> None:
    """``np.savez(_compressed)`` through a temporary file, so ``path`` is whole or absent."""
    with atomic_file(path, "wb") as stream:
        (np.savez_compressed if compressed else np.savez)(stream, **arrays)


# --------------------------------------------------------------------- reads


def damaged(path: Path, what: str = "") -> EngineError:
    return EngineError(
        "OUTPUT_DAMAGED",
        f"{path} is damaged or incomplete{': ' + what if what else ''}",
        "run the same command again: the engine redoes the stage that wrote it",
    )


def read_json(path: Path) -> Any:
    """A stage output's JSON; OUTPUT_DAMAGED naming the file when it is missing or cut short."""
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise damaged(path, "the file is missing") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise damaged(path, f"not valid JSON ({exc})") from None
    except OSError as exc:
        raise os_error(exc, path) from None


def load_npz(path: Path) -> dict[str, Any]:
    """Every array of a stage output's ``.npz``, read now; OUTPUT_DAMAGED when it is not whole."""
    try:
        with np.load(path, allow_pickle=False) as archive:
            return {key: archive[key] for key in archive.files}
    except FileNotFoundError:
        raise damaged(path, "the file is missing") from None
    except (zipfile.BadZipFile, EOFError, ValueError, KeyError) as exc:
        raise damaged(path, f"not a whole array archive ({type(exc).__name__})") from None
    except OSError as exc:
        raise os_error(exc, path) from None


# --------------------------------------------------------- output inventory

_HASH_CHUNK = 1 << 16


def cheap_hash(path: Path, size: int) -> str:
    """BLAKE2b of the size and the first and last 64 KiB: a truncation, a deletion or a
    file swapped for another is seen without reading gigabytes on every run."""
    digest = hashlib.blake2b(str(size).encode(), digest_size=16)
    with open(path, "rb") as stream:
        digest.update(stream.read(_HASH_CHUNK))
        if size > 2 * _HASH_CHUNK:
            stream.seek(size - _HASH_CHUNK)
        digest.update(stream.read(_HASH_CHUNK))
    return digest.hexdigest()


# Folders of logs that another library keeps appending to after the stage is done (glog
# writes COLMAP's account for as long as the process lives): not outputs, never listed.
LOG_FOLDERS = frozenset({"colmap-logs"})


def inventory(folder: Path, skip: tuple[str, ...] = (STAGE_RECORD,)) -> dict[str, list[Any]]:
    """{relative path: [size, cheap hash]} of every file under ``folder`` but its log folders."""
    files: dict[str, list[Any]] = {}
    for path in sorted(Path(folder).rglob("*")):
        relative = path.relative_to(folder)
        if path.is_file() and path.name not in skip and not LOG_FOLDERS & set(relative.parts[:-1]):
            size = path.stat().st_size
            files[path.relative_to(folder).as_posix()] = [size, cheap_hash(path, size)]
    return files


def check_inventory(folder: Path, files: dict[str, list[Any]]) -> str | None:
    """None when every listed file is there with its size and hash; else what is wrong."""
    for name, (size, digest) in files.items():
        path = Path(folder) / name
        try:
            actual = path.stat().st_size
            if actual != size:
                return f"{path} has {actual} bytes, {size} were written"
            if cheap_hash(path, actual) != digest:
                return f"{path} was changed after it was written"
        except FileNotFoundError:
            return f"{path} is missing"
        except OSError as exc:
            return f"{path} cannot be read ({exc.strerror})"
    return None
