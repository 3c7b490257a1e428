"""Multi-view PatchMatch stereo with slanted planes, in plain torch (CPU and CUDA alike).

Every pixel of a reference photo carries a plane hypothesis: its z-depth and a normal
(camera frame). A hypothesis is scored by photo-consistency with the photo's
neighbours: a window around the pixel is mapped through the plane's homography into
each neighbour and compared by bilateral-weighted normalised cross-correlation; the
cost of a hypothesis is the mean of its best ``best_k`` neighbour costs, so a
neighbour that sees the point occluded does not spoil it. Hypotheses spread over the
image by red-black (checkerboard) propagation and improve by random refinement with
shrinking perturbations; this is the scheme of Gipuma (Galliani et al., ICCV 2015) and
its successors (COLMAP's PatchMatch, ACMM), run coarse to fine over an image pyramid
(ACMM, Xu & Tao, CVPR 2019) so that the coarse level settles large planes quickly.

All tensors live on the device of the reference image; nothing here calls numpy in
the inner loops, so the same code runs on a GPU.
"""

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch.nn import functional as F  # noqa: N812 (torch's own idiom)

# The cost of a hypothesis that cannot be scored (leaves a neighbour's image, behind a
# camera, outside the depth range): worse than any NCC cost (which lies in [0, 2]).
INVALID_COST = 2.0


@dataclass(frozen=True)
class PatchMatchOptions:
    window: int = 7  # side of the matching window in pixels (odd)
    step: int = 2  # the window is sampled every ``step`` pixels (ACMM samples 11x11 at step 2)
    levels: int = 3  # pyramid levels (1: full resolution only)
    iterations: int = 4  # iterations at the coarsest level
    fine_iterations: int = 1  # iterations at each finer level
    best_k: int = 2  # a hypothesis' cost is the mean of its best this many neighbour costs
    sigma_colour: float = 0.12  # bilateral weight: grey-level difference (image in [0, 1])
    sigma_space: float = 3.0  # bilateral weight: distance in pixels
    min_texture: float = 1e-5  # pixels whose window varies less than this (weighted variance) get no depth
    geometric_weight: float = 0.0  # ACMM's geometric consistency: cost per pixel of round-trip error (0: off)
    geometric_clip_px: float = 3.0  # the round-trip error counts up to this many pixels
    chunk: int = 2048  # pixels scored at once (memory: chunk x hypotheses x window samples)


@dataclass
class Source:
    """A neighbour photo as the matcher sees it at one pyramid level."""

    image: torch.Tensor  # [1, 1, H, W] grey in [0, 1]
    K: torch.Tensor  # [3, 3]
    R: torch.Tensor  # [3, 3] source_from_reference rotation
    t: torch.Tensor  # [3]
    depth: torch.Tensor | None = None  # [1, 1, H, W] its own depth map (0 where unknown), for the geometric term

    @property
    def grid_K(self) -> torch.Tensor:
        """K followed by the map from pixel coordinates to grid_sample's [-1, 1] (align_corners=False)."""
        h, w = self.image.shape[-2:]
        to_grid = torch.tensor(
            [[2.0 / w, 0.0, -1.0], [0.0, 2.0 / h, -1.0], [0.0, 0.0, 1.0]], dtype=self.K.dtype, device=self.K.device
        )
        return to_grid @ self.K


@dataclass
class PlaneMap:
    depth: torch.Tensor  # [H, W] z-depth
    normal: torch.Tensor  # [H, W, 3] camera frame, facing the camera
    cost: torch.Tensor  # [H, W] aggregated 1 - NCC (INVALID_COST where unscored)


@dataclass
class Prior:
    """A plane per pixel that a hypothesis is drawn towards (ACMP's planar prior; engine/mvs/prior.py
    makes it): ``depth`` [HW] (NaN: none), ``normal`` [HW, 3]; a hypothesis at the prior's depth
    and normal agrees 1, one ``depth_sigma`` (relative) or ``angle_sigma`` (radians) off e^-1/2."""

    depth: torch.Tensor
    normal: torch.Tensor
    weight: float
    depth_sigma: float
    angle_sigma: float

    def agreement(self, index: torch.Tensor, depth: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
        """[P, K] in [0, 1] for hypotheses (depth [P, K], normal [P, K, 3]) at pixels ``index``; 0 where
        the pixel has no prior (so the prior adds the same ``weight`` to every hypothesis there)."""
        prior_depth = self.depth[index][:, None]
        relative = (depth - prior_depth) / prior_depth
        cosine = (normal * self.normal[index][:, None]).sum(-1).clamp(-1.0, 1.0)
        angle = torch.arccos(cosine)
        g = torch.exp(-0.5 * (relative / self.depth_sigma) ** 2 - 0.5 * (angle / self.angle_sigma) ** 2)
        return torch.where(torch.isfinite(prior_depth), g, torch.zeros_like(g))


class _Level:
    """The reference photo at one pyramid level: pixel rays and window statistics."""

    def __init__(
        self,
        grey: torch.Tensor,
        intrinsics: torch.Tensor,
        sources: list[Source],
        depth_range: tuple[float, float],
        options: PatchMatchOptions,
        prior: "Prior | None" = None,
    ) -> None:
        K = intrinsics  # noqa: N806
        self.prior = prior
        self.height, self.width = grey.shape
        self.K, self.sources, self.options = K, sources, options
        self.d_min, self.d_max = depth_range
        device, dtype = grey.device, grey.dtype
        v, u = torch.meshgrid(
            torch.arange(self.height, device=device, dtype=dtype),
            torch.arange(self.width, device=device, dtype=dtype),
            indexing="ij",
        )
        fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
        self.rays = torch.stack(
            [
                (u.reshape(-1) + 0.5 - cx) / fx,
                (v.reshape(-1) + 0.5 - cy) / fy,
                torch.ones(u.numel(), device=device, dtype=dtype),
            ],
            1,
        )  # [HW, 3], z = 1
        radius = options.window // 2
        taps = torch.arange(-radius, radius + 1, options.step, device=device, dtype=dtype)
        oy, ox = torch.meshgrid(taps, taps, indexing="ij")
        # [1, ox, oy] per window tap, in ray units: a tap's ray is r_p + ox e_x + oy e_y
        self.taps = torch.stack([torch.ones_like(ox.reshape(-1)), ox.reshape(-1) / fx, oy.reshape(-1) / fy])  # [3, S]
        kernel = len(taps)
        padded = F.pad(grey[None, None], (radius, radius, radius, radius), mode="replicate")
        values = F.unfold(padded, kernel_size=kernel, dilation=options.step)[0].T  # [HW, S]
        centre = grey.reshape(-1, 1)
        distance2 = ox.reshape(1, -1) ** 2 + oy.reshape(1, -1) ** 2
        weights = torch.exp(
            -((values - centre) ** 2) / (2 * options.sigma_colour**2) - distance2 / (2 * options.sigma_space**2)
        )
        self.weights = weights / weights.sum(1, keepdim=True)
        mean = (self.weights * values).sum(1, keepdim=True)
        self.centred = values - mean
        self.variance = (self.weights * self.centred**2).sum(1)
        self.weighted_centred = self.weights * self.centred
        self.textured = self.variance > options.min_texture

    def energy(self, index: torch.Tensor, depth: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
        """What the search minimises: the photo-consistency cost, plus the departure from the
        planar prior where the level has one."""
        cost = self.score(index, depth, normal)
        if self.prior is None:
            return cost
        return cost + self.prior.weight * (1.0 - self.prior.agreement(index, depth, normal))

    def score(self, index: torch.Tensor, depth: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
        """Costs [P, K] of hypotheses (depth [P, K], normal [P, K, 3]) at pixels ``index`` [P]."""
        out = torch.empty_like(depth)
        step = max(1, self.options.chunk)
        for first in range(0, len(index), step):
            part = slice(first, first + step)
            out[part] = self._score(index[part], depth[part], normal[part])
        return out

    def _score(self, index: torch.Tensor, depth: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
        p, k = depth.shape
        rays = self.rays[index]  # [P, 3], z = 1
        # the plane n . X = delta through the hypothesis' point X = d r_p, in the reference frame
        delta = depth * (normal * rays[:, None]).sum(-1)  # [P, K]
        ok = (depth > self.d_min) & (depth < self.d_max) & (delta.abs() > 1e-9) & self.textured[index][:, None]
        safe_delta = torch.where(delta.abs() > 1e-9, delta, torch.full_like(delta, 1e-9))
        weights = self.weights[index]  # [P, S]
        pair = torch.stack([weights, self.weighted_centred[index]], -1)  # [P, S, 2]
        variance = self.variance[index][:, None]
        costs = []
        for source in self.sources:
            # H = N K_s (R + t n^T / delta) on ray coordinates (K^-1 already taken), N the map
            # from pixels to grid_sample's [-1, 1]; linear in the window's ray offsets, so
            # every window sample's homogeneous coordinate comes from one matmul
            m = source.R[None, None] + source.t[None, None, :, None] * (normal / safe_delta[..., None])[..., None, :]
            h = source.grid_K[None, None] @ m  # [P, K, 3, 3]
            basis = torch.cat([(h @ rays[:, None, :, None]), h[..., :2]], -1)  # [P, K, 3, 3]: H r, H e_x, H e_y
            xyz = (basis @ self.taps).transpose(-1, -2)  # [P, K, S, 3]
            z = xyz[..., 2:]
            front = (z > 1e-9).all(-2)[..., 0]
            grid = xyz[..., :2] / z.clamp(min=1e-9)
            sampled = F.grid_sample(
                source.image, grid.reshape(1, p * k, -1, 2), mode="bilinear", padding_mode="border", align_corners=False
            ).reshape(p, k, -1)
            # weighted NCC without centring the source window: the reference window is
            # centred already, so cov = sum w a_c b and var_b = sum w b^2 - (sum w b)^2
            moments = sampled @ pair  # [P, K, 2]: sum w b, sum w a_c b
            second = (sampled * sampled @ weights[..., None])[..., 0]
            mean, covariance = moments[..., 0], moments[..., 1]
            other_variance = (second - mean * mean).clamp(min=self.options.min_texture * 0.1)
            ncc = covariance / torch.sqrt(variance * other_variance)
            centre = grid.mean(-2)  # the window's centre (the taps are symmetric)
            inside = front & (centre.abs() <= 1.0).all(-1)
            cost = 1.0 - ncc.clamp(-1.0, 1.0)
            if source.depth is not None and self.options.geometric_weight > 0:
                cost = cost + self.options.geometric_weight * self._round_trip(source, centre, rays)
            costs.append(torch.where(ok & inside, cost, torch.full_like(ncc, INVALID_COST)))
        stacked = torch.stack(costs)  # [N, P, K]
        best = min(self.options.best_k, len(self.sources))
        return stacked.topk(best, dim=0, largest=False).values.mean(0)

    def _round_trip(self, source: Source, centre: torch.Tensor, rays: torch.Tensor) -> torch.Tensor:
        """ACMM's geometric consistency (Xu & Tao, CVPR 2019): the hypothesis' point seen in ``source``
        at ``centre`` (grid coordinates [P, K, 2]) is lifted with the source's own depth there and
        projected back; the distance to the pixel it came from (``rays`` [P, 3], z = 1), in pixels,
        clipped at ``geometric_clip_px``, which is also what a pixel costs where the source has no depth."""
        assert source.depth is not None
        p, k = centre.shape[:2]
        clip = self.options.geometric_clip_px
        depth = F.grid_sample(
            source.depth, centre.reshape(1, p * k, 1, 2), mode="nearest", padding_mode="zeros", align_corners=False
        ).reshape(p, k)
        h, w = source.depth.shape[-2:]
        x = (centre[..., 0] + 1.0) * (w / 2.0)  # pixel-centre coordinates, as K takes them
        y = (centre[..., 1] + 1.0) * (h / 2.0)
        ks = source.K
        in_source = torch.stack(
            [(x - ks[0, 2]) / ks[0, 0] * depth, (y - ks[1, 2]) / ks[1, 1] * depth, depth], -1
        )  # [P, K, 3]
        back = (in_source - source.t) @ source.R  # R^T (X - t): the reference frame
        z = back[..., 2]
        safe = torch.where(z > 1e-9, z, torch.ones_like(z))
        du = (back[..., 0] / safe - rays[:, None, 0]) * self.K[0, 0]
        dv = (back[..., 1] / safe - rays[:, None, 1]) * self.K[1, 1]
        error = torch.sqrt(du * du + dv * dv)
        return torch.where((depth > 0) & (z > 1e-9), error.clamp(max=clip), torch.full_like(error, clip))


def _random_normals(rays: torch.Tensor, count: int, generator: torch.Generator) -> torch.Tensor:
    """Random unit normals [P, count, 3] facing the camera (n . ray < 0), within asin(0.6) = 37 degrees
    of the ray (the refinement's perturbations reach steeper ones)."""
    p = len(rays)
    n = torch.randn(p, count, 3, generator=generator, device=rays.device, dtype=rays.dtype)
    n = F.normalize(n, dim=-1)
    towards = -F.normalize(rays, dim=-1)[:, None]
    # bias the draw towards the camera: slanted surfaces are common, edge-on ones are not
    n = F.normalize(n * 0.6 + towards, dim=-1)
    return _facing(n, rays)


def _facing(normal: torch.Tensor, rays: torch.Tensor) -> torch.Tensor:
    flip = (normal * rays[:, None]).sum(-1, keepdim=True) > 0
    return torch.where(flip, -normal, normal)


def _random_depths(
    shape: tuple[int, ...],
    d_min: float,
    d_max: float,
    generator: torch.Generator,
    device: torch.device,
    dtype: torch.dtype,
) -> torch.Tensor:
    """Depths uniform in inverse depth (near surfaces get the resolution they need)."""
    r = torch.rand(shape, generator=generator, device=device, dtype=dtype)
    return 1.0 / (1.0 / d_max + r * (1.0 / d_min - 1.0 / d_max))


# Propagation neighbours of a checkerboard cell: all of the other colour (odd offsets).
_PROPAGATION = ((0, -1), (0, 1), (-1, 0), (1, 0), (0, -5), (0, 5), (-5, 0), (5, 0))


def _iterate(
    level: _Level,
    state: PlaneMap,
    generator: torch.Generator,
    spread: float,
    thorough: bool,
    active: torch.Tensor | None = None,
) -> None:
    """One red-black sweep: propagation from the neighbours, then random refinement (of the
    ``active`` pixels alone when given: flat bool [HW]; the others still propagate their planes).

    ``thorough`` (the coarsest level, where hypotheses still have to travel): eight
    propagation neighbours and four refinement candidates, one of them a fresh random
    plane; finer levels only polish an upsampled estimate: the four nearest neighbours
    and two perturbations."""
    h, w = level.height, level.width
    device = state.depth.device
    rows, cols = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    depth, normal, cost = state.depth.view(-1), state.normal.view(-1, 3), state.cost.view(-1)
    for colour in (0, 1):
        mask = ((rows + cols) % 2 == colour).reshape(-1)
        if active is not None:
            mask &= active
        index = mask.nonzero().squeeze(1)
        if len(index) == 0:
            continue
        r, c = rows.reshape(-1)[index], cols.reshape(-1)[index]
        rays = level.rays[index]
        # propagation: the neighbour's plane, evaluated at this pixel
        neighbours = []
        for dr, dc in _PROPAGATION if thorough else _PROPAGATION[:4]:
            nr, nc = (r + dr).clamp(0, h - 1), (c + dc).clamp(0, w - 1)
            neighbours.append(nr * w + nc)
        nb = torch.stack(neighbours, 1)  # [P, 8]
        nb_normal = normal[nb]  # [P, 8, 3]
        nb_point = depth[nb][..., None] * level.rays[nb]  # [P, 8, 3]
        denominator = (nb_normal * rays[:, None]).sum(-1)
        candidate = (nb_normal * nb_point).sum(-1) / torch.where(
            denominator.abs() > 1e-9, denominator, torch.full_like(denominator, -1e-9)
        )
        candidate = torch.where(candidate > 0, candidate, torch.full_like(candidate, -1.0))
        _take_best(level, index, candidate, _facing(nb_normal, rays), depth, normal, cost)
        # refinement: perturb depth and normal, and try one fresh random hypothesis
        cand_depth, cand_normal = _refinement_candidates(level, index, rays, depth, normal, generator, spread, thorough)
        _take_best(level, index, cand_depth, cand_normal, depth, normal, cost)


def _refinement_candidates(
    level: _Level,
    index: torch.Tensor,
    rays: torch.Tensor,
    depth: torch.Tensor,
    normal: torch.Tensor,
    generator: torch.Generator,
    spread: float,
    thorough: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(depths [P, K], normals [P, K, 3]) to try at pixels ``index``: the current plane with its depth
    or its normal perturbed (both, twice, and a fresh random plane when ``thorough``), and the
    level's prior plane where it has one."""
    device = depth.device
    d_now, n_now = depth[index], normal[index]
    inverse = 1.0 / d_now
    span = spread * (1.0 / level.d_min - 1.0 / level.d_max)
    shift = (torch.rand(len(index), 2, generator=generator, device=device, dtype=d_now.dtype) * 2 - 1) * span
    d_perturbed = 1.0 / (inverse[:, None] + shift).clamp(min=1.0 / level.d_max, max=1.0 / level.d_min)
    n_perturbed = _facing(
        F.normalize(
            n_now[:, None]
            + spread * 2.0 * torch.randn(len(index), 2, 3, generator=generator, device=device, dtype=d_now.dtype),
            dim=-1,
        ),
        rays,
    )
    if thorough:
        d_random = _random_depths((len(index), 1), level.d_min, level.d_max, generator, device, d_now.dtype)
        n_random = _random_normals(rays, 1, generator)
        cand_depth = torch.cat([d_perturbed[:, :1], d_now[:, None], d_perturbed[:, 1:], d_random], 1)
        cand_normal = torch.cat([n_now[:, None], n_perturbed[:, :1], n_perturbed[:, 1:], n_random], 1)
    else:
        cand_depth = torch.cat([d_perturbed[:, :1], d_now[:, None]], 1)
        cand_normal = torch.cat([n_now[:, None], n_perturbed[:, :1]], 1)
    if level.prior is not None:  # the prior plane itself (no depth where there is none: never taken)
        prior_depth = torch.nan_to_num(level.prior.depth[index], nan=-1.0)
        cand_depth = torch.cat([cand_depth, prior_depth[:, None]], 1)
        cand_normal = torch.cat([cand_normal, _facing(level.prior.normal[index][:, None], rays)], 1)
    return cand_depth, cand_normal


def _take_best(
    level: _Level,
    index: torch.Tensor,
    cand_depth: torch.Tensor,
    cand_normal: torch.Tensor,
    depth: torch.Tensor,
    normal: torch.Tensor,
    cost: torch.Tensor,
) -> None:
    scores = level.energy(index, cand_depth, cand_normal)
    best_score, best = scores.min(1)
    better = best_score < cost[index]
    chosen = index[better]
    pick = best[better]
    rows = torch.arange(len(index), device=index.device)[better]
    depth[chosen] = cand_depth[rows, pick]
    normal[chosen] = cand_normal[rows, pick]
    cost[chosen] = best_score[better]


def _resize(image: torch.Tensor, height: int, width: int) -> torch.Tensor:
    if image.shape[-2:] == (height, width):
        return image
    return F.interpolate(image, size=(height, width), mode="area")


def _scaled_inputs(
    reference: torch.Tensor, intrinsics: torch.Tensor, sources: list[Source], factor: int, h: int, w: int
) -> tuple[torch.Tensor, torch.Tensor, list[Source]]:
    """The reference at ``h`` x ``w`` with its K, and every source reduced by ``factor`` with its K."""
    height, width = reference.shape
    grey = _resize(reference[None, None], h, w)[0, 0]
    k = intrinsics.clone()
    k[0] *= w / width
    k[1] *= h / height
    level_sources = []
    for s in sources:
        sh, sw = s.image.shape[-2:]
        th, tw = max(8, round(sh / factor)), max(8, round(sw / factor))
        ks = s.K.clone()
        ks[0] *= tw / sw
        ks[1] *= th / sh
        level_sources.append(Source(_resize(s.image, th, tw), ks, s.R, s.t))
    return grey, k, level_sources


def _upsampled(state: PlaneMap, level: "_Level", h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The coarser level's depths and normals, bilinearly up to ``h`` x ``w`` (flat), the normals made
    unit again and turned to face the level's rays."""
    depth = _bilinear(state.depth[..., None], h, w).reshape(-1)
    normal = F.normalize(_bilinear(state.normal, h, w).reshape(-1, 3), dim=-1)
    return depth, _facing(normal[:, None], level.rays)[:, 0]


def _bilinear(values: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """``values`` [H0, W0, C] resampled bilinearly to [h, w, C], pixel centres on pixel centres (as
    ``F.interpolate(..., align_corners=False)``), in elementwise operations alone: the same numbers
    whatever torch's thread count, which F.interpolate's kernel on several channels does not give
    (measured: a photo's depth map then depended on how many threads made it; engine/pool.py)."""

    def taps(size: int, source: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        at = (torch.arange(size, device=values.device, dtype=values.dtype) + 0.5) * (source / size) - 0.5
        at = at.clamp(min=0.0)
        low = at.floor().long().clamp(max=source - 1)
        return low, (low + 1).clamp(max=source - 1), (at - low.to(values.dtype)).clamp(0.0, 1.0)

    (y0, y1, fy), (x0, x1, fx) = taps(h, values.shape[0]), taps(w, values.shape[1])
    fx, fy = fx[None, :, None], fy[:, None, None]
    top, bottom = values[y0], values[y1]
    top = top[:, x0] * (1.0 - fx) + top[:, x1] * fx
    bottom = bottom[:, x0] * (1.0 - fx) + bottom[:, x1] * fx
    return top * (1.0 - fy) + bottom * fy


def patch_match(
    reference: torch.Tensor,
    intrinsics: torch.Tensor,
    sources: list[Source],
    depth_range: tuple[float, float],
    options: PatchMatchOptions,
    *,
    seed: int = 0,
    check: Callable[[], None] | None = None,
) -> PlaneMap:
    """Depth, normal and cost maps of ``reference`` (grey [H, W] in [0, 1], ``intrinsics`` K)
    against ``sources`` (their images at full resolution; each level resizes them).

    ``depth_range``: (near, far) z-depths the scene lies in. ``check`` is called between
    iterations (a cancellation point). Costs are INVALID_COST where nothing could be scored.
    """
    device, dtype = reference.device, reference.dtype
    generator = torch.Generator(device=device)
    generator.manual_seed(seed)
    height, width = reference.shape
    state: PlaneMap | None = None
    levels = max(1, options.levels)
    for level_index in range(levels):
        factor = 2 ** (levels - 1 - level_index)
        h, w = max(8, round(height / factor)), max(8, round(width / factor))
        grey, k, level_sources = _scaled_inputs(reference, intrinsics, sources, factor, h, w)
        level = _Level(grey, k, level_sources, depth_range, options)
        if state is None:
            depth = _random_depths((h * w,), depth_range[0], depth_range[1], generator, device, dtype)
            normal = _random_normals(level.rays, 1, generator)[:, 0]
            iterations = options.iterations
        else:
            depth, normal = _upsampled(state, level, h, w)
            iterations = options.fine_iterations
        everything = torch.arange(h * w, device=device)
        cost = level.energy(everything, depth[:, None], normal[:, None])[:, 0]
        state = PlaneMap(depth.reshape(h, w), normal.reshape(h, w, 3), cost.reshape(h, w))
        for iteration in range(iterations):
            if check is not None:
                check()
            # perturbations shrink as the estimate settles (Gipuma halves them each iteration)
            spread = 0.25 * 0.5**iteration if level_index == 0 else 0.03 * 0.5**iteration
            _iterate(level, state, generator, spread, thorough=level_index == 0)
    assert state is not None
    return state


def refine(
    reference: torch.Tensor,
    intrinsics: torch.Tensor,
    sources: list[Source],
    depth_range: tuple[float, float],
    options: PatchMatchOptions,
    start: PlaneMap,
    prior: Prior,
    iterations: int,
    active: torch.Tensor,
    *,
    seed: int = 0,
    check: Callable[[], None] | None = None,
) -> PlaneMap:
    """A second PatchMatch pass at full resolution drawn towards ``prior`` (ACMP) and, where the
    sources carry depth maps, towards agreeing with them (ACMM). It starts from ``start`` (a first
    pass' planes; NaN depths take the prior's plane, or a random one where there is none) and
    changes only the ``active`` pixels (flat bool [HW]; the others are settled and pass their planes
    on); every refinement also tries the prior's plane. The returned cost is the photo-consistency
    alone (the prior decides which plane wins, not how sure the photos are): ``start.cost`` where
    a pixel was not active."""
    device, dtype = reference.device, reference.dtype
    generator = torch.Generator(device=device)
    generator.manual_seed(seed)
    h, w = reference.shape
    level = _Level(reference, intrinsics, sources, depth_range, options, prior)
    depth = start.depth.reshape(-1).clone()
    normal = start.normal.reshape(-1, 3).clone()
    missing = ~torch.isfinite(depth)
    from_prior = missing & torch.isfinite(prior.depth)
    depth[from_prior], normal[from_prior] = prior.depth[from_prior], prior.normal[from_prior]
    still = missing & ~from_prior
    depth[still] = _random_depths((int(still.sum()),), depth_range[0], depth_range[1], generator, device, dtype)
    normal[still] = _random_normals(level.rays[still], 1, generator)[:, 0]
    normal = _facing(F.normalize(normal, dim=-1)[:, None], level.rays)[:, 0]
    moving = active.nonzero().squeeze(1)
    cost = start.cost.reshape(-1).clone()
    cost[moving] = level.energy(moving, depth[moving, None], normal[moving, None])[:, 0]
    state = PlaneMap(depth.reshape(h, w), normal.reshape(h, w, 3), cost.reshape(h, w))
    for iteration in range(iterations):
        if check is not None:
            check()
        _iterate(level, state, generator, 0.03 * 0.5**iteration, thorough=False, active=active)
    photometric = start.cost.reshape(-1).clone()
    photometric[moving] = level.score(
        moving, state.depth.reshape(-1)[moving, None], state.normal.reshape(-1, 3)[moving, None]
    )[:, 0]
    return PlaneMap(state.depth, state.normal, photometric.reshape(h, w))


def grey_tensor(image_rgb, device: str | torch.device = "cpu") -> torch.Tensor:
    """A uint8 RGB photo [H, W, 3] as grey [H, W] float32 in [0, 1] on ``device``."""
    tensor = torch.as_tensor(image_rgb, device=device).float() / 255.0
    return tensor @ torch.tensor([0.299, 0.587, 0.114], device=device)


def default_depth_range(near: float, far: float) -> tuple[float, float]:
    if not (math.isfinite(near) and math.isfinite(far)) or near <= 0 or far <= near:
        raise ValueError(f"no usable depth range (near {near}, far {far})")
    return near, far
