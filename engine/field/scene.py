"""The contracted scene (mip-NeRF 360, Barron et al. 2022, Eq. 10) around the subject's
region of interest, and where samples go along a ray through it.

The *region* is a box (centre, half-sizes) in the unit frame around what the depth
maps measured. Normalised by it (y = (x - centre) / half), a point keeps its place
inside the box (|y|_inf <= 1) and is pulled into a shell outside, by the L-infinity
form of mip-NeRF 360's contraction (an axis-aligned grid fills a box, not a ball):

    c(y) = INNER * y                                            |y|_inf <= 1
    c(y) = (INNER + (1 - INNER) (1 - 1 / |y|_inf)) y / |y|_inf    otherwise

so the whole of space lands in [-1, 1]^3, the region in [-INNER, INNER]^3 (most of
the grid's cells) and infinity on the border. The background (the far ground, trees,
sky) is modelled in the shell rather than painted as fog in front of the cameras.

Along a ray, samples are spaced linearly inside the region and linearly in
disparity (1 / t) beyond it, as mip-NeRF 360's spacing function: equal steps of the
normalised ray coordinate s in [0, 1] cover the region finely and the far shell in
a few long steps.
"""

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

INNER = 0.75  # share of the grid's half-width given to the region of interest
FAR = 256.0  # rays end where they leave the region scaled by this factor (contracted: 0.999 of the way)
REGION_SHARE = 0.5  # share of s in [0, 1] spent inside the region (the rest in disparity beyond it)


@dataclass(frozen=True)
class Region:
    """An axis-aligned box in the unit frame: the subject's region of interest."""

    centre: tuple[float, float, float] = (0.0, 0.0, 0.0)
    half: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def tensors(self, device: torch.device | str) -> tuple[torch.Tensor, torch.Tensor]:
        return (
            torch.tensor(self.centre, dtype=torch.float32, device=device),
            torch.tensor(self.half, dtype=torch.float32, device=device),
        )


def contract(x: torch.Tensor, centre: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
    """Points [N, 3] of the unit frame -> grid coordinates in [-1, 1]^3 (see the module text)."""
    y = (x - centre) / half
    norm = y.abs().amax(-1, keepdim=True).clamp(min=1e-9)
    outer = (INNER + (1.0 - INNER) * (1.0 - 1.0 / norm)) * y / norm
    return torch.where(norm <= 1.0, INNER * y, outer)


def region_of_points(
    points: np.ndarray,
    *,
    low: float = 1.0,
    high: float = 99.0,
    pad: float = 0.15,
    min_share: float = 0.25,
    cameras: Optional[np.ndarray] = None,
) -> Region:
    """The region around points [N, 3] (unit frame): their per-axis percentile box, padded by
    ``pad`` of its size on each side, no axis thinner than ``min_share`` of the longest (a
    wall's region still has depth); then shrunk (5 % a time, at most 20 times) until none of
    the camera centres [M, 3] is inside it, so no camera stands in space the field must fill.

    The 1st to 99th percentile rather than the 5th to 95th: the subject's far ends (a beam's,
    the street beside a fountain) then get the region's fine cells, not the shell's coarse
    ones. At 600 steps, with view_degree 2: +0.5 dB held-out PSNR on the bracket sample and
    +0.8 dB on fountain-P11; on the wall sample, whose region grows more than its detail,
    -1.4 dB area PSNR (python -m engine.bench field)."""
    if len(points) < 8:
        return Region()
    lo, hi = np.percentile(points, low, axis=0), np.percentile(points, high, axis=0)
    half = (hi - lo) / 2.0 * (1.0 + 2.0 * pad)
    half = np.maximum(half, min_share * half.max())
    if not np.all(np.isfinite(half)) or half.max() <= 0:
        return Region()
    centre = (lo + hi) / 2.0
    if cameras is not None and len(cameras):
        for _ in range(20):
            if not (np.abs(cameras - centre) <= half).all(1).any():
                break
            half = half * 0.95
    return Region(tuple(float(v) for v in centre), tuple(float(v) for v in half))


def ray_box(
    origins: torch.Tensor, directions: torch.Tensor, centre: torch.Tensor, half: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(enter, leave) distances [R] of rays through the box; leave < enter where they miss it.
    Origins inside the box enter at a negative distance."""
    safe = torch.where(directions.abs() < 1e-9, torch.full_like(directions, 1e-9), directions)
    t0 = (centre - half - origins) / safe
    t1 = (centre + half - origins) / safe
    return torch.minimum(t0, t1).amax(-1), torch.maximum(t0, t1).amin(-1)


@dataclass
class RaySpan:
    """Where a ray's samples go: from ``near`` to ``far``, linear in t up to ``mid`` (where it
    leaves the region), then linear in disparity."""

    near: torch.Tensor  # [R]
    mid: torch.Tensor  # [R], near <= mid <= far
    far: torch.Tensor  # [R]

    def t_of(self, s: torch.Tensor) -> torch.Tensor:
        """Distances [R, K] along the rays at normalised coordinates s [R, K] in [0, 1]."""
        near, mid, far = self.near[:, None], self.mid[:, None], self.far[:, None]
        # rays that never cross the region spend all of s in disparity
        share = torch.where(mid > near, torch.full_like(mid, REGION_SHARE), torch.zeros_like(mid))
        inside = near + (mid - near) * (s / share.clamp(min=1e-9))
        u = ((s - share) / (1.0 - share)).clamp(0.0, 1.0)
        beyond = 1.0 / (1.0 / mid.clamp(min=1e-6) * (1.0 - u) + 1.0 / far * u)
        return torch.where(s < share, inside, beyond)

    def s_of(self, t: torch.Tensor) -> torch.Tensor:
        """The inverse of ``t_of``: normalised coordinates [R, K] of distances t [R, K]."""
        near, mid, far = self.near[:, None], self.mid[:, None], self.far[:, None]
        share = torch.where(mid > near, torch.full_like(mid, REGION_SHARE), torch.zeros_like(mid))
        t = torch.maximum(torch.minimum(t, far), near)
        inside = share * (t - near) / (mid - near).clamp(min=1e-9)
        u = (1.0 / t - 1.0 / mid.clamp(min=1e-6)) / (1.0 / far - 1.0 / mid.clamp(min=1e-6)).clamp(max=-1e-12)
        return torch.where(t <= mid, inside, share + (1.0 - share) * u).clamp(0.0, 1.0)


def ray_span(origins: torch.Tensor, directions: torch.Tensor, near: torch.Tensor, region: Region) -> RaySpan:
    """The span of rays starting at ``near`` (their camera's near bound) through ``region``
    and out to FAR times it."""
    centre, half = region.tensors(origins.device)
    _, leave = ray_box(origins, directions, centre, half)
    _, far = ray_box(origins, directions, centre, half * FAR)
    near = near.clamp(min=1e-4)
    far = torch.maximum(far, near * 2.0)
    mid = leave.clamp(min=near, max=far)
    return RaySpan(near, mid, far)
