"""The engine's one pinhole camera: intrinsics, pose and image size, with projection,
back-projection and rays on numpy and torch.

Conventions (those of COLMAP and OpenCV, as everywhere in the engine): ``cam_from_world``
maps world points into the camera frame, x right, y down, z forward; pixel coordinates
are continuous with the top-left pixel's centre at (0.5, 0.5), so pixel (row i, column j)
is the coordinate (j + 0.5, i + 0.5) and ``floor(u)`` is a column index. Depth is the
camera-frame z, not the distance along the ray.

Every stage uses this one type: the field's views, the depth stage's maps, the surface's
coverage and fusion, the photo labels and the texture bake. A photo with its camera is
``engine.field.data.View`` (unit frame) or ``engine.extract.bake.Photo`` (the mesh's
frame); neither repeats the projection.
"""

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class PinholeCamera:
    K: np.ndarray  # [3, 3] intrinsics in pixels
    cam_from_world: np.ndarray  # [4, 4]
    width: int
    height: int
    near: float = 0.0  # z-depth range the photo's content lies in (0 / inf: unknown)
    far: float = float("inf")

    @classmethod
    def from_center(cls, intrinsics: np.ndarray, rotation: np.ndarray, center: np.ndarray, width: int, height: int,
                    near: float = 0.0, far: float = float("inf")) -> "PinholeCamera":
        """The camera with cam_from_world rotation ``rotation`` [3, 3] whose centre is ``center`` [3]."""
        rotation = np.asarray(rotation, float)
        pose = np.eye(4)
        pose[:3, :3] = rotation
        pose[:3, 3] = -rotation @ np.asarray(center, float)
        return cls(np.asarray(intrinsics, float), pose, int(width), int(height), float(near), float(far))

    @property
    def R(self) -> np.ndarray:
        return self.cam_from_world[:3, :3]

    @property
    def t(self) -> np.ndarray:
        return self.cam_from_world[:3, 3]

    @property
    def center(self) -> np.ndarray:
        """The camera centre in world coordinates [3]."""
        return -self.R.T @ self.t

    @property
    def size(self) -> tuple[int, int]:
        return self.width, self.height

    def scaled(self, width: int, height: int) -> "PinholeCamera":
        """The same camera for the image resized to ``width`` x ``height`` pixels."""
        k = self.K.copy()
        k[0] *= width / self.width
        k[1] *= height / self.height
        return PinholeCamera(k, self.cam_from_world, int(width), int(height), self.near, self.far)

    def scaled_to_side(self, max_side: int) -> "PinholeCamera":
        """Scaled so the long side is at most ``max_side`` pixels (never up)."""
        factor = min(1.0, max_side / max(self.width, self.height))
        return self.scaled(max(1, int(round(self.width * factor))), max(1, int(round(self.height * factor))))

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points [N, 3] in the camera frame [N, 3]."""
        return points @ self.R.T + self.t

    def project(self, points: np.ndarray, min_depth: float = 1e-12) -> tuple[np.ndarray, np.ndarray]:
        """(pixel coordinates [N, 2], z-depth [N]) of world points [N, 3]. The division
        uses max(z, ``min_depth``), so points behind the camera get finite coordinates far
        outside the image; callers mask with ``z > near``."""
        cam = self.to_camera(np.asarray(points, float))
        z = cam[:, 2]
        safe = np.maximum(z, min_depth)
        uv = np.stack([self.K[0, 0] * cam[:, 0] / safe + self.K[0, 2],
                       self.K[1, 1] * cam[:, 1] / safe + self.K[1, 2]], 1)
        return uv, z

    def unproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """World points [N, 3] at z-depth ``depth`` [N] behind pixel coordinates ``uv`` [N, 2]."""
        cam = self.pixel_directions(uv) * np.asarray(depth, float)[:, None]
        return (cam - self.t) @ self.R  # R^T (x - t) for row vectors

    def pixel_directions(self, uv: np.ndarray) -> np.ndarray:
        """Camera-frame directions [N, 3] with z = 1 through pixel coordinates [N, 2]."""
        uv = np.asarray(uv, float)
        return np.stack([(uv[:, 0] - self.K[0, 2]) / self.K[0, 0], (uv[:, 1] - self.K[1, 2]) / self.K[1, 1],
                         np.ones(len(uv))], 1)

    def pixel_grid(self) -> np.ndarray:
        """Coordinates [H * W, 2] of every pixel centre, row-major."""
        v, u = np.mgrid[0:self.height, 0:self.width]
        return np.stack([u.ravel() + 0.5, v.ravel() + 0.5], 1).astype(float)

    def rays(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(origins [N, 3], unit world directions [N, 3]) through pixel coordinates [N, 2]."""
        d = self.pixel_directions(uv)
        d = (d / np.linalg.norm(d, axis=1, keepdims=True)) @ self.R
        return np.broadcast_to(self.center, d.shape).copy(), d

    def relative_to(self, other: "PinholeCamera") -> tuple[np.ndarray, np.ndarray]:
        """(R, t) with x_self = R x_other + t for camera-frame points of ``other``."""
        rotation = self.R @ other.R.T
        return rotation, self.t - rotation @ other.t

    # ------------------------------------------------------------------ torch

    def to_camera_torch(self, points: "Any") -> "Any":
        """``to_camera`` for a torch tensor of points [..., 3] (any device, its dtype). The
        tensor's own methods make the constants, so this module never imports torch."""
        return points @ points.new_tensor(self.R).T + points.new_tensor(self.t)

    def project_torch(self, points: "Any", min_depth: float = 1e-12) -> tuple["Any", "Any"]:
        """``project`` for a torch tensor of points [..., 3] (any device); returns (uv [..., 2], z [...])."""
        cam = self.to_camera_torch(points)
        z = cam[..., 2]
        focal = points.new_tensor([self.K[0, 0], self.K[1, 1]])
        principal = points.new_tensor([self.K[0, 2], self.K[1, 2]])
        return cam[..., :2] / z.clamp(min=min_depth)[..., None] * focal + principal, z
