"""Distances between surfaces, for the extraction benchmark: exact point-to-triangle
distances (candidates from a k-d tree over dense surface samples), area-uniform
surface samples, accuracy / completeness / Chamfer / F-score."""

import numpy as np


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, count: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """(points [count, 3], their face [count]) spread uniformly by area."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    areas = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    face = rng.choice(len(faces), size=count, p=areas / areas.sum())
    r1, r2 = np.sqrt(rng.random(count)), rng.random(count)
    points = (1 - r1)[:, None] * a[face] + (r1 * (1 - r2))[:, None] * b[face] + (r1 * r2)[:, None] * c[face]
    return points, face


def closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The closest point of triangle (a, b, c) to p, row by row (all [N, 3]); the region
    tests of Ericson, Real-Time Collision Detection, 5.1.5."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(1), (ac * ap).sum(1)
    bp = p - b
    d3, d4 = (ab * bp).sum(1), (ac * bp).sum(1)
    cp = p - c
    d5, d6 = (ab * cp).sum(1), (ac * cp).sum(1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = np.where(np.abs(va + vb + vc) < 1e-30, 1e-30, va + vb + vc)
    v, w = vb / denom, vc / denom
    result = a + ab * v[:, None] + ac * w[:, None]  # inside the face
    with np.errstate(divide="ignore", invalid="ignore"):
        # edges
        t_ab = d1 / (d1 - d3)
        on_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        result = np.where(on_ab[:, None], a + ab * t_ab[:, None], result)
        t_ac = d2 / (d2 - d6)
        on_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        result = np.where(on_ac[:, None], a + ac * t_ac[:, None], result)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        on_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        result = np.where(on_bc[:, None], b + (c - b) * t_bc[:, None], result)
    # vertices
    result = np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, result)
    result = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, result)
    result = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, result)
    return result


class MeshDistance:
    """Exact distance from points to a triangle mesh."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, samples: int = 400_000, seed: int = 0) -> None:
        from scipy.spatial import cKDTree

        self.vertices, self.faces = np.asarray(vertices, float), np.asarray(faces, np.int64)
        rng = np.random.default_rng(seed)
        points, face = sample_surface(self.vertices, self.faces, samples, rng)
        # every face gets its centroid too, so small faces are never missed
        centroids = self.vertices[self.faces].mean(1)
        self.points = np.concatenate([points, centroids])
        self.face_of = np.concatenate([face, np.arange(len(self.faces))])
        self.tree = cKDTree(self.points)

    def __call__(self, query: np.ndarray, k: int = 16, chunk: int = 65536) -> tuple[np.ndarray, np.ndarray]:
        """(distance [N], nearest face [N])."""
        query = np.asarray(query, float)
        distance = np.empty(len(query))
        nearest = np.empty(len(query), np.int64)
        for start in range(0, len(query), chunk):
            q = query[start : start + chunk]
            _, index = self.tree.query(q, k=k)
            candidates = self.face_of[index]  # [n, k]
            n = len(q)
            flat = candidates.reshape(-1)
            tri = self.vertices[self.faces[flat]]
            p = np.repeat(q, k, axis=0)
            closest = closest_on_triangles(p, tri[:, 0], tri[:, 1], tri[:, 2])
            d = np.linalg.norm(closest - p, axis=1).reshape(n, k)
            best = d.argmin(1)
            distance[start : start + chunk] = d[np.arange(n), best]
            nearest[start : start + chunk] = candidates[np.arange(n), best]
        return distance, nearest


def surface_scores(
    result_points: np.ndarray,
    to_truth: MeshDistance,
    truth_points: np.ndarray,
    to_result: MeshDistance,
    threshold: float,
) -> dict[str, float]:
    """Accuracy (mean result -> truth distance), completeness (share of truth points
    within ``threshold`` of the result), Chamfer (mean of both mean distances),
    precision / recall / F-score at ``threshold``; lengths in the inputs' unit."""
    accuracy_d, _ = to_truth(result_points)
    completeness_d, _ = to_result(truth_points)
    precision = float((accuracy_d < threshold).mean())
    recall = float((completeness_d < threshold).mean())
    return {
        "accuracy": float(accuracy_d.mean()),
        "accuracy_median": float(np.median(accuracy_d)),
        "completeness_distance": float(completeness_d.mean()),
        "completeness": recall,
        "chamfer": float(0.5 * (accuracy_d.mean() + completeness_d.mean())),
        "precision": precision,
        "recall": recall,
        "fscore": 2 * precision * recall / max(precision + recall, 1e-12),
    }
