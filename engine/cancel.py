"""Cooperative cancellation of a run.

A :class:`CancelToken` is set by SIGTERM or SIGINT, by a line ``cancel`` on stdin, or
by the death of the parent process (when the add-on that started the engine goes
away). Stages call :meth:`CancelToken.raise_if_set` between iterations, images and
steps; nothing is interrupted half-way, so the state written so far stays valid.
"""

import os
import signal
import sys
import threading
import time

from .core import portable
from .errors import CancelledRun

_signal_owner: "CancelToken | None" = None  # the token whose handlers this process installed


def restore_signal_handlers() -> None:
    """Put our SIGTERM/SIGINT handlers back after a native library replaced them."""
    if _signal_owner is not None:
        _signal_owner.install_signal_handlers()


class CancelToken:
    """A flag that long-running work polls between steps."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self.reason = ""
        self.requested_at: float | None = None
        self._parent_pid: int | None = None
        self.handles_signals = False  # True once install() connected the signals

    def set(self, reason: str) -> None:
        if not self._event.is_set():
            self.reason = reason
            self.requested_at = time.monotonic()
            self._event.set()

    def is_set(self) -> bool:
        if not self._event.is_set() and self._parent_pid is not None:
            if portable.parent_gone(self._parent_pid):
                self.set("the process that started the engine has exited")
        return self._event.is_set()

    def raise_if_set(self) -> None:
        if self.is_set():
            raise CancelledRun(self.reason)

    def wait(self, seconds: float) -> bool:
        """Sleep up to ``seconds``, waking early on cancel; True if cancelled."""
        return self._event.wait(seconds) or self.is_set()

    def install(self, *, watch_stdin: bool, stop_with_parent: bool) -> None:
        """Connect the token to signals, stdin and (optionally) the parent's lifetime."""
        self.install_signal_handlers()
        if stop_with_parent:
            self._parent_pid = os.getppid()
        if watch_stdin:
            threading.Thread(target=self._read_stdin, name="cancel-stdin", daemon=True).start()

    def install_signal_handlers(self) -> None:
        """(Re)install our SIGTERM and SIGINT handlers.

        Native libraries may replace them: pycolmap's glog installs a failure handler
        for SIGTERM on import that prints a stack trace and kills the process, so the
        SfM code calls this again before each pycolmap step.
        """
        global _signal_owner
        if threading.current_thread() is threading.main_thread():
            for signum in portable.stop_signals():
                signal.signal(signum, self._on_signal)
        self.handles_signals = True
        _signal_owner = self

    def _on_signal(self, signum: int, _frame: object) -> None:
        self.set(f"received {signal.Signals(signum).name}")

    def _read_stdin(self) -> None:
        # EOF on stdin is not a cancel: a run started from a script with no stdin
        # must go on. Only the word "cancel" stops it.
        try:
            for line in sys.stdin:
                if line.strip().lower() == "cancel":
                    self.set("cancel requested on stdin")
                    return
        except (OSError, ValueError):
            return
