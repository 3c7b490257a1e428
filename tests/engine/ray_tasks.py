"""Tasks for tests/engine/test_workers.py, in a module of their own: a Ray worker imports a task's
function by its module's name, which for a test file pytest gives differently."""

import os
import time

import numpy as np
import torch

from engine.errors import EngineError


def squared(x: np.ndarray, pause: float = 0.0, *, check) -> tuple[np.ndarray, int, int]:
    check()
    time.sleep(pause)
    return x * x, torch.get_num_threads(), os.getpid()


def refused(name: str, *, check) -> None:
    raise EngineError("PHOTOS_NOT_FOUND", f"{name} is gone", "put it back")


def crash(code: int, *, check) -> None:
    os._exit(code)  # what a worker killed for memory looks like to the driver
