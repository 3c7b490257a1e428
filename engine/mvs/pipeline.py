"""Depth maps of one photo set: neighbours, PatchMatch per photo (resumable per photo),
then the cross-view filter; what the depth stage calls."""

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from ..core.camera import PinholeCamera
from .consistency import agreeing_views
from .maps import DepthMap, write_preview
from .neighbours import select_neighbours
from .patchmatch import PatchMatchOptions, Source, grey_tensor, patch_match


@dataclass
class SetInputs:
    """One set's photos as the depth stage needs them (unit frame)."""

    names: list[str]
    images: list[np.ndarray]  # [H, W, 3] uint8 working photos
    cameras: list[PinholeCamera]  # of the working photos
    points: np.ndarray  # [N, 3] sparse SfM points


@dataclass
class DepthSettings:
    max_side: int
    neighbours: int
    options: PatchMatchOptions
    max_cost: float
    min_consistent: int
    max_reprojection_px: float
    max_relative_depth: float
    seed: int


def stem(name: str) -> str:
    return Path(name).stem


def estimate_set(
    inputs: SetInputs,
    settings: DepthSettings,
    work: Path,
    device: str,
    *,
    report: Callable[[int, int, str], None],
    check: Callable[[], None],
    warn: Callable[[str, str], None],
) -> dict[str, Any]:
    """Raw PatchMatch maps in ``work/raw`` (kept across a cancel), filtered maps in
    ``work/maps``, previews in ``work/previews``; returns the set's summary."""
    cameras = [c.scaled_to_side(settings.max_side) for c in inputs.cameras]
    neighbours = select_neighbours(cameras, inputs.points, settings.neighbours)
    for folder in ("raw", "maps", "previews"):
        (work / folder).mkdir(exist_ok=True)
    greys = _Greys(inputs.images, cameras, device)
    photos: list[dict[str, Any]] = []
    total = len(inputs.names)
    for i, name in enumerate(inputs.names):
        entry: dict[str, Any] = {"name": name, "neighbours": [inputs.names[j] for j in neighbours[i]]}
        photos.append(entry)
        raw_path = work / "raw" / f"{stem(name)}.npz"
        report(i, total, f"depth of photo {i + 1} of {total} ({name})")
        if raw_path.is_file():
            continue  # finished before a cancel
        if not neighbours[i]:
            warn(
                "DEPTH_NO_NEIGHBOURS",
                f"{name} shares no sparse points with any other photo of the set: "
                "it gets no depth map (take photos that overlap it by more than half)",
            )
            continue
        started = time.monotonic()
        raw_map(name, i, neighbours[i], cameras, greys, settings, device, check).save(raw_path)
        entry["seconds"] = round(time.monotonic() - started, 2)
    report(total, total, "filtering the depth maps across photos")
    raw = {
        i: DepthMap.load(work / "raw" / f"{stem(n)}.npz")
        for i, n in enumerate(inputs.names)
        if (work / "raw" / f"{stem(n)}.npz").is_file()
    }
    for i, entry in enumerate(photos):
        check()
        if i not in raw:
            entry["map"] = None
            continue
        filtered = filtered_map(raw[i], [raw[j] for j in neighbours[i] if j in raw], settings)
        path = Path("maps") / f"{stem(filtered.name)}.npz"
        filtered.save(work / path)
        write_preview(work / "previews" / f"{stem(filtered.name)}.png", inputs.images[i], filtered)
        entry.update(
            {
                "map": str(path),
                "valid_share": round(filtered.valid_share, 4),
                "raw_share": round(raw[i].valid_share, 4),
                "size": list(raw[i].camera.size),
            }
        )
    return {"photos": photos}


class _Greys:
    """Each photo as a grey tensor at its camera's size, made once when first asked for."""

    def __init__(self, images: list[np.ndarray], cameras: list[PinholeCamera], device: str) -> None:
        self.images, self.cameras, self.device = images, cameras, device
        self.made: dict[int, torch.Tensor] = {}

    def __call__(self, i: int) -> torch.Tensor:
        if i not in self.made:
            small = cv2.resize(self.images[i], self.cameras[i].size, interpolation=cv2.INTER_AREA)
            self.made[i] = grey_tensor(small, self.device)
        return self.made[i]


def raw_map(
    name: str,
    i: int,
    neighbours: list[int],
    cameras: list[PinholeCamera],
    greys: _Greys,
    settings: DepthSettings,
    device: str,
    check: Callable[[], None],
) -> DepthMap:
    """Photo ``i``'s PatchMatch map against its neighbours: depth (NaN where the matching cost is over
    ``settings.max_cost``), normals, confidence 1 - cost."""
    ref = cameras[i]
    sources = []
    for j in neighbours:
        rotation, translation = cameras[j].relative_to(ref)
        sources.append(
            Source(
                greys(j)[None, None],
                torch.tensor(cameras[j].K, dtype=torch.float32, device=device),
                torch.tensor(rotation, dtype=torch.float32, device=device),
                torch.tensor(translation, dtype=torch.float32, device=device),
            )
        )
    with torch.inference_mode():
        planes = patch_match(
            greys(i),
            torch.tensor(ref.K, dtype=torch.float32, device=device),
            sources,
            (ref.near, ref.far),
            settings.options,
            seed=settings.seed + i,
            check=check,
        )
    cost = planes.cost.float().cpu().numpy()
    depth = planes.depth.float().cpu().numpy()
    depth[cost > settings.max_cost] = np.nan
    return DepthMap(
        name, ref, depth, planes.normal.float().cpu().numpy(), np.clip(1.0 - cost, 0.0, 1.0).astype(np.float32)
    )


def filtered_map(own: DepthMap, others: list[DepthMap], settings: DepthSettings) -> DepthMap:
    """``own`` where at least ``settings.min_consistent`` of its neighbours' maps agree (or all of them,
    when fewer), its confidence scaled by the share that agree."""
    agree = agreeing_views(
        own.camera,
        own.depth,
        [(o.camera, o.depth) for o in others],
        settings.max_reprojection_px,
        settings.max_relative_depth,
    )
    needed = max(1, min(settings.min_consistent, len(others)))
    keep = np.isfinite(own.depth) & (agree >= needed)
    depth = np.where(keep, own.depth, np.nan).astype(np.float32)
    confidence = np.where(keep, own.confidence * np.minimum(1.0, agree / max(1, len(others))), 0.0)
    return DepthMap(own.name, own.camera, depth, own.normal, confidence.astype(np.float32))
