"""A field saved by the ``field`` stage, rebuilt for queries in the unit box."""

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from ..field.model import FieldSpec, ProposalField, build_field
from ..field.occupancy import OccupancyGrid
from ..field.render import Rays, Sampling, render_rays


@dataclass(frozen=True)
class FieldSample:
    """What the field says at N points: colour [N, 3] (seen along the query's directions) and the
    semantic probabilities, element [N, n_elements] and damage [N, n_damages]."""

    rgb: np.ndarray
    element: np.ndarray
    damage: np.ndarray

    @classmethod
    def mean(cls, samples: "list[FieldSample]") -> "FieldSample":
        """The point-wise mean of samples at the same N points."""
        return cls(*(np.mean([getattr(s, f) for s in samples], 0) for f in ("rgb", "element", "damage")))

    @classmethod
    def concatenate(cls, samples: "list[FieldSample]") -> "FieldSample":
        """Samples of consecutive point ranges, as one."""
        return cls(*(np.concatenate([getattr(s, f) for s in samples]) for f in ("rgb", "element", "damage")))


@dataclass
class SavedField:
    field: torch.nn.Module  # the fine field (the one renders end with)
    coarse: torch.nn.Module  # the coarse field (the same module for the grid field; the proposal density)
    occupancy: Optional[OccupancyGrid]
    scene_from_unit: np.ndarray  # [4, 4]
    sampling: Sampling
    device: torch.device

    @property
    def unit_length(self) -> float:
        """Scene units per unit-box length."""
        return float(np.cbrt(np.linalg.det(self.scene_from_unit[:3, :3])))

    @torch.no_grad()
    def depth(self, rays: Rays, chunk: int = 8192) -> tuple[np.ndarray, np.ndarray]:
        """(median depth along each ray, where its accumulated weight reaches half of its
        opacity; opacity) for ``rays`` in the unit box: the surface the renders show."""
        depths, opacities = [], []
        for start in range(0, len(rays), chunk):
            part = rays.slice(start, start + chunk).to(self.device)
            out = render_rays(
                self.coarse, self.field, part, self.sampling, occupied=self.occupancy, jitter=False, semantic=False
            )
            weights, t = out["fine"]["weights"], out["t"]
            cumulative = torch.cumsum(weights, -1)
            index = (cumulative < 0.5 * cumulative[:, -1:]).sum(-1).clamp(max=t.shape[1] - 1)
            depths.append(t.gather(1, index[:, None])[:, 0].float().cpu())
            opacities.append(out["fine"]["opacity"].float().cpu())
        return torch.cat(depths).numpy(), torch.cat(opacities).numpy()

    @torch.no_grad()
    def density(self, points: np.ndarray, chunk: int = 262144) -> np.ndarray:
        """sigma [N] (per unit-box length) at unit-box points [N, 3]."""
        out = np.empty(len(points), np.float32)
        for start in range(0, len(points), chunk):
            x = torch.as_tensor(points[start : start + chunk], dtype=torch.float32, device=self.device)
            out[start : start + chunk] = self.field.density(x).float().cpu().numpy()
        return out

    @torch.no_grad()
    def query(self, points: np.ndarray, directions: np.ndarray, chunk: int = 131072) -> FieldSample:
        """The field's colour at ``points`` seen along ``directions``, and its semantic probabilities."""
        spec: FieldSpec = self.field.spec
        rgb = np.empty((len(points), 3), np.float32)
        element = np.empty((len(points), spec.n_elements), np.float32)
        damage = np.empty((len(points), spec.n_damages), np.float32)
        for start in range(0, len(points), chunk):
            x = torch.as_tensor(points[start : start + chunk], dtype=torch.float32, device=self.device)
            d = torch.as_tensor(directions[start : start + chunk], dtype=torch.float32, device=self.device)
            out = self.field(x, torch.nn.functional.normalize(d, dim=-1), True)
            rgb[start : start + chunk] = out["rgb"].float().cpu().numpy()
            if "semantic" in out:
                logits = out["semantic"].float()
                element[start : start + chunk] = torch.softmax(logits[:, : spec.n_elements], -1).cpu().numpy()
                damage[start : start + chunk] = torch.softmax(logits[:, spec.n_elements :], -1).cpu().numpy()
            else:
                element[start : start + chunk] = 1.0 / spec.n_elements
                damage[start : start + chunk] = 1.0 / spec.n_damages
        return FieldSample(rgb, element, damage)


def load_field(path: Path, device: str = "cpu") -> SavedField:
    """The field in ``field.pt``; ValueError naming the file when it is not one."""
    try:
        state = torch.load(path, map_location=device, weights_only=True)
        spec = FieldSpec(**state["spec"])
        fields = state["fields"]
        proposal = bool(state.get("proposal", False))
        coarse = (ProposalField(spec) if proposal else build_field(spec)).to(device)
        coarse.load_state_dict(fields["coarse"])
        field = coarse
        if "fine" in fields:
            field = build_field(spec).to(device)
            field.load_state_dict(fields["fine"])
        sampling = Sampling(
            int(state["n_coarse"]),
            int(state["n_fine"]),
            shared_field="fine" not in fields,
            mode=str(state.get("sampler", "occupancy")),
            n_proposal=tuple(int(v) for v in state.get("n_proposal", [64])),
        )
    except (OSError, RuntimeError, KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path} is not a field saved by the field stage ({exc})") from None
    coarse.eval()
    field.eval()
    occupancy = None
    if state.get("occupancy") is not None:
        grid = state["occupancy"]
        occupancy = OccupancyGrid(int(grid["density"].shape[0]), device)
        occupancy.load_state_dict(grid)
    return SavedField(
        field, coarse, occupancy, np.asarray(state["scene_from_unit"], float), sampling, torch.device(device)
    )
