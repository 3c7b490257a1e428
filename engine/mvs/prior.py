"""Planar priors for weakly textured regions (ACMP, Xu & Tao, AAAI 2020; ACMMP, TPAMI 2022).

Where a wall is plastered or a court is paved, the photo-consistency of a window is flat and
noisy: PatchMatch finds no depth that its neighbours agree with and the map has a hole.
ACMP's remedy, as built here: the pixels whose depth is already reliable (kept by the
cross-view filter, with a high confidence) are picked on a sparse grid and triangulated in
the image; each triangle's three points span a plane, and every pixel inside the triangle
gets that plane as its prior (its depth along the pixel's ray and its normal). A second
PatchMatch pass then scores each hypothesis by its photo-consistency plus how far it is
from the prior (``patchmatch.refine``), so a weakly textured pixel takes the plane its
reliable surroundings span, while a textured pixel keeps what its window says.

A prior is only drawn where the surface between the points is likely one plane: a triangle
whose sides are longer than ``max_edge_px`` (it would bridge from a column to the wall
behind it, or across the sky) or that is seen nearly edge-on gives none.
"""

from dataclasses import dataclass

import numpy as np
from scipy.spatial import Delaunay

from ..core.camera import PinholeCamera


@dataclass(frozen=True)
class PriorOptions:
    weight: float = 0.3  # how much a full departure from the prior costs, in units of 1 - NCC
    depth_sigma: float = 0.02  # relative depth departure at which the prior's weight falls to e^-1/2
    angle_sigma_deg: float = 15.0  # normal departure likewise
    stride: int = 6  # one anchor pixel a cell of this many pixels (the most confident)
    min_confidence: float = (
        0.3  # anchors: filtered pixels at least this confident (1 - cost, times the share of agreeing neighbours)
    )
    max_edge_px: float = 60.0  # triangles with a longer side give no prior
    min_facing: float = 0.17  # nor those whose normal is within 80 degrees of edge-on (cos 80)
    max_cost: float = 1.0  # a depth that agrees with its prior is kept up to this cost (NCC >= 0)


@dataclass
class PlanarPrior:
    depth: np.ndarray  # [H, W] z-depth of the prior plane along each pixel's ray (NaN: no prior)
    normal: np.ndarray  # [H, W, 3] its normal, camera frame, facing the camera

    @property
    def valid(self) -> np.ndarray:
        return np.isfinite(self.depth)

    @property
    def share(self) -> float:
        return float(self.valid.mean())


def anchors(depth: np.ndarray, confidence: np.ndarray, options: PriorOptions) -> np.ndarray:
    """Pixel indices (row, col) [N, 2] of the most confident reliable pixel in each
    ``stride`` x ``stride`` cell, where that confidence reaches ``min_confidence``."""
    h, w = depth.shape
    s = max(1, options.stride)
    score = np.where(np.isfinite(depth) & (confidence >= options.min_confidence), confidence, -1.0)
    hh, ww = -(-h // s) * s, -(-w // s) * s
    padded = np.full((hh, ww), -1.0)
    padded[:h, :w] = score
    cells = padded.reshape(hh // s, s, ww // s, s).transpose(0, 2, 1, 3).reshape(hh // s, ww // s, s * s)
    best = cells.argmax(-1)
    ok = np.take_along_axis(cells, best[..., None], -1)[..., 0] >= 0
    cell_row, cell_col = np.nonzero(ok)
    pick = best[ok]
    return np.stack([cell_row * s + pick // s, cell_col * s + pick % s], 1)


def planar_prior(
    camera: PinholeCamera, depth: np.ndarray, confidence: np.ndarray, options: PriorOptions
) -> PlanarPrior:
    """The prior planes of one photo from its filtered map (``depth`` NaN where unknown)."""
    h, w = depth.shape
    prior_depth = np.full((h, w), np.nan, np.float32)
    prior_normal = np.zeros((h, w, 3), np.float32)
    picked = anchors(depth, confidence, options)
    if len(picked) < 3:
        return PlanarPrior(prior_depth, prior_normal)
    uv = picked[:, ::-1].astype(float) + 0.5
    rays = camera.pixel_directions(uv)  # camera frame, z = 1
    points = rays * depth[picked[:, 0], picked[:, 1]][:, None]
    try:
        triangulation = Delaunay(uv)
    except Exception:  # scipy's QhullError: all anchors on one line
        return PlanarPrior(prior_depth, prior_normal)
    corners = triangulation.simplices  # [T, 3]
    a, b, c = points[corners[:, 0]], points[corners[:, 1]], points[corners[:, 2]]
    normal = np.cross(b - a, c - a)
    length = np.linalg.norm(normal, axis=1)
    normal = normal / np.maximum(length, 1e-12)[:, None]
    centroid = (a + b + c) / 3.0
    towards = -centroid / np.linalg.norm(centroid, axis=1, keepdims=True)
    facing = (normal * towards).sum(1)
    normal = np.where(facing[:, None] < 0, -normal, normal)
    sides = np.stack(
        [np.linalg.norm(uv[corners[:, i]] - uv[corners[:, (i + 1) % 3]], axis=1) for i in range(3)], 1
    ).max(1)
    usable = (length > 1e-12) & (np.abs(facing) >= options.min_facing) & (sides <= options.max_edge_px)
    pixels = camera.pixel_grid()
    simplex = triangulation.find_simplex(pixels)
    inside = simplex >= 0
    inside[inside] = usable[simplex[inside]]
    t = simplex[inside]
    pixel_rays = camera.pixel_directions(pixels[inside])
    # the plane n . X = n . a met by the ray X = z r (r's z is 1): z = (n . a) / (n . r)
    offset = (normal[t] * a[t]).sum(1)
    along = (normal[t] * pixel_rays).sum(1)
    z = np.where(np.abs(along) > 1e-9, offset / np.where(np.abs(along) > 1e-9, along, 1.0), np.nan)
    far = camera.far if camera.far > camera.near else np.inf
    z = np.where((z > camera.near) & (z < far), z, np.nan)
    flat_depth = prior_depth.reshape(-1)
    flat_depth[np.flatnonzero(inside)] = z
    prior_normal.reshape(-1, 3)[np.flatnonzero(inside)] = normal[t]
    prior_normal[~np.isfinite(prior_depth)] = 0.0
    return PlanarPrior(prior_depth, prior_normal)
