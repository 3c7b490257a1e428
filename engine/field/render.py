"""Rays, samples and volume rendering (paper Eq. 2-4), coarse to fine (Eq. 5).

Rays live in the unit box frame; ``t`` is the distance along a unit direction. Two samplers:

``proposal`` (the default, with the contracted scene of engine/field/scene.py): a ray runs
from its camera's near bound through the region of interest out to the far shell; a cheap
proposal density is evaluated in ``n_proposal`` bins spaced by scene.RaySpan, its weights
place the bins of the next round (one round per entry of ``n_proposal``), and the last
round's weights place the ``n_fine`` intervals at whose midpoints the field itself is
evaluated (mip-NeRF 360's online distillation, Barron et al. 2022, Sec. 3). The proposal
learns from losses.interlevel only.

``occupancy`` (the unit box, as before): a ray is clipped to [-1, 1]^3 and to its camera's
near/far, then sampled in ``n_coarse`` stratified bins; the coarse weights place ``n_fine``
more samples by inverse-transform sampling (hierarchical sampling, as NeRF). Samples that
fall in cells the occupancy grid marks empty are not evaluated (their density is 0).
"""

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Optional

import torch

from ..core import taxonomy
from .scene import ray_span

N_ELEMENTS = len(taxonomy.ELEMENTS)


@dataclass
class Rays:
    origins: torch.Tensor  # [R, 3]
    directions: torch.Tensor  # [R, 3], unit length
    near: torch.Tensor  # [R]
    far: torch.Tensor  # [R]

    def __len__(self) -> int:
        return self.origins.shape[0]

    def slice(self, start: int, stop: int) -> "Rays":
        return Rays(self.origins[start:stop], self.directions[start:stop], self.near[start:stop], self.far[start:stop])

    def to(self, device: torch.device) -> "Rays":
        return Rays(self.origins.to(device), self.directions.to(device), self.near.to(device), self.far.to(device))


@dataclass(frozen=True)
class Sampling:
    n_coarse: int = 48
    n_fine: int = 48
    shared_field: bool = True  # the fine pass reuses the coarse samples (one field for both)
    background: float = 0.0  # the colour behind the box (0 black .. 1 white) for fields without their own
    mode: str = "occupancy"  # or "proposal" (then n_coarse is unused and n_fine counts the field's samples)
    n_proposal: tuple[int, ...] = (64,)  # proposal bins per ray, per round


def clip_to_box(rays: Rays, bound: float = 1.0) -> Rays:
    """near/far narrowed to where each ray is inside [-bound, bound]^3 (near = far: misses)."""
    safe = torch.where(rays.directions.abs() < 1e-9, torch.full_like(rays.directions, 1e-9), rays.directions)
    t0 = (-bound - rays.origins) / safe
    t1 = (bound - rays.origins) / safe
    enter = torch.minimum(t0, t1).amax(-1)
    leave = torch.maximum(t0, t1).amin(-1)
    near = torch.maximum(rays.near, enter)
    far = torch.minimum(rays.far, leave)
    far = torch.maximum(far, near)
    return Rays(rays.origins, rays.directions, near, far)


def stratified(near: torch.Tensor, far: torch.Tensor, n: int, jitter: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """(t [R, n], bin edges [R, n + 1]): one sample in each of n equal bins."""
    steps = torch.linspace(0.0, 1.0, n + 1, device=near.device)
    edges = near[:, None] + (far - near)[:, None] * steps
    u = (
        torch.rand(near.shape[0], n, device=near.device)
        if jitter
        else torch.full((near.shape[0], n), 0.5, device=near.device)
    )
    return edges[:, :-1] + (edges[:, 1:] - edges[:, :-1]) * u, edges


def sample_pdf(edges: torch.Tensor, weights: torch.Tensor, n: int, jitter: bool) -> torch.Tensor:
    """n samples [R, n] distributed like ``weights`` [R, S] over the bins ``edges`` [R, S + 1]."""
    weights = weights + 1e-5  # bins with no weight still get the odd sample
    pdf = weights / weights.sum(-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, -1)], -1).clamp(max=1.0)
    if jitter:
        u = torch.rand(weights.shape[0], n, device=weights.device)
    else:
        u = torch.linspace(0.5 / n, 1 - 0.5 / n, n, device=weights.device).expand(weights.shape[0], n)
    return invert_cdf(cdf, edges, u.contiguous(), 1e-6, clamp=False)


def invert_cdf(cdf: torch.Tensor, edges: torch.Tensor, u: torch.Tensor, eps: float, clamp: bool) -> torch.Tensor:
    """Positions [R, K] where the piecewise-linear ``cdf`` [R, S + 1] over ``edges`` [R, S + 1] reaches
    ``u`` [R, K] (bins flatter than ``eps`` count as one step; ``clamp`` keeps each inside its bin)."""
    index = torch.searchsorted(cdf, u, right=True)
    below = (index - 1).clamp(0, cdf.shape[1] - 1)
    above = index.clamp(0, cdf.shape[1] - 1)
    cdf_below, cdf_above = cdf.gather(1, below), cdf.gather(1, above)
    edge_below, edge_above = edges.gather(1, below), edges.gather(1, above)
    span = torch.where(cdf_above - cdf_below < eps, torch.ones_like(cdf_below), cdf_above - cdf_below)
    fraction = (u - cdf_below) / span
    return edge_below + (fraction.clamp(0, 1) if clamp else fraction) * (edge_above - edge_below)


def composite(t: torch.Tensor, sigma: torch.Tensor, far: torch.Tensor) -> torch.Tensor:
    """Eq. 2-3: weights w_i = T_i (1 - exp(-sigma_i delta_i)), T_i = exp(-sum_{j<i} sigma_j delta_j).

    ``t`` [R, S] sorted; delta_i = t_{i+1} - t_i, and the last sample's interval runs to ``far``.
    """
    delta = torch.cat([t[:, 1:] - t[:, :-1], far[:, None] - t[:, -1:]], -1)
    return interval_weights(sigma, delta)


def interval_weights(sigma: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """Eq. 2-3 over intervals of lengths ``delta`` [R, S] with densities ``sigma`` [R, S]."""
    optical = sigma * delta.clamp(min=0.0)
    before = torch.cumsum(optical, -1) - optical  # exclusive sum
    return torch.exp(-before) * (1.0 - torch.exp(-optical))


def integrate(
    weights: torch.Tensor, t: torch.Tensor, values: dict[str, torch.Tensor], background: "float | torch.Tensor"
) -> dict[str, torch.Tensor]:
    """Eq. 4: the ray's colour, expected depth, opacity and semantic logits from the weights."""
    opacity = weights.sum(-1)
    out = {"opacity": opacity, "weights": weights, "depth": (weights * t).sum(-1) / opacity.clamp(min=1e-6)}
    out["rgb"] = (weights[..., None] * values["rgb"]).sum(-2) + (1.0 - opacity[:, None]) * background
    if "semantic" in values:
        # Class probabilities are rendered, not logits: a pixel's label distribution is the
        # mixture over where its ray ends, with what lies past the box counted as background
        # and no damage (id 0 of each head; the heads come as elements, then damages).
        # Returned as log-probabilities, so argmax and softmax read them like logits.
        n = values["semantic"].shape[-1]
        parts = []
        for head in values["semantic"].split([min(n, N_ELEMENTS), n - min(n, N_ELEMENTS)], -1):
            if head.shape[-1] == 0:
                continue
            mixed = (weights[..., None] * torch.softmax(head.float(), -1)).sum(-2)
            past = torch.zeros_like(mixed)
            past[:, 0] = 1.0 - opacity
            parts.append(torch.log((mixed + past).clamp(min=1e-6)))
        out["semantic"] = torch.cat(parts, -1)
    return out


Occupied = Callable[[torch.Tensor], torch.Tensor]  # points [N, 3] -> bool [N]


def evaluate(
    field: torch.nn.Module, points: torch.Tensor, directions: torch.Tensor, mask: Optional[torch.Tensor], semantic: bool
) -> dict[str, torch.Tensor]:
    """The field at points [R, S, 3] where ``mask`` [R, S] is set; density 0 elsewhere."""
    r, s, _ = points.shape
    flat = points.reshape(-1, 3)
    dirs = directions[:, None, :].expand(r, s, 3).reshape(-1, 3)
    if mask is None:
        out = field(flat, dirs, semantic)
        return {k: v.reshape(r, s, *v.shape[1:]) for k, v in out.items()}
    index = mask.reshape(-1).nonzero().squeeze(1)
    out = field(flat[index], dirs[index], semantic)
    full = {}
    for key, value in out.items():
        blank = value.new_zeros((r * s, *value.shape[1:]))
        full[key] = blank.index_put((index,), value).reshape(r, s, *value.shape[1:])
    return full


def _background(field: torch.nn.Module, directions: torch.Tensor, sampling: Sampling) -> "float | torch.Tensor":
    return field.background(directions) if hasattr(field, "background") else sampling.background


def resample_edges(edges: torch.Tensor, weights: torch.Tensor, n: int, jitter: bool) -> torch.Tensor:
    """n intervals' edges [R, n + 1], sorted, distributed like the histogram ``weights`` [R, S] over
    ``edges`` [R, S + 1] (stratified: one edge in each n + 1-th of the distribution)."""
    weights = weights + 1e-4 * weights.sum(-1, keepdim=True).clamp(min=1e-4) / weights.shape[1]
    pdf = weights / weights.sum(-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, -1)], -1).clamp(max=1.0)
    cdf[:, -1] = 1.0
    k = n + 1
    offset = (
        torch.rand(weights.shape[0], k, device=weights.device)
        if jitter
        else torch.full((weights.shape[0], k), 0.5, device=weights.device)
    )
    u = ((torch.arange(k, device=weights.device) + offset) / k).clamp(0.0, 1.0).contiguous()
    return invert_cdf(cdf, edges, u, 1e-9, clamp=True).sort(-1).values


def _proposal_rounds(
    proposal: torch.nn.Module, span: Any, o: torch.Tensor, d: torch.Tensor, sampling: Sampling, jitter: bool
) -> tuple[torch.Tensor, list, int]:
    """The proposal network's rounds: uniform bins first (one random shift per ray with ``jitter``, the
    first and last edge kept), then each round's edges resampled from the last round's weights. Returns
    the last edges, every round's (edges, weights) and the number of proposal evaluations per ray."""
    r = len(o)
    count = sampling.n_proposal[0]
    s = torch.linspace(0.0, 1.0, count + 1, device=o.device).expand(r, count + 1)
    if jitter:
        shift = (torch.rand(r, 1, device=o.device) - 0.5) / count
        s = torch.cat([s[:, :1], (s[:, 1:-1] + shift).clamp(0, 1), s[:, -1:]], -1)
    rounds: list = []
    evaluated = 0
    for index, count in enumerate(sampling.n_proposal):
        if index:
            with torch.no_grad():
                s = resample_edges(s, rounds[-1][1].detach(), count, jitter)
        t = span.t_of(s)
        middle = span.t_of((s[:, 1:] + s[:, :-1]) / 2)
        sigma = proposal.density((o[:, None] + d[:, None] * middle[..., None]).reshape(-1, 3)).reshape(middle.shape)
        rounds.append((s, interval_weights(sigma.float(), t[:, 1:] - t[:, :-1])))
        evaluated += count
    return s, rounds, evaluated


def render_proposal(
    proposal: torch.nn.Module,
    field: torch.nn.Module,
    rays: Rays,
    sampling: Sampling,
    *,
    jitter: bool = True,
    semantic: bool = True,
    guide: Optional[torch.Tensor] = None,
    band: float = 0.01,
) -> dict[str, dict[str, torch.Tensor]]:
    """The proposal sampler (module text). 'coarse' holds the last proposal round's weights,
    'proposals' every round's (s edges, weights) for losses.interlevel, 's' the field's
    interval edges in the normalised ray coordinate.

    ``guide`` [R]: a measured distance per ray (NaN: none), in training only: the field's
    intervals are split at it and ``band`` of it either side, so the field is evaluated on
    the measured surface from the first step instead of waiting for the proposal to find it
    (depth-guided sampling, as Roessle et al. 2022, Dense Depth Priors for NeRF, Sec. 3.3).
    Rays without a measurement get empty intervals at the far end."""
    span = ray_span(rays.origins, rays.directions, rays.near, field.spec.region)
    o, d = rays.origins, rays.directions
    s, rounds, evaluated_proposal = _proposal_rounds(proposal, span, o, d, sampling, jitter)
    with torch.no_grad():
        s = resample_edges(s, rounds[-1][1].detach(), sampling.n_fine, jitter)
        if guide is not None:
            known = torch.isfinite(guide)
            at = torch.where(known, guide, span.far)[:, None] * torch.tensor(
                [1.0 - band, 1.0, 1.0 + band], device=o.device
            )
            s = torch.cat([s, torch.where(known[:, None], span.s_of(at), torch.ones_like(at))], -1).sort(-1).values
    t = span.t_of(s)
    middle = span.t_of((s[:, 1:] + s[:, :-1]) / 2)
    values = evaluate(field, o[:, None] + d[:, None] * middle[..., None], d, None, semantic)
    weights = interval_weights(values["sigma"].float(), t[:, 1:] - t[:, :-1])
    fine = integrate(weights, middle, values, _background(field, d, sampling))
    last = rounds[-1]
    return {
        "coarse": {"weights": last[1], "opacity": last[1].sum(-1)},
        "fine": fine,
        "proposals": rounds,
        "s": s,
        "t": middle,
        "t_edges": t,
        "far": t[:, -1],
        "samples": {
            "per_ray": torch.tensor(float(s.shape[1] - 1)),
            "proposal_per_ray": torch.tensor(float(evaluated_proposal)),
        },
    }


def render_rays(
    coarse: torch.nn.Module,
    fine: torch.nn.Module,
    rays: Rays,
    sampling: Sampling,
    *,
    occupied: Optional[Occupied] = None,
    jitter: bool = True,
    semantic: bool = True,
    guide: Optional[torch.Tensor] = None,
    band: float = 0.01,
) -> dict[str, dict[str, torch.Tensor]]:
    """{'coarse': ..., 'fine': ...} renders of ``rays``, each with rgb, depth, opacity, weights
    (and semantic logits); plus 'samples' (evaluated samples per ray, for statistics).
    With the proposal sampler ``coarse`` is the proposal density (render_proposal, which
    alone reads ``guide`` and ``band``)."""
    if sampling.mode == "proposal":
        return render_proposal(coarse, fine, rays, sampling, jitter=jitter, semantic=semantic, guide=guide, band=band)
    rays = clip_to_box(rays)
    o, d = rays.origins, rays.directions
    t_c, edges = stratified(rays.near, rays.far, sampling.n_coarse, jitter)
    p_c = o[:, None] + d[:, None] * t_c[..., None]
    hit = (rays.far > rays.near)[:, None]
    mask_c = hit & occupied(p_c.reshape(-1, 3)).reshape(t_c.shape) if occupied is not None else hit.expand_as(t_c)
    values_c = evaluate(coarse, p_c, d, mask_c, semantic)
    w_c = composite(t_c, values_c["sigma"], rays.far)
    result = {"coarse": integrate(w_c, t_c, values_c, _background(coarse, d, sampling))}
    evaluated = mask_c.sum()

    with torch.no_grad():
        t_f = sample_pdf(edges, w_c, sampling.n_fine, jitter)
    p_f = o[:, None] + d[:, None] * t_f[..., None]
    mask_f = hit & occupied(p_f.reshape(-1, 3)).reshape(t_f.shape) if occupied is not None else hit.expand_as(t_f)
    t_all, order = torch.sort(torch.cat([t_c, t_f], -1), -1)
    if sampling.shared_field:
        values_f = evaluate(fine, p_f, d, mask_f, semantic)
        merged = {k: torch.cat([values_c[k], values_f[k]], 1) for k in values_c}
        evaluated = evaluated + mask_f.sum()
    else:  # a separate fine field evaluates every sample, coarse ones included (NeRF)
        p_all = o[:, None] + d[:, None] * torch.cat([t_c, t_f], -1)[..., None]
        mask_all = torch.cat([mask_c, mask_f], -1)
        merged = evaluate(fine, p_all, d, mask_all, semantic)
        evaluated = evaluated + mask_all.sum()
    values = {k: v.gather(1, order.view(*order.shape, *([1] * (v.dim() - 2))).expand_as(v)) for k, v in merged.items()}
    w_f = composite(t_all, values["sigma"], rays.far)
    result["fine"] = integrate(w_f, t_all, values, _background(fine, d, sampling))
    result["samples"] = {"per_ray": evaluated.float() / max(1, len(rays))}
    result["t"], result["far"] = t_all, rays.far  # the fine samples and the box-clipped far bound
    return result


@torch.no_grad()
def render_chunked(
    coarse: torch.nn.Module,
    fine: torch.nn.Module,
    rays: Rays,
    sampling: Sampling,
    *,
    occupied: Optional[Occupied] = None,
    chunk: int = 8192,
    semantic: bool = True,
    keep: tuple[str, ...] = ("rgb", "depth", "opacity", "semantic"),
) -> dict[str, torch.Tensor]:
    """The fine render of many rays in chunks of ``chunk`` rays: bounded memory for a whole image."""
    parts: dict[str, list[torch.Tensor]] = {k: [] for k in keep}
    for start in range(0, len(rays), chunk):
        out = render_rays(
            coarse, fine, rays.slice(start, start + chunk), sampling, occupied=occupied, jitter=False, semantic=semantic
        )["fine"]
        for key in keep:
            if key in out:
                parts[key].append(out[key].float())
    return {k: torch.cat(v) for k, v in parts.items() if v}
