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
from .scene import INNER, Region, contract

DENSITY_OFFSET = 2.3
# In the contracted scene the shell's sample intervals are long (disparity spacing out to
# scene.FAR times the region): at the starting density the shell would be opaque and paint
# every photo's background as a wall of fog. The offset grows by this much from the region's
# face to the shell's border (starting density there e^-SHELL_OFFSET as high), so the shell
# starts clear and only holds what the photos need there.
SHELL_OFFSET = 6.0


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
    # the contracted scene (engine/field/scene.py): the grid covers all of space, the region
    # of interest in most of its cells; off: the grid covers the unit box only
    contracted: bool = False
    region_centre: tuple[float, float, float] = (0.0, 0.0, 0.0)
    region_half: tuple[float, float, float] = (1.0, 1.0, 1.0)
    # the proposal density's grid (the proposal sampler's, engine/field/render.py)
    proposal_levels: int = 3
    proposal_channels: int = 2
    proposal_resolution: int = 64
    # spherical-harmonic bands of the view direction the grid field's colour sees (1-4); 4, the
    # fields saved before the option, read back without it
    view_degree: int = 4

    def __post_init__(self) -> None:  # a spec read back from JSON or a checkpoint has lists
        object.__setattr__(self, "region_centre", tuple(float(v) for v in self.region_centre))
        object.__setattr__(self, "region_half", tuple(float(v) for v in self.region_half))

    @property
    def n_semantic(self) -> int:
        return self.n_elements + self.n_damages

    @property
    def region(self) -> Region:
        return Region(self.region_centre, self.region_half)


class _Frame(nn.Module):
    """Unit-frame points -> the grid's coordinates: contracted around the region, or as they are."""

    def __init__(self, spec: FieldSpec) -> None:
        super().__init__()
        self.contracted = spec.contracted
        centre, half = spec.region.tensors("cpu")
        self.register_buffer("region_centre", centre, persistent=False)
        self.register_buffer("region_half", half, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return contract(x, self.region_centre, self.region_half) if self.contracted else x

    def offset(self, c: torch.Tensor) -> "torch.Tensor | float":
        """The density offset at grid coordinates c [N, 3]: DENSITY_OFFSET in the region, rising
        by SHELL_OFFSET across the shell."""
        if not self.contracted:
            return DENSITY_OFFSET
        shell = ((c.abs().amax(-1) - INNER) / (1.0 - INNER)).clamp(0.0, 1.0)
        return DENSITY_OFFSET + SHELL_OFFSET * shell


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
        self.frame = _Frame(spec)
        self.encoding = GridEncoding(spec.levels, spec.channels, spec.base_resolution, spec.finest_resolution)
        self.density_net = mlp([self.encoding.out_dim, spec.hidden, 1 + spec.geo_features])
        self.colour_net = mlp([spec.geo_features + spec.view_degree**2, spec.hidden, spec.hidden, 3])
        self.semantic_net = mlp([spec.geo_features, spec.hidden, spec.n_semantic]) if spec.n_semantic else None
        self.background_net = mlp([16, 32, 3])

    def background(self, d: torch.Tensor) -> torch.Tensor:
        """The colour seen past the box in direction d (sky, far surroundings): a small
        environment map, so that the box need not fill with fog to explain them."""
        return torch.sigmoid(self.background_net(spherical_harmonics(d)))

    def geometry(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        c = self.frame(x)
        raw = self.density_net(self.encoding(c))
        # The offset starts the field nearly empty (sigma ~ 0.1, below the occupancy
        # threshold), so that empty space is pruned as soon as the grid is refreshed and
        # early renders are not a fog that hides the surfaces being learned.
        return trunc_exp(raw[:, 0] - self.frame.offset(c)), raw[:, 1:]

    def density(self, x: torch.Tensor) -> torch.Tensor:
        return self.geometry(x)[0]

    def forward(self, x: torch.Tensor, d: torch.Tensor, semantic: bool = True) -> dict[str, torch.Tensor]:
        sigma, features = self.geometry(x)
        rgb = torch.sigmoid(self.colour_net(torch.cat([features, spherical_harmonics(d, self.spec.view_degree)], -1)))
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


class ProposalField(nn.Module):
    """The proposal density (mip-NeRF 360's proposal MLP, as a small grid like nerfacto's): a
    coarse grid and a 16-wide layer to density alone, cheap enough to be evaluated at many
    points a ray; trained only to bound the field's weights from above (losses.interlevel),
    it says where along a ray the field's few samples go."""

    def __init__(self, spec: FieldSpec) -> None:
        super().__init__()
        self.spec = spec
        self.frame = _Frame(spec)
        self.encoding = GridEncoding(spec.proposal_levels, spec.proposal_channels, 16, spec.proposal_resolution)
        self.net = mlp([self.encoding.out_dim, 16, 1])

    def density(self, x: torch.Tensor) -> torch.Tensor:
        c = self.frame(x)
        return trunc_exp(self.net(self.encoding(c))[:, 0] - self.frame.offset(c))

    def forward(self, x: torch.Tensor, d: torch.Tensor, semantic: bool = True) -> dict[str, torch.Tensor]:
        return {"sigma": self.density(x)}


def build_field(spec: FieldSpec) -> nn.Module:
    if spec.kind == "grid":
        return GridField(spec)
    if spec.kind == "frequency":
        return FrequencyField(spec)
    raise ValueError(f"unknown field kind {spec.kind!r}: use 'grid' or 'frequency'")
