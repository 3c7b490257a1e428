"""One photo set as the field sees it: views (photo, pinhole camera, near/far) in the
unit box, optional label masks, and random ray batches across all training photos."""

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import cv2
import numpy as np
import pycolmap
import torch

from .. import files
from ..cancel import restore_signal_handlers
from ..core.camera import PinholeCamera, pixel_centres
from ..records import SPARSE_POINTS, CameraRecord, SfmCameras
from ..sfm.outputs import read_points_ply
from .render import Rays
from .scene import Region, region_of_points

restore_signal_handlers()  # importing pycolmap hands SIGTERM to glog (see engine/sfm/colmap.py)

IGNORE = 255  # label value of pixels without a label


@dataclass
class View:
    """A photo of the set and its camera in the unit frame (at the photo's size; near and
    far are the z-depth range of its content in unit-frame lengths)."""

    name: str
    image: np.ndarray  # [H, W, 3] uint8
    camera: PinholeCamera
    element: Optional[np.ndarray] = None  # [H, W] uint8 taxonomy ids, IGNORE where unknown
    damage: Optional[np.ndarray] = None

    @property
    def size(self) -> tuple[int, int]:
        return self.image.shape[1], self.image.shape[0]


def camera_rays(camera: PinholeCamera, u: np.ndarray, v: np.ndarray) -> Rays:
    """Rays through pixel centres (u + 0.5, v + 0.5) of ``camera``, with its near/far
    z-depths turned into distances along each ray."""
    d = camera.pixel_directions(pixel_centres(u, v))
    # near/far are z-depths; along a unit direction the distance is z * |(x, y, 1)|.
    length = np.linalg.norm(d, axis=1)
    directions = (d / length[:, None]) @ camera.R  # R^T d for row vectors
    origins = np.repeat(np.asarray(camera.center, dtype=float)[None], len(directions), 0)
    return Rays(
        torch.as_tensor(origins, dtype=torch.float32),
        torch.as_tensor(directions, dtype=torch.float32),
        torch.as_tensor(camera.near * length, dtype=torch.float32),
        torch.as_tensor(camera.far * length, dtype=torch.float32),
    )


def scaled_size(view: View, scale: float) -> tuple[int, int]:
    """(width, height) of ``view``'s photo at ``scale`` times its size."""
    width, height = view.size
    return max(1, int(round(width * scale))), max(1, int(round(height * scale)))


@dataclass
class Batch:
    rays: Rays
    rgb: torch.Tensor  # [N, 3] in [0, 1]
    element: Optional[torch.Tensor] = None  # [N] long, IGNORE where unknown
    damage: Optional[torch.Tensor] = None
    depth: Optional[torch.Tensor] = None  # [N] measured distance along the ray (unit frame), NaN where none
    depth_confidence: Optional[torch.Tensor] = None  # [N] in [0, 1]
    soft: Optional[torch.Tensor] = None  # [N, elements + damages] segmentation probabilities, NaN rows where none


@dataclass
class PhotoSet:
    """Views of one set; ``eval_views`` are held out of training. ``attach_depths`` adds the
    depth stage's maps of the training photos and the region of interest they span."""

    views: list[View]
    eval_views: list[int] = field(default_factory=list)
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # sparse points, unit frame
    scene_from_unit: np.ndarray = field(default_factory=lambda: np.eye(4))
    region: Optional[Region] = None  # the subject's region of interest (engine/field/scene.py)

    def __post_init__(self) -> None:
        held = set(self.eval_views)
        self.train_views = [i for i in range(len(self.views)) if i not in held]
        if not self.train_views:
            raise ValueError("no photos left to train on")
        sizes = [self.views[i].image.shape[0] * self.views[i].image.shape[1] for i in self.train_views]
        self._offsets = np.concatenate([[0], np.cumsum(sizes)])
        self._pixels = torch.from_numpy(np.concatenate([self.views[i].image.reshape(-1, 3) for i in self.train_views]))
        self.has_labels = any(self.views[i].element is not None for i in self.train_views)
        self.has_damage = any(self.views[i].damage is not None for i in self.train_views)
        self._element = self._labels("element") if self.has_labels else None
        self._damage = self._labels("damage") if self.has_damage else None
        self._depth: Optional[torch.Tensor] = None  # z-depth per training pixel, NaN where none
        self._confidence: Optional[torch.Tensor] = None
        self.depth_views = 0
        self._soft: dict[int, np.ndarray] = {}  # training slot -> [h, w, classes] float16 probabilities
        self.soft_views = 0

    def attach_probabilities(self, maps: dict[str, dict[str, np.ndarray]]) -> None:
        """The segmentation network's probability maps of the training photos (``maps``: photo
        name -> {'element': [C, h, w], 'damage': [D, h, w]}, each at its own small size, in
        the undistorted photo's frame), kept at that size and looked up per ray (nearest):
        the semantic head learns the network's soft distribution, not its argmax (issue 17)."""
        self._soft = {}
        for slot, i in enumerate(self.train_views):
            found = maps.get(self.views[i].name)
            if found is not None:
                stacked = np.concatenate([found["element"], found["damage"]], 0)
                self._soft[slot] = np.ascontiguousarray(stacked.transpose(1, 2, 0)).astype(np.float16)
        self.soft_views = len(self._soft)
        if self._soft:
            self.has_labels = True

    def attach_depths(self, maps: list[Any]) -> None:
        """The depth stage's filtered maps (engine/mvs/maps.DepthMap, unit frame) of the training
        photos, looked up per pixel (nearest map pixel); and, unless one is set, the region of
        interest: the box of the points the maps measured, no camera inside (scene.region_of_points)."""
        by_name = {m.name: m for m in maps}
        depth_parts, confidence_parts, points = [], [], []
        self.depth_views = 0
        for i in self.train_views:
            view = self.views[i]
            h, w = view.image.shape[:2]
            found = by_name.get(view.name)
            if found is None:
                depth_parts.append(np.full(h * w, np.nan, np.float32))
                confidence_parts.append(np.zeros(h * w, np.float32))
                continue
            self.depth_views += 1
            mh, mw = found.depth.shape
            rows = np.minimum(((np.arange(h) + 0.5) * mh / h).astype(int), mh - 1)
            cols = np.minimum(((np.arange(w) + 0.5) * mw / w).astype(int), mw - 1)
            depth_parts.append(found.depth[rows[:, None], cols[None, :]].reshape(-1).astype(np.float32))
            confidence_parts.append(
                np.nan_to_num(found.confidence[rows[:, None], cols[None, :]]).reshape(-1).astype(np.float32)
            )
            v, u = np.mgrid[0:mh:4, 0:mw:4]
            z = found.depth[v, u]
            hit = np.isfinite(z)
            if hit.any():
                points.append(found.camera.unproject(np.stack([u[hit] + 0.5, v[hit] + 0.5], 1), z[hit]))
        if self.depth_views:
            self._depth = torch.from_numpy(np.concatenate(depth_parts))
            self._confidence = torch.from_numpy(np.concatenate(confidence_parts))
        if self.region is None:
            centres = np.array([self.views[i].camera.center for i in self.train_views])
            self.region = region_of_points(np.concatenate(points) if points else self.points, cameras=centres)

    @property
    def has_depth(self) -> bool:
        return self._depth is not None

    def _labels(self, kind: str) -> torch.Tensor:
        parts = []
        for i in self.train_views:
            view = self.views[i]
            mask = getattr(view, kind)
            parts.append(
                mask.reshape(-1)
                if mask is not None
                else np.full(view.image.shape[0] * view.image.shape[1], IGNORE, np.uint8)
            )
        return torch.from_numpy(np.concatenate(parts))

    @property
    def train_pixel_count(self) -> int:
        return int(self._offsets[-1])

    def sample(self, n: int, generator: torch.Generator) -> Batch:
        """n rays drawn uniformly from every pixel of every training photo."""
        flat = torch.randint(0, self.train_pixel_count, (n,), generator=generator)
        return self.batch(flat)

    def batch(self, flat: torch.Tensor) -> Batch:
        """The rays and targets of training pixels ``flat`` (indices into all training pixels)."""
        flat_np = flat.numpy()
        which = np.searchsorted(self._offsets, flat_np, side="right") - 1
        local = flat_np - self._offsets[which]
        n = len(flat_np)
        origins, directions = torch.empty(n, 3), torch.empty(n, 3)
        near, far = torch.empty(n), torch.empty(n)
        lengths = torch.ones(n)
        soft = None
        if self._soft:
            classes = next(iter(self._soft.values())).shape[-1]
            soft = torch.full((n, classes), float("nan"))
        for slot in np.unique(which):
            rows = torch.from_numpy(np.nonzero(which == slot)[0])
            view = self.views[self.train_views[slot]]
            pick = local[rows.numpy()]
            width = view.image.shape[1]
            u, v = (pick % width).astype(float), (pick // width).astype(float)
            rays = camera_rays(view.camera, u, v)
            origins[rows], directions[rows], near[rows], far[rows] = (
                rays.origins,
                rays.directions,
                rays.near,
                rays.far,
            )
            if self._depth is not None:
                lengths[rows] = torch.as_tensor(view.camera.ray_lengths(pixel_centres(u, v)), dtype=torch.float32)
            if soft is not None and slot in self._soft:
                probabilities = self._soft[slot]
                ph, pw = probabilities.shape[:2]
                r = np.minimum(((v + 0.5) * ph / view.image.shape[0]).astype(int), ph - 1)
                c = np.minimum(((u + 0.5) * pw / width).astype(int), pw - 1)
                soft[rows] = torch.from_numpy(probabilities[r, c].astype(np.float32))
        rgb = self._pixels[flat].float() / 255.0
        element = self._element[flat].long() if self._element is not None else None
        damage = self._damage[flat].long() if self._damage is not None else None
        depth = confidence = None
        if self._depth is not None:
            depth = self._depth[flat] * lengths  # z-depth -> distance along the unit ray
            confidence = self._confidence[flat]
        return Batch(Rays(origins, directions, near, far), rgb, element, damage, depth, confidence, soft)

    def image_rays(self, index: int, scale: float = 1.0) -> tuple[Rays, tuple[int, int], np.ndarray]:
        """(rays of every pixel, (width, height), the photo) of view ``index`` at ``scale`` of its size."""
        view = self.views[index]
        width, height = view.size
        w, h = scaled_size(view, scale)
        v, u = np.mgrid[0:h, 0:w]
        rays = camera_rays(view.camera.scaled(w, h), u.ravel().astype(float), v.ravel().astype(float))
        image = view.image
        if (w, h) != (width, height):
            image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
        return rays, (w, h), image


def holdout(count: int, every: int) -> list[int]:
    """Indices held out for evaluation: one photo in ``every`` (the middle one of each run), none if every < 2."""
    if every < 2 or count < 3:
        return []
    return [i for i in range(count) if i % every == every // 2]


def load_sfm_set(
    set_dir: Path,
    *,
    held_out: Optional[list[str]] = None,
    eval_every: int = 8,
    labels: Optional[Path] = None,
    source_names: Optional[dict[str, str]] = None,
) -> PhotoSet:
    """The photo set the sfm stage left in ``set_dir`` (cameras.json, undistorted images, points.ply).

    ``held_out``: the names of the photos kept out of training (the field stage's record,
    ``engine.stages.outputs.FieldSet.held_out``); without it, one in ``eval_every``.

    ``labels``: a folder with ``<photo stem>_element.png`` (and optionally
    ``<photo stem>_damage.png``) index masks in taxonomy ids, at the photos' original
    size; ``source_names`` maps working image names to the user's file names for that match.
    """
    cameras = SfmCameras.read(set_dir)
    unit_from_scene = cameras.unit_from_scene
    views = []
    for entry in cameras.registered:
        bgr = cv2.imread(str(set_dir / entry.file), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"cannot read {set_dir / entry.file}")
        if bgr.shape[:2] != (entry.height, entry.width):
            raise ValueError(
                f"{set_dir / entry.file} is {bgr.shape[1]} x {bgr.shape[0]} pixels, {SfmCameras.FILE} "
                f"says {entry.width} x {entry.height}: run the sfm stage again with --force"
            )
        view = View(entry.name, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), entry.unit_camera(unit_from_scene))
        if labels is not None:
            stem = Path((source_names or {}).get(entry.name, entry.name)).stem
            view.element = read_label_mask(labels / f"{stem}_element.png", entry)
            view.damage = read_label_mask(labels / f"{stem}_damage.png", entry)
        views.append(view)
    points = np.zeros((0, 3))
    if (set_dir / SPARSE_POINTS).is_file():
        xyz = read_points_ply(set_dir / SPARSE_POINTS)["xyz"]
        points = xyz @ unit_from_scene[:3, :3].T + unit_from_scene[:3, 3]
    if held_out is None:
        eval_views = holdout(len(views), eval_every)
    else:
        index = {v.name: i for i, v in enumerate(views)}
        missing = [n for n in held_out if n not in index]
        if missing:
            raise ValueError(
                f"{set_dir / SfmCameras.FILE} has no registered photo {missing[0]!r} that the field "
                "held out: run the field stage again with --force"
            )
        eval_views = sorted(index[n] for n in held_out)
    return PhotoSet(views, eval_views, points, cameras.scene_from_unit)


def read_label_mask(path: Path, entry: CameraRecord) -> Optional[np.ndarray]:
    """An index mask for one photo, warped like its photo: resized to the working size
    and undistorted to the pinhole camera (nearest neighbour, so ids stay ids)."""
    if not path.is_file():
        return None
    mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if mask is None or mask.ndim != 2:
        raise ValueError(f"{path} is not a single-channel index mask (8-bit PNG of taxonomy ids)")
    distortion = entry.distortion
    mask = cv2.resize(mask, (distortion.width, distortion.height), interpolation=cv2.INTER_NEAREST)
    map_x, map_y = undistortion_maps(entry)
    return cv2.remap(
        mask.astype(np.uint8),
        map_x,
        map_y,
        interpolation=cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=IGNORE,
    )


def undistortion_maps(entry: CameraRecord) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap maps from a photo at its working (distorted) size to its undistorted
    pinhole image (``entry``: the photo's record of the sfm stage)."""
    distortion = entry.distortion
    camera = pycolmap.Camera(
        model=distortion.model, width=distortion.width, height=distortion.height, params=list(distortion.params)
    )
    k = entry.K
    v, u = np.mgrid[0 : entry.height, 0 : entry.width]
    cam = np.stack([(u.ravel() + 0.5 - k[0, 2]) / k[0, 0], (v.ravel() + 0.5 - k[1, 2]) / k[1, 1], np.ones(u.size)], 1)
    source = camera.img_from_cam(cam, check_cheirality=False)
    map_x = (source[:, 0] - 0.5).reshape(entry.height, entry.width).astype(np.float32)
    map_y = (source[:, 1] - 0.5).reshape(entry.height, entry.width).astype(np.float32)
    return map_x, map_y


def read_probability_maps(path: Path, entry: CameraRecord, max_side: int) -> dict[str, np.ndarray]:
    """The ipsa stage's probability maps of one photo (``element`` [C, h, w], ``damage``
    [D, h, w]) warped like its photo into the undistorted pinhole image and sized to a
    long side of at most ``max_side``: {head: [classes, h', w'] float32}."""
    map_x, map_y = undistortion_maps(entry)
    distortion = entry.distortion
    factor = min(1.0, max_side / max(entry.width, entry.height))
    size = (max(1, round(entry.width * factor)), max(1, round(entry.height * factor)))
    out = {}
    npz = files.load_npz(path)
    for head in ("element", "damage"):
        channels = []
        for channel in npz[head].astype(np.float32):
            full = cv2.resize(channel, (distortion.width, distortion.height), interpolation=cv2.INTER_LINEAR)
            warped = cv2.remap(
                full, map_x, map_y, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0
            )
            channels.append(cv2.resize(warped, size, interpolation=cv2.INTER_AREA))
        stack = np.stack(channels)
        out[head] = stack / np.maximum(stack.sum(0, keepdims=True), 1e-6)
    return out
