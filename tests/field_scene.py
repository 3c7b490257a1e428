"""A tiny analytic scene for the field tests: a textured sphere seen by a ring of
pinhole cameras, rendered exactly by ray-sphere intersection (numpy)."""

import numpy as np

from engine.core.camera import PinholeCamera
from engine.field.data import PhotoSet, View


def _look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """cam_from_world rotation, OpenCV axes (x right, y down, z forward)."""
    return PinholeCamera.look_at(center, target, np.eye(3), 1, 1).R


def sphere_views(
    count: int = 8, size=(48, 36), radius: float = 0.5, distance: float = 2.5, labels: bool = True
) -> list[View]:
    width, height = size
    focal = 0.9 * width
    k = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1.0]])
    views = []
    for i in range(count):
        angle = 2 * np.pi * i / count
        center = np.array([distance * np.cos(angle), distance * np.sin(angle), 0.4 * np.sin(3 * angle)])
        rotation = _look_at(center, np.zeros(3))
        v, u = np.mgrid[0:height, 0:width]
        cam = np.stack([(u + 0.5 - k[0, 2]) / focal, (v + 0.5 - k[1, 2]) / focal, np.ones_like(u, float)], -1)
        d = cam @ rotation
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        b = (d * center).sum(-1)
        disc = b**2 - (center @ center - radius**2)
        hit = disc > 0
        t = -b - np.sqrt(np.where(hit, disc, 0))
        p = center + d * t[..., None]
        n = p / radius
        # Colour bands by height and longitude: structure that a field has to learn.
        colour = np.stack(
            [
                0.5 + 0.4 * np.sin(6 * n[..., 2]),
                0.5 + 0.4 * np.cos(4 * np.arctan2(n[..., 1], n[..., 0])),
                0.3 + 0.3 * n[..., 0],
            ],
            -1,
        )
        image = np.where(hit[..., None], colour, np.array([0.9, 0.9, 1.0]))
        element = np.where(hit, np.where(n[..., 2] > 0, 5, 2), 0).astype(np.uint8) if labels else None
        camera = PinholeCamera.from_center(k, rotation, center, width, height, distance - 1.8, distance + 1.8)
        views.append(View(f"{i:03d}.png", (image.clip(0, 1) * 255).round().astype(np.uint8), camera, element=element))
    return views


def sphere_set(count: int = 8, eval_views=(3,), **kwargs) -> PhotoSet:
    rng = np.random.default_rng(0)
    points = rng.normal(size=(300, 3))
    points = 0.5 * points / np.linalg.norm(points, axis=1, keepdims=True)
    return PhotoSet(sphere_views(count, **kwargs), list(eval_views), points)


def sphere_depth(view: View, radius: float = 0.5) -> np.ndarray:
    """The exact z-depth map [H, W] of the sphere in ``view`` (NaN where a ray misses it)."""
    camera = view.camera
    height, width = view.image.shape[:2]
    v, u = np.mgrid[0:height, 0:width]
    cam = camera.pixel_directions(np.stack([u.ravel() + 0.5, v.ravel() + 0.5], 1))
    length = np.linalg.norm(cam, axis=1)
    d = (cam / length[:, None]) @ camera.R
    centre = camera.center
    b = d @ centre
    disc = b**2 - (centre @ centre - radius**2)
    t = -b - np.sqrt(np.where(disc > 0, disc, 0))
    return np.where(disc > 0, t / length, np.nan).reshape(height, width).astype(np.float32)
