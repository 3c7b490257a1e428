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

    def __reduce__(self) -> tuple[type["EngineError"], tuple[str, str, str]]:
        # pickled whole: an error a task raised on a Ray worker arrives as itself (engine/workers.py)
        return (type(self), (self.code, self.message, self.hint))


class CancelledRun(Exception):
    """Raised at a cancellation point; the runner saves state and reports ``cancelled``."""
