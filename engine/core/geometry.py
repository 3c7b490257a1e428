"""Small, exact geometry on numpy: similarity transforms, alignment, triangulation.

Conventions used across the engine: a pose ``cam_from_world`` is a 4x4 matrix that
maps world points (column vectors, homogeneous) into the camera frame, with the
camera looking down +z, x right and y down (OpenCV / COLMAP). Camera centres are
``-R^T t``. Lengths are in the frame's own units (model units, or metres once a
scale is known).
"""

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Similarity:
    """x' = scale * R x + t."""

    scale: float
    rotation: np.ndarray  # [3, 3]
    translation: np.ndarray  # [3]

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform points [N, 3]."""
        return self.scale * points @ self.rotation.T + self.translation

    def matrix(self) -> np.ndarray:
        """The 4x4 matrix of this transform."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def inverse(self) -> "Similarity":
        r_inv = self.rotation.T
        return Similarity(1.0 / self.scale, r_inv, -(r_inv @ self.translation) / self.scale)

    @staticmethod
    def from_matrix(m: np.ndarray) -> "Similarity":
        m = np.asarray(m, dtype=float)
        scale = float(np.cbrt(np.linalg.det(m[:3, :3])))
        return Similarity(scale, m[:3, :3] / scale, m[:3, 3].copy())


def align_similarity(source: np.ndarray, target: np.ndarray) -> Similarity:
    """The least-squares similarity mapping ``source`` [N, 3] onto ``target`` [N, 3].

    Umeyama's closed form (IEEE PAMI 13(4), 1991); needs N >= 3 non-collinear points.
    """
    source, target = np.asarray(source, float), np.asarray(target, float)
    if source.shape != target.shape or source.shape[0] < 3:
        raise ValueError("need at least 3 corresponding points of the same shape")
    mu_s, mu_t = source.mean(0), target.mean(0)
    s, t = source - mu_s, target - mu_t
    covariance = t.T @ s / len(source)
    u, d, vt = np.linalg.svd(covariance)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    rotation = u @ sign @ vt
    variance = (s**2).sum() / len(source)
    scale = float(np.trace(np.diag(d) @ sign) / variance)
    return Similarity(scale, rotation, mu_t - scale * rotation @ mu_s)


def camera_center(cam_from_world: np.ndarray) -> np.ndarray:
    r, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    return -r.T @ t


def rotation_angle_deg(r_a: np.ndarray, r_b: np.ndarray) -> float:
    """The angle of the rotation between two rotation matrices, in degrees."""
    cos = (np.trace(r_a @ r_b.T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def triangulate(projections: list[np.ndarray], pixels: list[np.ndarray]) -> np.ndarray:
    """One point [3] from >= 2 views: projection matrices [3, 4] and pixels [2] (linear DLT).

    Pixels follow COLMAP's convention (the centre of the top-left pixel is 0.5, 0.5).
    """
    rows = []
    for p, (u, v) in zip(projections, pixels):
        rows.append(u * p[2] - p[0])
        rows.append(v * p[2] - p[1])
    a = np.asarray(rows)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    _, _, vt = np.linalg.svd(a)
    x = vt[-1]
    return x[:3] / x[3]


def refine_point(
    projections: list[np.ndarray], pixels: list[np.ndarray], start: np.ndarray, steps: int = 10
) -> np.ndarray:
    """The point [3] of least squared reprojection error in pixels (Gauss-Newton from ``start``,
    e.g. :func:`triangulate`'s algebraic solution, which weighs the views unevenly)."""
    p = np.asarray(projections, float)  # [V, 3, 4]
    uv = np.asarray(pixels, float)  # [V, 2]
    x = np.asarray(start, float).copy()
    for _ in range(steps):
        h = p @ np.append(x, 1.0)  # [V, 3]
        if np.any(h[:, 2] <= 0):
            return np.asarray(start, float)  # behind a camera: keep the linear solution
        projected = h[:, :2] / h[:, 2:3]
        # d(projected)/dx = (P[:2, :3] - projected P[2, :3]) / h_z
        jacobian = (p[:, :2, :3] - projected[:, :, None] * p[:, 2:3, :3]) / h[:, 2, None, None]
        step, *_ = np.linalg.lstsq(jacobian.reshape(-1, 3), (uv - projected).ravel(), rcond=None)
        x = x + step
        if float(np.linalg.norm(step)) <= 1e-12 * max(1.0, float(np.linalg.norm(x))):
            break
    return x


def robust_box(points: np.ndarray, low: float = 2.0, high: float = 98.0) -> tuple[np.ndarray, np.ndarray]:
    """The per-axis percentile box [low, high] of points [N, 3]: (min corner, max corner)."""
    return np.percentile(points, low, axis=0), np.percentile(points, high, axis=0)


def unit_box_normalisation(points: np.ndarray, margin: float = 1.1) -> Similarity:
    """The similarity (no rotation) taking the robust box of ``points`` into [-1, 1]^3.

    The box centre goes to the origin and its longest half-side, times ``margin``,
    becomes 1, so the scene the photos cover fits the field's unit box.
    """
    lo, hi = robust_box(points)
    centre = (lo + hi) / 2.0
    half = float(np.max(hi - lo)) / 2.0 * margin
    if half <= 0:
        raise ValueError("degenerate point cloud: all points coincide")
    scale = 1.0 / half
    return Similarity(scale, np.eye(3), -scale * centre)
