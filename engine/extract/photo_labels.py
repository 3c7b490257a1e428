"""Per-face class probabilities from the photos that see each face: the IPSA stage's
probability maps, fused over the photos by visibility.

A face is seen by a photo where it wins the photo's z-buffer (the mesh rendered into
that photo, so occluded faces take nothing from it); its probabilities from that photo
are the average of the map over the pixels it wins (or, for a face smaller than a
pixel, the map at its centroid when the z-buffer says it is in front). The photos'
opinions are averaged, weighted by how squarely the photo sees the face (|cos| of the
angle between its normal and the viewing ray, squared: grazing views smear labels).
"""

from dataclasses import dataclass

import numpy as np

from ..core.camera import PinholeCamera
from .raster import rasterize
from .surface import face_normals


@dataclass
class PhotoProbabilities:
    camera: PinholeCamera  # at the maps' size
    element: np.ndarray  # [C, h, w]
    damage: np.ndarray  # [D, h, w]


@dataclass
class FusedProbabilities:
    element: np.ndarray  # [F, C]; rows of faces no photo sees are zero
    damage: np.ndarray  # [F, D]
    views: np.ndarray  # [F] how many photos see each face


def fuse_photo_probabilities(
    vertices: np.ndarray,
    faces: np.ndarray,
    photos: list[PhotoProbabilities],
    depth_tolerance: float = 0.01,
    progress=None,
) -> FusedProbabilities:
    """Visibility-weighted average of the photos' probabilities per face (unit frame);
    ``depth_tolerance``: share of the depth by which a centroid may lie behind the
    z-buffer and still count as seen; ``progress(done, total)`` before each photo (a
    cancellation point)."""
    centroids = vertices[faces].mean(1)
    normals = face_normals(vertices, faces)
    n_el, n_dm = photos[0].element.shape[0], photos[0].damage.shape[0]
    element = np.zeros((len(faces), n_el))
    damage = np.zeros((len(faces), n_dm))
    weight = np.zeros(len(faces))
    views = np.zeros(len(faces), np.int32)
    for n, photo in enumerate(photos):
        if progress is not None:
            progress(n, len(photos))
        cam = photo.camera
        uv, z = cam.project(vertices)
        front = (z[faces] > 1e-6).all(1)
        raster = rasterize(uv[faces[front]], cam.width, cam.height, depth=z[faces[front]])
        ray = centroids - cam.center
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        squareness = np.abs((ray * normals).sum(1)) ** 2
        # the pixels each face wins in the z-buffer: their probabilities, averaged per face
        owner = raster.face.reshape(-1)
        pixels = np.flatnonzero(owner >= 0)
        owner = np.flatnonzero(front)[owner[pixels]]
        count = np.bincount(owner, minlength=len(faces)).astype(float)
        el = np.zeros((len(faces), n_el))
        dm = np.zeros((len(faces), n_dm))
        np.add.at(el, owner, photo.element.reshape(n_el, -1)[:, pixels].T)
        np.add.at(dm, owner, photo.damage.reshape(n_dm, -1)[:, pixels].T)
        # faces smaller than a pixel own none: their centroid's pixel, if the z-buffer says they are seen
        cuv, cz = cam.project(centroids)
        col, row = np.floor(cuv[:, 0]).astype(np.int64), np.floor(cuv[:, 1]).astype(np.int64)
        inside = front & (count == 0) & (cz > 0) & (col >= 0) & (col < cam.width) & (row >= 0) & (row < cam.height)
        idx = np.flatnonzero(inside)
        seen = cz[idx] <= raster.depth[row[idx], col[idx]] * (1.0 + depth_tolerance) + 1e-9
        idx = idx[seen]
        el[idx] = photo.element[:, row[idx], col[idx]].T
        dm[idx] = photo.damage[:, row[idx], col[idx]].T
        count[idx] = 1.0
        hit = count > 0
        w = squareness[hit]
        element[hit] += w[:, None] * el[hit] / count[hit, None]
        damage[hit] += w[:, None] * dm[hit] / count[hit, None]
        weight[hit] += w
        views[hit] += 1
    seen_any = weight > 0
    element[seen_any] /= weight[seen_any, None]
    damage[seen_any] /= weight[seen_any, None]
    return FusedProbabilities(element, damage, views)


def combine(photo_p: np.ndarray, field_p: np.ndarray | None, seen: np.ndarray) -> np.ndarray:
    """Per-face probabilities [F, C] from the photos and the semantic field: their
    normalised product where a photo sees the face (two independent opinions), the
    field's alone where none does (or the photos' alone without a field)."""
    if field_p is None:
        out = photo_p.copy()
        out[~seen] = 1.0 / photo_p.shape[1]
        return out
    product = photo_p * np.clip(field_p, 1e-4, None)
    product /= np.maximum(product.sum(1, keepdims=True), 1e-12)
    return np.where(seen[:, None], product, field_p)
