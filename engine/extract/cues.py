"""What the surface's shape says about its labels: geometric evidence per face (issue 34).

A network trained on facades does not know a column from a wall on a Romanesque portal;
the mesh does. Each cue here is a number per face in [0, 1], from the mesh and gravity
alone (no photo), and :func:`apply_cues` lays them into the photos' probabilities per class
(as certainties, odds or vetoes: :data:`MIXTURE`, :data:`ODDS`, :data:`VETO`) before the
graph cut (engine/extract/labels.py). Where a cue is 0 the photos decide alone.

Up is the cameras' (``report.up_direction``); lengths are shares of the model's height
along up (``span``), so the cues do not depend on the set's scale.

- **ground**: up-facing faces on the ground plane (engine/extract/ground.py; 1 within its
  band, fading to 0 at three bands: cobbles are bumpy).
- **steps**: the treads of a flight of steps (up-facing faces no higher than ``step_height``
  above the ground plane) and its risers (any face that low with treads making up at least
  35 % of the area within ``riser_radius`` of it: a plinth beside the paving has none).
- **wall**: vertical faces that lie on one of the dominant vertical planes (sequential
  RANSAC over the vertical faces, area-weighted, each plane at least ``min_plane_share``
  of their area): the reference of the recesses and of whole wall objects; it only
  breaks ties between classes.
- **recess** (an opening: door or window set into the wall): vertical faces parallel to
  the largest vertical plane and behind it (away from the cameras) by more than three
  plane bands, in a connected region smaller than ``max_recess_share`` of the model and
  framed by other faces (at most 30 % of its border open): a facade set back and running
  off the model is wall, not a door. Only the recess's back is cued (the door itself);
  what stands in front of the back inside it (**proud**: a column in a portal) is not
  an opening.
- **column**: faces on a vertical cylinder of plausible radius (``radius_range``, shares of
  the span): a Hough vote of every vertical face for the axis one radius behind it along
  its normal; the strongest cells whose voters' normals turn (a wall's line of votes,
  whose every cell outweighs a slender column's, is left out), refined by a circle fit;
  kept when the faces on the circle face out from it over at least ``min_arc_deg`` of arc
  with their positions and ``min_turn_deg`` with their normals, run up at least
  ``min_height_radii`` radii and fit the circle within ``max_circle_residual`` of the
  radius (a wall's corner, a jamb or a pier's edge, lies near a circle too, but its
  normals keep its two walls' directions). Of two cylinders closer than the
  larger one's diameter, the one with more surface is the column (a draft surface fuses
  a portal's column to the jamb beside it, which then looks like a second, thinner one).
- **high**: vertical or downward faces above the step height: not ground.
"""

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from ..core import taxonomy
from .ground import GroundPlane, fit_ground_plane
from .labels import face_adjacency
from .surface import connected_labels, face_areas, face_normals

ID = {c.key: c.id for c in taxonomy.ELEMENTS}

# The labelling's model weights (issue 34 asks for them in the code), three kinds:
# - MIXTURE: what the shape makes certain. The ground plane and the steps on it pull a
#   face's probabilities that far towards ground, whatever the photos say (a network
#   trained on facades calls paving "wall" at 0.99): 0.8 leaves the photos a fifth of the say.
# - ODDS: what the shape makes likely. A door recess's back and a cylinder multiply the
#   odds of their class by that much: they decide where the photos are unsure (a portal
#   column the network calls opening 66 %, column 11 %) and lose where the photos are sure
#   (a bracket set's blocks that a noisy surface makes look round: as a mixture, 0.7, they
#   cost the demo's bracket 5.6 points of accuracy). A wall plane only breaks ties (1.2:
#   odds of 2 cost the street sample's doors, which stand on the facade's plane, 1.6
#   points of IoU for nothing); the planes serve the recesses and whole objects.
# - VETO: what the shape rules out: ``high`` (a vertical or downward face above the
#   steps) keeps a tenth of its ground probability, ``proud`` (in front of a recess's
#   back) a tenth of its opening probability.
MIXTURE = {"ground": 0.8, "steps": 0.7}
ODDS = {"wall": 1.2, "recess": 10.0, "column": 20.0}
VETO = {"high": 0.9, "proud": 0.9}


@dataclass
class Cylinder:
    centre: np.ndarray  # [2] in the horizontal plane's (e1, e2)
    radius: float  # unit-box length
    arc_deg: float
    height: float  # unit-box length the faces on it span along up
    faces: np.ndarray  # face indices on it


@dataclass
class Cues:
    up: np.ndarray
    span: float
    ground_plane: GroundPlane | None
    values: dict[str, np.ndarray]  # cue name -> [F] in [0, 1]
    planes: list = field(default_factory=list)  # (normal [3], offset, area share of the vertical faces)
    cylinders: list[Cylinder] = field(default_factory=list)
    on_plane: np.ndarray | None = None  # [F] the vertical plane a face lies on, -1: none

    def groups(self) -> dict[str, np.ndarray]:
        """Per label, [F] the primitive of that label's draft each face lies on (-1: none), for
        whole objects (engine/extract/split.py): ground, the ground plane (0); wall, the
        vertical planes (their index); column, the cylinders (their index). Pieces of one label
        on one primitive (paving cut by a kerb or a basin, a facade cut by its doors, a
        column cut by a shadowed strip) are one element; doors and windows stay one each."""
        n = len(self.values["ground"])
        ground = np.where(self.values["ground"] > 0.5, 0, -1)
        wall = self.on_plane.copy() if self.on_plane is not None else np.full(n, -1, np.int64)
        column = np.full(n, -1, np.int64)
        for k, cylinder in enumerate(self.cylinders):
            column[cylinder.faces] = k
        return {"ground": ground, "wall": wall, "column": column}

    def summary(self, areas: np.ndarray) -> dict:
        total = max(float(areas.sum()), 1e-12)
        return {
            "up": [round(float(x), 5) for x in self.up],
            "ground_plane": self.ground_plane is not None,
            "vertical_planes": len(self.planes),
            "cylinders": len(self.cylinders),
            "cylinder_radii_of_span": [round(c.radius / self.span, 4) for c in self.cylinders],
            "area_share": {k: round(float((areas * (v > 0.5)).sum() / total), 4) for k, v in self.values.items()},
        }


@dataclass(frozen=True)
class CueConfig:
    ground_band: float = 0.02  # share of the span
    step_height: float = 0.15
    riser_radius: float = 0.03
    plane_band: float = 0.012
    min_plane_share: float = 0.08
    max_planes: int = 4
    max_recess_share: float = 0.25
    radius_range: tuple[float, float] = (0.01, 0.1)
    min_arc_deg: float = 120.0
    min_height_radii: float = 4.0
    min_turn_deg: float = 45.0
    max_circle_residual: float = 0.15
    vertical_cos: float = 0.35  # |n . up| below this: a vertical face


def surface_cues(
    vertices: np.ndarray,
    faces: np.ndarray,
    up: np.ndarray,
    camera_centres: np.ndarray,
    config: CueConfig = CueConfig(),
    seed: int = 0,
    adjacency: np.ndarray | None = None,
    inferred: np.ndarray | None = None,
) -> Cues:
    """Every cue of a mesh (unit box) whose cameras' centres are ``camera_centres`` [N, 3];
    ``adjacency``: the faces' ``labels.face_adjacency``, when the caller has it; ``inferred``: the
    faces no depth map measured (``fit_ground_plane``)."""
    centroids = vertices[faces].mean(1)
    normals = face_normals(vertices, faces)
    areas = face_areas(vertices, faces)
    heights = centroids @ up
    span = float(np.ptp(heights)) if len(heights) else 0.0
    n_faces = len(faces)
    values = {k: np.zeros(n_faces) for k in ("ground", "steps", "wall", "recess", "proud", "column", "high")}
    if n_faces < 10 or span <= 0:
        return Cues(up, span, None, values, on_plane=np.full(n_faces, -1, np.int64))
    vertical = np.abs(normals @ up) < config.vertical_cos
    plane = fit_ground_plane(centroids, normals, areas, up, band=config.ground_band, inferred=inferred)
    if plane is not None:
        # up-facing along the plane's own normal: a street may slope (or the photos' up tilt)
        facing_up = normals @ plane.normal >= np.cos(np.radians(25.0))
        above = centroids @ plane.normal - plane.offset
        width = config.ground_band * span
        values["ground"] = np.where(facing_up, np.clip(1.5 - 0.5 * np.abs(above) / width, 0, 1), 0.0)
        values["steps"] = steps_cue(
            centroids, areas, facing_up, above, width, config.step_height * span, config.riser_radius * span
        )
        values["high"] = (~facing_up & (above > config.step_height * span)).astype(float)
    rng = np.random.default_rng(seed)
    band = config.plane_band * span
    planes, on_plane = vertical_planes(centroids, normals, areas, up, vertical, band, config, rng)
    values["wall"] = (on_plane >= 0).astype(float)
    if planes:
        if adjacency is None:
            adjacency = face_adjacency(faces)
        values["recess"], values["proud"] = recess_cue(
            centroids, normals, areas, adjacency, planes[0], camera_centres, up, 3 * band, band, config.max_recess_share
        )
        values["wall"][(values["recess"] > 0) | (values["proud"] > 0)] = 0.0
    cylinders = vertical_cylinders(centroids, normals, areas, up, vertical, span, config)
    for cylinder in cylinders:
        values["column"][cylinder.faces] = 1.0
        values["wall"][cylinder.faces] = 0.0
    return Cues(up, span, plane, values, planes, cylinders, on_plane)


def apply_cues(probabilities: np.ndarray, cues: Cues, weight: float = 1.0) -> np.ndarray:
    """The photos' per-face probabilities [F, C] with the cues laid in; ``weight`` scales them all.

    A face's cue value ``c`` in [0, 1] for class ``k``: a :data:`VETO` of strength ``s`` makes
    ``p(k) (1 - w s c)``; an :data:`ODDS` ratio ``r`` makes ``p(k) (1 + w (r - 1) c)``; both
    renormalised; then a :data:`MIXTURE` of strength ``s`` makes ``(1 - w s c) p + w s c
    onehot(k)``. Where every cue is 0 the photos decide alone."""
    if weight <= 0:
        return probabilities
    p = np.clip(probabilities.astype(np.float64), 1e-3, None)  # no class is ever ruled out by the photos
    p /= p.sum(1, keepdims=True)
    v = cues.values
    factor = np.ones_like(p)
    for cue, key in (("high", "ground"), ("proud", "opening")):
        factor[:, ID[key]] *= 1.0 - min(1.0, weight * VETO[cue]) * v[cue]
    for cue, key in (("wall", "wall"), ("recess", "opening"), ("column", "column")):
        factor[:, ID[key]] *= 1.0 + weight * (ODDS[cue] - 1.0) * v[cue]
    p *= factor
    p /= np.maximum(p.sum(1, keepdims=True), 1e-12)
    for cue in ("steps", "ground"):
        mix = (min(1.0, weight * MIXTURE[cue]) * v[cue])[:, None]
        onehot = np.zeros(p.shape[1])
        onehot[ID["ground"]] = 1.0
        p = (1.0 - mix) * p + mix * onehot
    return p


def steps_cue(
    centroids: np.ndarray,
    areas: np.ndarray,
    facing_up: np.ndarray,
    above: np.ndarray,
    band: float,
    step_height: float,
    radius: float,
    min_tread_share: float = 0.35,
) -> np.ndarray:
    """1 on the treads and risers of steps between the ground plane's band and ``step_height`` above it."""
    low = (above > band) & (above <= step_height)
    tread = facing_up & low
    out = tread.astype(float)
    if not tread.any() or radius <= 0:
        return out
    candidates = np.flatnonzero(low & ~tread)
    if not len(candidates):
        return out
    tree = cKDTree(centroids)
    tread_area = areas * tread
    for k, near in zip(candidates, tree.query_ball_point(centroids[candidates], radius)):
        near = np.asarray(near, np.int64)
        if tread_area[near].sum() >= min_tread_share * areas[near].sum():
            out[k] = 1.0
    return out


def _horizontal_plane_fit(points: np.ndarray, weights: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, float]:
    """The vertical plane (normal perpendicular to up) best fitting ``points`` by weight."""
    centre = (points * weights[:, None]).sum(0) / weights.sum()
    d = points - centre
    d = d - np.outer(d @ up, up)
    scatter = (d * weights[:, None]).T @ d
    values, vectors = np.linalg.eigh(scatter)
    # the smallest of the two horizontal directions (up's own eigenvalue is ~0: skip it)
    order = [k for k in np.argsort(values) if abs(vectors[:, k] @ up) < 0.5]
    normal = vectors[:, order[0]]
    normal = normal - (normal @ up) * up
    normal /= np.linalg.norm(normal)
    return normal, float(normal @ centre)


def vertical_planes(
    centroids: np.ndarray,
    normals: np.ndarray,
    areas: np.ndarray,
    up: np.ndarray,
    vertical: np.ndarray,
    band: float,
    config: CueConfig,
    rng: np.random.Generator,
    hypotheses: int = 200,
    score_faces: int = 20000,
) -> tuple[list, np.ndarray]:
    """Dominant vertical planes, largest first, by sequential RANSAC over the vertical faces:
    (normal, offset, share of the vertical area) each, and the plane each face lies on (-1: none)."""
    free = vertical.copy()
    total = float(areas[vertical].sum())
    on_plane = np.full(len(areas), -1, np.int64)
    planes = []
    cos_limit = np.cos(np.radians(25.0))
    while len(planes) < config.max_planes and free.sum() >= 10 and total > 0:
        pool = np.flatnonzero(free)
        weights = areas[pool] / areas[pool].sum()
        picks = rng.choice(pool, size=min(hypotheses, len(pool)), replace=False, p=weights)
        # each hypothesis scored on at most ``score_faces`` of the free faces, drawn by area
        scored = pool if len(pool) <= score_faces else rng.choice(pool, size=score_faces, replace=False, p=weights)
        scale = float(areas[pool].sum() / areas[scored].sum())
        best, best_area = None, 0.0
        for k in picks:
            n = normals[k] - (normals[k] @ up) * up
            if np.linalg.norm(n) < 1e-6:
                continue
            n /= np.linalg.norm(n)
            hit = (np.abs((centroids[scored] - centroids[k]) @ n) < band) & (np.abs(normals[scored] @ n) > cos_limit)
            area = scale * float(areas[scored][hit].sum())
            if area > best_area:
                best, best_area = scored[hit], area
        if best is None or best_area < config.min_plane_share * total:
            break
        normal, offset = _horizontal_plane_fit(centroids[best], areas[best], up)
        inliers = free & (np.abs(centroids @ normal - offset) < band) & (np.abs(normals @ normal) > cos_limit)
        if areas[inliers].sum() < config.min_plane_share * total:
            break
        on_plane[inliers] = len(planes)
        planes.append((normal, offset, round(float(areas[inliers].sum() / total), 4)))
        free &= ~inliers
    return planes, on_plane


def recess_cue(
    centroids: np.ndarray,
    normals: np.ndarray,
    areas: np.ndarray,
    adjacency: np.ndarray,
    plane: tuple,
    camera_centres: np.ndarray,
    up: np.ndarray,
    min_depth: float,
    band: float,
    max_share: float,
    max_open_share: float = 0.6,
) -> tuple[np.ndarray, np.ndarray]:
    """(back, proud) [F] of the recesses behind ``plane`` (a door or window set into it).

    A recess is a connected region of faces that lie more than ``min_depth`` behind the
    plane (away from the cameras) and do not face up (its back, jambs and soffits: a
    noisy wall's speckles do not make regions of their own), smaller than ``max_share``
    of the model and framed by the wall around it: at most ``max_open_share`` of its
    border edges are the mesh's own border (a setback wall running off the model has
    80-90 %; a portal with holes in its dark door about 45 %). ``back``: its faces parallel
    to the plane (within 40 degrees) within six ``band`` of its deepest part (the area-weighted 20th
    percentile of their depth): the door or window itself. ``proud``: the rest of its
    parallel faces, which stand in front of that back (a column in the portal). ``adjacency``:
    the faces' pairs that share an edge."""
    normal, offset, _ = plane
    if np.mean(camera_centres @ normal - offset) < 0:  # make the normal point to the cameras' side
        normal, offset = -normal, -offset
    depth = centroids @ normal - offset  # > 0 in front of the plane, < 0 behind it
    parallel = (np.abs(normals @ up) < 0.35) & (normals @ normal > np.cos(np.radians(40.0)))
    behind = (np.abs(normals @ up) < 0.9) & (depth < -min_depth)
    back, proud = np.zeros(len(areas)), np.zeros(len(areas))
    if not behind.any():
        return back, proud
    region = connected_labels(len(areas), adjacency[behind[adjacency[:, 0]] & behind[adjacency[:, 1]]])
    region_area = np.bincount(region, weights=areas * behind)
    degree = np.bincount(adjacency.ravel(), minlength=len(areas))
    open_edges = np.bincount(region, weights=(3 - degree).clip(0) * behind, minlength=len(region_area))
    leaving = behind[adjacency[:, 0]] != behind[adjacency[:, 1]]
    inner = np.where(behind[adjacency[leaving, 0]], adjacency[leaving, 0], adjacency[leaving, 1])
    framed_edges = np.bincount(region[inner], minlength=len(region_area)).astype(float)
    framed = open_edges <= max_open_share * (open_edges + framed_edges)
    kept = np.flatnonzero(framed & (region_area > 0) & (region_area <= max_share * areas.sum()))
    for r in kept:
        members = np.flatnonzero((region == r) & behind & parallel)
        if not len(members):
            continue
        order = np.argsort(depth[members])
        weight = np.cumsum(areas[members][order])
        deepest = depth[members][order][np.searchsorted(weight, 0.2 * weight[-1])]
        at_back = depth[members] <= deepest + 6 * band
        back[members[at_back]] = 1.0
        proud[members[~at_back]] = 1.0
    return back, proud


def _kasa(points: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares circle through 2D ``points`` (Kasa's algebraic fit), weighted."""
    a = np.column_stack([2 * points, np.ones(len(points))])
    b = (points**2).sum(1)
    s = np.sqrt(weights)
    x = np.linalg.lstsq(a * s[:, None], b * s, rcond=None)[0]
    centre = x[:2]
    return centre, float(np.sqrt(max(x[2] + centre @ centre, 1e-12)))


def _longest_arc(angles_deg: np.ndarray, weights: np.ndarray, bin_deg: float = 15.0) -> float:
    """Degrees of the longest run of arc bins holding at least a quarter of the fullest bin's weight."""
    bins = int(round(360 / bin_deg))
    mass = np.bincount((np.floor((angles_deg % 360.0) / bin_deg).astype(int)) % bins, weights=weights, minlength=bins)
    occupied = mass > 0.25 * mass.max()
    if occupied.all():
        return 360.0
    run = best = 0
    for filled in np.concatenate([occupied, occupied]):
        run = run + 1 if filled else 0
        best = max(best, run)
    return float(min(best, bins) * bin_deg)


def vertical_cylinders(
    centroids: np.ndarray,
    normals: np.ndarray,
    areas: np.ndarray,
    up: np.ndarray,
    vertical: np.ndarray,
    span: float,
    config: CueConfig,
    radii_count: int = 12,
    peaks_per_radius: int = 30,
    max_cylinders: int = 24,
) -> list[Cylinder]:
    """Vertical cylinders (columns) the vertical faces lie on, largest support first."""
    e1 = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    p2 = np.stack([centroids @ e1, centroids @ e2], 1)
    n2 = np.stack([normals @ e1, normals @ e2], 1)
    n2 /= np.maximum(np.linalg.norm(n2, axis=1, keepdims=True), 1e-9)
    heights = centroids @ up
    radii = span * np.geomspace(*config.radius_range, radii_count)
    candidates = _axis_votes(p2[vertical], n2[vertical], areas[vertical], radii, peaks_per_radius)
    pool = np.flatnonzero(vertical)
    tree = cKDTree(p2[pool]) if len(pool) else None
    taken = np.zeros(len(areas), bool)
    found: list[Cylinder] = []
    for _, r, centre in sorted(candidates, key=lambda c: -c[0]):
        support, centre, r = _circle_support(centre, r, p2, n2, areas, pool, tree, taken)
        if len(support) < 20 or not (0.8 * radii[0] <= r <= 1.2 * radii[-1]):
            continue
        cylinder = _cylinder_test(p2, n2, areas, heights, support, centre, float(r), config)
        if cylinder is None:
            continue
        crowded = [kept for kept in found if _crowds(cylinder, kept)]
        if any(areas[kept.faces].sum() >= areas[support].sum() for kept in crowded):
            continue
        for kept in crowded:  # the larger surface is the column; what stood beside it goes
            taken[kept.faces] = False
        found = [kept for kept in found if not _crowds(cylinder, kept)]
        found.append(cylinder)
        taken[support] = True
        if len(found) >= max_cylinders:
            break
    return sorted(found, key=lambda c: -float(areas[c.faces].sum()))


def _crowds(one: Cylinder, other: Cylinder) -> bool:
    """Whether two cylinders stand closer than the larger one's diameter: then the one with
    less surface is a piece of the other's surroundings (the jamb beside a portal's column
    that the draft surface fuses to the wall, a roll moulding beside it, the pier the shaft
    stands on), not a column of its own. Columns of a colonnade stand at least a diameter
    apart."""
    gap = float(np.linalg.norm(one.centre - other.centre)) - one.radius - other.radius
    return gap < 2.0 * max(one.radius, other.radius)


def _cylinder_test(
    p2: np.ndarray,
    n2: np.ndarray,
    areas: np.ndarray,
    heights: np.ndarray,
    support: np.ndarray,
    centre: np.ndarray,
    r: float,
    config: CueConfig,
) -> Cylinder | None:
    """The candidate circle through the ``support`` faces (``p2``, ``n2``: their centroids and
    unit normals in the horizontal plane) as a :class:`Cylinder`, or None where it is not one.

    Kept when its faces fit the circle within ``max_circle_residual`` of the radius, run up
    at least ``min_height_radii`` radii, and cover at least ``min_arc_deg`` of arc with
    their positions *and* ``min_turn_deg`` with their normals. The last tells a column from
    a wall's corner (a door's jamb, a pier's edge, the turn of a splayed portal), whose
    faces also lie near a circle on a draft surface, but whose normals keep its two walls'
    directions (on Herz-Jesus-P8 it drops two such, of 656 and 503 faces)."""
    offset = p2[support] - centre
    distance = np.linalg.norm(offset, axis=1)
    w = areas[support]
    residual = float(np.sqrt((w * (distance - r) ** 2).sum() / w.sum())) / r
    arc = _longest_arc(np.degrees(np.arctan2(offset[:, 1], offset[:, 0])), w)
    turn = _longest_arc(np.degrees(np.arctan2(n2[support, 1], n2[support, 0])), w)
    h = heights[support]
    low, high = float(np.quantile(h, 0.05)), float(np.quantile(h, 0.95))
    if (
        residual > config.max_circle_residual
        or high - low < config.min_height_radii * r
        or arc < config.min_arc_deg
        or turn < config.min_turn_deg
    ):
        return None
    return Cylinder(centre, r, arc, high - low, np.sort(support))


def _axis_votes(
    p2: np.ndarray,
    n2: np.ndarray,
    areas: np.ndarray,
    radii: np.ndarray,
    peaks_per_radius: int,
    max_resultant: float = 0.9,
) -> list[tuple[float, float, np.ndarray]]:
    """Hough candidates (votes per radius, radius, axis): each vertical face votes for the
    axis one radius behind it, in cells of half a radius; the strongest cells per radius
    whose voters' normals turn (their mean normal at most ``max_resultant`` long: 0.9 for
    a 90 degree arc, 0.83 for 120, nearly 1 for a wall). A tall wall's faces pile their
    votes along a line whose every cell outweighs a slender column's; without this the
    strongest cells are all walls and a column never becomes a candidate."""
    candidates = []
    for r in radii:
        votes = p2 - r * n2
        key = np.floor(votes / max(r / 2, 1e-6)).astype(np.int64)
        _, inverse = np.unique(key[:, 0] * 2_000_003 + key[:, 1], return_inverse=True)
        mass = np.bincount(inverse, weights=areas)
        count = np.bincount(inverse).astype(float)
        mean = np.stack([np.bincount(inverse, weights=votes[:, k]) for k in (0, 1)], 1) / count[:, None]
        pull = np.stack([np.bincount(inverse, weights=areas * n2[:, k]) for k in (0, 1)], 1)
        resultant = np.linalg.norm(pull, axis=1) / np.maximum(mass, 1e-12)
        mass = np.where(resultant <= max_resultant, mass, 0.0)
        for peak in np.argsort(-mass)[:peaks_per_radius]:
            if mass[peak] <= 0:
                break
            candidates.append((mass[peak] / r, r, mean[peak]))
    return candidates


def _circle_support(
    centre: np.ndarray,
    r: float,
    p2: np.ndarray,
    n2: np.ndarray,
    areas: np.ndarray,
    pool: np.ndarray,
    tree: Any,
    taken: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, float]:
    """(the faces on a candidate circle, its refitted centre and radius): three rounds of
    gathering the untaken faces within 1.25 r of the centre, near the circle and facing out
    from it, and a Kasa fit; fewer than 20 faces end it."""
    support = np.zeros(0, np.int64)
    for _ in range(3):
        near = pool[tree.query_ball_point(centre, 1.25 * r)] if tree is not None else pool
        offset = p2[near] - centre
        distance = np.linalg.norm(offset, axis=1)
        radial = offset / np.maximum(distance[:, None], 1e-12)
        support = near[
            ~taken[near] & (np.abs(distance - r) < 0.25 * r) & ((radial * n2[near]).sum(1) > np.cos(np.radians(30.0)))
        ]
        if len(support) < 20:
            break
        centre, r = _kasa(p2[support], areas[support])
    return support, centre, r
