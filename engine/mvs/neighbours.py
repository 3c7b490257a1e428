"""Which photos a photo is matched against: its best neighbours from the SfM model.

A pair's score sums, over the sparse points both photos see (inside both images, in
front of both cameras), a weight of the point's triangulation angle: angles below a
few degrees carry little depth information, very wide ones look different from the
two sides (the piecewise weight of Goesele et al., "Multi-View Stereo for Community
Photo Collections", ICCV 2007, used by COLMAP's and OpenMVS's view selection too).
"""

import numpy as np

from ..core.camera import PinholeCamera


def angle_weight(angle_deg: np.ndarray, best_deg: float = 10.0) -> np.ndarray:
    """1 at ``best_deg``, falling as (angle / best)^2 below it and as 0.5^((angle - best) / 15)
    above it (wide baselines change the appearance)."""
    angle = np.asarray(angle_deg, float)
    low = (angle / best_deg) ** 2
    high = 0.5 ** ((angle - best_deg) / 15.0)
    return np.where(angle < best_deg, low, np.minimum(1.0, high))


def visible(camera: PinholeCamera, points: np.ndarray) -> np.ndarray:
    """bool [N]: the point lies in front of the camera and inside its image."""
    uv, z = camera.project(points)
    return (z > 1e-9) & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)


def pair_scores(cameras: list[PinholeCamera], points: np.ndarray, min_angle_deg: float = 1.0) -> np.ndarray:
    """Symmetric scores [N, N] of every pair of cameras (0 on the diagonal)."""
    n = len(cameras)
    scores = np.zeros((n, n))
    if not len(points):
        return scores
    seen = np.stack([visible(c, points) for c in cameras])  # [N, P]
    centres = np.stack([c.center for c in cameras])
    for i in range(n):
        to_i = centres[i] - points
        to_i /= np.linalg.norm(to_i, axis=1, keepdims=True)
        for j in range(i + 1, n):
            both = seen[i] & seen[j]
            if not both.any():
                continue
            to_j = centres[j] - points[both]
            to_j /= np.linalg.norm(to_j, axis=1, keepdims=True)
            cosine = np.clip((to_i[both] * to_j).sum(1), -1.0, 1.0)
            angle = np.degrees(np.arccos(cosine))
            weight = angle_weight(angle)
            weight[angle < min_angle_deg] = 0.0
            scores[i, j] = scores[j, i] = float(weight.sum())
    return scores


def select_neighbours(
    cameras: list[PinholeCamera], points: np.ndarray, count: int, min_score_share: float = 0.05
) -> list[list[int]]:
    """For every camera, up to ``count`` neighbour indices, best first; a neighbour whose
    score is below ``min_score_share`` of the photo's best pair is left out (it shares
    almost nothing). A photo sharing nothing with any other gets an empty list."""
    scores = pair_scores(cameras, points)
    result = []
    for i in range(len(cameras)):
        order = [int(j) for j in np.argsort(-scores[i]) if j != i and scores[i, j] > 0]
        if not order:
            result.append([])
            continue
        best = scores[i, order[0]]
        result.append([j for j in order[:count] if scores[i, j] >= min_score_share * best])
    return result
