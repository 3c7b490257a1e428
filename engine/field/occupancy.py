"""Empty-space skipping: a coarse grid over the unit box saying where the field has mass.

Seeded before training from what the photos tell: cells no training camera sees
(outside every view frustum's near-far range) are empty from the start, and cells
around the sparse SfM points are kept occupied for good, so surfaces the SfM saw can
never be pruned away. During training the grid is refreshed from the field: each
cell keeps a decaying maximum of the density sampled at a random point inside it,
and a cell is occupied when that density would make a sample step of one cell width
more than ``alpha_threshold`` opaque.
"""

import math

import torch

from ..core.camera import PinholeCamera


class OccupancyGrid:
    def __init__(
        self,
        resolution: int = 64,
        device: torch.device | str = "cpu",
        decay: float = 0.95,
        alpha_threshold: float = 0.01,
    ) -> None:
        self.resolution = resolution
        self.device = torch.device(device)
        self.decay = decay
        cell = 2.0 / resolution
        self.density_threshold = -math.log(1.0 - alpha_threshold) / cell
        shape = (resolution,) * 3
        self.density = torch.full(shape, float("inf"), device=self.device)  # unknown: occupied
        self.visible = torch.ones(shape, dtype=torch.bool, device=self.device)
        self.forced = torch.zeros(shape, dtype=torch.bool, device=self.device)
        self.mask = torch.ones(shape, dtype=torch.bool, device=self.device)
        self._centres: torch.Tensor | None = None

    def cell_index(self, points: torch.Tensor) -> torch.Tensor:
        """Integer (x, y, z) cell of points [N, 3] in [-1, 1]^3 (clamped)."""
        return ((points + 1.0) * (self.resolution / 2.0)).long().clamp(0, self.resolution - 1)

    def cell_centres(self) -> torch.Tensor:
        """Centres of all cells [R^3, 3], in the order of ``density.reshape(-1)`` (made once)."""
        if self._centres is not None:
            return self._centres
        r = self.resolution
        axis = (torch.arange(r, device=self.device, dtype=torch.float32) + 0.5) * (2.0 / r) - 1.0
        x, y, z = torch.meshgrid(axis, axis, axis, indexing="ij")
        self._centres = torch.stack([x, y, z], -1).reshape(-1, 3)
        return self._centres

    def __call__(self, points: torch.Tensor) -> torch.Tensor:
        """Occupied? bool [N] for points [N, 3]."""
        i = self.cell_index(points.detach())
        return self.mask[i[:, 0], i[:, 1], i[:, 2]]

    def seed(self, points: torch.Tensor, cameras: list[PinholeCamera], dilation: int = 2) -> None:
        """Mark cells no camera sees as empty; keep cells within ``dilation`` cells of ``points`` occupied.

        ``cameras``: the training photos' cameras in the unit frame (near and far: z-depths).
        """
        centres = self.cell_centres()
        seen = torch.zeros(len(centres), dtype=torch.bool, device=self.device)
        margin = 2.0 / self.resolution * math.sqrt(3) / 2  # half a cell diagonal: a cell partly in view counts
        for camera in cameras:
            uv, z = camera.project_torch(centres, min_depth=1e-6)
            pad = margin * float(camera.K[0, 0]) / z.clamp(min=1e-6)
            u, v = uv[:, 0], uv[:, 1]
            seen |= (
                (z > -margin)
                & (u > -pad)
                & (u < camera.width + pad)
                & (v > -pad)
                & (v < camera.height + pad)
                & (z > camera.near - margin)
                & (z < camera.far + margin)
            )
        self.visible = seen.reshape(self.density.shape)
        if len(points):
            i = self.cell_index(points.to(self.device))
            forced = torch.zeros_like(self.forced)
            forced[i[:, 0], i[:, 1], i[:, 2]] = True
            if dilation > 0:
                kernel = 2 * dilation + 1
                forced = torch.nn.functional.max_pool3d(forced[None, None].float(), kernel, 1, dilation)[0, 0] > 0
            self.forced = forced & self.visible
        self._refresh_mask()

    @torch.no_grad()
    def update(self, density_fn, chunk: int = 131072) -> float:
        """Refresh from the field's density; returns the occupied share of the box."""
        r = self.resolution
        centres = self.cell_centres()
        jitter = (torch.rand_like(centres) - 0.5) * (2.0 / r)
        values = torch.empty(len(centres), device=self.device)
        candidates = self.visible.reshape(-1)
        values.zero_()
        index = candidates.nonzero().squeeze(1)
        for start in range(0, len(index), chunk):
            part = index[start : start + chunk]
            values[part] = density_fn(centres[part] + jitter[part]).float()
        previous = torch.where(torch.isinf(self.density), torch.zeros_like(self.density), self.density)
        self.density = torch.maximum(previous * self.decay, values.reshape(self.density.shape))
        self._refresh_mask()
        return self.occupied_share()

    def _refresh_mask(self) -> None:
        self.mask = self.visible & ((self.density > self.density_threshold) | self.forced)

    def occupied_share(self) -> float:
        return float(self.mask.float().mean())

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"density": self.density.cpu(), "visible": self.visible.cpu(), "forced": self.forced.cpu()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.density = state["density"].to(self.device)
        self.visible = state["visible"].to(self.device)
        self.forced = state["forced"].to(self.device)
        self._refresh_mask()
