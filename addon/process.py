"""Child processes that outlive a frame: the engine, and the engine's set-up.

No bpy here. A :class:`ManagedProcess` starts a command in its own process group,
reads its stdout on a thread into a queue (the thread never touches bpy), sends its
stderr to a log file, and stops it cooperatively with a grace period before ending
the whole group. The main thread collects lines with :meth:`ManagedProcess.poll`. What
differs between Windows and POSIX (process groups, stopping, ending) is ``engine.core.portable``'s.
"""

import os
import queue
import subprocess
import threading
import time
from collections.abc import Sequence
from pathlib import Path

from ..engine.core import portable


def child_environment(**extra: str) -> dict[str, str]:
    """This process's environment for a child Python: without Blender's Python settings."""
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("PYTHONHOME", "PYTHONPATH", "PYTHONSTARTUP", "PIP_REQUIRE_VIRTUALENV")
    }
    env.update(extra)
    return env


class ManagedProcess:
    """One child process with its stdout lines queued for the main thread."""

    def __init__(self, argv: Sequence[str], *, cwd: Path, env: dict[str, str], log_path: Path) -> None:
        self.argv = list(argv)
        self.log_path = log_path
        log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(log_path, "ab")
        self._queue: queue.Queue[tuple[str, object]] = queue.Queue()
        self.returncode: int | None = None
        self.stop_requested_at: float | None = None
        self.killed = False
        try:
            self._popen = subprocess.Popen(
                self.argv,
                cwd=str(cwd),
                env=env,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=self._log,
                **portable.group_options(),  # its own process group: end it and its children together
            )
        except BaseException:
            self._log.close()
            raise
        self.pid = self._popen.pid
        self._reader = threading.Thread(target=self._read, name=f"yingzao-reader-{self.pid}", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self._popen.stdout is not None
        for raw in self._popen.stdout:
            self._queue.put(("line", raw.decode("utf-8", "replace").rstrip("\r\n")))
        self._queue.put(("exit", self._popen.wait()))

    def poll(self) -> list[tuple[str, object]]:
        """Everything the process said since the last call: ("line", str) and ("exit", code)."""
        items = []
        while True:
            try:
                kind, value = self._queue.get_nowait()
            except queue.Empty:
                break
            if kind == "exit":
                self.returncode = int(value)  # type: ignore[call-overload]
                self._close_log()
            items.append((kind, value))
        return items

    @property
    def running(self) -> bool:
        return self._popen.poll() is None

    def send_line(self, text: str) -> None:
        try:
            assert self._popen.stdin is not None
            self._popen.stdin.write((text + "\n").encode("utf-8"))
            self._popen.stdin.flush()
        except (BrokenPipeError, OSError, ValueError):
            pass

    def request_stop(self) -> None:
        """Ask the process to stop (``cancel`` on stdin, and SIGTERM or Ctrl+Break); see enforce_grace."""
        if self.stop_requested_at is None:
            self.stop_requested_at = time.monotonic()
        self.send_line("cancel")
        if self.running:
            portable.ask_to_stop(self.pid)

    def enforce_grace(self, grace_s: float) -> bool:
        """Kill the process group once ``grace_s`` has passed since request_stop; True if killed."""
        if self.stop_requested_at is not None and self.running:
            if time.monotonic() - self.stop_requested_at >= grace_s:
                self.kill()
                return True
        return False

    def kill(self) -> None:
        self.killed = True
        portable.end_group(self.pid)

    def stop(self, grace_s: float) -> None:
        """Stop now, blocking at most about ``grace_s`` seconds, and reap the process."""
        if self.running:
            self.request_stop()
            try:
                self._popen.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                self.kill()
        portable.end_group(self.pid)  # children it may have left behind
        try:
            self._popen.wait(timeout=5)
        except subprocess.TimeoutExpired:
            pass
        self._reader.join(timeout=2)
        self._close_log()

    def _close_log(self) -> None:
        if not self._log.closed:
            self._log.close()

    def __del__(self) -> None:  # never leak a file handle, even if the owner forgot stop()
        log = getattr(self, "_log", None)
        if log is not None and not log.closed:
            log.close()
