"""Input encodings: the paper's frequency encoding (Eq. 1), a multiresolution grid, and
spherical harmonics for view directions."""

import math

import torch
import torch.nn.functional as F
from torch import nn


class FrequencyEncoding(nn.Module):
    """Eq. 1: gamma(p) = (sin(2^0 pi p), cos(2^0 pi p), ..., sin(2^(L-1) pi p), cos(2^(L-1) pi p)).

    Applied to each coordinate; ``include_input`` prepends p itself (as NeRF does).
    """

    def __init__(self, in_dim: int, n_frequencies: int, include_input: bool = True) -> None:
        super().__init__()
        self.in_dim, self.n_frequencies, self.include_input = in_dim, n_frequencies, include_input
        self.register_buffer(
            "scales", math.pi * 2.0 ** torch.arange(n_frequencies, dtype=torch.float32), persistent=False
        )
        self.out_dim = in_dim * (2 * n_frequencies + int(include_input))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        angles = x[..., None, :] * self.scales[:, None]  # [..., L, D]
        parts = [torch.sin(angles), torch.cos(angles)]
        encoded = torch.stack(parts, -2).flatten(-3)  # per frequency: sin of every coordinate, then cos
        return torch.cat([x, encoded], -1) if self.include_input else encoded


def grid_resolutions(levels: int, base: int, finest: int) -> list[int]:
    """Geometric progression of per-level resolutions from ``base`` to ``finest`` (as Instant-NGP)."""
    if levels == 1:
        return [finest]
    growth = math.exp((math.log(finest) - math.log(base)) / (levels - 1))
    return [int(round(base * growth**level)) for level in range(levels)]


class GridEncoding(nn.Module):
    """A multiresolution stack of dense feature grids over the unit box [-1, 1]^3.

    Each level is a (C, R, R, R) grid read by trilinear interpolation; the levels'
    features are concatenated. Dense grids rather than hashed tables: PyTorch's
    ``grid_sample`` interpolates a dense grid in one fused kernel, which on a 2-core
    CPU measured 4.3x faster (forward + backward, 100k points) than a pure-PyTorch
    hash-table lookup of the same number of features, and collision-free. The finest
    level bounds the detail; memory is C * R^3 floats per level (256^3 x 4: 256 MiB).
    """

    def __init__(
        self,
        levels: int = 6,
        channels: int = 4,
        base_resolution: int = 16,
        finest_resolution: int = 256,
        init_scale: float = 1e-4,
    ) -> None:
        super().__init__()
        self.resolutions = grid_resolutions(levels, base_resolution, finest_resolution)
        self.channels = channels
        self.grids = nn.ParameterList(
            nn.Parameter(torch.empty(1, channels, r, r, r).uniform_(-init_scale, init_scale)) for r in self.resolutions
        )
        self.out_dim = levels * channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [N, 3] in [-1, 1] (outside is clamped to the border) -> features [N, levels * C]."""
        n = x.shape[0]
        # On CPU, 3-D grid_sample runs one thread per batch item: the points are split into
        # one batch per thread over the same (expanded, not copied) grid. Measured on 2 cores,
        # 100k points, a 128^3 x 4 grid: 185 -> 123 ms forward + backward.
        parts = torch.get_num_threads() if x.device.type == "cpu" and n >= 4096 else 1
        padded = -n % parts
        if padded:
            x = torch.cat([x, x.new_zeros(padded, 3)])
        # grid_sample's (x, y, z) index the grid's (W, H, D) axes; align_corners maps -1/+1 to the
        # centres of the first and last cells, so level r has cells of size 2 / (r - 1).
        where = x.reshape(parts, -1, 1, 1, 3).to(self.grids[0].dtype)
        features = []
        for grid in self.grids:
            sampled = F.grid_sample(
                grid.expand(parts, -1, -1, -1, -1), where, mode="bilinear", padding_mode="border", align_corners=True
            )  # [parts, C, n / parts, 1, 1]
            features.append(sampled.reshape(parts, self.channels, -1).permute(1, 0, 2).reshape(self.channels, -1))
        return torch.cat(features, 0).t()[:n]


def reference_grid_lookup(grid: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Slow explicit trilinear interpolation of one (1, C, R, R, R) grid at x [N, 3]: the
    definition GridEncoding's fast path must match (tests compare values and gradients)."""
    _, c, r, _, _ = grid.shape
    volume = grid[0]  # [C, D(z), H(y), W(x)]
    position = ((x.clamp(-1, 1) + 1) / 2) * (r - 1)  # continuous index per axis (x, y, z)
    low = position.floor().clamp(0, r - 2).long()
    frac = position - low
    out = torch.zeros(x.shape[0], c, dtype=grid.dtype)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                weight = (
                    (frac[:, 0] if dx else 1 - frac[:, 0])
                    * (frac[:, 1] if dy else 1 - frac[:, 1])
                    * (frac[:, 2] if dz else 1 - frac[:, 2])
                )
                corner = volume[:, low[:, 2] + dz, low[:, 1] + dy, low[:, 0] + dx]  # [C, N]
                out = out + weight[:, None] * corner.t()
    return out


def spherical_harmonics(d: torch.Tensor, degree: int = 4) -> torch.Tensor:
    """Real spherical harmonics of unit directions d [N, 3] up to ``degree`` bands (degree^2 values)."""
    x, y, z = d.unbind(-1)
    out = [torch.full_like(x, 0.28209479177387814)]
    if degree > 1:
        out += [-0.48860251190291987 * y, 0.48860251190291987 * z, -0.48860251190291987 * x]
    if degree > 2:
        xx, yy, zz = x * x, y * y, z * z
        out += [
            1.0925484305920792 * x * y,
            -1.0925484305920792 * y * z,
            0.94617469575755997 * zz - 0.31539156525251999,
            -1.0925484305920792 * x * z,
            0.54627421529603959 * (xx - yy),
        ]
    if degree > 3:
        out += [
            0.59004358992664352 * y * (-3.0 * xx + yy),
            2.8906114426405538 * x * y * z,
            0.45704579946446572 * y * (1.0 - 5.0 * zz),
            0.3731763325901154 * z * (5.0 * zz - 3.0),
            0.45704579946446572 * x * (1.0 - 5.0 * zz),
            1.4453057213202769 * z * (xx - yy),
            0.59004358992664352 * x * (-xx + 3.0 * yy),
        ]
    if degree > 4:
        raise ValueError("spherical harmonics are implemented up to degree 4")
    return torch.stack(out, -1)
