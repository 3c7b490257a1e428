"""Depth maps of one photo set: neighbours, PatchMatch per photo (resumable per photo),
then the cross-view filter; what the depth stage calls."""

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from ..core.camera import PinholeCamera
from ..records import DepthPhoto
from ..tasks import InProcess, TaskRunner
from .consistency import agreeing_views
from .maps import DepthMap, write_preview
from .neighbours import select_neighbours
from .patchmatch import PatchMatchOptions, PlaneMap, Prior, Source, grey_tensor, patch_match, refine
from .prior import PlanarPrior, PriorOptions, planar_prior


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
    prior: PriorOptions | None = None  # None: no planar-prior pass
    prior_iterations: int = 2
    geometric_weight: float = 0.0  # the planar-prior pass' geometric consistency with the first pass' maps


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
    pool: TaskRunner | None = None,
) -> list[DepthPhoto]:
    """Raw PatchMatch maps in ``work/raw`` (kept across a cancel), the second pass' maps (planar
    priors and geometric consistency; ``settings.prior`` None: none) in ``work/prior`` (likewise),
    filtered maps in ``work/maps``, previews in ``work/previews``; returns each photo's record.
    Each photo of a pass is a task of ``pool`` (engine/tasks.py; None: in this process)."""
    pool = pool or InProcess()
    cameras = [c.scaled_to_side(settings.max_side) for c in inputs.cameras]
    neighbours = select_neighbours(cameras, inputs.points, settings.neighbours)
    for folder in ("raw", "prior", "maps", "previews"):
        (work / folder).mkdir(exist_ok=True)
    greys = _Greys(inputs.images, cameras, pool)
    photos = [PhotoTask.of(i, inputs.names, cameras, neighbours, settings, device) for i in range(len(cameras))]
    steps = len(inputs.names) * (2 if settings.prior is not None else 1)
    seconds = first_pass(photos, neighbours, greys, work, pool, steps, report, check, warn)
    raw = _load_maps(work / "raw", inputs.names)
    first = {i: filtered_map(raw[i], [raw[j] for j in neighbours[i] if j in raw], settings) for i in raw}
    second: dict[int, tuple[float, float]] = {}
    if settings.prior is not None:
        second = second_pass(photos, raw, first, neighbours, greys, work, pool, report, check)
        raw = _load_maps(work / "prior", inputs.names)
    report(steps, steps, "filtering the depth maps across photos")
    records = []
    for i, name in enumerate(inputs.names):
        check()
        seen_with = tuple(inputs.names[j] for j in neighbours[i])
        if i not in raw:
            records.append(DepthPhoto(name, None, seen_with, seconds=seconds.get(i)))
            continue
        filtered = filtered_map(raw[i], [raw[j] for j in neighbours[i] if j in raw], settings)
        path = Path("maps") / f"{stem(filtered.name)}.npz"
        filtered.save(work / path)
        write_preview(work / "previews" / f"{stem(filtered.name)}.png", inputs.images[i], filtered)
        prior_seconds, prior_share = second.get(i, (None, None))
        records.append(
            DepthPhoto(
                name,
                str(path),
                seen_with,
                valid_share=round(filtered.valid_share, 4),
                raw_share=round(raw[i].valid_share, 4),
                first_pass_share=round(first[i].valid_share, 4),
                size=raw[i].camera.size,
                seconds=seconds.get(i),
                prior_seconds=prior_seconds,
                prior_share=prior_share,
            )
        )
    return records


@dataclass(frozen=True)
class PhotoTask:
    """What one photo's task needs besides the shared images and maps (it travels to a worker)."""

    name: str
    index: int
    camera: PinholeCamera
    neighbours: tuple[PinholeCamera, ...]  # the cameras of its neighbours, in the order their images come
    settings: DepthSettings
    device: str

    @classmethod
    def of(
        cls,
        i: int,
        names: list[str],
        cameras: list[PinholeCamera],
        neighbours: list[list[int]],
        settings: DepthSettings,
        device: str,
    ) -> "PhotoTask":
        return cls(names[i], i, cameras[i], tuple(cameras[j] for j in neighbours[i]), settings, device)


def first_pass(
    photos: list[PhotoTask],
    neighbours: list[list[int]],
    greys: "_Greys",
    work: Path,
    pool: TaskRunner,
    steps: int,
    report: Callable[[int, int, str], None],
    check: Callable[[], None],
    warn: Callable[[str, str], None],
) -> dict[int, float]:
    """Every photo's PatchMatch map (:func:`raw_map`) in ``work/raw`` (kept across a cancel: a resumed
    run goes on at the next photo without one); the seconds of those made now, by photo."""
    total, seconds, tasks = len(photos), {}, []
    for photo in photos:
        if (work / "raw" / f"{stem(photo.name)}.npz").is_file():
            continue  # finished before a cancel
        if not neighbours[photo.index]:
            warn(
                "DEPTH_NO_NEIGHBOURS",
                f"{photo.name} shares no sparse points with any other photo of the set: "
                "it gets no depth map (take photos that overlap it by more than half)",
            )
            continue
        tasks.append((photo.index, (photo, greys(photo.index), *(greys(j) for j in neighbours[photo.index]))))
    made = total - len(tasks)
    report(made, steps, f"depth of {total} photos ({pool.describe()})")

    def commit(i: int, result: tuple[DepthMap, float]) -> None:
        nonlocal made
        depth_map, seconds[i] = result
        depth_map.save(work / "raw" / f"{stem(photos[i].name)}.npz")
        made += 1
        report(made, steps, f"depth of photo {made} of {total} ({photos[i].name} done)")

    pool.run(raw_map_task, tasks, commit, check)
    return seconds


def second_pass(
    photos: list[PhotoTask],
    raw: dict[int, DepthMap],
    first: dict[int, DepthMap],
    neighbours: list[list[int]],
    greys: "_Greys",
    work: Path,
    pool: TaskRunner,
    report: Callable[[int, int, str], None],
    check: Callable[[], None],
) -> dict[int, tuple[float, float]]:
    """Every photo's second-pass map (:func:`prior_map`) in ``work/prior`` (kept across a cancel: a
    resumed run goes on at the next photo without one); (seconds, prior share) of those made now."""
    total, made = len(photos), {}
    shared: dict[int, Any] = {}
    tasks = []
    for photo in photos:
        i = photo.index
        if i not in first or (work / "prior" / f"{stem(photo.name)}.npz").is_file():
            continue
        others = [j for j in neighbours[i] if j in raw]
        maps = [shared.setdefault(j, pool.share(raw[j])) for j in others]
        task = dataclasses.replace(photo, neighbours=tuple(photos[j].camera for j in others))
        tasks.append((i, (task, first[i], raw[i], greys(i), *(greys(j) for j in others), *maps)))
    count = total - len(tasks)
    report(total + count, 2 * total, f"planar priors of {total} photos ({pool.describe()})")

    def commit(i: int, result: tuple[DepthMap, float, float]) -> None:
        nonlocal count
        depth_map, share, seconds = result
        depth_map.save(work / "prior" / f"{stem(photos[i].name)}.npz")
        made[i] = (seconds, round(share, 4))
        count += 1
        report(total + count, 2 * total, f"planar priors, photo {count} of {total} ({photos[i].name} done)")

    pool.run(prior_map_task, tasks, commit, check)
    return made


def _load_maps(folder: Path, names: list[str]) -> dict[int, DepthMap]:
    return {
        i: DepthMap.load(folder / f"{stem(n)}.npz")
        for i, n in enumerate(names)
        if (folder / f"{stem(n)}.npz").is_file()
    }


class _Greys:
    """Each photo as a grey image [H, W] float32 in [0, 1] at its camera's size, made once when first
    asked for and shared with the pool's tasks (a handle on Ray)."""

    def __init__(self, images: list[np.ndarray], cameras: list[PinholeCamera], pool: TaskRunner) -> None:
        self.images, self.cameras, self.pool = images, cameras, pool
        self.made: dict[int, Any] = {}

    def __call__(self, i: int) -> Any:
        if i not in self.made:
            small = cv2.resize(self.images[i], self.cameras[i].size, interpolation=cv2.INTER_AREA)
            self.made[i] = self.pool.share(grey_tensor(small).numpy())
        return self.made[i]


def raw_map_task(
    photo: PhotoTask, grey: np.ndarray, *neighbour_greys: np.ndarray, check: Callable[[], None]
) -> tuple[DepthMap, float]:
    """A photo's first-pass map (:func:`raw_map`) and the seconds it took: one task of the pool."""
    started = time.monotonic()
    sources = _sources(photo, neighbour_greys)
    depth_map = raw_map(photo, _tensor(grey, photo.device), sources, check)
    return depth_map, round(time.monotonic() - started, 2)


def prior_map_task(
    photo: PhotoTask, first: DepthMap, raw: DepthMap, grey: np.ndarray, *shared: Any, check: Callable[[], None]
) -> tuple[DepthMap, float, float]:
    """A photo's second-pass map (:func:`prior_map`), its prior share and the seconds it took: one task
    of the pool; ``shared`` is its neighbours' grey images, then their first-pass maps."""
    started = time.monotonic()
    count = len(photo.neighbours)
    sources = _sources(photo, shared[:count])
    depth_map, share = prior_map(photo, first, raw, list(shared[count:]), _tensor(grey, photo.device), sources, check)
    return depth_map, share, round(time.monotonic() - started, 2)


def _tensor(values: np.ndarray, device: str) -> torch.Tensor:
    return torch.as_tensor(np.ascontiguousarray(values), dtype=torch.float32, device=device)


def raw_map(photo: PhotoTask, grey: torch.Tensor, sources: list[Source], check: Callable[[], None]) -> DepthMap:
    """A photo's PatchMatch map against its neighbours ``sources``: depth (NaN where the matching cost
    is over ``settings.max_cost``), normals, confidence 1 - cost."""
    ref, settings, device = photo.camera, photo.settings, photo.device
    with torch.inference_mode():
        planes = patch_match(
            grey,
            torch.tensor(ref.K, dtype=torch.float32, device=device),
            sources,
            (ref.near, ref.far),
            settings.options,
            seed=settings.seed + photo.index,
            check=check,
        )
    cost = planes.cost.float().cpu().numpy()
    depth = planes.depth.float().cpu().numpy()
    depth[cost > settings.max_cost] = np.nan
    return DepthMap(
        photo.name, ref, depth, planes.normal.float().cpu().numpy(), np.clip(1.0 - cost, 0.0, 1.0).astype(np.float32)
    )


def prior_map(
    photo: PhotoTask,
    first: DepthMap,
    raw: DepthMap,
    others: list[DepthMap],
    grey: torch.Tensor,
    sources: list[Source],
    check: Callable[[], None],
) -> tuple[DepthMap, float]:
    """A photo's map from the second pass (planar priors, engine/mvs/prior.py, and geometric
    consistency with its neighbours' first-pass maps ``others``, those of ``sources``), and the share of
    its pixels that had a prior. It starts from the filtered first-pass map ``first``; where that has no
    depth, from the prior's plane, else from the unfiltered ``raw``. A depth is kept where its cost is
    within ``settings.max_cost``, or within the prior's looser ``max_cost`` where it agrees with its
    prior (a weakly textured pixel whose plane its reliable surroundings span)."""
    ref, settings, device = photo.camera, photo.settings, photo.device
    options = settings.prior
    assert options is not None
    if options.weight > 0:
        prior = planar_prior(ref, first.depth, first.confidence, options)
    else:  # geometric consistency alone
        prior = PlanarPrior(np.full(first.depth.shape, np.nan, np.float32), np.zeros(first.normal.shape, np.float32))
    for source, other in zip(sources, others, strict=True):
        source.depth = _tensor(np.nan_to_num(other.depth, nan=0.0), device)[None, None]
    h, w = first.depth.shape
    start, active = (_tensor(values, device) for values in _start(first, raw, prior))
    start = PlaneMap(start[..., 0], start[..., 1:4], start[..., 4])
    active = active > 0
    sigmas = (options.depth_sigma, math.radians(options.angle_sigma_deg))
    towards = Prior(
        _tensor(prior.depth.reshape(-1), device), _tensor(prior.normal.reshape(-1, 3), device), options.weight, *sigmas
    )
    with torch.inference_mode():
        planes = refine(
            grey,
            torch.tensor(ref.K, dtype=torch.float32, device=device),
            sources,
            (ref.near, ref.far),
            dataclasses.replace(settings.options, geometric_weight=settings.geometric_weight),
            start,
            towards,
            settings.prior_iterations,
            active,
            seed=settings.seed + photo.index,
            check=check,
        )
        index = torch.arange(h * w, device=device)
        agreement = towards.agreement(index, planes.depth.reshape(-1, 1), planes.normal.reshape(-1, 1, 3))
    cost = planes.cost.float().cpu().numpy()
    agrees = agreement.reshape(h, w).float().cpu().numpy() >= 0.5
    keep = (cost <= settings.max_cost) | (agrees & (cost <= options.max_cost))
    depth = np.where(keep, planes.depth.float().cpu().numpy(), np.nan).astype(np.float32)
    confidence = np.clip(1.0 - cost, 0.0, 1.0).astype(np.float32)
    return DepthMap(first.name, ref, depth, planes.normal.float().cpu().numpy(), confidence), prior.share


def _start(first: DepthMap, raw: DepthMap, prior: PlanarPrior) -> tuple[np.ndarray, np.ndarray]:
    """The second pass' start, [H, W, 5] (depth, normal, cost), and the pixels it moves (flat [HW], 1):
    the filtered first pass where it kept a depth (settled: its photo cost stays its own); elsewhere
    the prior's plane, else the unfiltered first pass' (or NaN: a random plane)."""
    kept = np.isfinite(first.depth)
    depth = np.where(kept, first.depth, np.where(prior.valid, prior.depth, raw.depth))
    normal = np.where(kept[..., None], first.normal, np.where(prior.valid[..., None], prior.normal, raw.normal))
    cost = np.where(kept, 1.0 - raw.confidence, 0.0)
    return np.concatenate([depth[..., None], normal, cost[..., None]], -1), (~kept).reshape(-1).astype(np.float32)


def _sources(photo: PhotoTask, greys: Sequence[np.ndarray]) -> list[Source]:
    """The photo's neighbours as the matcher sees them: their grey images and poses relative to it."""
    sources = []
    for camera, grey in zip(photo.neighbours, greys, strict=True):
        rotation, translation = camera.relative_to(photo.camera)
        sources.append(
            Source(
                _tensor(grey, photo.device)[None, None],
                torch.tensor(camera.K, dtype=torch.float32, device=photo.device),
                torch.tensor(rotation, dtype=torch.float32, device=photo.device),
                torch.tensor(translation, dtype=torch.float32, device=photo.device),
            )
        )
    return sources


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
