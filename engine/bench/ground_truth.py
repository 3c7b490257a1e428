"""Reading ground-truth cameras (the Strecha ``.camera`` format)."""

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class GroundTruthCamera:
    name: str  # the image file name
    K: np.ndarray  # [3, 3] pixels, COLMAP's convention (top-left pixel centre at 0.5, 0.5)
    cam_from_world: np.ndarray  # [4, 4], metres
    width: int
    height: int

    @property
    def center(self) -> np.ndarray:
        r, t = self.cam_from_world[:3, :3], self.cam_from_world[:3, 3]
        return -r.T @ t


def read_strecha_camera(path: Path) -> GroundTruthCamera:
    """One ``<image>.camera`` file: K, distortion (zeros), R (world_from_camera), C, size.

    A world point X projects as x ~ K R^T (X - C); K uses the pixel-centre-at-0
    convention, shifted here by half a pixel to COLMAP's.
    """
    rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
    k = np.array(rows[0:3], float)
    world_from_camera = np.array(rows[4:7], float)
    center = np.array(rows[7], float)
    width, height = (int(v) for v in rows[8][:2])
    k[0, 2] += 0.5
    k[1, 2] += 0.5
    cam_from_world = np.eye(4)
    cam_from_world[:3, :3] = world_from_camera.T
    cam_from_world[:3, 3] = -world_from_camera.T @ center
    return GroundTruthCamera(path.name.removesuffix(".camera"), k, cam_from_world, width, height)


def read_strecha_scene(scene: Path) -> dict[str, GroundTruthCamera]:
    """{image name: camera} for a folder with ``images/`` and ``gt_cameras/``."""
    cameras = {}
    for path in sorted((scene / "gt_cameras").glob("*.camera")):
        camera = read_strecha_camera(path)
        cameras[camera.name] = camera
    if not cameras:
        raise FileNotFoundError(f"no ground-truth cameras (*.camera) in {scene / 'gt_cameras'}")
    return cameras
