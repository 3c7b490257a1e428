"""The IPSA segmentation network: an encoder (``scratch``: a compact residual CNN
trained from scratch; ``efficientnet-lite0``: ImageNet-pretrained EfficientNet-Lite0,
engine/ipsa/efficientnet.py), the feature-enhancement module of Fig. 6 at 1/16
resolution, a decoder with skip connections at 1/8, 1/4 and 1/2, and three 1x1 heads:

- ``element``: the taxonomy's building elements (engine/core/taxonomy.py ELEMENTS),
- ``damage``: the taxonomy's damage classes (DAMAGES),
- ``facade``: the 12 classes of the CMP Facade Database, trained on CMP only, so that
  the network can be compared with the facade-parsing literature.

:class:`NetSpec` is everything that rebuilds the network; it is saved with the weights.
"""

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ..core import taxonomy
from . import efficientnet
from .modules import ENHANCEMENTS, FeatureEnhancement, conv_norm_act, group_norm

CMP_CLASSES = (
    "background",
    "facade",
    "window",
    "door",
    "cornice",
    "sill",
    "balcony",
    "blind",
    "deco",
    "molding",
    "pillar",
    "shop",
)  # CMP label ids 1-12, stored 0-11 here
HEADS = {"element": len(taxonomy.ELEMENTS), "damage": len(taxonomy.DAMAGES), "facade": len(CMP_CLASSES)}

# Photos are normalised with these for the scratch encoder (ImageNet's statistics; any
# fixed pair would do for weights trained from scratch); a pretrained encoder brings its own.
MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)
ENCODERS = ("scratch", "efficientnet-lite0")


@dataclass
class NetSpec:
    width: int = 32  # decoder channels at 1/2 resolution (and the scratch encoder's at 1/4); the rest scale with it
    enhancement: str = "ipsa-parallel"  # one of modules.ENHANCEMENTS
    rates: tuple[int, ...] = (2, 4, 6)  # ASPP dilation rates at 1/16 resolution
    encoder: str = "scratch"  # one of ENCODERS

    def __post_init__(self) -> None:
        self.rates = tuple(int(r) for r in self.rates)
        if self.enhancement not in ENHANCEMENTS:
            raise ValueError(f"enhancement must be one of {', '.join(ENHANCEMENTS)}, not {self.enhancement!r}")
        if self.encoder not in ENCODERS:
            raise ValueError(f"encoder must be one of {', '.join(ENCODERS)}, not {self.encoder!r}")

    def to_dict(self) -> dict:
        return {**asdict(self), "rates": list(self.rates)}


class ResidualBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int = 1, dilation: int = 1) -> None:
        super().__init__()
        self.conv1 = conv_norm_act(c_in, c_out, 3, stride, dilation)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=dilation, dilation=dilation, bias=False)
        self.norm2 = group_norm(c_out)
        self.shortcut = None
        if stride != 1 or c_in != c_out:
            self.shortcut = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), group_norm(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skip = x if self.shortcut is None else self.shortcut(x)
        return F.relu(self.norm2(self.conv2(self.conv1(x))) + skip)


class ScratchEncoder(nn.Module):
    """A compact residual CNN: features at strides 2, 4, 8, 16 with ``channels`` channels."""

    def __init__(self, w: int) -> None:
        super().__init__()
        c1, c2, c3, c4 = (3 * w) // 4, w, 2 * w, 4 * w  # 1/2, 1/4, 1/8, 1/16
        self.channels = (c1, c2, c3, c4)
        self.stem = nn.Sequential(conv_norm_act(3, c1, 3, 2), conv_norm_act(c1, c1, 3))
        self.layer1 = nn.Sequential(ResidualBlock(c1, c2, 2), ResidualBlock(c2, c2))
        self.layer2 = nn.Sequential(ResidualBlock(c2, c3, 2), ResidualBlock(c3, c3))
        self.layer3 = nn.Sequential(ResidualBlock(c3, c4, 2), ResidualBlock(c4, c4), ResidualBlock(c4, c4, dilation=2))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        s1 = self.stem(x)
        s2 = self.layer1(s1)
        s3 = self.layer2(s2)
        return s1, s2, s3, self.layer3(s3)


class IPSANet(nn.Module):
    def __init__(self, spec: NetSpec | None = None, pretrained: bool = False) -> None:
        """``pretrained``: start a pretrained encoder from its ImageNet weights (training;
        a weights file already holds the encoder's weights)."""
        super().__init__()
        self.spec = spec = spec or NetSpec()
        w = spec.width
        if spec.encoder == "scratch":
            self.encoder = ScratchEncoder(w)
            mean, std = MEAN, STD
        else:
            self.encoder = efficientnet.LiteEncoder(pretrained)
            mean, std = efficientnet.MEAN, efficientnet.STD
        c1, c2, c3, c4 = self.encoder.channels
        self.enhance = FeatureEnhancement(c4, 4 * w, spec.enhancement, spec.rates)
        d3, d2, d1 = 3 * w, 2 * w, w
        self.up3 = conv_norm_act(4 * w + c3, d3)
        self.up2 = conv_norm_act(d3 + c2, d2)
        self.up1 = conv_norm_act(d2 + c1, d1)
        self.heads = nn.ModuleDict({name: nn.Conv2d(d1, count, 1) for name, count in HEADS.items()})
        self.register_buffer("mean", torch.tensor(mean).reshape(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).reshape(1, 3, 1, 1), persistent=False)

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """``image``: [B, 3, H, W] RGB in [0, 1], any size. Returns {head: logits [B, classes, H, W]}."""
        x = (image - self.mean) / self.std
        s1, s2, s3, s4 = self.encoder(x)
        y = self.enhance(s4)
        y = self.up3(torch.cat([_resize(y, s3), s3], 1))
        y = self.up2(torch.cat([_resize(y, s2), s2], 1))
        y = self.up1(torch.cat([_resize(y, s1), s1], 1))
        # the heads run at 1/2 resolution; their logits are upsampled (cheaper than the features)
        return {
            name: F.interpolate(head(y), size=image.shape[2:], mode="bilinear", align_corners=False)
            for name, head in self.heads.items()
        }


def _resize(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, size=like.shape[2:], mode="bilinear", align_corners=False)


def parameter_count(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())
