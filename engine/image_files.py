"""Image files the engine writes, whole or absent (through ``engine.files``), encoded by OpenCV."""

from pathlib import Path
from typing import Any

import cv2

from .errors import EngineError
from .files import write_bytes


def write_image(path: Path, image: Any, params: list[int] | None = None) -> None:
    """Encode ``image`` (OpenCV's channel order: BGR, grey, or BGRA) by ``path``'s suffix."""
    path = Path(path)
    ok, encoded = cv2.imencode(path.suffix, image, params or [])
    if not ok:
        raise EngineError(
            "FILE_ERROR",
            f"cannot encode {path} as {path.suffix} (OpenCV refused the "
            f"{getattr(image, 'shape', '?')} {getattr(image, 'dtype', '')} image)",
            "this is a bug in Yingzao if it repeats; please report it with the job's engine.log",
        )
    write_bytes(path, encoded.tobytes())


def write_rgb(path: Path, rgb: Any, params: list[int] | None = None) -> None:
    """Encode an RGB (or RGBA) array; OpenCV wants BGR."""
    code = cv2.COLOR_RGBA2BGRA if rgb.ndim == 3 and rgb.shape[2] == 4 else cv2.COLOR_RGB2BGR
    write_image(path, cv2.cvtColor(rgb, code), params)
