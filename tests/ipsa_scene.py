"""Photos whose labels are known exactly, for IPSA tests (numpy only).

A photo is a field of one texture (fine horizontal stripes, the "stele" class) with
rectangles of a second texture (a checkerboard, the "inscription" class); which pixel
shows which texture is the label. Neither the shipped weights nor any dataset has seen
these textures as these classes, so what a network gets right here it learned here.
"""

import numpy as np

BACKGROUND_CLASS = 11  # stele
PATCH_CLASS = 9  # inscription


def texture_photo(rng: np.random.Generator, width: int, height: int, patches: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """(photo [H, W, 3] uint8 RGB, element labels [H, W] uint8)."""
    v, u = np.mgrid[0:height, 0:width]
    stripes = ((v // 3) % 2).astype(np.float32)
    checker = (((u // 6) + (v // 6)) % 2).astype(np.float32)
    labels = np.full((height, width), BACKGROUND_CLASS, np.uint8)
    for _ in range(patches):
        w, h = int(rng.integers(width // 6, width // 3)), int(rng.integers(height // 6, height // 3))
        x, y = int(rng.integers(0, width - w)), int(rng.integers(0, height - h))
        labels[y : y + h, x : x + w] = PATCH_CLASS
    patch = labels == PATCH_CLASS
    grey = np.where(patch, 0.25 + 0.5 * checker, 0.35 + 0.3 * stripes)
    tint = np.where(patch[..., None], [0.9, 0.8, 0.6], [0.7, 0.75, 0.8])
    photo = grey[..., None] * tint + rng.normal(0, 0.02, (height, width, 3))
    return (np.clip(photo, 0, 1) * 255).astype(np.uint8), labels
