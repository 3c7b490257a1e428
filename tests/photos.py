"""Test photo sets, made on the fly (engine environment: needs numpy and OpenCV).

    python -m tests.photos OUT_DIR COUNT [WIDTH HEIGHT]

writes COUNT distinct textured JPEGs: crops of the Strecha fountain photos when
../shared/data is present, else blurred noise. The add-on tests call this with the
engine interpreter, since Blender's side has no OpenCV.
"""

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
FOUNTAIN = SHARED_DATA / "strecha" / "fountain-P11" / "images"


def make_photos(folder: Path, count: int, size=(640, 480), prefix: str = "p", offset: int = 0) -> list[Path]:
    """Write ``count`` distinct photos named ``<prefix>000.jpg``...; returns their paths."""
    import cv2
    import numpy as np

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(offset + count)
    sources = sorted(FOUNTAIN.glob("*.jpg")) if FOUNTAIN.is_dir() else []
    paths = []
    for i in range(offset, offset + count):
        if sources:
            image = cv2.imread(str(sources[i % len(sources)]))
            dx, dy = (i * 7) % 200, (i * 11) % 150
            image = image[dy : dy + 800, dx : dx + 1200]
        else:
            image = (rng.random((600, 800, 3)) * 255).astype(np.uint8)
            image = cv2.GaussianBlur(image, (0, 0), 3)
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        path = folder / f"{prefix}{i - offset:03d}.jpg"
        cv2.imwrite(str(path), image, [cv2.IMWRITE_JPEG_QUALITY, 92])
        paths.append(path)
    return paths


if __name__ == "__main__":
    out, count = Path(sys.argv[1]), int(sys.argv[2])
    size = (int(sys.argv[3]), int(sys.argv[4])) if len(sys.argv) > 4 else (640, 480)
    make_photos(out, count, size)
