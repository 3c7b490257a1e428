"""Synthetic photo sets with exact cameras, rendered with numpy and OpenCV (engine environment).

A textured floor (z = 0) and back wall (y = WALL_Y), optionally with ArUco markers of
known size lying on the floor, seen by pinhole cameras on an arc in front of the
wall. Every pixel is ray-cast onto the nearer plane and textured by bilinear lookup,
so the ground truth is exact: metres, cam_from_world (OpenCV axes), K in COLMAP's
pixel convention (the top-left pixel centre at 0.5, 0.5).
"""

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from engine.core.camera import PinholeCamera

FLOOR_HALF = 1.5  # the floor spans [-1.5, 1.5] m in x and y
WALL_Y = 1.5
WALL_HEIGHT = 2.0
TEXELS_PER_M = 700


@dataclass
class SyntheticScene:
    images: dict[str, Path] = field(default_factory=dict)
    K: np.ndarray | None = None
    cam_from_world: dict[str, np.ndarray] = field(default_factory=dict)
    markers: dict[int, np.ndarray] = field(default_factory=dict)  # id -> corners [4, 3] m

    def centers(self) -> dict[str, np.ndarray]:
        return {n: -m[:3, :3].T @ m[:3, 3] for n, m in self.cam_from_world.items()}


def _noise_texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """Grey multi-scale noise with strong local contrast, good for SIFT."""
    import cv2

    texture = np.zeros((height, width), np.float32)
    for sigma, weight in ((1.0, 0.35), (3.0, 0.3), (9.0, 0.25), (27.0, 0.1)):
        layer = cv2.GaussianBlur(rng.standard_normal((height, width)).astype(np.float32), (0, 0), sigma)
        texture += weight * layer / (layer.std() + 1e-6)
    texture = (texture - texture.min()) / (np.ptp(texture) + 1e-6)
    return (40 + 180 * texture).astype(np.uint8)


def look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """cam_from_world (OpenCV axes: x right, y down, z forward) for a camera at ``center``."""
    return PinholeCamera.look_at(center, target, np.eye(3), 1, 1).cam_from_world


def render_scene(
    out: Path,
    *,
    views: int = 12,
    size=(640, 480),
    focal: float = 560.0,
    marker_size: float = 0.0,
    marker_positions=((-0.45, -0.35), (0.45, -0.35), (-0.45, 0.35), (0.45, 0.35)),
    dictionary: str = "DICT_4X4_50",
    seed: int = 0,
    arc_deg: float = 70.0,
    arc_centre_deg: float = 0.0,
    identical: bool = False,
) -> SyntheticScene:
    """Render ``views`` photos into ``out``; with ``marker_size`` > 0, markers 0, 1, ... on the floor.

    ``identical`` puts every camera at the same spot (a set without parallax); ``arc_centre_deg``
    turns the cameras' arc about the scene (the same scene seen from another side with the same
    ``seed``).
    """
    import cv2

    rng = np.random.default_rng(seed)
    out.mkdir(parents=True, exist_ok=True)
    floor_px = int(2 * FLOOR_HALF * TEXELS_PER_M)
    floor = _noise_texture(rng, floor_px, floor_px)
    wall = _noise_texture(rng, int(WALL_HEIGHT * TEXELS_PER_M), floor_px)
    scene = SyntheticScene()
    if marker_size > 0:
        aruco = cv2.aruco
        vocabulary = aruco.getPredefinedDictionary(getattr(aruco, dictionary))
        side_px = int(round(marker_size * TEXELS_PER_M))
        border = max(4, side_px // 6)
        for marker_id, (x, y) in enumerate(marker_positions):
            tile = np.full((side_px + 2 * border, side_px + 2 * border), 255, np.uint8)
            tile[border : border + side_px, border : border + side_px] = aruco.generateImageMarker(
                vocabulary, marker_id, side_px
            )
            # Texture row r holds y = FLOOR_HALF - r / TEXELS_PER_M (north up in the texture).
            col0 = int(round((x + FLOOR_HALF) * TEXELS_PER_M - side_px / 2)) - border
            row0 = int(round((FLOOR_HALF - y) * TEXELS_PER_M - side_px / 2)) - border
            floor[row0 : row0 + tile.shape[0], col0 : col0 + tile.shape[1]] = tile
            # The marker's outer corners (its black square), in the order OpenCV reports them:
            # top-left, top-right, bottom-right, bottom-left of the texture image.
            c0, r0 = col0 + border, row0 + border
            corners = [(c0, r0), (c0 + side_px, r0), (c0 + side_px, r0 + side_px), (c0, r0 + side_px)]
            scene.markers[marker_id] = np.array(
                [[c / TEXELS_PER_M - FLOOR_HALF, FLOOR_HALF - r / TEXELS_PER_M, 0.0] for c, r in corners]
            )
    scene.K = np.array([[focal, 0, size[0] / 2], [0, focal, size[1] / 2], [0, 0, 1.0]])
    # Rendered at twice the size and area-averaged down, like a camera's pixels: point
    # samples of the fine texture would alias into features that no other view sees.
    ss = 2
    width, height = size[0] * ss, size[1] * ss
    k = np.array([[focal * ss, 0, width / 2], [0, focal * ss, height / 2], [0, 0, 1.0]])
    target = np.array([0.0, 0.3, 0.4])
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    pixels = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1)
    rays_cam = pixels @ np.linalg.inv(k).T
    for i in range(views):
        t = 0.5 if identical else i / max(1, views - 1)
        azimuth = np.radians(arc_centre_deg - arc_deg / 2 + arc_deg * t)
        radius = 2.6 + (0.0 if identical else 0.25 * np.sin(3 * t))
        height_m = 1.3 + (0.0 if identical else 0.35 * (i % 2))
        center = np.array([radius * np.sin(azimuth), -radius * np.cos(azimuth) + 0.3, height_m])
        pose = look_at(center, target)
        rays = rays_cam @ pose[:3, :3]  # world directions (R^T d)
        image = np.zeros(u.size, np.float32)
        depth = np.full(u.size, np.inf)
        # Floor: z = 0.
        t_floor = -center[2] / np.where(np.abs(rays[:, 2]) > 1e-9, rays[:, 2], np.nan)
        hit = center + t_floor[:, None] * rays
        ok = (t_floor > 0) & (np.abs(hit[:, 0]) < FLOOR_HALF) & (hit[:, 1] > -FLOOR_HALF) & (hit[:, 1] < WALL_Y)
        cols = (hit[:, 0] + FLOOR_HALF) * TEXELS_PER_M - 0.5
        rows = (FLOOR_HALF - hit[:, 1]) * TEXELS_PER_M - 0.5
        image[ok] = _sample(floor, cols, rows, (height, width))[ok]
        depth[ok] = t_floor[ok]
        # Wall: y = WALL_Y.
        t_wall = (WALL_Y - center[1]) / np.where(np.abs(rays[:, 1]) > 1e-9, rays[:, 1], np.nan)
        hit = center + t_wall[:, None] * rays
        ok = (
            (t_wall > 0)
            & (t_wall < depth)
            & (np.abs(hit[:, 0]) < FLOOR_HALF)
            & (hit[:, 2] > 0)
            & (hit[:, 2] < WALL_HEIGHT)
        )
        cols = (hit[:, 0] + FLOOR_HALF) * TEXELS_PER_M - 0.5
        rows = (WALL_HEIGHT - hit[:, 2]) * TEXELS_PER_M - 0.5
        image[ok] = _sample(wall, cols, rows, (height, width))[ok]
        picture = cv2.resize(image.reshape(height, width), size, interpolation=cv2.INTER_AREA)
        if identical:
            picture = picture + rng.normal(0, 1.5, picture.shape)
        picture = np.clip(picture + 0.5, 0, 255).astype(np.uint8)
        name = f"view{i:02d}.png"
        cv2.imwrite(str(out / name), cv2.cvtColor(picture, cv2.COLOR_GRAY2BGR))
        scene.images[name] = out / name
        scene.cam_from_world[name] = pose
    return scene


def _sample(texture: np.ndarray, cols: np.ndarray, rows: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bilinear texture lookup at every pixel (invalid coordinates give anything; callers mask)."""
    import cv2

    map_x = np.nan_to_num(cols, nan=-1.0).astype(np.float32).reshape(shape)
    map_y = np.nan_to_num(rows, nan=-1.0).astype(np.float32).reshape(shape)
    return cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT).ravel().astype(np.float32)
