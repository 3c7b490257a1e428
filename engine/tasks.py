"""How a library hands out work of many independent pieces (one a photo): a :class:`TaskRunner`.

The library (the depth stage's multi-view stereo, engine/mvs/pipeline.py) writes each piece as a
module-level function ``function(*args, check=...)`` and gives the runner the list of
``(key, args)``; the runner calls ``done(key, result)`` in the library's process as each piece comes
back, where the library commits it (writes a photo's map), so a run cut short resumes at the next
piece without one. :class:`InProcess` runs them one after the other here; the job's runner
(engine/pool.py) runs them on Ray when the job asks for workers. Standard library only: the
libraries import it and know nothing of Ray or of jobs.
"""

from collections.abc import Callable, Sequence
from typing import Any, Protocol

Tasks = Sequence[tuple[Any, tuple[Any, ...]]]


class TaskRunner(Protocol):
    def share(self, value: Any) -> Any:
        """``value`` as tasks take it: an argument many tasks read, handed over once."""
        ...

    def run(
        self, function: Callable[..., Any], tasks: Tasks, done: Callable[[Any, Any], None], check: Callable[[], None]
    ) -> None:
        """``function(*args, check=...)`` for every ``(key, args)``; ``done(key, result)`` here as each
        comes back; ``check`` the cancellation point (it raises to stop the run)."""
        ...

    def describe(self) -> str:
        """Where the tasks run, for progress lines ("in this process", "on 2 local Ray workers")."""
        ...


class InProcess:
    """The tasks one after the other in this process, in order; each task calls ``check`` itself."""

    def share(self, value: Any) -> Any:
        return value

    def run(
        self, function: Callable[..., Any], tasks: Tasks, done: Callable[[Any, Any], None], check: Callable[[], None]
    ) -> None:
        for key, args in tasks:
            done(key, function(*args, check=check))

    def describe(self) -> str:
        return "in this process"
