"""The fields: the fast grid field (the default) and the paper's vanilla NeRF.

Both map points x in the unit box and view directions d to density sigma, colour c
(which sees d) and semantic logits (element classes, then damage classes) from a head
that does not see d, as in Semantic-NeRF: labels belong to the surface, not the view.
"""

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from .encoding import FrequencyEncoding, GridEncoding, spherical_harmonics

DENSITY_OFFSET = 2.3


class _TruncExp(torch.autograd.Function):
    """exp(min(x, 15)), whose gradient still sees x: a density that can neither overflow
    (exp(89) is inf in float32, and inf * 0 a NaN that ends training) nor blow up the
    step, and that comes back down when the loss wants it lower."""

    @staticmethod
    def forward(ctx, x):  # type: ignore[override]
        ctx.save_for_backward(x)
        return torch.exp(x.clamp(max=15))

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        (x,) = ctx.saved_tensors
        return grad * torch.exp(x.clamp(max=15))


def trunc_exp(x: torch.Tensor) -> torch.Tensor:
    return _TruncExp.apply(x)


@dataclass(frozen=True)
class FieldSpec:
    """What it takes to rebuild a field from its saved weights."""

    kind: str = "grid"  # "grid" (fast) or "frequency" (the paper's vanilla NeRF)
    levels: int = 6
    channels: int = 4
    base_resolution: int = 16
    finest_resolution: int = 256
    hidden: int = 64
    geo_features: int = 15
    n_elements: int = 12
    n_damages: int = 5
    # vanilla NeRF (paper Eq. 1): L = 10 for positions, 4 for directions, 8 layers of 256
    pos_frequencies: int = 10
    dir_frequencies: int = 4
    depth: int = 8
    width: int = 256

    @property
    def n_semantic(self) -> int:
        return self.n_elements + self.n_damages


def mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class GridField(nn.Module):
    """Multiresolution grid -> tiny density MLP -> (sigma, geometry features);
    colour from the features and the direction's spherical harmonics; semantics from
    the features alone."""

    def __init__(self, spec: FieldSpec) -> None:
        super().__init__()
        self.spec = spec
        self.encoding = GridEncoding(spec.levels, spec.channels, spec.base_resolution, spec.finest_resolution)
        self.density_net = mlp([self.encoding.out_dim, spec.hidden, 1 + spec.geo_features])
        self.colour_net = mlp([spec.geo_features + 16, spec.hidden, spec.hidden, 3])
        self.semantic_net = mlp([spec.geo_features, spec.hidden, spec.n_semantic]) if spec.n_semantic else None
        self.background_net = mlp([16, 32, 3])

    def background(self, d: torch.Tensor) -> torch.Tensor:
        """The colour seen past the box in direction d (sky, far surroundings): a small
        environment map, so that the box need not fill with fog to explain them."""
        return torch.sigmoid(self.background_net(spherical_harmonics(d)))

    def geometry(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raw = self.density_net(self.encoding(x))
        # The offset starts the field nearly empty (sigma ~ 0.1, below the occupancy
        # threshold), so that empty space is pruned as soon as the grid is refreshed and
        # early renders are not a fog that hides the surfaces being learned.
        return trunc_exp(raw[:, 0] - DENSITY_OFFSET), raw[:, 1:]

    def density(self, x: torch.Tensor) -> torch.Tensor:
        return self.geometry(x)[0]

    def forward(self, x: torch.Tensor, d: torch.Tensor, semantic: bool = True) -> dict[str, torch.Tensor]:
        sigma, features = self.geometry(x)
        rgb = torch.sigmoid(self.colour_net(torch.cat([features, spherical_harmonics(d)], -1)))
        out = {"sigma": sigma, "rgb": rgb}
        if semantic and self.semantic_net is not None:
            out["semantic"] = self.semantic_net(features)
        return out


class FrequencyField(nn.Module):
    """The paper's INeRF MLP: Eq. 1 encodings, 8 layers of 256 with the input joined
    again after the fourth, sigma from the trunk, colour through one 128 layer that
    sees the encoded direction, semantic logits from the trunk (Semantic-NeRF)."""

    def __init__(self, spec: FieldSpec) -> None:
        super().__init__()
        self.spec = spec
        self.pos_encoding = FrequencyEncoding(3, spec.pos_frequencies)
        self.dir_encoding = FrequencyEncoding(3, spec.dir_frequencies)
        width, skip = spec.width, spec.depth // 2
        self.skip = skip
        self.trunk = nn.ModuleList()
        for i in range(spec.depth):
            fan_in = self.pos_encoding.out_dim if i == 0 else width
            if i == skip:
                fan_in += self.pos_encoding.out_dim
            self.trunk.append(nn.Linear(fan_in, width))
        self.sigma_head = nn.Linear(width, 1)
        self.feature = nn.Linear(width, width)
        self.colour_net = mlp([width + self.dir_encoding.out_dim, width // 2, 3])
        self.semantic_net = mlp([width, width // 2, spec.n_semantic]) if spec.n_semantic else None
        self.background_net = mlp([16, 32, 3])  # the same environment map as the grid field

    def background(self, d: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.background_net(spherical_harmonics(d)))

    def _trunk(self, x: torch.Tensor) -> torch.Tensor:
        encoded = self.pos_encoding(x)
        h = encoded
        for i, layer in enumerate(self.trunk):
            if i == self.skip:
                h = torch.cat([h, encoded], -1)
            h = F.relu(layer(h))
        return h

    def density(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.sigma_head(self._trunk(x))[:, 0])

    def forward(self, x: torch.Tensor, d: torch.Tensor, semantic: bool = True) -> dict[str, torch.Tensor]:
        h = self._trunk(x)
        out = {"sigma": F.relu(self.sigma_head(h)[:, 0])}
        out["rgb"] = torch.sigmoid(self.colour_net(torch.cat([self.feature(h), self.dir_encoding(d)], -1)))
        if semantic and self.semantic_net is not None:
            out["semantic"] = self.semantic_net(h)
        return out


def build_field(spec: FieldSpec) -> nn.Module:
    if spec.kind == "grid":
        return GridField(spec)
    if spec.kind == "frequency":
        return FrequencyField(spec)
    raise ValueError(f"unknown field kind {spec.kind!r}: use 'grid' or 'frequency'")
