"""``python -m tests.fault_engine ARGS``: the real engine CLI with one injected file-system fault.

The fault corpus (tests/engine/test_faults.py) runs this where a fault cannot be made for
real on every machine (a full disk where no tmpfs can be mounted): ``YZ_FAULT_WRITE=N``
makes the Nth atomic write of the run (``engine.files.atomic_file``, counting from 1) fail
with ``YZ_FAULT_ERRNO`` (default ENOSPC) before it writes a byte; ``YZ_FAULT_IMAGES=1``
makes every image encoding report failure, as ``cv2.imencode`` does on a broken codec.
Everything else is the engine as shipped.
"""

import contextlib
import errno
import os
import sys

from engine import cli, files

_count = [0]
_real_atomic_file = files.atomic_file


@contextlib.contextmanager
def _failing_atomic_file(path, mode="wb"):
    _count[0] += 1
    if _count[0] == int(os.environ.get("YZ_FAULT_WRITE", "0")):
        number = getattr(errno, os.environ.get("YZ_FAULT_ERRNO", "ENOSPC"))
        raise files.os_error(OSError(number, os.strerror(number), str(path)), path)
    with _real_atomic_file(path, mode) as stream:
        yield stream


def _install() -> None:
    files.atomic_file = _failing_atomic_file
    if os.environ.get("YZ_FAULT_IMAGES") == "1":
        import cv2

        cv2.imencode = lambda *args, **kwargs: (False, None)


if __name__ == "__main__":
    _install()
    sys.exit(cli.main(sys.argv[1:]))
