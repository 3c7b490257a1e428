"""Where a run's messages go: protocol lines, the job's event log, a person's terminal.

:class:`Reporter` sends every message to ``events.jsonl`` of the job and either prints
it as a protocol line on stdout (``--json``: stdout carries nothing else) or renders
it for a person on stderr (stage headers, progress bars, warnings). A stage reports
through a :class:`StageProgress`, which also carries the cancel token and the folder
the stage writes into.
"""

import logging
import sys
import time
from pathlib import Path
from typing import IO, Any

from .cancel import CancelToken
from .core import protocol

log = logging.getLogger("engine")


class Reporter:
    """Sends protocol messages to stdout or a person, and to the job's event log."""

    def __init__(
        self, *, json_mode: bool, cancel: CancelToken, out: IO[str] | None = None, human: IO[str] | None = None
    ) -> None:
        self.json_mode = json_mode
        self.cancel = cancel
        self.current_stage = ""  # for the ``cancelled`` message
        self.out = out or sys.stdout
        self.human = human or sys.stderr
        self._events: IO[str] | None = None
        self._pending: list[str] = []
        self._events_lost = False  # the event log failed: stdout alone from then on
        self._bar_open = False
        self._tty = bool(getattr(self.human, "isatty", lambda: False)())
        self._last_percent: dict[str, int] = {}

    def attach_events(self, path: Path) -> None:
        """Append this run's messages (those sent so far too) to ``path``.

        The event log is a copy: when it cannot be written (a full disk) the run goes on
        with stdout alone, and the error that the disk is full still reaches the user.
        """
        try:
            self._events = open(path, "a", encoding="utf-8")
        except OSError as exc:
            log.warning("the event log %s cannot be opened (%s); messages go to stdout only", path, exc)
            self._events_lost = True
            self._pending.clear()
            return
        for line in self._pending:
            self._write_event(line)
        self._pending.clear()

    def close(self) -> None:
        if self._events is not None:
            try:
                self._events.close()
            except OSError:
                pass
            self._events = None

    def _write_event(self, line: str) -> None:
        if self._events is None:
            return
        try:
            self._events.write(line + "\n")
            self._events.flush()
        except (OSError, ValueError) as exc:
            events, self._events = self._events, None  # degrade to stdout; never raise from our own log
            self._events_lost = True
            try:
                events.close()
            except OSError:
                pass
            log.warning("the event log can no longer be written (%s); messages go to stdout only", exc)

    def send(self, message: protocol.Message) -> None:
        line = protocol.encode(message)
        if self._events is not None:
            self._write_event(line)
        elif not self._events_lost:
            self._pending.append(line)
        if self.json_mode:
            try:
                self.out.write(line + "\n")
                self.out.flush()
            except (BrokenPipeError, ValueError):
                # Whoever read our stdout is gone: stop at the next safe point.
                self.cancel.set("the reader of the engine's output went away")
        else:
            self._render(message)
        self._log(message)

    # ------------------------------------------------------------ for a person

    def _render(self, message: protocol.Message) -> None:
        if isinstance(message, protocol.Progress):
            self._render_progress(message)
            return
        self._end_bar()
        if isinstance(message, protocol.Hello):
            text = f"Yingzao engine {message.engine_version} on {message.device}"
        elif isinstance(message, protocol.Stage):
            text = {
                "started": f"== {message.name}",
                "skipped": f"== {message.name}: already done with these inputs, skipped",
                "finished": f"   {message.name} finished in {message.seconds or 0:.1f} s",
            }[message.state]
        elif isinstance(message, protocol.Metric):
            text = f"   {message.name}: {_number(message.value)}{' ' + message.unit if message.unit else ''}"
        elif isinstance(message, protocol.WarningMessage):
            text = f"warning: {message.message}"
        elif isinstance(message, protocol.Error):
            text = f"error [{message.code}]: {message.message}"
            if message.hint:
                text += f"\n  what to do: {message.hint}"
        elif isinstance(message, protocol.Result):
            text = f"done: {message.path}"
        elif isinstance(message, protocol.Cancelled):
            text = f"cancelled during {message.stage}; run the same command again to resume"
        else:  # pragma: no cover - every type is handled above
            text = str(message)
        self._print(text + "\n")

    def _render_progress(self, p: protocol.Progress) -> None:
        fraction = p.done / p.total if p.total else 1.0
        width = 30
        filled = int(round(fraction * width))
        eta = f" eta {_duration(p.eta_s)}" if p.eta_s is not None and p.done < p.total else ""
        text = f"   [{'#' * filled}{'.' * (width - filled)}] {p.done}/{p.total}{eta}  {p.message}"
        if self._tty:
            self._print("\r" + text[:110].ljust(110))
            self._bar_open = True
            if p.done >= p.total:
                self._end_bar()
        else:
            # A log file or pipe gets a line per 10 %, not a carriage-return storm.
            percent = int(fraction * 10)
            if self._last_percent.get(p.stage) != percent:
                self._last_percent[p.stage] = percent
                self._print(text + "\n")

    def _end_bar(self) -> None:
        if self._bar_open:
            self._print("\n")
            self._bar_open = False

    def _print(self, text: str) -> None:
        try:
            self.human.write(text)
            self.human.flush()
        except (OSError, ValueError):
            pass

    @staticmethod
    def _log(message: protocol.Message) -> None:
        if isinstance(message, protocol.Progress):
            log.debug("progress %s %d/%d %s", message.stage, message.done, message.total, message.message)
        elif isinstance(message, protocol.Error):
            log.error(
                "%s: %s (%s)%s",
                message.code,
                message.message,
                message.hint,
                "\n" + message.traceback if message.traceback else "",
            )
        elif isinstance(message, protocol.WarningMessage):
            log.warning("%s: %s", message.code, message.message)
        else:
            log.info("%s", protocol.encode(message))


class StageProgress:
    """What a stage's ``run`` gets as ``progress``: reporting, cancel and its folder."""

    def __init__(
        self, stage: str, reporter: Reporter, workdir: Path, resumed: bool, min_interval_s: float = 0.1
    ) -> None:
        self.stage = stage
        self.reporter = reporter
        self.cancel = reporter.cancel
        self.workdir = workdir  # the partial folder; becomes the stage folder when done
        self.resumed = resumed  # True if workdir holds a checkpoint of an earlier attempt
        self._min_interval_s = min_interval_s
        self._last_sent = 0.0
        self._rate_start: tuple[float, int] | None = None
        self._total = self._done = -1

    def check(self) -> None:
        """A cancellation point: raises CancelledRun if the run should stop."""
        self.cancel.raise_if_set()

    def update(self, done: int, total: int, message: str = "") -> None:
        """Report ``done`` of ``total`` items; throttled, except the first and last.

        A stage may report several phases one after the other (features, then
        matching); a new ``total`` or a count going back starts a new phase, and the
        time left is estimated from the current phase's own rate.
        """
        now = time.monotonic()
        if self._rate_start is None or total != self._total or done < self._done:
            self._rate_start = (now, done)
        self._total, self._done = total, done
        start_time, start_done = self._rate_start
        eta = None
        if done > start_done and total > done:
            eta = (now - start_time) / (done - start_done) * (total - done)
        if done not in (start_done, total) and now - self._last_sent < self._min_interval_s:
            return
        self._last_sent = now
        self.reporter.send(protocol.Progress(self.stage, done, total, message, None if eta is None else round(eta, 1)))

    def warn(self, code: str, message: str) -> None:
        self.reporter.send(protocol.WarningMessage(code, message))

    def metric(self, name: str, value: float, unit: str = "") -> None:
        self.reporter.send(protocol.Metric(self.stage, name, value, unit))


def _number(value: Any) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 60}m{seconds % 60:02d}s" if seconds >= 60 else f"{seconds}s"
