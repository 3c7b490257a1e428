"""The fusion volume a block at a time: memory follows the surface, not its bounding box
(issue 36, item 3; issue 37, item 4).

:func:`surface.fuse_depths` and :func:`surface.fused_surface` hold the whole lattice over the
region's bounds: ``mesh.resolution`` points across the unit box, about 20 bytes a point between
the distances, the weights and the masks of the contour. A long wall, a street or a courtyard
fills a thin slab of that box, and the box is what costs: at 512 points across, 134 million
points, 2.7 GB, for a surface that crosses a few per cent of them.

Here the lattice is cut into cubes of :data:`BLOCK` cells. Only the blocks the region reaches
are visited (the region: the coarse cells the depth maps measured surface in, seen by enough
photos, grown by a cell); each is fused with a margin of :data:`MARGIN` lattice points on every
side, which is what the contour of its own cells reads (the corners of its cubes, and one point
beyond them for the solid space kept behind a surface), contoured, and keeps the faces whose
cube is its own. The views are tested against the block's box first, so a block costs the photos
that see it. The blocks' pieces are then joined where they meet: a vertex of marching cubes lies
on one lattice edge, and the two blocks on either side of a seam find it on the same edge, so
vertices are merged by their edge, exactly, not by a distance. The surface is the one the whole
lattice gives (the same faces, vertices within float32 rounding), and the peak memory is a
block's lattice plus the depth maps.
"""

import numpy as np

from ..core.camera import PinholeCamera
from .surface import DepthView, Region, Surface, compact, fuse_depths, observed_contour, voting_views

BLOCK = 64  # cells along each side of a block: 69^3 points with the margins, 7 MB of distances and weights
WHOLE = 1e-4  # a vertex coordinate this close to a whole number of cells lies on the lattice plane
MARGIN = 2  # lattice points around a block (one is read by its last cubes, one more by the solid behind)


def reaching_blocks(region: Region, block: int = BLOCK) -> list[np.ndarray]:
    """The first lattice index [3] of each block of ``block`` cells that the region's mask reaches
    within a lattice point of its cells (what its contour can touch)."""
    cells = region.mask.shape[0]
    per_axis = []
    for axis in range(3):
        n = region.counts[axis]
        position = region.origin[axis] + np.arange(n) * region.spacing
        coarse = np.clip(((position + region.extent) * (cells / (2.0 * region.extent))).astype(int), 0, cells - 1)
        starts = np.arange(0, max(n - 1, 1), block)
        spans = [(coarse[max(s - 1, 0)], coarse[min(s + block + 1, n - 1)]) for s in starts]
        per_axis.append((starts, spans))
    out = []
    for i, (x0, x1) in zip(*per_axis[0]):
        for j, (y0, y1) in zip(*per_axis[1]):
            slab = region.mask[x0 : x1 + 1, y0 : y1 + 1]
            if not slab.any():
                continue
            for k, (z0, z1) in zip(*per_axis[2]):
                if slab[:, :, z0 : z1 + 1].any():
                    out.append(np.array([i, j, k]))
    return out


def sees_box(camera: PinholeCamera, lo: np.ndarray, hi: np.ndarray) -> bool:
    """Whether any point of the axis-aligned box ``lo``-``hi`` can fall in ``camera``'s image: False
    only when all eight corners lie beyond one of the image's four sides (planes through the camera
    centre) or before its near plane, which then holds for the whole box (it is convex)."""
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    cam = corners @ camera.cam_from_world[:3, :3].T + camera.cam_from_world[:3, 3]
    homogeneous = cam @ camera.K.T  # (u z, v z, z)
    z = cam[:, 2]
    near = max(camera.near, 1e-9)
    outside = (
        (z < near).all()
        or (homogeneous[:, 0] < 0).all()
        or (homogeneous[:, 0] > camera.width * z).all()
        or (homogeneous[:, 1] < 0).all()
        or (homogeneous[:, 1] > camera.height * z).all()
    )
    return not outside


def edge_keys(lattice: np.ndarray, counts: tuple[int, int, int]) -> np.ndarray:
    """One int64 per vertex [V, 3] (in lattice units from the lattice's first point) naming the
    lattice edge it lies on: its lower end and its axis, the coordinate furthest from a whole
    number (the other two are whole but for float32 rounding, about 1e-5 of a cell). A vertex on
    a lattice point (a distance of exactly 0 there: the mean of equal votes of -1 and 1) is named
    by the point, axis 3: several edges' vertices meet there, as in the whole lattice's contour.
    A vertex inside a cube gets a key of its own (negative)."""
    off = np.abs(lattice - np.round(lattice))
    whole = (off < WHOLE).sum(axis=1)
    on_point = whole == 3
    axis = np.where(on_point, 3, np.argmax(off, axis=1))
    base = np.round(lattice)
    rows = np.flatnonzero(~on_point)
    base[rows, axis[rows]] = np.floor(lattice[rows, axis[rows]])
    base = base.astype(np.int64)
    _, ny, nz = (int(c) + 1 for c in counts)
    keys = (((base[:, 0] * ny + base[:, 1]) * nz + base[:, 2]) * 4) + axis
    # Lewiner's marching cubes puts a vertex inside a cube for some ambiguous cases: on no edge,
    # in one block only (its cube's), it is merged with nothing
    inner = np.flatnonzero(whole < 2)
    keys[inner] = -1 - inner
    return keys


def fused_blocks(
    depths: list[DepthView],
    region: Region,
    truncation: float,
    max_stretch: float = 4.0,
    progress=None,
    block: int = BLOCK,
) -> Surface:
    """:func:`surface.fused_surface` of :func:`surface.fuse_depths` over ``region``, a block of
    ``block`` cells at a time (see the module's notes). ValueError when nothing is observed on
    both sides of a surface."""
    voting = voting_views(depths, truncation, max_stretch)
    counts = np.asarray(region.counts)
    starts = reaching_blocks(region, block)
    points, faces, used = [], [], 0
    for n, start in enumerate(starts):
        lo = np.maximum(start - MARGIN, 0)
        hi = np.minimum(start + block + MARGIN + 1, counts)
        part = region.block(lo, hi)
        box = part.bounds()
        seen = [v for v in voting if sees_box(v[0], *box)]
        if seen:
            tsdf, weight = fuse_depths([], part, truncation, voting=seen)
            verts, tri = observed_contour(tsdf, weight)
            cube = np.floor(verts[tri].mean(1)).astype(np.int64) + lo if len(tri) else np.zeros((0, 3), np.int64)
            own = np.all((cube >= start) & (cube < start + block), axis=1)
            points.append(verts + lo)
            faces.append(tri[own] + used)
            used += len(verts)
        if progress is not None:
            progress(n + 1, len(starts))
    if not used or not sum(len(f) for f in faces):
        raise ValueError("the fused depth maps hold no surface (no observed sign change)")
    lattice = np.concatenate(points)
    _, first, inverse = np.unique(edge_keys(lattice, region.counts), return_index=True, return_inverse=True)
    merged = np.concatenate(faces)
    vertices = region.origin + (lattice[first] + np.asarray(region.first)) * region.spacing
    return compact(Surface(vertices, inverse.reshape(-1)[merged]))
