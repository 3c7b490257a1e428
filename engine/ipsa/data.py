"""Labelled images for IPSA: the real datasets in ``../shared/data`` (their fixed
splits), the sample-scene renders, a scene's own label masks (PNG index masks or
LabelMe polygons), and the augmented crops training draws from them.

A :class:`Sample` holds one photo with three label maps (``element`` and ``damage`` in
taxonomy ids, ``facade`` in CMP ids 0-11), each IGNORE where that source says nothing:
CMP labels facades but no damage, the crack patches label cracks (and masonry) but no
facade parts, the renders label elements and damage but no CMP classes.
"""

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from ..core import taxonomy

IGNORE = 255

# The CMP Facade Database's label PNGs are colour images: label id k (1-12, in
# label_names.txt order) is drawn in the k-th colour of a 12-step jet palette.
CMP_PALETTE = (
    (0, 0, 170),
    (0, 0, 255),
    (0, 85, 255),
    (0, 170, 255),
    (0, 255, 255),
    (85, 255, 170),
    (170, 255, 85),
    (255, 255, 0),
    (255, 170, 0),
    (255, 85, 0),
    (255, 0, 0),
    (170, 0, 0),
)
CMP_TRAIN = 300  # the first 300 images by name train, the rest are the test split (data/README.md)
WALL = taxonomy.ELEMENT_BY_KEY["wall"].id
CRACK = taxonomy.DAMAGE_BY_KEY["crack"].id
NO_DAMAGE = taxonomy.DAMAGE_BY_KEY["none"].id


@dataclass
class Sample:
    name: str
    image: np.ndarray  # [H, W, 3] uint8 RGB
    element: np.ndarray  # [H, W] uint8 taxonomy element ids, IGNORE where unknown
    damage: np.ndarray  # [H, W] uint8 taxonomy damage ids, IGNORE where unknown
    facade: np.ndarray  # [H, W] uint8 CMP ids 0-11, IGNORE where unknown

    @classmethod
    def unlabelled(cls, name: str, image: np.ndarray, **labels: np.ndarray) -> "Sample":
        blank = np.full(image.shape[:2], IGNORE, np.uint8)
        maps = {key: labels.get(key, blank) for key in ("element", "damage", "facade")}
        return cls(name, image, **maps)


def read_rgb(path: Path, max_side: int = 0) -> np.ndarray:
    """A photo as [H, W, 3] uint8 RGB, shrunk so that its long side is at most ``max_side`` (0: as is)."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"cannot read the image {path}")
    return shrink(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), max_side)


def shrink(image: np.ndarray, max_side: int, nearest: bool = False) -> np.ndarray:
    height, width = image.shape[:2]
    if not max_side or max(height, width) <= max_side:
        return image
    scale = max_side / max(height, width)
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    return cv2.resize(image, size, interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)


def cmp_ids(label_rgb: np.ndarray) -> np.ndarray:
    """CMP's colour label image [H, W, 3] RGB -> [H, W] uint8 ids 0-11 (IGNORE for any other colour)."""
    key = (label_rgb[..., 0].astype(np.int32) << 16) | (label_rgb[..., 1].astype(np.int32) << 8) | label_rgb[..., 2]
    ids = np.full(label_rgb.shape[:2], IGNORE, np.uint8)
    for index, (r, g, b) in enumerate(CMP_PALETTE):
        ids[key == (r << 16 | g << 8 | b)] = index
    return ids


CMP_TO_ELEMENT = np.full(256, IGNORE, np.uint8)
for _cmp_id, _element in taxonomy.CMP_FACADE_TO_ELEMENT.items():
    CMP_TO_ELEMENT[_cmp_id - 1] = _element


def load_cmp(root: Path, split: str, max_side: int = 512) -> list[Sample]:
    """The CMP facades of ``split`` ("train": the first 300 by name, "test": the other 78)."""
    images = sorted((root / "images").glob("*.jpg"))
    if not images:
        raise FileNotFoundError(f"no CMP facade images in {root / 'images'}")
    chosen = images[:CMP_TRAIN] if split == "train" else images[CMP_TRAIN:]
    samples = []
    for path in chosen:
        label = read_rgb(root / "labels" / f"{path.stem}.png")
        image = read_rgb(path)
        if label.shape[:2] != image.shape[:2]:
            raise ValueError(f"{root / 'labels' / path.name} is not the size of its photo")
        facade = shrink(cmp_ids(label), max_side, nearest=True)
        samples.append(
            Sample.unlabelled(path.stem, shrink(image, max_side), facade=facade, element=CMP_TO_ELEMENT[facade])
        )
    return samples


def load_cracks(root: Path, split: str) -> list[Sample]:
    """The masonry crack patches of ``split`` (sorted by name, index % 5 == 4 is the test split):
    damage crack / none from the mask, every pixel masonry wall."""
    images = sorted((root / "images").glob("*.png"))
    if not images:
        raise FileNotFoundError(f"no masonry-crack patches in {root / 'images'}")
    samples = []
    for index, path in enumerate(images):
        if (index % 5 == 4) != (split == "test"):
            continue
        mask = cv2.imread(str(root / "masks" / path.name), cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise ValueError(f"no crack mask {root / 'masks' / path.name} for {path}")
        damage = np.where(mask > 127, CRACK, NO_DAMAGE).astype(np.uint8)
        samples.append(
            Sample.unlabelled(path.stem, read_rgb(path), damage=damage, element=np.full(mask.shape, WALL, np.uint8))
        )
    return samples


def load_renders(root: Path) -> list[Sample]:
    """Every finished sample-scene render under ``root`` (folders with manifest.json,
    images/ and gt/labels/ as tools/samples.py writes them)."""
    samples = []
    for manifest in sorted(root.rglob("manifest.json")):
        scene = manifest.parent
        labels = scene / "gt" / "labels"
        if not labels.is_dir():
            continue
        for image_path in sorted((scene / "images").glob("*.png")):
            element = read_index_mask(labels / f"{image_path.stem}_element.png")
            damage = read_index_mask(labels / f"{image_path.stem}_damage.png")
            samples.append(
                Sample.unlabelled(
                    f"{scene.name}/{image_path.stem}", read_rgb(image_path), element=element, damage=damage
                )
            )
    return samples


def read_index_mask(path: Path) -> np.ndarray:
    mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if mask is None:
        raise ValueError(f"cannot read the label mask {path}")
    if mask.ndim != 2 or mask.dtype != np.uint8:
        raise ValueError(f"{path} is not a single-channel 8-bit index mask")
    return mask


# ------------------------------------------------------------- a scene's own labels


def read_user_labels(folder: Path, photo_stem: str, size: tuple[int, int]) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """The user's labels for one photo, as (element, damage) [H, W] uint8 at ``size`` (width, height).

    Either PNG index masks ``<stem>_element.png`` / ``<stem>_damage.png`` in taxonomy
    ids (255: unlabelled), or a LabelMe file ``<stem>.json`` whose polygon labels are
    taxonomy keys (``column``, ``crack``, ...; a damage key marks damage on an unknown
    element). None when the folder has neither for this photo. Raises ValueError naming
    the file when a mask has the wrong size or an id or key outside the taxonomy.
    """
    width, height = size
    element_png, damage_png = folder / f"{photo_stem}_element.png", folder / f"{photo_stem}_damage.png"
    labelme = folder / f"{photo_stem}.json"
    if element_png.is_file() or damage_png.is_file():
        maps = []
        for path, count in ((element_png, len(taxonomy.ELEMENTS)), (damage_png, len(taxonomy.DAMAGES))):
            if not path.is_file():
                maps.append(np.full((height, width), IGNORE, np.uint8))
                continue
            mask = read_index_mask(path)
            if mask.shape[1] * height != mask.shape[0] * width:
                raise ValueError(
                    f"{path} is {mask.shape[1]}x{mask.shape[0]}, not the shape of its photo ({width}x{height})"
                )
            bad = np.setdiff1d(np.unique(mask), [*range(count), IGNORE])
            if bad.size:
                raise ValueError(f"{path} holds ids {bad.tolist()} outside the taxonomy (0-{count - 1}, 255)")
            maps.append(cv2.resize(mask, (width, height), interpolation=cv2.INTER_NEAREST))
        return maps[0], maps[1]
    if labelme.is_file():
        return _labelme(labelme, size)
    return None


def _labelme(path: Path, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    width, height = size
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        shapes = doc["shapes"]
        scale_x = width / float(doc.get("imageWidth") or width)
        scale_y = height / float(doc.get("imageHeight") or height)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path} is not a LabelMe file ({exc})") from None
    element = np.full((height, width), IGNORE, np.uint8)
    damage = np.full((height, width), IGNORE, np.uint8)
    for shape in shapes:
        key = str(shape.get("label", "")).strip().lower().replace(" ", "_")
        if key in taxonomy.ELEMENT_BY_KEY:
            target, value = element, taxonomy.ELEMENT_BY_KEY[key].id
        elif key in taxonomy.DAMAGE_BY_KEY:
            target, value = damage, taxonomy.DAMAGE_BY_KEY[key].id
        else:
            raise ValueError(
                f"{path}: the label {shape.get('label')!r} is not a taxonomy class; use one of "
                f"{', '.join([*taxonomy.ELEMENT_BY_KEY, *taxonomy.DAMAGE_BY_KEY])}"
            )
        points = np.asarray(shape.get("points", []), float)
        if points.ndim != 2 or points.shape[0] < 3 or points.shape[1] != 2:
            continue  # lines and points carry no area
        polygon = np.round(points * [scale_x, scale_y]).astype(np.int32)
        cv2.fillPoly(target, [polygon], int(value))
    # a polygon of damage on a wall says nothing of the damage elsewhere; a labelled
    # element without damage polygons is taken as undamaged there
    damage[(damage == IGNORE) & (element != IGNORE)] = NO_DAMAGE
    return element, damage


# ------------------------------------------------------------------ augmented crops


@dataclass
class Augment:
    crop: int = 256  # side of the square training crops in pixels
    scale: tuple[float, float] = (0.6, 1.4)  # random rescale of the stored image before cropping
    flip: bool = True
    jitter: float = 0.25  # brightness / contrast / saturation jitter (share)
    blur: float = 0.2  # probability of a Gaussian blur


def augmented_crop(sample: Sample, aug: Augment, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """One random crop of ``sample``: (image [3, S, S] float32 in [0, 1], labels [3, S, S] uint8
    in head order element, damage, facade), padded with IGNORE where the crop leaves the image."""
    labels = np.stack([sample.element, sample.damage, sample.facade], -1)
    image = sample.image
    scale = rng.uniform(*aug.scale)
    height, width = image.shape[:2]
    size = (max(8, round(width * scale)), max(8, round(height * scale)))
    image = cv2.resize(image, size, interpolation=cv2.INTER_LINEAR if scale > 1 else cv2.INTER_AREA)
    labels = cv2.resize(labels, size, interpolation=cv2.INTER_NEAREST)
    s = aug.crop
    out_image = np.zeros((s, s, 3), np.float32)
    out_labels = np.full((s, s, 3), IGNORE, np.uint8)
    y0 = int(rng.integers(0, max(1, size[1] - s + 1)))
    x0 = int(rng.integers(0, max(1, size[0] - s + 1)))
    patch = image[y0 : y0 + s, x0 : x0 + s].astype(np.float32) / 255.0
    out_image[: patch.shape[0], : patch.shape[1]] = patch
    out_labels[: patch.shape[0], : patch.shape[1]] = labels[y0 : y0 + s, x0 : x0 + s]
    if aug.flip and rng.random() < 0.5:
        out_image, out_labels = out_image[:, ::-1], out_labels[:, ::-1]
    if aug.jitter > 0:
        j = aug.jitter
        grey = out_image.mean(-1, keepdims=True)
        out_image = grey + (out_image - grey) * rng.uniform(1 - j, 1 + j)  # saturation
        out_image = (out_image - out_image.mean()) * rng.uniform(1 - j, 1 + j) + out_image.mean()  # contrast
        out_image = out_image * rng.uniform(1 - j, 1 + j) * rng.uniform(1 - j / 4, 1 + j / 4, 3)  # brightness, tint
    if aug.blur > 0 and rng.random() < aug.blur:
        out_image = cv2.GaussianBlur(np.ascontiguousarray(out_image), (0, 0), rng.uniform(0.5, 1.5))
    out_image = np.clip(out_image, 0.0, 1.0)
    return (
        np.ascontiguousarray(out_image.transpose(2, 0, 1), dtype=np.float32),
        np.ascontiguousarray(out_labels.transpose(2, 0, 1)),
    )


class Mix:
    """Draws training batches from several sources with fixed shares."""

    def __init__(self, sources: dict[str, list[Sample]], shares: dict[str, float], aug: Augment, seed: int = 0) -> None:
        self.sources = {k: v for k, v in sources.items() if v}
        if not self.sources:
            raise ValueError("no training images: every source is empty")
        weights = np.array([shares.get(k, 0.0) for k in self.sources], float)
        if weights.sum() <= 0:
            weights = np.ones(len(self.sources))
        self.names = list(self.sources)
        self.p = weights / weights.sum()
        self.aug = aug
        self.rng = np.random.default_rng(seed)

    def batch(self, size: int) -> tuple[np.ndarray, np.ndarray]:
        images, labels = [], []
        for source in self.rng.choice(len(self.names), size=size, p=self.p):
            pool = self.sources[self.names[source]]
            image, label = augmented_crop(pool[int(self.rng.integers(len(pool)))], self.aug, self.rng)
            images.append(image)
            labels.append(label)
        return np.stack(images), np.stack(labels)
