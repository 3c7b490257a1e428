"""Training one field on one photo set: the loop, the schedule, evaluation, checkpoints.

Loss (paper Eq. 5-7, Semantic-NeRF): MSE of the coarse and of the fine render, plus
``s3im_weight`` times S3IM of the fine render, plus ``semantic_weight`` times the
soft-label cross-entropy of the coarse and fine semantic renders (elements and
damage) where the photo has labels.

With the proposal sampler (the default) there is no coarse render: MSE of the render,
``interlevel_weight`` times the proposal loss (losses.interlevel), the distortion loss in
the normalised ray coordinate, and where the depth stage measured the pixel
``depth_weight`` (decaying to ``depth_final_ratio`` of it over the run) times the
line-of-sight and expected-depth terms (losses.depth_terms).
"""

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from .. import files
from ..core import metrics, taxonomy
from .data import IGNORE, PhotoSet
from .losses import depth_terms, distortion, interlevel, s3im, soft_cross_entropy
from .model import FieldSpec, ProposalField, build_field
from .occupancy import OccupancyGrid
from .render import Rays, Sampling, render_chunked, render_rays
from .scene import Region
from .settings import TrainSettings


def field_spec(cfg: TrainSettings, region: Optional[Region] = None) -> FieldSpec:
    """The field's spec; with the proposal sampler the scene is contracted around ``region``."""
    contracted = cfg.sampler == "proposal"
    region = region or Region()
    return FieldSpec(
        kind=cfg.kind,
        levels=cfg.levels,
        channels=cfg.channels,
        finest_resolution=cfg.finest_resolution,
        hidden=cfg.hidden,
        n_elements=len(taxonomy.ELEMENTS),
        n_damages=len(taxonomy.DAMAGES),
        contracted=contracted,
        region_centre=region.centre if contracted else (0.0, 0.0, 0.0),
        region_half=region.half if contracted else (1.0, 1.0, 1.0),
        view_degree=cfg.view_degree,
    )


def sampling_of(cfg: TrainSettings) -> Sampling:
    if cfg.sampler == "proposal":
        return Sampling(0, cfg.samples, shared_field=True, mode="proposal", n_proposal=tuple(cfg.proposal_samples))
    return Sampling(cfg.n_coarse, cfg.n_fine, shared_field=cfg.kind == "grid")


@dataclass(frozen=True)
class ViewRender:
    """One photo rendered by the field, one ray per pixel, [H, W] at the render's size: colour
    (0-1), depth along the ray (unit box), opacity, the semantic log-probabilities [H, W, C]
    (None for a field without labels) and the photo at that size (uint8, ``target``)."""

    rgb: np.ndarray
    depth: np.ndarray
    opacity: np.ndarray
    target: np.ndarray
    semantic: Optional[np.ndarray] = None


@dataclass(frozen=True)
class ViewScore:
    """A held-out photo's render and its scores; ``psnr_area`` / ``psnr_full`` only when
    :meth:`Trainer.evaluate` was asked for them (``area`` and a scale under 1)."""

    view: str
    psnr: float
    ssim: float
    render: ViewRender
    psnr_area: Optional[float] = None
    psnr_full: Optional[float] = None

    def to_json(self) -> dict[str, Any]:
        row = {"view": self.view, "psnr": self.psnr, "ssim": self.ssim}
        if self.psnr_area is not None:
            row.update(psnr_area=self.psnr_area, psnr_full=self.psnr_full)
        return row


@dataclass(frozen=True)
class Evaluation:
    """The held-out photos' scores (:meth:`Trainer.evaluate`), their means NaN for no photo."""

    views: tuple[ViewScore, ...]

    @property
    def psnr(self) -> float:
        return float(np.mean([v.psnr for v in self.views])) if self.views else math.nan

    @property
    def ssim(self) -> float:
        return float(np.mean([v.ssim for v in self.views])) if self.views else math.nan

    @property
    def psnr_area(self) -> Optional[float]:
        """The mean area-averaged PSNR, None when it was not asked for."""
        return _mean_of_all([v.psnr_area for v in self.views])

    @property
    def psnr_full(self) -> Optional[float]:
        return _mean_of_all([v.psnr_full for v in self.views])


def _mean_of_all(values: list[Optional[float]]) -> Optional[float]:
    """The mean, None when there are none or one is missing."""
    if not values or any(v is None for v in values):
        return None
    return float(np.mean([v for v in values if v is not None]))


class Trainer:
    def __init__(self, data: PhotoSet, settings: TrainSettings, device: str | torch.device = "cpu") -> None:
        self.data, self.settings = data, settings
        self.device = torch.device(device)
        torch.manual_seed(settings.seed)
        self.proposal = settings.sampler == "proposal"
        spec = field_spec(settings, data.region)
        if self.proposal:  # coarse: the proposal density; fine: the field
            self.coarse = ProposalField(spec).to(self.device)
            self.fine = build_field(spec).to(self.device)
        else:
            self.coarse = build_field(spec).to(self.device)
            self.fine = self.coarse if settings.kind == "grid" else build_field(spec).to(self.device)
        self.spec = spec
        self.sampling = sampling_of(settings)
        self.generator = torch.Generator().manual_seed(settings.seed)
        self.step = 0
        self.elapsed = 0.0  # training seconds so far, across resumes
        self.skipped = 0  # steps whose loss was not finite (no update)
        params = list({id(p): p for m in (self.coarse, self.fine) for p in m.parameters()}.values())
        grid = [p for p in params if p.dim() == 5]
        other = [p for p in params if p.dim() != 5]
        groups = [{"params": other, "weight_decay": settings.weight_decay}]
        if grid:
            groups.append({"params": grid, "weight_decay": 0.0})
        optimizer = {"adam": torch.optim.Adam, "adamw": torch.optim.AdamW}.get(settings.optimizer)
        if optimizer is None:
            raise ValueError(f"unknown optimizer {settings.optimizer!r}: use adam or adamw")
        eps = 1e-15 if settings.kind == "grid" else 1e-8  # tiny eps: rarely touched grid cells still move
        # fused: one pass over each parameter instead of a dozen element-wise kernels; the dense
        # grids' Adam update was 19 % of a CPU step (bench: python -m engine.bench field)
        self.optimizer = optimizer(
            groups, lr=settings.lr, betas=(0.9, 0.99), eps=eps, fused=self.device.type in ("cpu", "cuda")
        )
        self.occupancy: Optional[OccupancyGrid] = None
        if settings.occupancy_resolution > 0 and not self.proposal:
            self.occupancy = OccupancyGrid(settings.occupancy_resolution, self.device)
            cameras = [self.data.views[i].camera for i in self.data.train_views]
            self.occupancy.seed(torch.as_tensor(self.data.points, dtype=torch.float32), cameras)
        self.autocast = settings.mixed_precision and self.device.type == "cuda" and torch.cuda.is_bf16_supported()

    # -- training ---------------------------------------------------------------------------------

    def learning_rate(self, progress: float) -> float:
        """Exponential decay from lr to lr * lr_final_ratio over the run (NeRF's schedule), with a
        short warm-up for the grid field."""
        s = self.settings
        ramp = max(1, min(50, s.steps // 20))
        warmup = min(1.0, (self.step + 1) / ramp) if s.kind == "grid" else 1.0
        return s.lr * warmup * s.lr_final_ratio ** min(1.0, progress)

    def train_step(self, progress: Optional[float] = None) -> dict[str, float]:
        """One optimisation step on a batch of rays; returns each loss term's value and the step's figures."""
        s = self.settings
        started = time.monotonic()
        fraction = self.step / max(1, s.steps) if progress is None else progress
        for group in self.optimizer.param_groups:
            group["lr"] = self.learning_rate(fraction)
        batch = self.data.sample(s.batch_rays, self.generator)
        semantic = self.data.has_labels and s.semantic_weight > 0
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=self.autocast):
            guide = None
            if self.proposal and s.depth_guided and batch.depth is not None:
                guide = batch.depth.to(self.device)
            out = render_rays(
                self.coarse,
                self.fine,
                batch.rays.to(self.device),
                self.sampling,
                occupied=self.occupancy,
                jitter=True,
                semantic=semantic,
                guide=guide,
                band=s.depth_margin / 2,
            )
        losses = self.loss_terms(out, batch, fraction, semantic)
        loss = sum(weight * term for weight, term in losses.values())
        self.optimizer.zero_grad(set_to_none=True)
        if torch.isfinite(loss):
            loss.backward()
            self.optimizer.step()
        else:  # a batch that overflowed: its gradient would turn every weight into NaN
            self.skipped += 1
        self.step += 1
        terms = {name: float(term.detach()) for name, (_, term) in losses.items()}
        if self.occupancy is not None and self.step >= s.occupancy_warmup and self.step % s.occupancy_every == 0:
            terms["occupied"] = self.occupancy.update(self._density)
        self.elapsed += time.monotonic() - started
        terms.update(
            loss=float(loss.detach()),
            psnr=metrics.psnr(terms["mse_fine"]),
            samples_per_ray=float(out["samples"]["per_ray"]),
        )
        if "proposal_per_ray" in out["samples"]:
            terms["proposal_samples"] = float(out["samples"]["proposal_per_ray"])
        return terms

    def loss_terms(
        self, out: dict[str, Any], batch: Any, fraction: float, semantic: bool
    ) -> dict[str, tuple[float, torch.Tensor]]:
        """The objective as named terms, each with its weight; the loss is their weighted sum (as
        nerfstudio's ``get_loss_dict``). The photometric MSE of the fine rendering and, with a coarse
        network, of the coarse one (Eq. 5); with proposal sampling the interlevel bound and the depth
        maps' supervision; distortion; S3IM (Eq. 6-7); the semantic cross-entropy."""
        s = self.settings
        target = batch.rgb.to(self.device)
        coarse, fine = out["coarse"], out["fine"]
        terms = {"mse_fine": (1.0, F.mse_loss(fine["rgb"].float(), target))}
        if self.proposal:
            terms.update(self._proposal_terms(out, batch, fraction))
        else:
            terms["mse_coarse"] = (1.0, F.mse_loss(coarse["rgb"].float(), target))
            if s.distortion_weight > 0:
                terms["distortion"] = (s.distortion_weight, distortion(fine["weights"], out["t"], out["far"]))
        if s.s3im_weight > 0:
            terms["s3im"] = (
                s.s3im_weight,
                s3im(
                    fine["rgb"].float(),
                    target,
                    kernel=s.s3im_kernel,
                    stride=s.s3im_stride,
                    repeats=s.s3im_repeats,
                    patch_height=s.s3im_patch_height,
                    generator=self.generator,
                ),
            )
        if semantic:
            term = self._semantic_loss(fine, batch)
            if not self.proposal:
                term = term + self._semantic_loss(coarse, batch)
            terms["semantic"] = (s.semantic_weight, term)
        return terms

    def _proposal_terms(self, out: dict[str, Any], batch: Any, fraction: float) -> dict[str, tuple[float, Any]]:
        """Proposal sampling's terms: the interlevel bound (mip-NeRF 360), distortion in the normalised
        ray coordinate (the far shell's long steps stay short), and the depth maps' free-space and depth
        terms, their weight decaying to ``depth_final_ratio`` over training."""
        s, fine = self.settings, out["fine"]
        terms: dict[str, tuple[float, Any]] = {
            "interlevel": (
                s.interlevel_weight,
                sum(interlevel(out["s"], fine["weights"], edges, weights) for edges, weights in out["proposals"]),
            )
        }
        if s.distortion_weight > 0:
            terms["distortion"] = (s.distortion_weight, distortion(fine["weights"], out["s"][:, :-1], out["s"][:, -1]))
        if batch.depth is not None and s.depth_weight > 0:
            depth = depth_terms(
                fine["weights"],
                out["t"],
                out["t_edges"][:, 1:],
                batch.depth.to(self.device),
                batch.depth_confidence.to(self.device),
                s.depth_margin,
            )
            weight = s.depth_weight * s.depth_final_ratio ** min(1.0, fraction)
            terms.update(depth_free=(weight, depth["free"]), depth_error=(weight, depth["depth"]))
        return terms

    def _density(self, x: torch.Tensor) -> torch.Tensor:
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=self.autocast):
            return self.fine.density(x)

    def _semantic_loss(self, render: dict[str, torch.Tensor], batch: Any) -> torch.Tensor:
        logits = render["semantic"].float()
        n_el = len(taxonomy.ELEMENTS)
        total = logits.new_zeros(())
        if batch.soft is not None:  # the segmentation's probabilities as soft targets
            soft = batch.soft.to(self.device)
            valid = torch.isfinite(soft).all(-1)
            soft = torch.nan_to_num(soft)
            return soft_cross_entropy(logits[:, :n_el], soft[:, :n_el], valid) + soft_cross_entropy(
                logits[:, n_el:], soft[:, n_el:], valid
            )
        for labels, part, count in (
            (batch.element, logits[:, :n_el], n_el),
            (batch.damage, logits[:, n_el:], len(taxonomy.DAMAGES)),
        ):
            if labels is None:
                continue
            labels = labels.to(self.device)
            valid = labels != IGNORE
            target = F.one_hot(labels.clamp(max=count - 1), count).float()
            total = total + soft_cross_entropy(part, target, valid)
        return total

    # -- rendering and evaluation -----------------------------------------------------------------

    def render(self, rays: Rays, chunk: int = 8192) -> dict[str, torch.Tensor]:
        was = self.coarse.training
        self.coarse.eval()
        self.fine.eval()
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=self.autocast):
            out = render_chunked(
                self.coarse,
                self.fine,
                rays.to(self.device),
                self.sampling,
                occupied=self.occupancy,
                chunk=chunk,
                semantic=True,
            )
        self.coarse.train(was)
        self.fine.train(was)
        return {k: v.cpu() for k, v in out.items()}

    def render_view(self, index: int, scale: float = 1.0) -> ViewRender:
        rays, (w, h), image = self.data.image_rays(index, scale)
        out = self.render(rays)
        return ViewRender(
            rgb=out["rgb"].reshape(h, w, 3).clamp(0, 1).numpy(),
            depth=out["depth"].reshape(h, w).numpy(),
            opacity=out["opacity"].reshape(h, w).numpy(),
            target=image,
            semantic=out["semantic"].reshape(h, w, -1).numpy() if "semantic" in out else None,
        )

    def evaluate(self, views: Optional[list[int]] = None, scale: float = 1.0, area: bool = False) -> Evaluation:
        """PSNR and SSIM of the held-out views (or ``views``) rendered at ``scale`` of their size,
        one ray per pixel. The photo at that size is an area average of its pixels (INTER_AREA),
        the render a point sample at each pixel's centre: on textured surfaces the two differ
        even for a perfect field. With ``area`` (and ``scale`` < 1) each view is also rendered at
        full size and area-averaged the same way: ``psnr_area`` compares like with like, and
        ``psnr_full`` is the full-size render against the photo."""
        views = self.data.eval_views if views is None else views
        rows = []
        for index in views:
            r = self.render_view(index, scale)
            truth = r.target.astype(np.float32) / 255.0
            area_psnr, full_psnr = self.full_size_psnr(index, truth) if area and scale < 1.0 else (None, None)
            psnr, ssim = metrics.psnr_of(r.rgb, truth), metrics.ssim(r.rgb, truth)
            rows.append(ViewScore(self.data.views[index].name, psnr, ssim, r, area_psnr, full_psnr))
        return Evaluation(tuple(rows))

    def full_size_psnr(self, index: int, truth: np.ndarray) -> tuple[float, float]:
        """View ``index`` rendered at full size: (PSNR area-averaged to ``truth``'s size (0-1 RGB),
        PSNR at full size against the photo, NeRF's usual protocol)."""
        full = self.render_view(index, 1.0)
        rgb = full.rgb.astype(np.float32)
        height, width = truth.shape[:2]
        pred = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)
        photo = full.target.astype(np.float32) / 255.0
        return metrics.psnr_of(pred, truth), metrics.psnr_of(rgb, photo)

    # -- checkpoints ------------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        state = {
            "step": self.step,
            "elapsed": self.elapsed,
            "coarse": self.coarse.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "torch_rng": torch.get_rng_state(),
        }
        if self.fine is not self.coarse:
            state["fine"] = self.fine.state_dict()
        if self.occupancy is not None:
            state["occupancy"] = self.occupancy.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.step, self.elapsed = int(state["step"]), float(state["elapsed"])
        self.coarse.load_state_dict(state["coarse"])
        if "fine" in state:
            self.fine.load_state_dict(state["fine"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        if self.occupancy is not None and "occupancy" in state:
            self.occupancy.load_state_dict(state["occupancy"])

    def save_checkpoint(self, path: Path) -> None:
        with files.atomic_file(path) as stream:
            torch.save(self.state_dict(), stream)

    def load_checkpoint(self, path: Path) -> None:
        self.load_state_dict(torch.load(path, map_location=self.device, weights_only=True))
