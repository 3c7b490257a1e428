"""One photo set's surface from one of three sources, cleaned to the preset's budget.

The mesh stage and ``python -m engine.bench extract`` both call :func:`build_surface`,
so the benchmark's three surfaces side by side are exactly what ``mesh.method`` ships:

- ``mvs``: the depth stage's filtered multi-view stereo maps fused into a truncated
  signed distance field over the region their points fill (no camera sits inside it), a
  block of the lattice at a time (``blocks.py``: memory follows the surface);
- ``fusion``: the field's median depth rendered from every training photo, fused the
  same way over the region the field occupies;
- ``density``: marching cubes on the field's density.

Then the same clean-up for all three: welding, floaters (pieces below a share of the
largest), small holes, quadric decimation to ``max_faces``.
"""

import time
from collections.abc import Callable
from dataclasses import dataclass, field

from . import surface as extraction
from .blocks import fused_blocks
from .field_io import SavedField

METHODS = ("mvs", "fusion", "density")

Report = Callable[[str], Callable[[int, int], None]]
"""``report(message)`` gives a ``(done, total)`` callback (a cancellation point) for a long loop."""


def quiet(message: str) -> Callable[[int, int], None]:
    return lambda done, total: None


@dataclass(frozen=True)
class SurfaceSettings:
    """What building a surface takes (the mesh stage makes it from its options: ``engine.stages.mesh``)."""

    resolution: int  # lattice points along each axis of the region
    min_views: int  # photos that must see a lattice point for the region to reach it
    density_level: float  # density's iso-level (0: the field's own default)
    depth_scale: float  # rendered depth maps' size over the photos' (fusion)
    truncation: float  # the signed distance's band, in lattice spacings
    band_stretch: float  # the most a pixel's band is stretched along its ray at grazing incidence
    min_support: int  # depth maps that must agree with a face (mvs)
    min_component_share: float  # pieces below this share of the largest are floaters
    max_hole_edges: int  # holes with up to this many boundary edges are filled
    max_faces: int  # decimation's target


@dataclass
class BuiltSurface:
    surface: extraction.Surface  # cleaned and decimated, unit box
    region: extraction.Region
    raw_faces: int  # straight out of marching cubes (after the support filter)
    floaters_removed: int
    holes_filled: int
    seconds: dict[str, float] = field(default_factory=dict)


def build_surface(
    method: str,
    saved: SavedField,
    views: list,
    measured: list[extraction.DepthView],
    cfg: SurfaceSettings,
    report: Report = quiet,
    name: str = "",
) -> BuiltSurface:
    """The cleaned surface of ``method`` (one of :data:`METHODS`). ``views`` are the field's
    training views (engine.field.data.View); ``measured`` the depth stage's maps (mvs only).
    Raises ValueError when there is nothing to mesh."""
    if method not in METHODS:
        raise ValueError(f"unknown surface method {method!r} (use {', '.join(METHODS)})")
    seconds: dict[str, float] = {}
    clock = [time.monotonic()]

    def lap(key: str) -> None:
        now = time.monotonic()
        seconds[key] = round(now - clock[0], 2)
        clock[0] = now

    cameras = [v.camera for v in views]
    if method == "mvs":
        region = extraction.points_region(extraction.measured_points(measured), cameras, cfg.resolution, cfg.min_views)
    else:
        region = extraction.mesh_region(saved, cameras, cfg.resolution, cfg.min_views)
    lap("region")
    if method == "density":
        density = extraction.density_grid(saved, region, progress=report(f"{name}: sampling the field's density"))
        lap("density")
        level = cfg.density_level or extraction.default_level(saved.field.spec.finest_resolution)
        surface = extraction.marching_cubes(density, region.origin, region.spacing, level)
    else:
        depths = measured
        if method == "fusion":
            depths = extraction.render_depths(
                saved,
                views,
                cfg.depth_scale,
                progress=report(f"{name}: rendering the field's depth from photo {{done}} of {{total}}"),
            )
            lap("depths")
        band, fusing = cfg.truncation * region.spacing, report(f"{name}: fusing the depth maps")
        surface = fused_blocks(depths, region, band, cfg.band_stretch, progress=fusing)
        lap("fusion")
        keep = extraction.consistent_faces(surface, depths, region.spacing, cfg.min_support)
        surface = extraction.compact(extraction.Surface(surface.vertices, surface.faces[keep]))
    lap("contour")
    raw_faces = len(surface.faces)
    surface = extraction.weld(surface)
    surface, floaters = extraction.remove_small_components(surface, cfg.min_component_share)
    surface, holes = extraction.fill_small_holes(surface, cfg.max_hole_edges)
    surface = extraction.decimate(surface, cfg.max_faces)
    surface, more = extraction.remove_small_components(surface, cfg.min_component_share)
    lap("clean")
    return BuiltSurface(surface, region, raw_faces, floaters + more, holes, seconds)
