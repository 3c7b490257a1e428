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


def pixel_centres(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The coordinates [N, 2] of the centres of pixels in columns ``u`` and rows ``v`` [N]."""
    return np.stack([np.asarray(u, float) + 0.5, np.asarray(v, float) + 0.5], 1)


@dataclass(frozen=True)
class PinholeCamera:
    K: np.ndarray  # [3, 3] intrinsics in pixels
    cam_from_world: np.ndarray  # [4, 4]
    width: int
    height: int
    near: float = 0.0  # z-depth range the photo's content lies in (0 / inf: unknown)
    far: float = float("inf")

    @classmethod
    def from_center(
        cls,
        intrinsics: np.ndarray,
        rotation: np.ndarray,
        center: np.ndarray,
        width: int,
        height: int,
        near: float = 0.0,
        far: float = float("inf"),
    ) -> "PinholeCamera":
        """The camera with cam_from_world rotation ``rotation`` [3, 3] whose centre is ``center`` [3]."""
        rotation = np.asarray(rotation, float)
        pose = np.eye(4)
        pose[:3, :3] = rotation
        pose[:3, 3] = -rotation @ np.asarray(center, float)
        return cls(np.asarray(intrinsics, float), pose, int(width), int(height), float(near), float(far))

    @classmethod
    def look_at(
        cls,
        center: np.ndarray,
        target: np.ndarray,
        intrinsics: np.ndarray,
        width: int,
        height: int,
        up: tuple[float, float, float] = (0.0, 0.0, 1.0),
        near: float = 0.0,
        far: float = float("inf"),
    ) -> "PinholeCamera":
        """The camera at ``center`` looking at ``target``, its x axis level (across ``up``) and its y axis
        down the image (OpenCV axes). Refuses a view along ``up``, which has no level x axis."""
        center = np.asarray(center, float)
        forward = np.asarray(target, float) - center
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, np.asarray(up, float))
        if np.linalg.norm(right) < 1e-9:
            raise ValueError("look_at: the view is along the up direction, so no level x axis exists")
        right /= np.linalg.norm(right)
        return cls.from_center(
            intrinsics, np.stack([right, np.cross(forward, right), forward]), center, width, height, near, far
        )

    @classmethod
    def from_record(cls, record: dict[str, Any]) -> "PinholeCamera":
        """The camera of a JSON record with ``K``, ``cam_from_world``, ``width`` and ``height`` (a result
        package's camera, a sample scene's ground truth); ``near``/``far`` when it has them."""
        return cls(
            np.asarray(record["K"], float),
            np.asarray(record["cam_from_world"], float),
            int(record["width"]),
            int(record["height"]),
            float(record.get("near", 0.0)),
            float(record.get("far", float("inf"))),
        )

    def to_record(self) -> dict[str, Any]:
        """The JSON record :meth:`from_record` reads (without the depth range)."""
        return {
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "cam_from_world": self.cam_from_world.tolist(),
        }

    @property
    def projection_matrix(self) -> np.ndarray:
        """K [R | t] [3, 4]: world points (homogeneous) to pixel coordinates (homogeneous)."""
        return self.K @ self.cam_from_world[:3]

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
        uv = np.stack(
            [self.K[0, 0] * cam[:, 0] / safe + self.K[0, 2], self.K[1, 1] * cam[:, 1] / safe + self.K[1, 2]], 1
        )
        return uv, z

    def unproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """World points [N, 3] at z-depth ``depth`` [N] behind pixel coordinates ``uv`` [N, 2]."""
        cam = self.pixel_directions(uv) * np.asarray(depth, float)[:, None]
        return (cam - self.t) @ self.R  # R^T (x - t) for row vectors

    def pixel_directions(self, uv: np.ndarray) -> np.ndarray:
        """Camera-frame directions [N, 3] with z = 1 through pixel coordinates [N, 2]."""
        uv = np.asarray(uv, float)
        return np.stack(
            [(uv[:, 0] - self.K[0, 2]) / self.K[0, 0], (uv[:, 1] - self.K[1, 2]) / self.K[1, 1], np.ones(len(uv))], 1
        )

    def ray_lengths(self, uv: np.ndarray) -> np.ndarray:
        """|(x, y, 1)| through pixel coordinates [N, 2]: the distance along each unit ray per unit of
        z-depth (a z-depth times it is the distance from the centre)."""
        return np.linalg.norm(self.pixel_directions(uv), axis=1)

    def pixel_grid(self) -> np.ndarray:
        """Coordinates [H * W, 2] of every pixel centre, row-major."""
        v, u = np.mgrid[0 : self.height, 0 : self.width]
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
