"""The engine's user-facing failures.

A stage raises :class:`EngineError` for anything the user can fix (a missing folder,
too few photos); the runner turns it into a protocol ``error`` message with its
stable code, a message naming the file concerned, and a hint. Any other exception
is a bug and is reported as ``INTERNAL`` with its traceback.
"""

from .core.protocol import ERROR_CODES


class EngineError(Exception):
    """A failure with a stable code (see protocol.ERROR_CODES), a message and a hint."""

    def __init__(self, code: str, message: str, hint: str = "") -> None:
        if code not in ERROR_CODES:
            raise ValueError(f"unregistered error code {code!r}; add it to protocol.ERROR_CODES")
        super().__init__(message)
        self.code = code
        self.message = message
        self.hint = hint


class CancelledRun(Exception):
    """Raised at a cancellation point; the runner saves state and reports ``cancelled``."""
