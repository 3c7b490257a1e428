"""Training losses: photometric MSE (Eq. 5), S3IM (Eq. 6-7), soft-label semantic cross-entropy.

The SSIM here is S3IM's, in torch over batches of virtual patches; images are evaluated with
``engine.core.metrics`` (PSNR, and SSIM as scikit-image computes it)."""

import torch
import torch.nn.functional as F


def gaussian_window(size: int, sigma: float = 1.5, device: torch.device | str = "cpu") -> torch.Tensor:
    coords = torch.arange(size, dtype=torch.float32, device=device) - (size - 1) / 2.0
    g = torch.exp(-(coords**2) / (2 * sigma**2))
    g = g / g.sum()
    return g[:, None] * g[None, :]


def ssim(
    x: torch.Tensor, y: torch.Tensor, kernel: int = 11, stride: int = 1, sigma: float = 1.5, data_range: float = 1.0
) -> torch.Tensor:
    """Mean SSIM of images x, y [B, C, H, W] with a Gaussian window of ``kernel`` taps moved by ``stride``
    (differentiable: S3IM's; for evaluation use ``engine.core.metrics.ssim``)."""
    c = x.shape[1]
    window = gaussian_window(kernel, sigma, x.device).to(x.dtype).expand(c, 1, kernel, kernel).contiguous()

    def blur(z: torch.Tensor) -> torch.Tensor:
        return F.conv2d(z, window, stride=stride, groups=c)

    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    mu_x, mu_y = blur(x), blur(y)
    var_x = blur(x * x) - mu_x**2
    var_y = blur(y * y) - mu_y**2
    cov = blur(x * y) - mu_x * mu_y
    value = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)) / ((mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2))
    return value.mean()


def virtual_patches(values: torch.Tensor, order: torch.Tensor, patch_height: int) -> torch.Tensor:
    """Rays' values [N, 3] taken in ``order`` [M] and laid out as one image [1, 3, patch_height, M / patch_height]."""
    picked = values[order]
    return picked.t().reshape(1, values.shape[1], patch_height, -1)


def s3im(
    pred: torch.Tensor,
    target: torch.Tensor,
    *,
    kernel: int = 4,
    stride: int = 4,
    repeats: int = 10,
    patch_height: int = 64,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Eq. 6-7: 1 - SSIM over virtual patches made of the batch's rays.

    The batch [N, 3] (rays from many images, in random order) is laid out as a
    patch_height x (N / patch_height) image, once in batch order and ``repeats - 1``
    more times in random permutations, side by side; SSIM with a ``kernel``-tap window
    moved by ``stride`` compares the rendered and the true virtual images. With
    N = 4096 and patch_height = 64 this is the S3IM paper's 64x64 patch.
    """
    n = pred.shape[0]
    usable = n - n % patch_height
    if usable // patch_height < kernel:
        raise ValueError(
            f"S3IM needs at least {patch_height * kernel} rays per batch for a "
            f"{patch_height}-row patch and a {kernel}-tap window, got {n}"
        )
    orders = [torch.arange(usable, device=pred.device)]
    for _ in range(repeats - 1):
        orders.append(torch.randperm(n, device=pred.device, generator=generator)[:usable])
    order = torch.cat(orders)
    return 1.0 - ssim(
        virtual_patches(pred, order, patch_height),
        virtual_patches(target, order, patch_height),
        kernel=kernel,
        stride=stride,
    )


def distortion(weights: torch.Tensor, t: torch.Tensor, far: torch.Tensor) -> torch.Tensor:
    """mip-NeRF 360's distortion loss: sum_ij w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 delta_i over the
    sample intervals (midpoints m, lengths delta), in O(S) per ray. It is small when each ray's
    weight sits in one short stretch (a surface) and large for fog spread along the ray."""
    edges = torch.cat([t, far[:, None]], -1)
    delta = (edges[:, 1:] - edges[:, :-1]).clamp(min=0)
    middle = t + delta / 2
    w_before = torch.cumsum(weights, -1) - weights
    wm_before = torch.cumsum(weights * middle, -1) - weights * middle
    between = 2 * (weights * (middle * w_before - wm_before)).sum(-1)
    within = (weights**2 * delta).sum(-1) / 3
    return (between + within).mean()


def soft_cross_entropy(logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """- sum_k p_k log softmax(logits)_k, averaged over rays; ``target`` holds probabilities [N, K]
    (one-hot for index masks, the segmentation network's probabilities otherwise)."""
    loss = -(target * F.log_softmax(logits, -1)).sum(-1)
    if valid is not None:
        if not valid.any():
            return logits.sum() * 0.0
        loss = loss[valid]
    return loss.mean()


def interlevel(
    fine_edges: torch.Tensor, fine_weights: torch.Tensor, proposal_edges: torch.Tensor, proposal_weights: torch.Tensor
) -> torch.Tensor:
    """mip-NeRF 360's proposal loss (Barron et al. 2022, Eq. 13): the proposal's weights, summed over
    the proposal intervals that overlap each of the field's intervals, must bound the field's weight
    there from above; sum_i max(0, w_i - bound_i)^2 / w_i, averaged over rays. The field's weights
    are a fixed target (only the proposal learns from this). Edges [R, S + 1] sorted, in the same
    ray coordinate; weights [R, S]."""
    w = fine_weights.detach()
    cumulative = torch.cat([torch.zeros_like(proposal_weights[:, :1]), torch.cumsum(proposal_weights, -1)], -1)
    last = proposal_weights.shape[1]
    low = (torch.searchsorted(proposal_edges.contiguous(), fine_edges[:, :-1].contiguous(), right=True) - 1).clamp(
        0, last
    )
    high = torch.searchsorted(proposal_edges.contiguous(), fine_edges[:, 1:].contiguous(), right=False).clamp(0, last)
    bound = cumulative.gather(1, high) - cumulative.gather(1, low)
    return (torch.clamp(w - bound, min=0.0) ** 2 / (w + 1e-7)).sum(-1).mean()


def depth_terms(
    weights: torch.Tensor,
    t: torch.Tensor,
    far_edges: torch.Tensor,
    depth: torch.Tensor,
    confidence: torch.Tensor,
    margin: float = 0.02,
) -> dict[str, torch.Tensor]:
    """Depth supervision of rays with a measured distance ``depth`` [R] (NaN: none), weighted by
    the map's ``confidence`` [R]; ``weights`` [R, S] at sample distances ``t`` [R, S] whose
    intervals end at ``far_edges`` [R, S] (each sample's interval's far end).

    Two terms, each a mean over the measured rays (a line-of-sight loss as in Urban Radiance
    Fields, Rematas et al. 2022, with the expected-depth term of depth-supervised NeRFs):
    ``free``: the weight of intervals that end more than ``margin`` times the depth before the
    measured surface (fog in front of it, which the photos alone cannot rule out), plus the
    share of the ray that stays open (the surface is opaque);
    ``depth``: |expected depth - measured| / measured, a Huber loss of width ``margin``, so a ray
    ends on the surface, not as a mixture that averages to it.
    """
    valid = torch.isfinite(depth) & (confidence > 0)
    if not valid.any():
        zero = weights.sum() * 0.0
        return {"free": zero, "depth": zero, "rays": torch.zeros(())}
    w, ts, ends = weights[valid], t[valid], far_edges[valid]
    measured, conf = depth[valid], confidence[valid]
    before = ends < measured[:, None] * (1.0 - margin)
    opacity = w.sum(-1)
    free = (w * before).sum(-1) + (1.0 - opacity).clamp(min=0)
    expected = (w * ts).sum(-1) / opacity.clamp(min=1e-3)
    relative = (expected - measured) / measured
    depth_loss = F.huber_loss(relative, torch.zeros_like(relative), reduction="none", delta=margin) / margin
    norm = conf.sum().clamp(min=1e-6)
    return {"free": (conf * free).sum() / norm, "depth": (conf * depth_loss).sum() / norm, "rays": valid.sum().float()}
