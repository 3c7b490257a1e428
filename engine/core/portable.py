"""Everything that differs between Windows and POSIX (Linux, macOS), in one module.

Locking a job folder, starting a child process in its own process group, asking it to
stop, ending it together with its children, naming how it ended, the signals a process
stops on, whether the process that started us is still there, where a virtual
environment keeps its interpreter, and splitting a typed option line. No other module of
the engine or the add-on imports ``fcntl`` or ``msvcrt``, calls ``os.killpg`` or
``os.setsid``, or names ``SIGKILL`` (``tests/engine/test_layout.py`` says so). Stdlib
only: the add-on imports this module inside Blender's Python.

Each operating system is one class whose calls into the system are attributes, so the
Windows branch can be run on Linux with those calls recorded (``tests/engine/test_portable.py``);
:data:`SYSTEM` is the one for this machine and the module functions delegate to it.

On Windows a child started with ``CREATE_NEW_PROCESS_GROUP`` is asked to stop with
``CTRL_BREAK_EVENT`` (the engine takes it as ``SIGBREAK``) and ended with
``taskkill /T /F``, which also ends the processes it started.
"""

from __future__ import annotations

import ctypes
import os
import shlex
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

WINDOWS = sys.platform == "win32"

# Windows: where a lock is taken. A byte far past the pid the lock file holds, so the pid
# stays readable by the engine that is refused (Windows locks bar reading a locked byte).
_WINDOWS_LOCK_OFFSET = 1 << 30

# Windows NTSTATUS exit codes a crashed process ends with, in words.
_WINDOWS_CRASHES = {
    0xC0000005: "an access violation",
    0xC0000017: "running out of memory",
    0xC00000FD: "a stack overflow",
    0xC000013A: "Ctrl+C",
    0xC0000409: "a buffer overrun check",
    0xC0000374: "a corrupted heap",
}


class Posix:
    """Linux and macOS: ``flock``, process groups and signals."""

    name = "posix"

    def __init__(self) -> None:
        import fcntl  # POSIX only; imported here so this module loads on Windows

        self._fcntl = fcntl
        self.kill: Callable[[int, int], None] = os.kill
        self.killpg: Callable[[int, int], None] = os.killpg

    def try_lock(self, handle: IO[Any]) -> bool:
        try:
            self._fcntl.flock(handle.fileno(), self._fcntl.LOCK_EX | self._fcntl.LOCK_NB)
        except BlockingIOError:
            return False
        return True

    def unlock(self, handle: IO[Any]) -> None:
        self._fcntl.flock(handle.fileno(), self._fcntl.LOCK_UN)

    def group_options(self) -> dict[str, Any]:
        return {"start_new_session": True}

    def ask_to_stop(self, pid: int) -> None:
        _quietly(self.kill, pid, signal.SIGTERM)

    def end_group(self, pid: int) -> None:
        _quietly(self.killpg, pid, signal.SIGKILL)

    def how_it_ended(self, code: int) -> str | None:
        if code >= 0:
            return None
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"

    def stop_signals(self) -> tuple[int, ...]:
        return (signal.SIGTERM, signal.SIGINT)

    def parent_gone(self, parent_pid: int) -> bool:
        return os.getppid() != parent_pid  # an orphan is adopted by another process

    def venv_python(self, env_dir: Path) -> Path:
        return env_dir / "bin" / "python"

    def split_options(self, text: str) -> list[str]:
        return shlex.split(text)


class Windows:
    """Windows: ``msvcrt`` byte locks, process groups, Ctrl+Break and ``taskkill``.

    The system calls are attributes (``locking``, ``kill``, ``run``, ``process_alive``)
    so a test on another system can record them.
    """

    name = "windows"
    CREATE_NEW_PROCESS_GROUP = 0x00000200  # subprocess.CREATE_NEW_PROCESS_GROUP
    CTRL_BREAK_EVENT = 1  # signal.CTRL_BREAK_EVENT
    SIGBREAK = 21  # signal.SIGBREAK
    LK_NBLCK = 2  # msvcrt.LK_NBLCK
    LK_UNLCK = 0  # msvcrt.LK_UNLCK

    def __init__(self) -> None:
        self.locking: Callable[[int, int, int], None] = _msvcrt_locking
        self.kill: Callable[[int, int], None] = os.kill
        self.run: Callable[..., Any] = subprocess.run
        self.process_alive: Callable[[int], bool] = _windows_process_alive

    def _at_lock_byte(self, handle: IO[Any], mode: int) -> None:
        position = handle.tell()
        handle.seek(_WINDOWS_LOCK_OFFSET)
        try:
            self.locking(handle.fileno(), mode, 1)
        finally:
            handle.seek(position)

    def try_lock(self, handle: IO[Any]) -> bool:
        try:
            self._at_lock_byte(handle, self.LK_NBLCK)
        except OSError:  # PermissionError: another process holds the byte
            return False
        return True

    def unlock(self, handle: IO[Any]) -> None:
        self._at_lock_byte(handle, self.LK_UNLCK)

    def group_options(self) -> dict[str, Any]:
        return {"creationflags": self.CREATE_NEW_PROCESS_GROUP}

    def ask_to_stop(self, pid: int) -> None:
        # The child leads its own group (CREATE_NEW_PROCESS_GROUP): Ctrl+Break reaches it
        # and whatever it started in that group; the engine takes it as SIGBREAK.
        _quietly(self.kill, pid, self.CTRL_BREAK_EVENT)

    def end_group(self, pid: int) -> None:
        try:
            self.run(
                ["taskkill", "/T", "/F", "/PID", str(pid)], capture_output=True, check=False, creationflags=0x08000000
            )  # CREATE_NO_WINDOW: no console flashes up
        except OSError:
            pass

    def how_it_ended(self, code: int) -> str | None:
        status = code & 0xFFFFFFFF
        if status in _WINDOWS_CRASHES:
            return f"crashed with {_WINDOWS_CRASHES[status]}, 0x{status:08X}"
        return None

    def stop_signals(self) -> tuple[int, ...]:
        return (signal.SIGTERM, signal.SIGINT, getattr(signal, "SIGBREAK", self.SIGBREAK))

    def parent_gone(self, parent_pid: int) -> bool:
        return not self.process_alive(parent_pid)  # Windows never re-parents an orphan

    def venv_python(self, env_dir: Path) -> Path:
        return env_dir / "Scripts" / "python.exe"

    def split_options(self, text: str) -> list[str]:
        # Backslashes are path separators here, not escapes; quotes still group words.
        return [_unquote(word) for word in shlex.split(text, posix=False)]


def _quietly(call: Callable[[int, int], None], pid: int, signum: int) -> None:
    try:
        call(pid, signum)
    except (ProcessLookupError, PermissionError, OSError):
        pass  # it has already gone


def _unquote(word: str) -> str:
    if len(word) >= 2 and word[0] == word[-1] and word[0] in "\"'":
        return word[1:-1]
    return word


def _msvcrt_locking(fd: int, mode: int, nbytes: int) -> None:
    import msvcrt  # Windows only

    msvcrt.locking(fd, mode, nbytes)  # type: ignore[attr-defined]


def _windows_process_alive(pid: int) -> bool:
    synchronize, wait_timeout = 0x00100000, 0x00000102
    kernel32 = ctypes.WinDLL("kernel32")  # type: ignore[attr-defined]
    handle = kernel32.OpenProcess(synchronize, False, pid)
    if not handle:
        return False
    try:
        return kernel32.WaitForSingleObject(handle, 0) == wait_timeout
    finally:
        kernel32.CloseHandle(handle)


SYSTEM: Posix | Windows = Windows() if WINDOWS else Posix()


def try_lock(handle: IO[Any]) -> bool:
    """Take an exclusive lock on an open file without waiting; False if another process holds it."""
    return SYSTEM.try_lock(handle)


def unlock(handle: IO[Any]) -> None:
    SYSTEM.unlock(handle)


def group_options() -> dict[str, Any]:
    """``subprocess.Popen`` keywords that start the child in a process group of its own."""
    return SYSTEM.group_options()


def ask_to_stop(pid: int) -> None:
    """Ask a child (started with :func:`group_options`) to stop: SIGTERM, or Ctrl+Break."""
    SYSTEM.ask_to_stop(pid)


def end_group(pid: int) -> None:
    """End a child and every process it started, now; quiet if they have gone."""
    SYSTEM.end_group(pid)


def how_it_ended(code: int) -> str | None:
    """How a process that ended with ``code`` was ended ("killed by SIGKILL"), or None for a plain exit."""
    return SYSTEM.how_it_ended(code)


def stop_signals() -> tuple[int, ...]:
    """The signals a process is asked to stop with on this system."""
    return SYSTEM.stop_signals()


def parent_gone(parent_pid: int) -> bool:
    """True once the process with ``parent_pid`` (our parent when we started) has ended."""
    return SYSTEM.parent_gone(parent_pid)


def venv_python(env_dir: Path) -> Path:
    """The interpreter of the virtual environment at ``env_dir``."""
    return SYSTEM.venv_python(env_dir)


def split_options(text: str) -> list[str]:
    """A typed option line as arguments; ValueError on an unclosed quote."""
    return SYSTEM.split_options(text)
