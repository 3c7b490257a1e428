"""Choosing the compute device: ``auto`` takes CUDA when torch sees a GPU."""

import os

from .errors import EngineError


def detect_device(requested: str) -> str:
    """ "cpu" or "cuda:<GPU name>" for the requested "auto", "cpu" or "cuda"."""
    try:
        import torch
    except ImportError as exc:
        raise EngineError(
            "ENGINE_ENV_INCOMPLETE",
            f"the engine's Python environment has no torch ({exc})",
            "run 'Set up engine' in the add-on's preferences, or "
            "pip install -r engine/requirements.txt into the engine environment",
        ) from None
    has_cuda = torch.cuda.is_available()
    if requested == "cuda" and not has_cuda:
        raise EngineError(
            "DEVICE_UNAVAILABLE",
            "CUDA was requested but torch sees no CUDA GPU "
            f"(torch {torch.__version__}, built {'with' if torch.version.cuda else 'without'} CUDA)",
            "choose device 'auto' or 'cpu', or install a CUDA build of torch in the engine environment",
        )
    if requested in ("auto", "cuda") and has_cuda:
        return f"cuda:{torch.cuda.get_device_name(0)}"
    return "cpu"


def cpu_threads() -> int:
    """Threads for torch on the CPU: ``OMP_NUM_THREADS`` when set (to run two trainings side by side on
    a small machine without oversubscribing it), else every core this process may use."""
    try:
        wanted = int(os.environ.get("OMP_NUM_THREADS", "0"))
    except ValueError:
        wanted = 0
    if wanted > 0:
        return wanted
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)
