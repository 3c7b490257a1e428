"""The surface of a field: marching cubes on its density inside the region the photos
cover, then clean-up (floaters, small holes) and quadric decimation.

Everything here works in the field's unit box; the export stage maps the result to
the package's frame (metres when the SfM stage found a scale).
"""

import math
from dataclasses import dataclass
from typing import Optional

import cv2
import fast_simplification
import numpy as np
import torch
import trimesh
from scipy import ndimage
from scipy.ndimage import binary_dilation
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from skimage import measure

from ..core.camera import PinholeCamera, pixel_centres
from ..field.data import camera_rays, scaled_size
from .field_io import SavedField


@dataclass
class Surface:
    vertices: np.ndarray  # [V, 3] float64
    faces: np.ndarray  # [F, 3] int64

    @property
    def areas(self) -> np.ndarray:
        return face_areas(self.vertices, self.faces)

    @property
    def area(self) -> float:
        return float(self.areas.sum())


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    n = np.cross(b - a, c - a)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)


def coverage(
    cameras: list[PinholeCamera],
    resolution: int,
    margin_cells: float = 1.0,
    extent: float = 1.0,
    cells: np.ndarray | None = None,
) -> np.ndarray:
    """How many cameras see each cell centre of a ``resolution``^3 grid over
    [-extent, extent]^3 (inside the image and the camera's near/far range): uint8 [R, R, R],
    indexed x, y, z. With ``cells`` (a bool mask of the grid), only those are counted (0
    elsewhere)."""
    step = 2.0 * extent / resolution
    index = np.argwhere(cells) if cells is not None else np.indices((resolution,) * 3).reshape(3, -1).T
    centres = (index + 0.5) * step - extent
    margin = margin_cells * step
    count = np.zeros(len(centres), np.uint8)
    for camera in cameras:
        uv, z = camera.project(centres, min_depth=1e-6)
        u, v = uv[:, 0], uv[:, 1]
        pad = margin * camera.K[0, 0] / np.maximum(z, 1e-6)
        seen = (
            (u > -pad)
            & (u < camera.width + pad)
            & (v > -pad)
            & (v < camera.height + pad)
            & (z > camera.near - margin)
            & (z < camera.far + margin)
        )
        count += seen.astype(np.uint8)
    grid = np.zeros((resolution,) * 3, np.uint8)
    grid[index[:, 0], index[:, 1], index[:, 2]] = count
    return grid


def dilated(mask: np.ndarray) -> np.ndarray:
    """``mask`` grown by one cell in all 26 directions (within the grid)."""
    return binary_dilation(mask, np.ones((3, 3, 3), bool))


@dataclass
class Region:
    """The part of the box worth meshing: a coarse mask (cells seen by enough cameras
    where the field has mass, grown by a cell) and the fine lattice over its bounds."""

    mask: np.ndarray  # bool [C, C, C] over [-extent, extent]^3
    origin: np.ndarray  # [3] first lattice point
    spacing: float
    counts: tuple[int, int, int]
    extent: float = 1.0  # half-side of the cube the mask covers (1: the unit box)
    # a block of a larger lattice (:func:`fused_blocks`): the index of its first point there; ``origin``
    # stays the larger lattice's, so a point's position is computed the same way in every block
    first: tuple[int, int, int] = (0, 0, 0)

    def axes(self) -> list[np.ndarray]:
        return [self.origin[i] + (self.first[i] + np.arange(self.counts[i])) * self.spacing for i in range(3)]

    def block(self, lo: np.ndarray, hi: np.ndarray) -> "Region":
        """The lattice points ``lo`` to ``hi`` (exclusive; indices into this lattice) as a region."""
        counts = tuple(int(v) for v in np.asarray(hi) - np.asarray(lo))
        first = tuple(int(a + b) for a, b in zip(self.first, lo))
        return Region(self.mask, self.origin, self.spacing, counts, self.extent, first)  # type: ignore[arg-type]

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The lattice's first and last point."""
        first = np.asarray(self.first)
        return self.origin + first * self.spacing, self.origin + (first + np.asarray(self.counts) - 1) * self.spacing

    def contains(self, points: np.ndarray) -> np.ndarray:
        c = self.mask.shape[0]
        cell = np.clip(((points + self.extent) * (c / (2.0 * self.extent))).astype(int), 0, c - 1)
        return self.mask[cell[:, 0], cell[:, 1], cell[:, 2]]

    def slab_points(self, i: int) -> np.ndarray:
        """Lattice points [ny * nz, 3] of slab x = axes[0][i], y-major."""
        axes = self.axes()
        yz = np.stack(np.meshgrid(axes[1], axes[2], indexing="ij"), -1).reshape(-1, 2)
        return np.concatenate([np.full((len(yz), 1), axes[0][i]), yz], 1)


def mesh_region(saved: SavedField, cameras: list[PinholeCamera], resolution: int, min_views: int) -> Region:
    coarse_res = saved.occupancy.resolution if saved.occupancy is not None else 64
    occupied = saved.occupancy.mask.cpu().numpy() if saved.occupancy is not None else np.ones((coarse_res,) * 3, bool)
    covered = coverage(cameras, coarse_res) >= min_views
    region = covered & occupied
    if not region.any():
        raise ValueError("no part of the box is both seen by the cameras and occupied by the field")
    return grown_region(region, covered, resolution)


def grown_region(region: np.ndarray, covered: np.ndarray, resolution: int, extent: float = 1.0) -> Region:
    """The coarse mask ``region`` (over [-extent, extent]^3) grown by one cell (a surface
    right at a cell's edge keeps both sides), kept inside ``covered``, with the fine lattice
    (``resolution`` points across the unit box) over its bounds."""
    coarse_res = region.shape[0]
    region = dilated(region) & covered
    cells = np.argwhere(region)
    cell = 2.0 * extent / coarse_res
    lo = -extent + cells.min(0) * cell
    hi = -extent + (cells.max(0) + 1) * cell
    spacing = 2.0 / resolution
    counts = np.maximum(2, np.round((hi - lo) / spacing).astype(int) + 1)
    return Region(region, lo, spacing, (int(counts[0]), int(counts[1]), int(counts[2])), extent)


def density_grid(saved: SavedField, region: Region, progress=None) -> np.ndarray:
    """The field's density on the region's lattice [nx, ny, nz] (0 outside the region)."""
    density = np.zeros(region.counts, np.float32)
    for i in range(region.counts[0]):
        points = region.slab_points(i)
        inside = region.contains(points)
        if inside.any():
            values = np.zeros(len(points), np.float32)
            values[inside] = saved.density(points[inside])
            density[i] = values.reshape(region.counts[1], region.counts[2])
        if progress is not None:
            progress(i + 1, region.counts[0])
    return density


@dataclass
class DepthView:
    """A rendered depth map: the camera (unit frame, at the map's size) and z-depths
    (inf where the ray ends on nothing)."""

    camera: PinholeCamera
    depth: np.ndarray  # [H, W] float32 z-depth in unit lengths
    confidence: Optional[np.ndarray] = None  # [H, W] float32, a pixel's weight in fusion (None: 1)


FIELD_WEIGHT = 0.1
"""A hole pixel filled from the field weighs this much in fusion against a measured one, so that
where a lattice point has measured votes too (another photo measured it) they set the surface:
on the bracket sample's column the field's depth lies 4-7 mm inside the surface the maps measure."""


def field_depth(saved: SavedField, view, scale: float) -> tuple[PinholeCamera, np.ndarray, np.ndarray]:
    """(the camera at ``scale`` of ``view``'s size, the field's median z-depth [H, W] and opacity
    [H, W] seen from it)."""
    w, h = scaled_size(view, scale)
    camera = view.camera.scaled(w, h)
    v, u = np.mgrid[0:h, 0:w]
    u, v = u.ravel().astype(float), v.ravel().astype(float)
    t, opacity = saved.depth(camera_rays(camera, u, v))
    length = camera.ray_lengths(pixel_centres(u, v))
    return camera, (t / length).reshape(h, w), opacity.reshape(h, w)


def render_depths(
    saved: SavedField, views: list, scale: float, min_opacity: float = 0.5, progress=None
) -> list[DepthView]:
    """The field's median depth seen from each of ``views`` (engine.field.data.View) at
    ``scale`` of their size; rays with less than ``min_opacity`` end on nothing."""
    out = []
    for n, view in enumerate(views):
        camera, z, opacity = field_depth(saved, view, scale)
        z = z.astype(np.float32)
        z[opacity < min_opacity] = np.inf
        out.append(DepthView(camera, z))
        if progress is not None:
            progress(n + 1, len(views))
    return out


# How far out of the field's region of interest (times its half-size) hole filling reaches. On
# the demo's bracket 76 % of the opaque hole pixels' field depths lie in the region, 82 % within
# 1.25 of it (the column's foot, the beam's ends: the region is the 5-95th percentile box of
# the measured points), 83 % within 2, and the rest 20 to 60 times out: the background the
# shell paints.
FILL_REACH = 1.5


@dataclass(frozen=True)
class FieldFill:
    """What the field's depth filled in one view's depth map (:func:`field_filled_depths`)."""

    view: str
    filled_share: float  # of the map's pixels
    disagreement: float  # the field's median relative difference from the view's measured pixels


def field_filled_depths(
    saved: SavedField,
    views: list,
    maps: dict,
    scale: float,
    min_opacity: float = 0.95,
    max_disagreement: float = 0.02,
    progress=None,
) -> tuple[list[DepthView], list[DepthView], list[FieldFill]]:
    """The depth stage's maps with their holes filled by the field's depth (design: the mesh
    fuses the field's depth only where multi-view stereo has none and the field is confident).

    Per training view with a map (``maps``: view name -> DepthView at the map's size, NaN
    where unmeasured): the field's median depth rendered at ``scale`` of the photo's size and
    read at each map pixel. A hole pixel takes it where the field's opacity reaches
    ``min_opacity``; a view whose field depth disagrees with its own measured pixels by more
    than ``max_disagreement`` (median relative difference) is not filled at all: there the
    field has not learned the surface. Only depths within ``FILL_REACH`` times the field's
    region of interest are taken (the box the depth maps measured, about its centre): far
    beyond it the contracted shell paints the background. Returns (the filled maps, maps of
    the filled pixels alone (for marking faces ``source = field``), a record per view)."""
    region = saved.field.spec.region
    centre, half = np.asarray(region.centre), FILL_REACH * np.asarray(region.half)
    filled, only, records = [], [], []
    for n, view in enumerate(views):
        if progress is not None:
            progress(n, len(views))
        measured = maps.get(view.name)
        if measured is None:
            continue
        _, z, opacity = field_depth(saved, view, scale)
        h, w = z.shape
        mh, mw = measured.depth.shape
        rows = np.minimum(((np.arange(mh) + 0.5) * h / mh).astype(int), h - 1)
        cols = np.minimum(((np.arange(mw) + 0.5) * w / mw).astype(int), w - 1)
        z_map, opacity_map = z[rows[:, None], cols[None, :]], opacity[rows[:, None], cols[None, :]]
        known = np.isfinite(measured.depth)
        disagreement = (
            float(np.median(np.abs(z_map[known] - measured.depth[known]) / measured.depth[known]))
            if known.any()
            else float("inf")
        )
        hole = ~known & (opacity_map >= min_opacity) & np.isfinite(z_map) & (z_map > 0)
        points = measured.camera.unproject(measured.camera.pixel_grid(), np.where(hole, z_map, 0.0).reshape(-1))
        hole &= np.all(np.abs(points - centre) <= half, axis=1).reshape(hole.shape)
        if disagreement > max_disagreement:
            hole[:] = False
        depth = np.where(hole, z_map, measured.depth).astype(np.float32)
        filled.append(DepthView(measured.camera, depth, np.where(hole, FIELD_WEIGHT, 1.0).astype(np.float32)))
        only.append(DepthView(measured.camera, np.where(hole, z_map, np.nan).astype(np.float32)))
        records.append(FieldFill(view.name, round(float(hole.mean()), 4), round(disagreement, 4)))
    return filled, only, records


def incidence_weights(camera: PinholeCamera, depth: np.ndarray, power: float = 2.0, floor: float = 0.05) -> np.ndarray:
    """Per pixel of a depth map, the weight of its samples in fusion: the cosine of the angle
    between the pixel's ray and the normal of the map's own surface there
    (:func:`incidence_cosines`), to ``power``, at least ``floor`` (also where a neighbour is
    unknown). Curless & Levoy (1996) weight a range sample by this angle: a pixel seen at
    grazing incidence, at a silhouette above all, stands for a patch many lattice cells wide
    and its depth changes fastest there."""
    return np.maximum(incidence_cosines(camera, depth) ** power, floor).astype(np.float32)


def incidence_cosines(camera: PinholeCamera, depth: np.ndarray) -> np.ndarray:
    """Per pixel of a depth map, |cos| of the angle between its ray and the normal of the map's own
    surface there (central differences of the back-projected pixels); 0 where a neighbour is unknown."""
    h, w = depth.shape
    points = camera.pixel_directions(camera.pixel_grid()).reshape(h, w, 3) * depth[..., None]  # the map's camera
    along_u = np.full_like(points, np.nan)
    along_v = np.full_like(points, np.nan)
    along_u[:, 1:-1] = points[:, 2:] - points[:, :-2]
    along_v[1:-1] = points[2:] - points[:-2]
    normal = np.cross(along_u, along_v)
    with np.errstate(invalid="ignore", divide="ignore"):
        cosine = np.abs((normal * points).sum(-1)) / (np.linalg.norm(normal, axis=-1) * np.linalg.norm(points, axis=-1))
    return np.nan_to_num(cosine, nan=0.0).astype(np.float32)


EDGE_FAR_WEIGHT = 0.1
"""The weight of a view's vote that a lattice point lies far (beyond the truncation) in front of
its depth when it comes from a pixel next to a nearer surface (within a pixel of a depth edge).
That pixel is coarser than the lattice: its ray may pass right beside a surface and cut a point
the surface holds, which eroded convex parts. Other far votes weigh their pixel's incidence like
the band's (1 where the ray ends on nothing), so open edges (a beam's end, a wall's top) do not
grow. Measured on the bracket sample's column (standard preset, field-filled maps), the fused
surface lay 1.9 mm inside it with equal weights and 1.0 mm with these."""


def behind_edge(depth: np.ndarray, truncation: float) -> np.ndarray:
    """Pixels (bool [H, W]) with a neighbour (3 x 3) nearer by more than ``truncation``: a
    surface's silhouette lies within a pixel of their ray."""
    nearest = cv2.erode(np.where(np.isfinite(depth), depth, np.inf).astype(np.float32), np.ones((3, 3), np.uint8))
    with np.errstate(invalid="ignore"):
        return nearest < depth - truncation


def voting_views(depths: list[DepthView], truncation: float, max_stretch: float = 4.0) -> list[tuple]:
    """Every depth map's :func:`_voting_view`: made once, used by every block of the lattice."""
    return [_voting_view(view, truncation, max_stretch) for view in depths]


def _voting_view(view: DepthView, truncation: float, max_stretch: float = 4.0) -> tuple:
    """(camera, depth, per-pixel vote weight, far-vote weight, per-pixel band along the ray) of one depth
    map, as tensors. A pixel whose ray ends on nothing next to one that hits carves nothing: the voxels
    behind it may still be solid (the pixel is coarser than the lattice at the silhouette).

    The band: ``truncation`` / cos(incidence), at most ``max_stretch`` times it (4: a surface seen at up
    to 75.5 degrees keeps a band ``truncation`` thick across it; 1: the band along the ray). The band is
    meant across the surface; along a ray that meets the surface at incidence theta, a lattice point at
    distance s from it lies s / cos(theta) before or behind the depth. With the band along the ray, a
    surface seen at a grazing angle (paving from standing height, a wall down a street) got solid votes
    only in a sliver a fraction of a cell thick: the lattice points beside it stayed unobserved, their
    cubes were dropped, and the paving came out in stripes (fountain-P11: 85.3 % of a held-out photo
    covered; 90.2 % with the band across the surface)."""
    depth = view.depth.copy()
    empty = ~np.isfinite(depth)
    near_hit = cv2.dilate((~empty).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    depth[empty & near_hit] = np.nan
    known = np.where(np.isfinite(depth), depth, np.nan)
    cosines = incidence_cosines(view.camera, known)
    weights = np.maximum(cosines**2, 0.05).astype(np.float32)
    # where the incidence is unknown (a pixel beside a hole or the map's border) the band is not stretched
    stretch = np.where(cosines > 0, 1.0 / np.maximum(cosines, 1.0 / max_stretch), 1.0)
    band = (truncation * stretch).astype(np.float32)
    if view.confidence is not None:
        weights = weights * view.confidence
    far = np.where(behind_edge(depth, truncation), EDGE_FAR_WEIGHT, np.where(np.isfinite(depth), weights, 1.0)).astype(
        np.float32
    )
    return (
        view.camera,
        torch.from_numpy(depth),
        torch.from_numpy(weights),
        torch.from_numpy(far),
        torch.from_numpy(band),
    )


def fuse_depths(
    depths: list[DepthView],
    region: Region,
    truncation: float,
    max_stretch: float = 4.0,
    progress=None,
    voting: list | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Truncated signed distances (Curless & Levoy 1996) of the region's lattice from the
    depth maps: (tsdf [nx, ny, nz] in [-1, 1], observation count). A lattice point a view
    sees in front of its depth (or where its ray ends on nothing) counts towards empty
    space, one up to ``truncation`` behind the surface (across it: along the ray the pixel's
    band is stretched by its incidence, :func:`_voting_view`) towards solid; points further
    behind stay unobserved by that view. Each vote is weighted by its pixel's incidence
    (:func:`incidence_weights`) times its ``confidence`` (a pixel filled from the field:
    :data:`FIELD_WEIGHT`); a vote far in front of the surface weighs its pixel's incidence
    (1 where the ray ends on nothing), or :data:`EDGE_FAR_WEIGHT` from a pixel next to a depth
    edge (:func:`behind_edge`). ``voting``: the views' :func:`voting_views`, when made already."""
    nx, ny, nz = region.counts
    cams = voting if voting is not None else voting_views(depths, truncation, max_stretch)
    # only the lattice points inside the region, slab by slab
    lattice = []
    for i in range(nx):
        inside = np.flatnonzero(region.contains(region.slab_points(i)))
        lattice.append(inside + i * ny * nz)
    flat = np.concatenate(lattice)
    total, weight_sum, count = torch.zeros(len(flat)), torch.zeros(len(flat)), torch.zeros(len(flat))
    chunk = 2_000_000
    for first in range(0, len(flat), chunk):
        ijk = np.stack(np.unravel_index(flat[first : first + chunk], region.counts), 1)
        x = torch.from_numpy((region.origin + (ijk + np.asarray(region.first)) * region.spacing).astype(np.float32))
        part = slice(first, first + chunk)
        for camera, depth, pixel_weight, far_weight, pixel_band in cams:
            uv, z = camera.project_torch(x, min_depth=1e-6)
            u, v = torch.floor(uv[:, 0]).long(), torch.floor(uv[:, 1]).long()
            valid = (z > camera.near) & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
            index = valid.nonzero().squeeze(1)
            u, v = u[index], v[index]
            sdf = depth[v, u] - z[index]
            band = pixel_band[v, u]
            keep = sdf > -band  # NaN (unknown) compares False: no update
            index, sdf, u, v, band = index[keep], sdf[keep], u[keep], v[keep], band[keep]
            w = torch.where(sdf > band, far_weight[v, u], pixel_weight[v, u])
            total[part].index_add_(0, index, w * (sdf / band).clamp(-1.0, 1.0))
            weight_sum[part].index_add_(0, index, w)
            count[part].index_add_(0, index, torch.ones_like(w))
        if progress is not None:
            progress(min(first + chunk, len(flat)), len(flat))
    tsdf = np.ones(nx * ny * nz, np.float32)
    weight = np.zeros(nx * ny * nz, np.float32)
    tsdf[flat] = (total / weight_sum.clamp(min=1e-12)).numpy()
    weight[flat] = count.numpy()
    return tsdf.reshape(region.counts), weight.reshape(region.counts)


def fused_surface(tsdf: np.ndarray, weight: np.ndarray, region: Region, min_weight: float = 1.0) -> Surface:
    """The zero level of the fused distances, only in cubes all of whose corners were observed."""
    verts, faces = observed_contour(tsdf, weight, min_weight)
    if not len(faces):
        raise ValueError("the fused depth maps hold no surface (no observed sign change)")
    return compact(Surface(region.origin + (verts + np.asarray(region.first)) * region.spacing, faces))


def observed_contour(tsdf: np.ndarray, weight: np.ndarray, min_weight: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The zero level of ``tsdf`` in the cubes whose corners were all observed: (vertices [V, 3] in
    the lattice's units from its first point, faces [F, 3]; empty when nothing is observed on both
    sides)."""
    observed = weight >= min_weight
    tsdf = tsdf.copy()
    # space right behind an observed surface is solid even where no view's truncation band
    # reached it: without it the cubes the surface passes through lose corners and it tears
    ball = np.ones((3, 3, 3), bool)
    behind = (
        ndimage.binary_dilation(observed & (tsdf < 0), ball)
        & ~observed
        & ~ndimage.binary_dilation(observed & (tsdf > 0), ball)
    )
    tsdf[behind] = -1.0
    observed = observed | behind
    cube = observed[:-1, :-1, :-1].copy()
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                cube &= observed[
                    dx : observed.shape[0] - 1 + dx, dy : observed.shape[1] - 1 + dy, dz : observed.shape[2] - 1 + dz
                ]
    values = np.where(observed, tsdf, 1.0).astype(np.float32)
    if not ((values[observed] < 0).any() and (values[observed] > 0).any()):
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    # contour everything (unobserved counts as empty), then keep the faces of fully
    # observed cubes: scikit-image's own mask argument misplaces vertices next to
    # masked cubes (measured: 0.5 lattice cells of error on an analytic sphere)
    verts, faces, _, _ = measure.marching_cubes(values, level=0.0, gradient_direction="descent", allow_degenerate=False)
    centroid_cell = np.clip(np.floor(verts[faces].mean(1)).astype(np.int64), 0, np.array(cube.shape) - 1)
    keep = cube[centroid_cell[:, 0], centroid_cell[:, 1], centroid_cell[:, 2]]
    return verts.astype(np.float64), faces[keep].astype(np.int64)


def consistent_faces(surface: Surface, depths: list[DepthView], tolerance: float, min_support: int = 2) -> np.ndarray:
    """Faces the depth maps agree on (bool [F]): at least ``min_support`` views end their
    ray within ``tolerance`` of the face's centroid, and no more views see through it
    (their ray goes on past it: the face hangs in space they saw empty). Fog and
    floaters that one or two renders show fail; surfaces seen from many photos pass."""
    support, through = _support(surface, depths, tolerance)
    return (support >= min_support) & (through <= support)


def face_support(surface: Surface, depths: list[DepthView], tolerance: float) -> np.ndarray:
    """How many depth maps end their ray within ``tolerance`` of each face's centroid: int [F]."""
    return _support(surface, depths, tolerance)[0]


def _support(surface: Surface, depths: list[DepthView], tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    centroids = surface.vertices[surface.faces].mean(1)
    support = np.zeros(len(centroids), np.int32)
    through = np.zeros(len(centroids), np.int32)
    for view in depths:
        uv, z = view.camera.project(centroids, min_depth=1e-9)
        u, v = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
        h, w = view.depth.shape
        ok = (z > view.camera.near) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        d = np.full(len(z), np.nan)
        d[ok] = view.depth[v[ok], u[ok]]
        with np.errstate(invalid="ignore"):
            support += np.abs(d - z) <= tolerance
            through += d - z > tolerance
    return support, through


def marching_cubes(density: np.ndarray, origin: np.ndarray, spacing: float, level: float) -> Surface:
    """The ``level`` iso-surface of ``density``, faces wound so normals point to lower
    density (out of the object; scikit-image's "ascent")."""
    if not (density.min() < level < density.max()):
        raise ValueError(f"the field's density never crosses the surface level {level:g} in the region")
    verts, faces, _, _ = measure.marching_cubes(
        density, level=level, spacing=(spacing,) * 3, gradient_direction="ascent", allow_degenerate=False
    )
    return Surface(verts.astype(np.float64) + origin, faces.astype(np.int64))


def weld(surface: Surface) -> Surface:
    """Merge duplicate vertices, drop degenerate and duplicate faces, unused vertices."""
    mesh = trimesh.Trimesh(surface.vertices, surface.faces, process=True, validate=True)
    return Surface(np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64))


def face_components(faces: np.ndarray) -> np.ndarray:
    """Component id [F] of every face (faces sharing an edge are connected)."""
    adjacency = trimesh.graph.face_adjacency(faces)
    return connected_labels(len(faces), adjacency)


def connected_labels(n: int, pairs: np.ndarray) -> np.ndarray:
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def remove_small_components(surface: Surface, min_share: float) -> tuple[Surface, int]:
    """Drop connected pieces whose area is below ``min_share`` of the largest piece's
    (floaters, specks of fog); returns the surface and how many pieces went."""
    components = face_components(surface.faces)
    areas = np.bincount(components, weights=surface.areas)
    keep = areas >= min_share * areas.max()
    kept_faces = surface.faces[keep[components]]
    return compact(Surface(surface.vertices, kept_faces)), int((~keep).sum())


def compact(surface: Surface) -> Surface:
    used = np.unique(surface.faces)
    remap = np.full(len(surface.vertices), -1, np.int64)
    remap[used] = np.arange(len(used))
    return Surface(surface.vertices[used], remap[surface.faces])


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """The mesh's boundary loops as vertex sequences (edges used by one face only, walked
    in their faces' direction; a loop that touches itself at a vertex is walked whole)."""
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = np.sort(edges, 1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    boundary = edges[counts[inverse.ravel()] == 1]  # directed as in their face
    outgoing: dict[int, list[int]] = {}
    for a, b in boundary:
        outgoing.setdefault(int(a), []).append(int(b))
    loops = []
    for start in list(outgoing):
        while outgoing.get(start):
            loop, v = [start], outgoing[start].pop()
            while v != start and outgoing.get(v):
                loop.append(v)
                v = outgoing[v].pop()
            if v == start and len(loop) >= 3:
                loops.append(np.array(loop))
    return loops


def fill_small_holes(surface: Surface, max_edges: int) -> tuple[Surface, int]:
    """Close boundary loops of at most ``max_edges`` edges with a fan around their centroid."""
    vertices, new_faces, filled = list(surface.vertices), [], 0
    for loop in boundary_loops(surface.faces):
        if len(loop) > max_edges:
            continue
        centre = len(vertices)
        vertices.append(surface.vertices[loop].mean(0))
        # boundary edges run along their face; the hole's faces run the other way
        for a, b in zip(loop, np.roll(loop, -1)):
            new_faces.append((b, a, centre))
        filled += 1
    if not filled:
        return surface, 0
    return Surface(np.asarray(vertices), np.concatenate([surface.faces, np.asarray(new_faces, np.int64)])), filled


def decimate(surface: Surface, max_faces: int) -> Surface:
    """Quadric edge-collapse decimation (fast-simplification) down to ``max_faces``."""
    if len(surface.faces) <= max_faces:
        return surface
    reduction = 1.0 - max_faces / len(surface.faces)
    points, faces = fast_simplification.simplify(
        surface.vertices.astype(np.float32), surface.faces.astype(np.int32), target_reduction=reduction
    )
    return weld(Surface(np.asarray(points, np.float64), np.asarray(faces, np.int64)))


def default_level(finest_resolution: int) -> float:
    """A density at which one grid-cell step of the field is half opaque."""
    cell = 2.0 / finest_resolution
    return -math.log(0.5) / cell


MAX_EXTENT = 2.0  # the mesh region reaches at most this far out of the unit box (half-side)


def points_extent(points: np.ndarray, share: float = 99.9) -> float:
    """The half-side of the cube about the unit box's centre that holds ``share`` % of the
    measured points with a tenth to spare, 1 (the unit box) to ``MAX_EXTENT``. The unit box
    is fitted to the SfM points' 2-98th percentiles, so an element at the edge of the photos
    (a beam's ends) can be measured outside it."""
    if not len(points):
        return 1.0
    reach = float(np.percentile(np.abs(points).max(1), share)) * 1.1
    return float(np.clip(np.ceil(reach * 8) / 8, 1.0, MAX_EXTENT))


def points_region(
    points: np.ndarray,
    cameras: list[PinholeCamera],
    resolution: int,
    min_views: int,
    coarse_res: int = 64,
    min_points: int = 4,
) -> Region:
    """The region to mesh from measured surface points [N, 3] (the depth stage's maps,
    unit frame): coarse cells (``coarse_res`` across the unit box, over the cube of
    ``points_extent``) holding at least ``min_points`` of them and seen by ``min_views``
    cameras, grown by a cell. Empty space around the cameras holds no measured points, so
    no camera sits inside what is meshed."""
    extent = points_extent(points)
    cells_across = int(round(coarse_res * extent))
    inside = np.all(np.abs(points) < extent, axis=1)
    cells = np.clip(((points[inside] + extent) * (cells_across / (2.0 * extent))).astype(np.int64), 0, cells_across - 1)
    counts = np.zeros((cells_across,) * 3, np.int64)
    np.add.at(counts, (cells[:, 0], cells[:, 1], cells[:, 2]), 1)
    occupied = counts >= min_points
    # only where a grown region can reach: the occupied cells and their neighbours
    covered = coverage(cameras, cells_across, extent=extent, cells=dilated(occupied)) >= min_views
    region = occupied & covered
    if not region.any():
        raise ValueError("no measured surface point lies where enough photos see it")
    return grown_region(region, covered, resolution, extent)


def measured_points(depths: list[DepthView], per_view: int = 200_000, seed: int = 0) -> np.ndarray:
    """Points [N, 3] (unit box) behind the finite pixels of the depth maps, at most
    ``per_view`` a map."""
    rng = np.random.default_rng(seed)
    out = []
    for view in depths:
        camera = view.camera
        flat = view.depth.reshape(-1)
        valid = np.flatnonzero(np.isfinite(flat))
        if len(valid) > per_view:
            valid = rng.choice(valid, per_view, replace=False)
        out.append(camera.unproject(camera.pixel_grid()[valid], flat[valid]))
    return np.concatenate(out) if out else np.zeros((0, 3))
