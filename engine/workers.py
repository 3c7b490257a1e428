"""How a job's per-photo work runs: in this process, or on Ray (issue 36, item 4). This module is the
job's side (the options, their checks, Ray's presence); engine/pool.py runs the tasks.

A stage hands an ``engine.pool.Pool`` a list of tasks (a module-level function and its arguments,
one task a photo) and a callback that commits each result the way the stage always did (the depth stage
writes a photo's map atomically as its task comes back), so a run cut short resumes at the next
photo without one, whichever way the tasks ran. Large inputs that many tasks read (the photos'
grey images, the first pass' maps) are handed over once with ``Pool.share``.

- ``--workers 1`` (the default) and no ``--cluster``: the tasks run one after the other in this
  process; Ray is not needed.
- ``--workers N``: a local Ray instance with N CPUs is started in this process the first time a
  stage asks for it (no cluster needed), and N tasks run at once.
- ``--cluster ADDRESS``: the tasks run on an existing Ray cluster (``ray start --head`` on one
  machine, ``ray start --address ...`` on the others); the engine's code travels with the tasks
  (Ray's ``py_modules``); the cluster's nodes need the engine's requirements installed. Results
  come back to this process, which alone writes the job folder: the nodes need no shared disk.

A task's result does not depend on where it ran or on how many threads ran it (the one operation of
the depth stage's that did, F.interpolate on several channels, was replaced: engine/mvs/patchmatch.py),
so the packages with and without Ray are identical, byte for byte (tested).
"""

import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .errors import EngineError

MAX_WORKERS = 512
REQUIREMENTS = Path(__file__).resolve().parent / "requirements-ray.txt"


@dataclass(frozen=True)
class Workers:
    """How the per-photo work runs: ``count`` tasks at once, on a local Ray instance when over 1,
    on the Ray cluster at ``cluster`` when given (``auto``: the one ``ray start`` began on this machine)."""

    count: int = 1
    cluster: str = ""

    @property
    def distributed(self) -> bool:
        return self.count > 1 or bool(self.cluster)

    def describe(self) -> str:
        if self.cluster:
            return f"on the Ray cluster at {self.cluster}"
        return f"on {self.count} local Ray workers" if self.count > 1 else "in this process"


def check_workers(count: Any, cluster: Any) -> Workers:
    """The job's ``--workers`` / ``--cluster`` checked; JOB_INVALID naming the option otherwise."""
    if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= MAX_WORKERS:
        raise EngineError(
            "JOB_INVALID",
            f"--workers {count!r} is not a whole number from 1 to {MAX_WORKERS}",
            "give --workers 1 to work in this process, or the number of photos to work on at once "
            "(at most the machine's cores: each worker uses one)",
        )
    if not isinstance(cluster, str) or cluster != cluster.strip() or any(c.isspace() for c in cluster):
        raise EngineError(
            "JOB_INVALID",
            f"--cluster {cluster!r} is not a Ray address",
            "give the address 'ray start --head' printed (HOST:6379, or ray://HOST:10001), 'auto', or '' for none",
        )
    return Workers(count, cluster)


def require_ray(workers: Workers) -> None:
    """ENGINE_ENV_INCOMPLETE, with the command that installs it, when the job asks for Ray and it is
    not installed; called before any stage runs, so nothing is half done."""
    if workers.distributed:
        import_ray(workers)


def import_ray(workers: Workers) -> Any:
    """The ``ray`` module; ENGINE_ENV_INCOMPLETE naming the requirements file when it is not installed."""
    try:
        import ray  # optional: engine/requirements-ray.txt
    except ImportError:
        raise EngineError(
            "ENGINE_ENV_INCOMPLETE",
            f"running {workers.describe()} needs Ray, which the engine environment ({sys.executable}) lacks",
            f"install it: {sys.executable} -m pip install -r {REQUIREMENTS}, or run with --workers 1",
        ) from None
    return ray


_on_stop: list[Callable[[], None]] = []


def on_stop(callback: Callable[[], None]) -> None:
    """Have :func:`stop` call ``callback`` (engine/pool.py's Ray shutdown), once."""
    if callback not in _on_stop:
        _on_stop.append(callback)


def stop() -> None:
    """End what this process started to run tasks (a local Ray instance ends with it); the engine's
    command line calls it on the way out. A no-op when the work ran in this process."""
    while _on_stop:
        _on_stop.pop()()
