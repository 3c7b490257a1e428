"""A photo's depth map as the depth stage stores it, and the stage's outputs as the
stages after it read them.

``depth/<set id>/maps/<photo stem>.npz`` holds ``depth`` (z-depth in unit-box lengths,
NaN where the stage has no depth), ``normal`` ([H, W, 3], camera frame), ``confidence``
([0, 1]) and the camera the map is in (``K`` at the map's size, ``cam_from_world``).
``previews/<photo stem>.png`` shows photo | depth | normal | confidence.
"""

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .. import files
from ..core.camera import PinholeCamera
from ..image_files import write_image


@dataclass
class DepthMap:
    name: str  # the photo's working name
    camera: PinholeCamera  # at the map's size, unit frame
    depth: np.ndarray  # [H, W] float32, NaN: unknown
    normal: np.ndarray  # [H, W, 3] float32, camera frame
    confidence: np.ndarray  # [H, W] float32 in [0, 1] (0 where depth is NaN)

    def save(self, path: Path) -> None:
        files.save_npz(
            path,
            depth=self.depth.astype(np.float32),
            normal=self.normal.astype(np.float16),
            confidence=self.confidence.astype(np.float16),
            K=self.camera.K,
            cam_from_world=self.camera.cam_from_world,
            name=self.name,
            near_far=np.array([self.camera.near, self.camera.far]),
        )

    @classmethod
    def load(cls, path: Path) -> "DepthMap":
        npz = files.load_npz(path)
        depth = npz["depth"].astype(np.float32)
        near, far = (float(v) for v in npz["near_far"])
        camera = PinholeCamera(
            npz["K"].astype(float), npz["cam_from_world"].astype(float), depth.shape[1], depth.shape[0], near, far
        )
        return cls(
            str(npz["name"]), camera, depth, npz["normal"].astype(np.float32), npz["confidence"].astype(np.float32)
        )

    @property
    def valid_share(self) -> float:
        return float(np.isfinite(self.depth).mean())


def colourise_depth(depth: np.ndarray) -> np.ndarray:
    """RGB uint8 [H, W, 3]: near red, far blue (turbo), black where unknown."""
    valid = np.isfinite(depth)
    out = np.zeros(depth.shape + (3,), np.uint8)
    if not valid.any():
        return out
    inverse = np.zeros_like(depth)
    inverse[valid] = 1.0 / depth[valid]
    lo, hi = np.percentile(inverse[valid], [2, 98])
    scaled = np.clip((inverse - lo) / max(hi - lo, 1e-12), 0, 1)
    colour = cv2.applyColorMap((255 * scaled).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
    out[valid] = colour[valid]
    return out


def write_preview(path: Path, photo: np.ndarray, depth_map: DepthMap) -> None:
    """photo | depth | normal | confidence, at the map's size."""
    h, w = depth_map.depth.shape
    image = cv2.resize(photo, (w, h), interpolation=cv2.INTER_AREA)
    valid = np.isfinite(depth_map.depth)
    normal = np.zeros((h, w, 3), np.uint8)
    # camera frame: x right, y down, z forward; shown as the usual normal-map colours
    shown = depth_map.normal * np.array([1.0, -1.0, -1.0])
    normal[valid] = np.clip((shown[valid] + 1) * 127.5, 0, 255).astype(np.uint8)
    confidence = cv2.applyColorMap((255 * np.clip(depth_map.confidence, 0, 1)).astype(np.uint8), cv2.COLORMAP_VIRIDIS)[
        ..., ::-1
    ].copy()
    confidence[~valid] = 0
    tiles = np.concatenate([image, colourise_depth(depth_map.depth), normal, confidence], 1)
    write_image(path, cv2.cvtColor(tiles, cv2.COLOR_RGB2BGR))
