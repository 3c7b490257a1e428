"""Damage only where it is damage (issue 34, item 5): each damage region the photos'
probabilities leave on the mesh is checked against what the surface and its colour show.

A network trained on facades and masonry cracks calls the shadows of relief carving
spalling and a dark downpipe a crack; the mesh knows better. For each connected region of
one damage class, against its *ring* (the undamaged faces within ``ring`` edges around it):

- **texture**: damage changes the colour (a crack's shadow, fresh stone where material
  was lost, moss, a stain): the region's mean colour must differ from its ring's by at
  least ``min_contrast`` (CIE76 Delta E over the faces' sRGB colour). Carving in the same
  stone as the wall around it does not.
- **crack shape**: a crack is a line: its area over its length squared (``thinness``,
  0.79 for a disc, w / L for a strip) at most ``crack_max_thinness``.
- **relief**: on carved elements (ornament, inscription, bracket set, stele) and on
  surface whose own shape is relief (the region and its ring deviate from their best
  plane by more than ``max_relief`` of the region's length: capitals, mouldings, a
  carved basin), the photos must be sure: a mean damage probability of at least
  ``relief_min_probability``. Their shadows are what the network mistakes for loss.

What each region measured and why it went is returned for ``mesh.json``.
"""

from dataclasses import dataclass

import numpy as np

from ..core import taxonomy
from ..records import RegionCheck
from .split import label_components

CARVED = frozenset(taxonomy.ELEMENT_BY_KEY[k].id for k in ("ornament", "inscription", "bracket_set", "stele"))
CRACK = taxonomy.DAMAGE_BY_KEY["crack"].id


@dataclass
class DamageChecks:
    min_contrast: float = 6.0  # Delta E (CIE76) between a region's mean colour and its ring's
    crack_max_thinness: float = 0.25  # a crack's area / length^2 (a strip 4 times longer than wide)
    max_relief: float = 0.03  # the region and ring's RMS distance from their plane, per region length
    relief_min_probability: float = 0.8  # on carving or relief, the photos' damage probability a region needs
    ring: int = 3  # edges around a region that make its ring


def srgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """[N, 3] sRGB in [0, 1] -> CIE L*a*b* (D65)."""
    rgb = np.clip(np.asarray(rgb, float), 0.0, 1.0)
    linear = np.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)
    xyz = linear @ np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]]).T
    xyz /= np.array([0.95047, 1.0, 1.08883])
    f = np.where(xyz > (6 / 29) ** 3, np.cbrt(xyz), xyz / (3 * (6 / 29) ** 2) + 4 / 29)
    return np.stack([116 * f[:, 1] - 16, 500 * (f[:, 0] - f[:, 1]), 200 * (f[:, 1] - f[:, 2])], 1)


def ring_of(region: np.ndarray, blocked: np.ndarray, adjacency: np.ndarray, rounds: int) -> np.ndarray:
    """[F] bool: faces within ``rounds`` shared edges of ``region`` that are not ``blocked``."""
    reached = region.copy()
    a, b = adjacency[:, 0], adjacency[:, 1]
    for _ in range(rounds):
        grow = reached.copy()
        grow[b[reached[a]]] = True
        grow[a[reached[b]]] = True
        reached = grow
    return reached & ~region & ~blocked


def region_shape(centroids: np.ndarray, areas: np.ndarray, region: np.ndarray, ring: np.ndarray) -> tuple[float, float]:
    """(thinness: the region's area over its length squared; relief: the RMS distance of the
    region's and ring's centroids from their best plane over the region's length)."""
    points, weights = centroids[region], areas[region]
    centre = (points * weights[:, None]).sum(0) / weights.sum()
    _, _, axes = np.linalg.svd((points - centre) * np.sqrt(weights)[:, None], full_matrices=False)
    along = (points - centre) @ axes[0]
    length = float(np.ptp(along)) + 2.0 * float(np.sqrt(weights.mean()))  # a face's own size at either end
    thinness = float(weights.sum()) / length**2
    around = centroids[region | ring]
    middle = around.mean(0)
    _, _, plane = np.linalg.svd(around - middle, full_matrices=False)
    relief = float(np.sqrt(np.mean(((around - middle) @ plane[2]) ** 2))) / length
    return thinness, relief


def check_damage(
    vertices: np.ndarray,
    faces: np.ndarray,
    adjacency: np.ndarray,
    areas: np.ndarray,
    damage: np.ndarray,
    damage_probability: np.ndarray,
    rgb: np.ndarray,
    element: np.ndarray,
    checks: DamageChecks,
) -> tuple[np.ndarray, list[RegionCheck]]:
    """(damage ids [F] with the regions that fail the checks set to none, one record per
    region: class, faces, the measures and ``kept`` or the ``reason`` it went)."""
    damage = damage.copy()
    damaged = damage > 0
    if not damaged.any():
        return damage, []
    centroids = vertices[faces].mean(1)
    lab = srgb_to_lab(rgb)
    components = label_components(damaged, damage, adjacency)
    records = []
    for comp in np.unique(components[damaged]):
        region = components == comp
        ring = ring_of(region, damaged, adjacency, checks.ring)
        kind = int(damage[region][0])
        probability = round(float(np.average(damage_probability[region], weights=areas[region])), 3)
        carved = bool(np.isin(element[region], list(CARVED)).mean() >= 0.5)
        if ring.any():
            contrast = float(
                np.linalg.norm(np.average(lab[region], 0, areas[region]) - np.average(lab[ring], 0, areas[ring]))
            )
            thinness, relief = region_shape(centroids, areas, region, ring)
        else:  # a region with nothing undamaged around it: nothing to hold it against
            contrast, thinness, relief = float("inf"), 0.0, 0.0
        reason = None
        if contrast < checks.min_contrast:
            reason = "its colour is its surroundings'"
        elif kind == CRACK and thinness > checks.crack_max_thinness:
            reason = "not a line"
        elif (carved or relief > checks.max_relief) and probability < checks.relief_min_probability:
            reason = "carving or relief, the photos not sure"
        if reason is not None:
            damage[region] = 0
        records.append(
            RegionCheck(
                damage_class=taxonomy.DAMAGES[kind].key,
                faces=int(region.sum()),
                area_share=round(float(areas[region].sum() / areas.sum()), 6),
                probability=probability,
                contrast=round(contrast, 2),
                thinness=round(thinness, 3),
                relief=round(relief, 3),
                carved=carved,
                kept=reason is None,
                reason=reason,
            )
        )
    return damage, records
