"""The feature-enhancement building blocks of IPSA: polarized self-attention (paper
Eq. 8-13, after Liu et al., "Polarized Self-Attention", 2021) and atrous spatial
pyramid pooling (Eq. 14-15), and the module of Fig. 6 that joins them.

Every block works on one image at a time (GroupNorm / LayerNorm, no BatchNorm), so
training at batch 1-8 on a CPU and inference on a single photo behave the same.
"""

import torch
from torch import nn


def group_norm(channels: int) -> nn.GroupNorm:
    """GroupNorm with up to 8 groups that divide ``channels``."""
    groups = next(g for g in (8, 4, 2, 1) if channels % g == 0)
    return nn.GroupNorm(groups, channels)


def conv_norm_act(c_in: int, c_out: int, kernel: int = 3, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride, padding=dilation * (kernel - 1) // 2, dilation=dilation, bias=False),
        group_norm(c_out),
        nn.ReLU(inplace=True),
    )


class ChannelAttention(nn.Module):
    """PSA's channel-only branch, Eq. 8: R_ch(Y) = sigmoid(LN(W_z(t1(Q_a Y) * softmax(t2(Q_d Y))))).

    The query Q_d is a 1x1 conv to one channel, softmax over all positions; the value
    Q_a a 1x1 conv to C/2 channels; their product pools the value over space with the
    query's weights ([B, C/2, 1, 1]); W_z (1x1 conv, C/2 -> C), LayerNorm and a sigmoid
    give one weight in [0, 1] per channel. Returns the weights, [B, C, 1, 1].
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        half = max(1, channels // 2)
        self.query = nn.Conv2d(channels, 1, 1)  # Q_d
        self.value = nn.Conv2d(channels, half, 1)  # Q_a
        self.expand = nn.Conv2d(half, channels, 1)  # W_z (Q_{H|alpha_1})
        self.norm = nn.LayerNorm([channels, 1, 1])

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        b, _, h, w = y.shape
        query = torch.softmax(self.query(y).reshape(b, 1, h * w), dim=-1)  # [B, 1, HW]
        value = self.value(y).reshape(b, -1, h * w)  # [B, C/2, HW]
        pooled = torch.bmm(value, query.transpose(1, 2)).unsqueeze(-1)  # [B, C/2, 1, 1]
        return torch.sigmoid(self.norm(self.expand(pooled)))


class SpatialAttention(nn.Module):
    """PSA's spatial-only branch, Eq. 9: R_sp(Y) = sigmoid(t3(softmax(t1(pool(Q_d Y))) * t2(Q_a Y))).

    Both projections are 1x1 convs to C/2 channels; the query is pooled over space and
    softmaxed over channels, then weights the value's channels at every position.
    Returns the weights, [B, 1, H, W], in [0, 1].
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        half = max(1, channels // 2)
        self.query = nn.Conv2d(channels, half, 1)  # Q_d
        self.value = nn.Conv2d(channels, half, 1)  # Q_a

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        b, _, h, w = y.shape
        query = torch.softmax(self.query(y).mean(dim=(2, 3)), dim=-1).unsqueeze(1)  # [B, 1, C/2]
        value = self.value(y).reshape(b, -1, h * w)  # [B, C/2, HW]
        return torch.sigmoid(torch.bmm(query, value).reshape(b, 1, h, w))


class PolarizedSelfAttention(nn.Module):
    """PSA in the parallel form (Eq. 10: R_ch(Y) . Y + R_sp(Y) . Y) or the sequential
    form (Eq. 11: channel weighting first, then spatial weighting of its result)."""

    def __init__(self, channels: int, mode: str = "parallel") -> None:
        super().__init__()
        if mode not in ("parallel", "sequential"):
            raise ValueError(f"PSA mode must be 'parallel' or 'sequential', not {mode!r}")
        self.mode = mode
        self.channel = ChannelAttention(channels)
        self.spatial = SpatialAttention(channels)

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        if self.mode == "parallel":
            return self.channel(y) * y + self.spatial(y) * y
        by_channel = self.channel(y) * y
        return self.spatial(by_channel) * by_channel


def receptive_size(kernel: int, dilation: int) -> int:
    """Eq. 15: the span of a dilated kernel, G = (u - 1)(j - 1) + j."""
    return (dilation - 1) * (kernel - 1) + kernel


class ASPP(nn.Module):
    """Atrous spatial pyramid pooling (Fig. 5): a 1x1 conv, 3x3 convs at each dilation
    rate and an image-pooling branch, in parallel; returns their concatenation,
    [B, (2 + len(rates)) * C_branch, H, W] (the caller projects it)."""

    def __init__(self, c_in: int, c_branch: int, rates: tuple[int, ...] = (2, 4, 6)) -> None:
        super().__init__()
        self.branches = nn.ModuleList(
            [conv_norm_act(c_in, c_branch, 1)] + [conv_norm_act(c_in, c_branch, 3, dilation=r) for r in rates]
        )
        self.pool = nn.Sequential(
            nn.AdaptiveAvgPool2d(1),
            nn.Conv2d(c_in, c_branch, 1, bias=False),
            group_norm(c_branch),
            nn.ReLU(inplace=True),
        )
        self.out_channels = c_branch * (len(rates) + 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pooled = self.pool(x).expand(-1, -1, x.shape[2], x.shape[3])
        return torch.cat([branch(x) for branch in self.branches] + [pooled], dim=1)


ENHANCEMENTS = ("ipsa-parallel", "ipsa-sequential", "aspp", "psa", "none")


class FeatureEnhancement(nn.Module):
    """The feature-enhancement module of Fig. 6 and its ablations.

    ``ipsa-parallel`` / ``ipsa-sequential``: ASPP's branches are concatenated, PSA
    weights the fused features across channels and positions (the "feature fusion
    stage" of Fig. 6), a 1x1 conv projects them, and a residual path adds the input.
    ``aspp``: the same without PSA (a DeepLabv3-style head). ``psa``: PSA on the input,
    then the projection, no multi-scale branches. ``none``: the residual 3x3 conv only.
    Returns [B, c_out, H, W].
    """

    def __init__(self, c_in: int, c_out: int, kind: str = "ipsa-parallel", rates: tuple[int, ...] = (2, 4, 6)) -> None:
        super().__init__()
        if kind not in ENHANCEMENTS:
            raise ValueError(f"feature enhancement must be one of {', '.join(ENHANCEMENTS)}, not {kind!r}")
        self.kind = kind
        self.aspp = ASPP(c_in, c_out // 2, rates) if kind in ("ipsa-parallel", "ipsa-sequential", "aspp") else None
        fused = self.aspp.out_channels if self.aspp is not None else c_in
        self.psa = None
        if kind.startswith("ipsa"):
            self.psa = PolarizedSelfAttention(fused, kind.split("-")[1])
        elif kind == "psa":
            self.psa = PolarizedSelfAttention(fused, "parallel")
        self.project = conv_norm_act(fused, c_out, 1) if kind != "none" else conv_norm_act(c_in, c_out, 3)
        self.residual = nn.Conv2d(c_in, c_out, 1, bias=False) if kind != "none" else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.kind == "none":
            return self.project(x)
        y = self.aspp(x) if self.aspp is not None else x
        if self.psa is not None:
            y = self.psa(y)
        return self.project(y) + self.residual(x)
