"""Stage ``ipsa``: element and damage probabilities for every photo of every set.

The IPSA network (engine/ipsa/, default weights in engine/weights/ipsa.pt) predicts
each working photo of the ingest stage at ``input_side``. A set with its own label
folder (``--labels NAME=FOLDER``: ``<photo>_element.png`` / ``<photo>_damage.png``
index masks in taxonomy ids, or LabelMe ``<photo>.json``) first fine-tunes a copy of
the network on those photos for ``adapt_steps`` steps.

Outputs in ``ipsa/<set id>/``: ``probs/<photo>.npz`` (``element`` [12, h, w] and
``damage`` [5, h, w] float16 probabilities at ``output_side``), ``labels/<photo>_element.png``
and ``_damage.png`` (the top class, 255 below ``min_confidence``; the user's own labels
where given; what the field's semantic head learns from), ``previews/<photo>.png``
(photo | elements | damage), ``ipsa.json``; and ``ipsa/ipsa.json``.
"""

import hashlib
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .. import files
from ..config import IpsaConfig
from ..errors import EngineError
from ..records import Adaptation, IngestPhoto, IpsaSummary, StageOutcome, StageSets
from ..reporting import StageProgress
from . import outputs
from .per_set import SetRun, from_data, run_sets, torch_device

if TYPE_CHECKING:
    from ..job import Job

NAME = "ipsa"
VERSION = 1
DEPENDS: tuple[str, ...] = ("ingest",)
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "ipsa.pt"


def weights_path(cfg: IpsaConfig) -> Path:
    return Path(cfg.weights).expanduser() if cfg.weights else DEFAULT_WEIGHTS


def inputs(job: "Job", cfg: IpsaConfig) -> dict[str, Any]:
    """The weights (by content) and every set's label files (name, size, mtime)."""
    path = weights_path(cfg)
    digest = hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else f"missing: {path}"
    labels: dict[str, Any] = {}
    for photo_set in job.spec.photo_sets:
        folder = Path(photo_set.labels) if photo_set.labels else None
        if folder is not None and folder.is_dir():
            labels[photo_set.name] = [
                [p.name, p.stat().st_size, int(p.stat().st_mtime)]
                for p in sorted(folder.iterdir())
                if p.suffix.lower() in (".png", ".json")
            ]
        elif folder is not None:
            labels[photo_set.name] = f"missing: {folder}"
    return {"weights": digest, "labels": labels}


def run(job: "Job", cfg: IpsaConfig, progress: StageProgress) -> StageOutcome:
    import torch

    from ..ipsa.weights import load_weights

    device = torch_device(job)
    path = weights_path(cfg)
    if not path.is_file():
        raise EngineError(
            "IPSA_BAD_WEIGHTS",
            f"the IPSA weights {path} do not exist",
            "leave ipsa.weights empty for the shipped weights, or train some with python -m engine.ipsa.train",
        )
    try:
        net, meta = load_weights(path, device)
    except ValueError as exc:
        raise EngineError("IPSA_BAD_WEIGHTS", str(exc), "leave ipsa.weights empty for the shipped weights") from None
    ingest = outputs.IngestOutputs.load(job)
    label_folders = {s.id: Path(s.labels) for s in job.spec.photo_sets if s.labels}
    summaries = run_sets(
        job,
        progress,
        [s.ref for s in ingest.sets],
        lambda run: segment_set(run, cfg, net, ingest, label_folders.get(run.id)),
        from_data(IpsaSummary.from_json),
        keep_partial=False,
    )
    if device == "cuda":
        torch.cuda.empty_cache()
    adapted = [s.id for s in summaries if s.adaptation]
    return StageOutcome(
        StageSets.file_name(NAME), {"weights": str(path), "weights_commit": meta.get("commit"), "adapted": adapted}
    )


def segment_set(
    run: SetRun, cfg: IpsaConfig, base_net: Any, ingest: outputs.IngestOutputs, label_folder: Path | None
) -> IpsaSummary:
    from ..core import taxonomy

    name, progress, work, device = run.name, run.progress, run.work, run.device
    photos = ingest.record.set(run.id).photos
    images = read_images(ingest.images_dir(run.id), photos, cfg.input_side)
    user = read_set_labels(name, photos, images, label_folder, progress) if label_folder is not None else {}
    net, adaptation = adapted_net(base_net, user, images, cfg, device, progress, name)
    for folder in ("probs", "labels", "previews"):
        (work / folder).mkdir()
    element_share = np.zeros(len(taxonomy.ELEMENTS))
    damage_share = np.zeros(len(taxonomy.DAMAGES))
    started = time.monotonic()
    for index, p in enumerate(photos):
        progress.check()
        progress.update(index, len(photos), f"{name}: segmenting photo {index + 1} of {len(photos)}")
        element_top, damage_top = segment_photo(
            net, images[p.file], user.get(p.file), Path(p.file).stem, cfg, device, work
        )
        element_share += np.bincount(element_top.ravel(), minlength=len(element_share)) / element_top.size
        damage_share += np.bincount(damage_top.ravel(), minlength=len(damage_share)) / damage_top.size
    seconds = time.monotonic() - started
    count = max(1, len(photos))
    summary = IpsaSummary(
        id=run.id,
        name=name,
        photos=len(photos),
        device=device,
        seconds_per_photo=round(seconds / count, 3),
        user_labelled_photos=len(user),
        adaptation=adaptation,
        output_side=cfg.output_side,
        min_confidence=cfg.min_confidence,
        element_share={c.key: round(float(v / count), 4) for c, v in zip(taxonomy.ELEMENTS, element_share) if v},
        damage_share={c.key: round(float(v / count), 4) for c, v in zip(taxonomy.DAMAGES, damage_share) if v},
    )
    progress.metric("seconds_per_photo", summary.seconds_per_photo, "s")
    return summary


def read_images(image_dir: Path, photos: Sequence[IngestPhoto], side: int) -> dict[str, np.ndarray]:
    """{photo file: RGB at ``side``} of the ingest stage's working images."""
    from ..ipsa.data import read_rgb

    images = {}
    for p in photos:
        try:
            images[p.file] = read_rgb(image_dir / p.name, side)
        except ValueError as exc:
            raise EngineError(
                "JOB_INVALID", str(exc), "rerun the ingest stage (python -m engine ingest --force)"
            ) from None
    return images


def read_set_labels(
    name: str, photos: Sequence[IngestPhoto], images: dict[str, np.ndarray], label_folder: Path, progress: StageProgress
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{photo file: (element ids, damage ids)} of the user's label masks in ``label_folder``,
    found by the photo's own name or its working name."""
    from ..ipsa.data import read_user_labels

    if not label_folder.is_dir():
        raise EngineError(
            "IPSA_BAD_LABELS",
            f"{name}: the label folder {label_folder} does not exist",
            "attach an existing folder of label masks to the set, or none",
        )
    user = {}
    for p in photos:
        image = images[p.file]
        size = (image.shape[1], image.shape[0])
        try:
            found = None
            for stem in dict.fromkeys((Path(p.source_name).stem, Path(p.file).stem)):
                found = read_user_labels(label_folder, stem, size)
                if found is not None:
                    break
        except ValueError as exc:
            raise EngineError(
                "IPSA_BAD_LABELS",
                f"{name}: {exc}",
                "label masks are 8-bit single-channel PNGs of taxonomy ids (255: unlabelled), "
                "the shape of their photo; LabelMe labels are taxonomy keys",
            ) from None
        if found is not None:
            user[p.file] = found
    if not user:
        progress.warn(
            "IPSA_NO_LABELS",
            f"{name}: no label file in {label_folder} matches a photo of the set "
            "(expected <photo>_element.png, <photo>_damage.png or <photo>.json); not adapting",
        )
    return user


def adapted_net(
    base_net: Any,
    user: dict[str, tuple[np.ndarray, np.ndarray]],
    images: dict[str, np.ndarray],
    cfg: IpsaConfig,
    device: str,
    progress: StageProgress,
    name: str,
) -> tuple[Any, Adaptation | None]:
    """The network fine-tuned on the set's own labelled photos (a copy), or the shipped one."""
    import copy

    from ..ipsa.adapt import AdaptSettings, adapt
    from ..ipsa.data import IGNORE, Sample

    if not user or cfg.adapt_steps <= 0:
        return base_net, None
    net = copy.deepcopy(base_net)
    samples = [Sample(f, images[f], *user[f], np.full(user[f][0].shape, IGNORE, np.uint8)) for f in user]

    def report(step: int, terms: dict[str, float]) -> None:
        progress.check()
        progress.update(
            step,
            cfg.adapt_steps,
            f"{name}: adapting to {len(samples)} labelled photo{'' if len(samples) == 1 else 's'}",
        )

    adaptation = adapt(
        net,
        samples,
        AdaptSettings(cfg.adapt_steps, cfg.adapt_lr, cfg.adapt_batch, cfg.adapt_crop, cfg.seed),
        device,
        report,
    )
    net.eval()
    if adaptation.labelled_accuracy_after is not None:
        progress.metric("adapted_labelled_accuracy", adaptation.labelled_accuracy_after)
    return net, adaptation


def segment_photo(
    net: Any,
    image: np.ndarray,
    user: tuple[np.ndarray, np.ndarray] | None,
    stem: str,
    cfg: IpsaConfig,
    device: str,
    work: Path,
) -> tuple[np.ndarray, np.ndarray]:
    """One photo's probabilities, confident label masks (the user's word wins where they
    gave one) and preview written; its top element and damage ids."""
    from ..ipsa.adapt import confident_labels
    from ..ipsa.data import IGNORE, shrink
    from ..ipsa.evaluate import predict, resize_probabilities

    probs = predict(net, image, device)
    element, damage = (resize_probabilities(probs[h], cfg.output_side) for h in ("element", "damage"))
    files.save_npz(work / "probs" / f"{stem}.npz", element=element.astype(np.float16), damage=damage.astype(np.float16))
    element_ids = confident_labels(element, cfg.min_confidence)
    damage_ids = confident_labels(damage, cfg.min_confidence)
    if user is not None:
        for ids, given in zip((element_ids, damage_ids), user):
            given = shrink(given, cfg.output_side, nearest=True)
            ids[given != IGNORE] = given[given != IGNORE]
    write_index_png(work / "labels" / f"{stem}_element.png", element_ids)
    write_index_png(work / "labels" / f"{stem}_damage.png", damage_ids)
    element_top, damage_top = element.argmax(0), damage.argmax(0)
    write_preview(work / "previews" / f"{stem}.png", shrink(image, cfg.output_side), element_top, damage_top)
    return element_top, damage_top


def write_index_png(path: Path, ids: np.ndarray) -> None:
    from ..image_files import write_image

    write_image(path, ids.astype(np.uint8))


def write_preview(path: Path, image: np.ndarray, element: np.ndarray, damage: np.ndarray) -> None:
    """photo | element colours | damage colours over a dimmed photo (RGB PNG)."""
    import cv2

    from ..core import taxonomy
    from ..image_files import write_image

    if element.shape != image.shape[:2]:
        image = cv2.resize(image, (element.shape[1], element.shape[0]), interpolation=cv2.INTER_AREA)
    element_rgb = np.array([c.colour for c in taxonomy.ELEMENTS], np.uint8)[element]
    damage_rgb = np.array([c.colour for c in taxonomy.DAMAGES], np.uint8)[damage]
    damage_tile = np.where((damage > 0)[..., None], damage_rgb, (image * 0.4).astype(np.uint8))
    tiles = np.concatenate([image, element_rgb, damage_tile], 1)
    write_image(path, cv2.cvtColor(tiles, cv2.COLOR_RGB2BGR))
