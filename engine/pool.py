"""Running a stage's per-photo tasks as the job's workers say (engine/workers.py): one after the other
in this process (each with all of torch's threads), or at once on Ray (a local instance, or a
cluster; one thread a task), with the same results either way (issue 36, item 4): a task's
arithmetic does not depend on the number of threads that run it (tests/engine/test_workers.py
holds the depth maps to that, bit for bit).

A stage hands a :class:`Pool` a list of tasks (a module-level function and its arguments) and a
callback that commits each result in this process the way the stage always did; large inputs that
many tasks read go in once with :meth:`Pool.share`. Only this process writes the job folder: a
cluster's nodes need no shared disk, only the engine's requirements.
"""

import logging
import os
import socket
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from .cancel import restore_signal_handlers
from .errors import EngineError
from .tasks import InProcess, Tasks
from .workers import Workers, import_ray, on_stop

try:
    import ray
except ImportError:  # optional (engine/requirements-ray.txt): only --workers N over 1 or --cluster need it
    ray = None  # type: ignore[assignment]

log = logging.getLogger("engine.pool")

WORKER_THREADS = 1  # CPUs (and torch threads) of one task on a Ray worker: photo-level parallelism there
POLL_SECONDS = 0.25  # how often the driver looks at the cancel token while tasks run


def _remote_task(function: Callable[..., Any], *args: Any) -> Any:
    """A task on a Ray worker: torch's threads are the CPUs Ray gave it (:data:`WORKER_THREADS`); the
    driver cancels it with ``ray.cancel``, so it has no cancellation point of its own."""
    torch.set_num_threads(WORKER_THREADS)
    return function(*args, check=_no_cancel)


def _no_cancel() -> None:
    """The cancellation point of a task on a Ray worker: none (the driver stops it)."""


class Pool:
    """A stage's :class:`engine.tasks.TaskRunner` as the job's workers say (see the module's docstring);
    use one per stage run, cheap to make."""

    def __init__(self, workers: Workers, device: str = "cpu", *, on_ray: bool | None = None) -> None:
        # one GPU is one worker: on CUDA the tasks stay in this process, whatever --workers says;
        # ``on_ray`` True: on Ray even with one worker (the workers benchmark's baseline)
        self.workers = workers
        self.ray = (workers.distributed if on_ray is None else on_ray) and device == "cpu"
        if workers.distributed and not self.ray:
            log.info("the job computes on %s: its per-photo tasks run in this process, not on Ray", device)
        if self.ray:
            start(workers)

    def share(self, value: Any) -> Any:
        """``value`` put in Ray's object store once (a handle that a task given it as an argument
        receives as the value), or the value itself in this process."""
        return _started_ray().put(value) if self.ray else value

    def run(
        self, function: Callable[..., Any], tasks: Tasks, done: Callable[[Any, Any], None], check: Callable[[], None]
    ) -> None:
        """As :meth:`engine.tasks.TaskRunner.run`: in this process in order (each task calls ``check``
        between its steps); on Ray in the order they finish, the driver looking at ``check`` every
        :data:`POLL_SECONDS` and stopping the tasks still running on a cancel (those done were
        committed by ``done``). An exception a task raised is raised here (an EngineError as itself)."""
        if self.ray:
            _run_on_ray(function, tasks, done, check, self.workers)
        else:
            InProcess().run(function, tasks, done, check)

    def describe(self) -> str:
        return self.workers.describe() if self.ray else InProcess().describe()


def _run_on_ray(
    function: Callable[..., Any],
    tasks: Tasks,
    done: Callable[[Any, Any], None],
    check: Callable[[], None],
    workers: Workers,
) -> None:
    exceptions = _started_ray().exceptions
    remote = ray.remote(num_cpus=WORKER_THREADS, max_retries=0)(_remote_task)
    pending = {remote.remote(function, *args): key for key, args in tasks}
    try:
        while pending:
            check()
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=POLL_SECONDS)
            for ref in ready:
                key = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except exceptions.RayTaskError as failed:
                    raise _task_failure(failed) from None
                except (exceptions.WorkerCrashedError, exceptions.NodeDiedError, exceptions.ObjectLostError) as lost:
                    raise EngineError(
                        "WORKER_LOST",
                        f"a worker died while computing task {key!r} {workers.describe()} ({type(lost).__name__})",
                        "run again: the engine resumes at the first photo without a result; with fewer "
                        "--workers each has more memory",
                    ) from None
                done(key, result)
    except BaseException:  # a cancel, a failed task: stop what still runs, then let it rise
        for ref in pending:
            ray.cancel(ref, force=True)
        raise


def _task_failure(failed: Exception) -> BaseException:
    """What a task raised on its worker, as this process raises it."""
    cause = getattr(failed, "cause", None)
    return cause if isinstance(cause, BaseException) else RuntimeError(f"a worker's task failed: {failed}")


_started: Workers | None = None


def _started_ray() -> Any:
    """The ``ray`` module, its driver connected (:func:`start`) already."""
    if _started is None or ray is None or not ray.is_initialized():
        raise RuntimeError("Ray is not started: call engine.pool.start(workers) first")
    return ray


def start(workers: Workers) -> None:
    """Connect this process to Ray as ``workers`` asks (a local instance of ``count`` CPUs, or the
    cluster), once. WORKERS_UNAVAILABLE when the cluster does not answer."""
    global _started
    if _started == workers:
        return
    import_ray(workers)  # ENGINE_ENV_INCOMPLETE, naming the requirements file, when it is not installed
    stop()
    engine_dir = Path(__file__).resolve().parent
    options: dict[str, Any] = {
        "include_dashboard": False,
        "log_to_driver": False,
        "configure_logging": False,
        "ignore_reinit_error": True,
    }
    if workers.cluster:
        _check_reachable(workers)  # Ray itself retries an address that does not answer for minutes
        options["address"] = workers.cluster
        options["runtime_env"] = {"py_modules": [str(engine_dir)], "excludes": ["__pycache__"]}
    else:
        options["num_cpus"] = workers.count
        options["num_gpus"] = 0
        options["object_store_memory"] = 256 * 1024**2 * max(2, workers.count)
        options["runtime_env"] = {"env_vars": {"PYTHONPATH": _python_path(engine_dir.parent)}}
    try:
        ray.init(**options)
    except (ConnectionError, RuntimeError, ValueError, TimeoutError) as failed:
        raise EngineError(
            "WORKERS_UNAVAILABLE",
            f"Ray could not start {workers.describe()}: {failed}",
            "check the address (ray status on the cluster's head prints it), or run without --cluster",
        ) from None
    finally:
        restore_signal_handlers()  # Ray's driver takes SIGTERM/SIGINT; the engine's cancel wants them back
    _started = workers
    on_stop(stop)
    log.info("Ray started %s: %s", workers.describe(), ray.cluster_resources())


def _check_reachable(workers: Workers, seconds: float = 5.0) -> None:
    """WORKERS_UNAVAILABLE unless the cluster's ``HOST:PORT`` (or ``ray://HOST:PORT``) takes a TCP
    connection within ``seconds``; ``auto`` is left to Ray (it reads the address ``ray start`` wrote)."""
    address = workers.cluster.removeprefix("ray://")
    if address == "auto":
        return
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise EngineError(
            "JOB_INVALID",
            f"--cluster {workers.cluster!r} is not HOST:PORT",
            "give the address 'ray start --head' printed (HOST:6379, or ray://HOST:10001), or 'auto'",
        )
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=seconds).close()
    except OSError as refused:
        raise EngineError(
            "WORKERS_UNAVAILABLE",
            f"the Ray cluster at {workers.cluster} does not answer ({refused})",
            "start it (ray start --head on the head node) or check the address (ray status prints it), "
            "or run without --cluster",
        ) from None


def stop() -> None:
    """Disconnect from Ray (a local instance ends with it); a no-op when it was not started."""
    global _started
    if _started is None:
        return
    _started = None
    if ray is not None and ray.is_initialized():
        ray.shutdown()


def _python_path(root: Path) -> str:
    """The local workers' import path: the engine's parent folder first, then what this process had."""
    existing = os.environ.get("PYTHONPATH", "")
    return os.pathsep.join([str(root), existing]) if existing else str(root)
