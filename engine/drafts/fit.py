"""Robust fits of the primitives a restoration draft is drawn with: plane, cylinder, oriented box.

Every fit takes oriented, weighted surface samples (face centroids, face normals and
face areas of a scanned object) and works in two steps: RANSAC on minimal samples finds
the primitive that most of the surface's *area* agrees with, within a tolerance, so that
damage, neighbouring parts and floaters do not pull it (Fischler & Bolles, CACM 24(6),
1981); then least squares on those inliers refines it. Minimal samples:

- plane: three points;
- cylinder: two oriented points: the axis is the cross product of their normals, the
  centre is where the two normal lines meet in the plane across the axis;
- box: its three axes from the normals alone (the dominant normal direction, then the
  dominant one across it), refined by orthogonal Procrustes on every normal assigned to
  its nearest axis; each face's offset is the weighted median of the points that face it.

``deviation(fit, points)`` is the signed distance of points to the fitted surface
(positive outside, in the frame's units); ``Fit.stats`` carries the RMS and largest
deviation over the object's whole area, and the share of the area within the tolerance.
"""

from dataclasses import dataclass, replace
from typing import Optional

import numpy as np
from scipy.ndimage import binary_opening, distance_transform_cdt
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from ..core.primitives import Blocks, Box, Cylinder, Plane, Primitive, Stats, across, deviation, unit

MIN_MEASURED_SHARE = 0.5  # a shape is fitted to the measured surface alone when it holds this share of the area


@dataclass(frozen=True)
class Samples:
    """Oriented surface samples: points [N, 3], unit normals [N, 3], weights (areas) [N], and
    whether the surface each lies on was measured (bool [N]; False where it was inferred: a
    depth-map hole filled from the field, or by the mesh's own hole filling)."""

    points: np.ndarray
    normals: np.ndarray
    weights: np.ndarray
    measured: Optional[np.ndarray] = None  # None: all measured

    @staticmethod
    def from_mesh(
        vertices: np.ndarray,
        faces: np.ndarray,
        count: int = 20_000,
        seed: int = 0,
        measured: Optional[np.ndarray] = None,
    ) -> "Samples":
        """``count`` points spread uniformly over the surface (faces drawn by area, a uniform
        barycentric point in each), with their face's unit normal, an equal share of the area
        and their face's ``measured`` flag (bool [F]; None: every face measured)."""
        tri = np.asarray(vertices, float)[np.asarray(faces)]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        double_area = np.linalg.norm(cross, axis=1)
        keep = double_area > 0
        tri, cross, double_area = tri[keep], cross[keep], double_area[keep]
        if measured is not None:
            measured = np.asarray(measured, bool)[keep]
        if len(tri) == 0:
            raise ValueError("the mesh has no face with an area")
        rng = np.random.default_rng(seed)
        which = rng.choice(len(tri), count, p=double_area / double_area.sum())
        a, b = rng.random((2, count))
        flip = a + b > 1
        a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
        t = tri[which]
        points = t[:, 0] + a[:, None] * (t[:, 1] - t[:, 0]) + b[:, None] * (t[:, 2] - t[:, 0])
        normals = cross[which] / double_area[which, None]
        return Samples(
            points,
            normals,
            np.full(count, 0.5 * double_area.sum() / count),
            None if measured is None else measured[which],
        )

    def __len__(self) -> int:
        return len(self.points)

    def subset(self, mask: np.ndarray) -> "Samples":
        return Samples(
            self.points[mask],
            self.normals[mask],
            self.weights[mask],
            None if self.measured is None else self.measured[mask],
        )

    def shape_samples(self, min_share: float = MIN_MEASURED_SHARE) -> "Samples":
        """The samples a primitive's shape is fitted to: the measured ones where they hold at
        least ``min_share`` of the area, else all. Inferred surface (the field's depth in a
        hole of the maps) is less accurate than measured (on the bracket sample's column, 4.5 mm
        inside it where the measured faces are 1 mm): it may extend a fit, not bend it."""
        if self.measured is None or self.weights[self.measured].sum() < min_share * self.weights.sum():
            return self
        return self.subset(self.measured)

    def measured_share(self) -> float:
        """The share of the area that was measured."""
        if self.measured is None:
            return 1.0
        return float(self.weights[self.measured].sum() / self.weights.sum())


def stats_of(fit: Primitive, samples: Samples, tolerance: float) -> Stats:
    d = np.abs(deviation(fit, samples.points))
    w = samples.weights / samples.weights.sum()
    return Stats(
        float(np.sqrt(w @ d**2)), weighted_quantile(d, w, 0.995), float(w[d <= tolerance].sum()), float(tolerance)
    )


def weighted_quantile(values: np.ndarray, weights: np.ndarray, q: float) -> float:
    """The value below which a share ``q`` of the weight lies."""
    order = np.argsort(values)
    cumulative = np.cumsum(weights[order])
    return float(values[order][min(len(values) - 1, int(np.searchsorted(cumulative, q * cumulative[-1])))])


def _check(samples: Samples, minimum: int, what: str) -> None:
    if len(samples) < minimum:
        raise ValueError(f"a {what} fit needs at least {minimum} surface samples, got {len(samples)}")


# --- plane ---------------------------------------------------------------------------------------------------------


def _weighted_plane(points: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    centroid = weights @ points / weights.sum()
    centred = (points - centroid) * np.sqrt(weights)[:, None]
    return centroid, np.linalg.svd(centred, full_matrices=False)[2][2]


def fit_plane(samples: Samples, tolerance: float, iterations: int = 300, seed: int = 0) -> Plane:
    """The plane most of the (measured: :meth:`Samples.shape_samples`) area lies within
    ``tolerance`` of; its statistics over all the samples."""
    _check(samples, 3, "plane")
    rng = np.random.default_rng(seed)
    shape = samples.shape_samples()
    p, w = shape.points, shape.weights
    best, best_score = None, -1.0
    for _ in range(iterations):
        a, b, c = p[rng.choice(len(p), 3, replace=False)]
        normal = np.cross(b - a, c - a)
        length = np.linalg.norm(normal)
        if length < 1e-12:
            continue
        normal /= length
        score = w[np.abs((p - a) @ normal) <= tolerance].sum()
        if score > best_score:
            best, best_score = (a, normal), score
    if best is None:
        raise ValueError("a plane fit needs samples that are not all on one line")
    origin, normal = best
    for _ in range(3):  # least squares on the inliers, then the inliers of the refined plane
        inliers = np.abs((p - origin) @ normal) <= tolerance
        if inliers.sum() < 3:
            break
        origin, normal = _weighted_plane(p[inliers], w[inliers])
    inliers = np.abs((p - origin) @ normal) <= tolerance
    if w[inliers] @ (shape.normals[inliers] @ normal) < 0:
        normal = -normal
    plane = Plane(origin, normal)
    return replace(plane, stats=stats_of(plane, samples, tolerance))


# --- cylinder ------------------------------------------------------------------------------------------------------


def _cylinder_from_pair(p: np.ndarray, n: np.ndarray) -> Optional[tuple[np.ndarray, np.ndarray, float]]:
    axis = np.cross(n[0], n[1])
    length = np.linalg.norm(axis)
    if length < 0.05:  # nearly parallel normals: no axis
        return None
    axis /= length
    e1, e2 = across(axis)
    frame = np.stack([e1, e2])
    p2, n2 = p @ frame.T, n @ frame.T  # both in the plane across the axis
    # p2[0] + s n2[0] = p2[1] + t n2[1]
    matrix = np.stack([n2[0], -n2[1]], axis=1)
    if abs(np.linalg.det(matrix)) < 1e-9:
        return None
    s, t = np.linalg.solve(matrix, p2[1] - p2[0])
    centre2 = 0.5 * (p2[0] + s * n2[0] + p2[1] + t * n2[1])
    radius = 0.5 * (abs(s) + abs(t))
    centre = centre2 @ frame + (p[0] @ axis) * axis
    return centre, axis, float(radius)


def _cylinder_residuals(p: np.ndarray, centre: np.ndarray, axis: np.ndarray, radius: float) -> np.ndarray:
    offset = p - centre
    radial = offset - np.outer(offset @ axis, axis)
    return np.linalg.norm(radial, axis=1) - radius


def _refine_cylinder(
    p: np.ndarray, w: np.ndarray, centre: np.ndarray, axis: np.ndarray, radius: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """Weighted least squares over axis direction (2), axis position (2) and radius."""
    e1, e2 = across(axis)
    root = np.sqrt(w / w.sum())

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        a = unit(axis + x[0] * e1 + x[1] * e2)
        return centre + x[2] * e1 + x[3] * e2, a, x[4]

    def residuals(x: np.ndarray) -> np.ndarray:
        c, a, r = unpack(x)
        return root * _cylinder_residuals(p, c, a, r)

    solution = least_squares(residuals, np.array([0.0, 0.0, 0.0, 0.0, radius]), method="lm", x_scale="jac")
    return unpack(solution.x)


def _covered_span(along: np.ndarray, weights: np.ndarray, step: float) -> tuple[float, float]:
    """The longest run of ``step``-wide bins along an axis that the surface covers (every bin holding at
    least a fifth of the median bin's area): the extent of the surface, not of a stray inlier off its end."""
    if len(along) == 0:
        return 0.0, 0.0
    low = float(along.min())
    bins = np.floor((along - low) / step).astype(int)
    area = np.bincount(bins, weights=weights)
    covered = area >= 0.2 * np.median(area[area > 0])
    best, start, best_span = (0, 0), None, -1
    for index, on in enumerate(np.append(covered, False)):
        if on and start is None:
            start = index
        elif not on and start is not None:
            if index - start > best_span:
                best, best_span = (start, index), index - start
            start = None
    inside = (bins >= best[0]) & (bins < best[1])
    return float(along[inside].min()), float(along[inside].max())


def fit_cylinder(
    samples: Samples, tolerance: float, iterations: int = 400, seed: int = 0, max_normal_angle_deg: float = 30.0
) -> Cylinder:
    """The cylinder most of the (measured: :meth:`Samples.shape_samples`) area lies within
    ``tolerance`` of, with normals pointing away from its axis within ``max_normal_angle_deg``;
    its height is the span all the samples cover on it, its statistics over all of them."""
    _check(samples, 6, "cylinder")
    rng = np.random.default_rng(seed)
    shape = samples.shape_samples()
    p, n, w = shape.points, shape.normals, shape.weights
    cos_limit = np.cos(np.radians(max_normal_angle_deg))
    extent = float(np.linalg.norm(p.max(0) - p.min(0)))

    def inliers_of(centre: np.ndarray, axis: np.ndarray, radius: float, of: Samples = shape) -> np.ndarray:
        offset = of.points - centre
        radial = offset - np.outer(offset @ axis, axis)
        distance = np.linalg.norm(radial, axis=1)
        facing = np.einsum("ij,ij->i", radial, of.normals) >= cos_limit * np.maximum(distance, 1e-12)
        return (np.abs(distance - radius) <= tolerance) & facing

    best, best_score = None, -1.0
    for _ in range(iterations):
        pair = rng.choice(len(p), 2, replace=False)
        model = _cylinder_from_pair(p[pair], n[pair])
        if model is None or not (0 < model[2] < extent):
            continue
        score = w[inliers_of(*model)].sum()
        if score > best_score:
            best, best_score = model, score
    if best is None:
        raise ValueError("a cylinder fit needs samples whose normals point in different directions")
    centre, axis, radius = best
    for _ in range(3):
        inliers = inliers_of(centre, axis, radius)
        if inliers.sum() < 6:
            break
        centre, axis, radius = _refine_cylinder(p[inliers], w[inliers], centre, axis, radius)
    inliers = inliers_of(centre, axis, radius, samples)
    if axis[2] < 0:
        axis = -axis
    low, high = _covered_span((samples.points[inliers] - centre) @ axis, samples.weights[inliers], 2 * tolerance)
    centre = centre + 0.5 * (low + high) * axis
    cylinder = Cylinder(centre, axis, float(abs(radius)), high - low)
    return replace(cylinder, stats=stats_of(cylinder, samples, tolerance))


# --- oriented box --------------------------------------------------------------------------------------------------


def _dominant_direction(
    normals: np.ndarray, weights: np.ndarray, cos_limit: float, rng: np.random.Generator, iterations: int
) -> Optional[np.ndarray]:
    """The direction (up to sign) that the most weight of ``normals`` lies within the cone of."""
    if len(normals) == 0:
        return None
    best, best_score = None, -1.0
    for index in rng.choice(len(normals), min(iterations, len(normals)), replace=False):
        score = weights[np.abs(normals @ normals[index]) >= cos_limit].sum()
        if score > best_score:
            best, best_score = normals[index], score
    return best


def box_axes(samples: Samples, angle_deg: float = 15.0, iterations: int = 200, seed: int = 0) -> np.ndarray:
    """Three orthogonal unit axes (rows, right-handed) that the surface's normals cluster along."""
    rng = np.random.default_rng(seed)
    n, w = samples.normals, samples.weights
    cos_limit = np.cos(np.radians(angle_deg))
    first = _dominant_direction(n, w, cos_limit, rng, iterations)
    sideways = n - np.outer(n @ first, first)
    length = np.linalg.norm(sideways, axis=1)
    keep = length > np.sin(np.radians(60.0))  # normals well away from the first axis
    second = _dominant_direction(sideways[keep] / length[keep, None], w[keep], cos_limit, rng, iterations)
    if second is None:  # a single flat face: any perpendicular pair
        second = across(first)[0]
    second = unit(second - (second @ first) * first)
    axes = np.stack([first, second, np.cross(first, second)])
    for _ in range(5):  # Procrustes: rotate the frame onto the normals assigned to their nearest axis
        dots = n @ axes.T
        nearest = np.abs(dots).argmax(1)
        good = np.abs(dots[np.arange(len(n)), nearest]) >= cos_limit
        targets = np.zeros_like(n)
        targets[np.arange(len(n)), nearest] = np.sign(dots[np.arange(len(n)), nearest])
        m = (w[good, None] * targets[good]).T @ n[good]  # sum of w e_k n^T: rows of R map e_k onto n
        u, _, vt = np.linalg.svd(m)
        d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
        axes = u @ d @ vt
    return axes


def _face_offset(along: np.ndarray, facing: np.ndarray, weights: np.ndarray) -> float:
    """The weighted median of the projections of the samples on one face, or NaN when too
    little of the surface faces that way."""
    if weights[facing].sum() < 0.02 * weights.sum():
        return float("nan")
    return weighted_quantile(along[facing], weights[facing], 0.5)


def fit_box(samples: Samples, tolerance: float, angle_deg: float = 15.0, seed: int = 0) -> Box:
    """The oriented box whose faces most of the surface lies on: axes from the normals,
    each face's offset from the samples facing it (faces nobody saw, like a base on the
    ground, fall back to the surface's extent along that axis)."""
    _check(samples, 6, "box")
    axes = box_axes(samples, angle_deg, seed=seed)
    p, n, w = samples.points, samples.normals, samples.weights
    cos_limit = np.cos(np.radians(angle_deg))
    along = p @ axes.T  # [N, 3]
    facing = n @ axes.T
    low, high = np.full(3, np.nan), np.full(3, np.nan)
    for k in range(3):
        low[k] = _face_offset(along[:, k], facing[:, k] <= -cos_limit, w)
        high[k] = _face_offset(along[:, k], facing[:, k] >= cos_limit, w)
    seen = [int(not np.isnan(low[k])) + int(not np.isnan(high[k])) for k in range(3)]
    for k in range(3):  # a face nobody saw ends where the side faces that were seen end
        if np.isnan(low[k]) or np.isnan(high[k]):
            on_sides = np.zeros(len(p), bool)
            for j in {0, 1, 2} - {k}:
                for offset, sign in ((low[j], -1.0), (high[j], 1.0)):
                    if not np.isnan(offset):
                        on_sides |= (sign * facing[:, j] >= cos_limit) & (np.abs(along[:, j] - offset) <= tolerance)
            side = on_sides if on_sides.any() else np.ones(len(p), bool)
            start, end = _covered_span(along[side, k], w[side], 2 * tolerance)
            low[k] = start if np.isnan(low[k]) else low[k]
            high[k] = end if np.isnan(high[k]) else high[k]
    order = np.argsort(low - high, kind="stable")  # longest first: length, width, height of a beam
    axes, low, high = axes[order], low[order], high[order]
    seen = [seen[k] for k in order]
    if np.linalg.det(axes) < 0:  # keep the frame right-handed: flip the shortest axis
        axes[2], (low[2], high[2]) = -axes[2], (-high[2], -low[2])
    box = Box(((low + high) / 2) @ axes, axes, high - low, faces_seen=tuple(seen))
    return replace(box, stats=stats_of(box, samples, tolerance))


# --- a set of blocks (a bracket set) -------------------------------------------------------------------------------


def _solid_voxels(
    local: np.ndarray, normals: np.ndarray, lo: np.ndarray, cell: float, shape: tuple[int, int, int]
) -> np.ndarray:
    """The voxels inside the surface: those that two of the three line scans put inside
    (``_scan_votes``), and those that one scan puts inside and the surface's nearest samples put
    behind it (``_behind_surface``). A scan alone ends early where a face next to its line marks
    it (stacked blocks of nearly the same width, a face cut open where the element meets its
    neighbour); the nearest samples alone call voxels far from any face inside."""
    votes = _scan_votes(local, normals, lo, cell, shape)
    solid = votes >= 2
    undecided = np.argwhere(votes == 1)
    solid[tuple(undecided.T)] = _behind_surface(local, normals, lo + (undecided + 0.5) * cell)
    # the scans' 3 x 3 marks thicken the solid by a voxel where two of them meet (under an overhang):
    # an opening takes off every part thinner than three voxels and leaves boxes as they are
    return binary_opening(solid, structure=np.ones((3, 3, 3), bool))


def _behind_surface(local: np.ndarray, normals: np.ndarray, points: np.ndarray, k: int = 8) -> np.ndarray:
    """Whether most of the ``k`` surface samples nearest to each of ``points`` face away from it:
    the sign of the distance to the tangent plane of the nearest oriented points (Hoppe et al.
    1992, "Surface reconstruction from unorganized points")."""
    if len(points) == 0:
        return np.zeros(0, bool)
    _, nearest = cKDTree(local).query(points, k=k, workers=-1)
    side = np.einsum("nkd,nkd->nk", points[:, None, :] - local[nearest], normals[nearest])
    return (side < 0).mean(1) > 0.5


def _scan_votes(
    local: np.ndarray, normals: np.ndarray, lo: np.ndarray, cell: float, shape: tuple[int, int, int]
) -> np.ndarray:
    """How many of the three axes' line scans put each voxel inside: along an axis, a line of
    voxels is inside between a sample facing backwards (entering) and the next one facing
    forwards (leaving). Faces never seen, like a block's base on the column, leave a scan open."""

    index = np.clip(np.floor((local - lo) / cell).astype(int), 0, np.array(shape) - 1)
    votes = np.zeros(shape, np.int8)
    for k in range(3):
        entering = np.zeros(shape, bool)
        leaving = np.zeros(shape, bool)
        facing = normals[:, k]
        enter, leave = facing < -0.5, facing > 0.5
        others = [j for j in range(3) if j != k]
        for da in (-1, 0, 1):  # each sample marks its voxel's 3 x 3 neighbours across the line: no leaks
            for db in (-1, 0, 1):  # between sparse samples
                shifted = index.copy()
                shifted[:, others[0]] += da
                shifted[:, others[1]] += db
                shifted = np.clip(shifted, 0, np.array(shape) - 1)
                entering[tuple(shifted[enter].T)] = True
                leaving[tuple(shifted[leave].T)] = True
        moved_e, moved_l = np.moveaxis(entering, k, -1), np.moveaxis(leaving, k, -1)
        inside = np.zeros_like(moved_e)
        state = np.zeros(moved_e.shape[:-1], bool)
        for step in range(moved_e.shape[-1]):
            state |= moved_e[..., step]
            inside[..., step] = state | moved_l[..., step]
            state &= ~moved_l[..., step]
        votes += np.moveaxis(inside, -1, k)
    return votes


def _grow_box(free: np.ndarray, low: np.ndarray, high: np.ndarray, fill: float) -> tuple[np.ndarray, np.ndarray]:
    """The box (low, high voxel indices, high exclusive) grown from ``low``, ``high`` one layer at a
    time in whichever of the six directions keeps it at least ``fill`` solid, largest layer first."""
    low, high = np.array(low), np.array(high)
    while True:
        best, best_size = None, 0
        for k in range(3):
            for side in (0, 1):
                lo2, hi2 = low.copy(), high.copy()
                if side == 0:
                    if lo2[k] == 0:
                        continue
                    lo2[k] -= 1
                    layer_lo, layer_hi = lo2.copy(), hi2.copy()
                    layer_hi[k] = lo2[k] + 1
                else:
                    if hi2[k] == free.shape[k]:
                        continue
                    hi2[k] += 1
                    layer_lo, layer_hi = lo2.copy(), hi2.copy()
                    layer_lo[k] = hi2[k] - 1
                layer = free[layer_lo[0] : layer_hi[0], layer_lo[1] : layer_hi[1], layer_lo[2] : layer_hi[2]]
                if layer.mean() >= fill and layer.size > best_size:
                    best, best_size = (lo2, hi2), layer.size
        if best is None:
            return low, high
        low, high = best


def fit_blocks(samples: Samples, tolerance: float, max_blocks: int = 40, cells: int = 192, seed: int = 0) -> Blocks:
    """Split a composite element into the oriented boxes it is built of. Its frames come from the
    normals (``block_frames``: the set's own, then one for each group of blocks turned out of it,
    like the ang of a bracket set); in each frame the solid is voxelised and cut into boxes
    (``_frame_boxes``); of all those, the boxes that explain the most surface are kept
    (``_cover``), so a turned block is one box in its own frame, not a staircase in the set's. On
    the bracket sample's draft mesh this took the blocks' RMS from 56-109 mm (three sampling seeds;
    one frame, the line scans' solid, every box kept) to 11.6-11.9 mm, and 0 of its 6 true
    untapered blocks matched to 1-3."""
    _check(samples, 20, "blocks")
    candidates: list[Box] = []
    for axes in block_frames(samples, seed=seed):
        candidates += _frame_boxes(samples, axes, tolerance, max_blocks, cells)
    boxes = _cover(candidates, samples, tolerance, max_blocks)
    if not boxes:
        raise ValueError("a blocks fit found no box of at least three voxels in the surface")
    blocks = Blocks(tuple(boxes))
    return replace(blocks, stats=stats_of(blocks, samples, tolerance))


def block_frames(
    samples: Samples, angle_deg: float = 15.0, min_share: float = 0.02, max_frames: int = 4, seed: int = 0
) -> list[np.ndarray]:
    """The frames (rows, right-handed, upright) a composite element's blocks are set in: the one
    its normals cluster along (``box_axes``), then, while the normals that no frame so far explains
    (within ``angle_deg``) hold ``min_share`` of the area, one more: their dominant direction,
    turned about the first frame's axis most across it (a block turned out of the set turns about
    one of the set's axes, an ang about the horizontal one)."""
    rng = np.random.default_rng(seed)
    n, w = samples.normals, samples.weights
    cos_limit = np.cos(np.radians(angle_deg))
    frames = [upright_frame(box_axes(samples, angle_deg, seed=seed))]
    rest = np.ones(len(n), bool)
    while len(frames) < max_frames:
        rest &= np.abs(n @ frames[-1].T).max(1) < cos_limit
        first = _dominant_direction(n[rest], w[rest], cos_limit, rng, 200)
        if first is None:
            break
        dots = n[rest] @ first
        cone = np.abs(dots) >= cos_limit
        if w[rest][cone].sum() < min_share * w.sum():
            break
        first = unit((w[rest][cone] * np.sign(dots[cone])) @ n[rest][cone])  # the cone's mean direction
        pivot = frames[0][int(np.abs(frames[0] @ first).argmin())]
        second = unit(pivot - (pivot @ first) * first)
        frames.append(upright_frame(np.stack([first, second, np.cross(first, second)])))
    return frames


def _frame_boxes(samples: Samples, axes: np.ndarray, tolerance: float, max_blocks: int, cells: int) -> list[Box]:
    """The boxes of the solid in one frame: voxelised, the largest box the solid holds, grown from
    the voxel deepest inside, claimed, and again, until what is left is thinner than three voxels or
    less than 2 % of the solid; each box's faces then moved onto the surface samples that face them
    (their median), as in ``fit_box``."""
    local = samples.points @ axes.T
    lo, hi = local.min(0), local.max(0)
    cell = max(tolerance, float((hi - lo).max()) / cells)
    shape = tuple(int(x) for x in np.ceil((hi - lo) / cell) + 1)
    local_normals = samples.normals @ axes.T
    solid = _solid_voxels(local, local_normals, lo, cell, shape)
    free = solid.copy()
    total = int(solid.sum())
    found: list[tuple[np.ndarray, np.ndarray]] = []
    while len(found) < max_blocks and free.sum() > 0.02 * total:
        depth = distance_transform_cdt(np.pad(free, 1), metric="chessboard")[1:-1, 1:-1, 1:-1]
        if depth.max() < 2:  # only slivers left
            break
        seed_voxel = tuple(int(i) for i in np.unravel_index(depth.argmax(), depth.shape))
        low, high = _grow_box(free, np.array(seed_voxel), np.array(seed_voxel) + 1, fill=0.9)
        free[low[0] : high[0], low[1] : high[1], low[2] : high[2]] = False
        if (high - low).min() >= 3:
            found.append((low, high))
    # each box grown again in the whole solid: a block whose end another box claimed first (the
    # stack of a gong's end, its dou and the next gong's end) or that another crosses gets it back
    regrown = [_grow_box(solid, low, high, fill=0.9) for low, high in found]
    return [
        _snap_box(lo + low * cell, lo + high * cell, local, local_normals, samples.weights, cell, axes)
        for low, high in _merge_collinear(regrown, solid)
    ]


def _cover(
    candidates: list[Box], samples: Samples, tolerance: float, max_blocks: int, min_gain: float = 0.005
) -> list[Box]:
    """Of the candidate boxes, the ones that explain the surface, greedily: each time the box on
    whose faces (within twice ``tolerance``, facing the same way within 37 degrees) lies the most
    area that no box taken so far explains, until a box would add less than ``min_gain`` of it."""
    if not candidates:
        return []
    w = samples.weights
    explains = np.stack([_on_faces(box, samples, 2 * tolerance) for box in candidates])
    left = np.ones(len(w), bool)
    taken: list[int] = []
    while len(taken) < max_blocks:
        gain = explains.astype(float) @ (w * left)
        best = int(gain.argmax())
        if gain[best] < min_gain * w.sum():
            break
        taken.append(best)
        left &= ~explains[best]
    return [candidates[k] for k in taken]


def _on_faces(box: Box, samples: Samples, distance: float, cos_limit: float = 0.8) -> np.ndarray:
    """Which samples lie on one of ``box``'s faces: within ``distance`` of its surface, their normal
    within ``arccos(cos_limit)`` of the nearest face's."""
    local = (samples.points - box.center) @ box.axes.T
    half = box.size / 2
    k = np.abs(np.abs(local) - half).argmin(1)  # the nearest face's axis
    rows = np.arange(len(local))
    facing = np.sign(local[rows, k]) * (samples.normals @ box.axes.T)[rows, k]
    return (np.abs(deviation(box, samples.points)) <= distance) & (facing >= cos_limit)


def upright_frame(axes: np.ndarray) -> np.ndarray:
    """The same right-handed frame (rows) with its most vertical axis pointing up (that axis and
    the next turned over together). The solid's line scan (``_solid_voxels``) runs from an
    entering face to the next leaving one, and a scan's faces unseen from the photos are not the
    same ones scanned downwards: on the bracket sample a frame with its vertical axis pointing
    down gave a blocks RMS of 0.29 units where the same frame upright gave 0.07."""
    k = int(np.abs(axes[:, 2]).argmax())
    if axes[k, 2] >= 0:
        return axes
    flipped = axes.copy()
    flipped[[k, (k + 1) % 3]] *= -1
    return flipped


def _merge_collinear(
    found: list[tuple[np.ndarray, np.ndarray]], solid: np.ndarray, slack: int = 1
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Join boxes of the same cross-section (within ``slack`` voxels) that lie end to end along
    the third axis with only solid between them: the two arms of a gong that another gong
    crosses are one block."""
    boxes = [(low.copy(), high.copy()) for low, high in found]
    merged = True
    while merged:
        merged = False
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                (lo_a, hi_a), (lo_b, hi_b) = boxes[i], boxes[j]
                same = (np.abs(lo_a - lo_b) <= slack) & (np.abs(hi_a - hi_b) <= slack)
                if same.sum() != 2:
                    continue
                k = int(np.flatnonzero(~same)[0])
                start, end = min(lo_a[k], lo_b[k]), max(hi_a[k], hi_b[k])
                low, high = np.minimum(lo_a, lo_b), np.maximum(hi_a, hi_b)
                low[k], high[k] = start, end
                between_lo, between_hi = np.maximum(lo_a, lo_b), np.minimum(hi_a, hi_b)  # the shared section
                between_lo[k], between_hi[k] = min(hi_a[k], hi_b[k]), max(lo_a[k], lo_b[k])  # and the gap
                gap = solid[tuple(slice(int(a), int(b)) for a, b in zip(between_lo, between_hi))]
                if gap.size == 0 or gap.mean() >= 0.9:  # touching, overlapping or joined by solid
                    boxes[i] = (low, high)
                    del boxes[j]
                    merged = True
                    break
            if merged:
                break
    return boxes


def _snap_box(
    low: np.ndarray,
    high: np.ndarray,
    local: np.ndarray,
    normals: np.ndarray,
    weights: np.ndarray,
    cell: float,
    axes: np.ndarray,
) -> Box:
    """A voxel box with each face moved to the median of the samples facing it within two cells."""
    low, high = low.copy(), high.copy()
    for k in range(3):
        others = [j for j in range(3) if j != k]
        inside = np.all((local[:, others] >= low[others] - cell) & (local[:, others] <= high[others] + cell), axis=1)
        for bound, sign in ((low, -1.0), (high, 1.0)):
            near = inside & (np.abs(local[:, k] - bound[k]) <= 2 * cell) & (sign * normals[:, k] > 0.8)
            if weights[near].sum() > 0:
                bound[k] = float(np.median(local[near, k]))
    centre = ((low + high) / 2) @ axes
    return Box(centre, axes.copy(), high - low)
