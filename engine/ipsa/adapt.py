"""Per-scene adaptation: fine-tune the network on the few photos of a set that the
user labelled, for a bounded number of steps, before it predicts the whole set."""

from collections.abc import Callable
from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..records import Adaptation
from .data import IGNORE, Augment, Mix, Sample
from .evaluate import predict
from .model import IPSANet
from .train import TrainSettings, train


@dataclass
class AdaptSettings:
    steps: int = 150
    lr: float = 5e-4
    batch: int = 4
    crop: int = 256
    seed: int = 0


def labelled_accuracy(net: IPSANet, samples: list[Sample], device: str = "cpu") -> Optional[float]:
    """Element pixel accuracy over the labelled pixels of ``samples`` (None if none is labelled)."""
    right = total = 0
    for sample in samples:
        valid = sample.element != IGNORE
        if not valid.any():
            continue
        pred = predict(net, sample.image, device)["element"].argmax(0)
        right += int((pred[valid] == sample.element[valid]).sum())
        total += int(valid.sum())
    return right / total if total else None


def adapt(
    net: IPSANet,
    samples: list[Sample],
    settings: AdaptSettings,
    device: str = "cpu",
    report: Optional[Callable[[int, dict[str, float]], None]] = None,
) -> Adaptation:
    """Fine-tune ``net`` in place on ``samples``; returns the steps, seconds and the
    labelled-pixel accuracy before and after (on the same photos: a check that it fit,
    not a held-out score)."""
    before = labelled_accuracy(net, samples, device)
    mix = Mix({"scene": samples}, {"scene": 1.0}, Augment(crop=settings.crop, scale=(0.7, 1.3)), seed=settings.seed)
    run = train(
        net,
        mix,
        TrainSettings(
            steps=settings.steps,
            batch=settings.batch,
            crop=settings.crop,
            lr=settings.lr,
            warmup=max(1, min(20, settings.steps // 5)),
            seed=settings.seed,
        ),
        device,
        report,
    )
    after = labelled_accuracy(net, samples, device)
    return Adaptation(
        len(samples),
        run["steps"],
        run["seconds"],
        None if before is None else round(before, 4),
        None if after is None else round(after, 4),
    )


def confident_labels(probabilities: np.ndarray, min_confidence: float) -> np.ndarray:
    """argmax ids [H, W] uint8 of [classes, H, W] probabilities, IGNORE where the top class is below the bar."""
    ids = probabilities.argmax(0).astype(np.uint8)
    ids[probabilities.max(0) < min_confidence] = IGNORE
    return ids
