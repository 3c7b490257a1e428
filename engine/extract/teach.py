"""The job teaches the network (issue 34, item 3): the mesh's labels, decided in 3D from
every photo, the surface's shape and the modeler's corrections, are drawn back into each
training photo as pseudo-labels that agree across views; a copy of the IPSA network is
fine-tuned on them for a bounded number of steps, and predicts the photos again.

Where the photos alone were unsure (a paving the facade-trained network calls wall, a
column the modeler relabelled), the adapted network has seen this scene's own answer, so
its twin elsewhere in the scene (the second column, the paving seen from another side)
moves with it. Everything here is in the undistorted pinhole frame of the sfm stage's
working images: the pseudo-labels, the photos the network learns from and the photos it
predicts, so no warp stands between a label and its pixel.

The held-out photos (the field's, kept out of the labelling too) measure it: the share of
their surface pixels where the network agrees with the mesh's labels, before and after.
"""

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Optional

import cv2
import numpy as np
import torch

from ..core.camera import PinholeCamera
from ..ipsa.adapt import AdaptSettings, adapt, labelled_accuracy
from ..ipsa.data import IGNORE, Sample, shrink
from ..ipsa.evaluate import predict, resize_probabilities
from ..records import Adaptation, Teaching
from .photo_labels import PhotoProbabilities
from .raster import rasterize


@dataclass
class TeachSettings:
    steps: int = 60  # fine-tuning steps (a step: ``batch`` crops)
    lr: float = 5e-4
    batch: int = 4
    crop: int = 256
    seed: int = 0
    side: int = 512  # long side of the photos it learns from and predicts
    min_confidence: float = 0.6  # faces whose label has less probability teach nothing (corrected faces always do)
    border_px: int = 1  # pixels this close to a label border or the surface's outline teach nothing


@dataclass
class TeachView:
    """One photo the network learns from or is measured on: its working image and camera."""

    name: str
    image: np.ndarray  # [H, W, 3] uint8 RGB, undistorted
    camera: PinholeCamera  # at the image's size, unit frame


def pseudo_labels(
    vertices: np.ndarray,
    faces: np.ndarray,
    labels: np.ndarray,
    trusted: np.ndarray,
    camera: PinholeCamera,
    border_px: int = 1,
) -> np.ndarray:
    """The mesh's labels as a photo sees them: [H, W] uint8 element ids at the camera's size,
    IGNORE (255) where no face is seen, on faces not ``trusted`` and within ``border_px`` of
    a label border or the outline (where a pixel's class is a guess)."""
    uv, z = camera.project(vertices)
    front = np.flatnonzero((z[faces] > 1e-6).all(1))
    raster = rasterize(uv[faces[front]], camera.width, camera.height, depth=z[faces[front]])
    out = np.full((camera.height, camera.width), IGNORE, np.uint8)
    hit = raster.face >= 0
    face = front[raster.face[hit]]
    out[hit] = np.where(trusted[face], labels[face], IGNORE).astype(np.uint8)
    if border_px > 0:
        kernel = np.ones((2 * border_px + 1, 2 * border_px + 1), np.uint8)
        uneven = cv2.dilate(out, kernel) != cv2.erode(out, kernel)
        out[uneven] = IGNORE
    return out


def agreement(net: Any, views: list[TeachView], targets: list[np.ndarray], device: str) -> Optional[float]:
    """The share of the labelled pixels of ``targets`` where the network's top element agrees."""
    samples = [Sample.unlabelled(v.name, v.image, element=t) for v, t in zip(views, targets)]
    return labelled_accuracy(net, samples, device)


def teach(
    net: Any,
    train: list[TeachView],
    held_out: list[TeachView],
    vertices: np.ndarray,
    faces: np.ndarray,
    labels: np.ndarray,
    trusted: np.ndarray,
    settings: TeachSettings,
    device: str = "cpu",
    report: Optional[Callable[[int, dict[str, float]], None]] = None,
) -> Teaching:
    """Fine-tune ``net`` in place on the mesh's labels drawn into the ``train`` photos
    (:func:`adapt_decoder`). Returns what it did: photos, labelled share, steps, seconds,
    the agreement with the mesh's labels of the train and held-out photos before / after."""

    def targets(views: list[TeachView]) -> list[np.ndarray]:
        return [pseudo_labels(vertices, faces, labels, trusted, v.camera, settings.border_px) for v in views]

    train_targets, held_targets = targets(train), targets(held_out)
    labelled = [float((t != IGNORE).mean()) for t in train_targets]
    samples = [
        Sample.unlabelled(v.name, v.image, element=t) for v, t in zip(train, train_targets) if (t != IGNORE).any()
    ]
    before = agreement(net, held_out, held_targets, device) if held_out else None
    if not samples:
        return Teaching(0, 0, 0.0, 0.0, len(held_out), before, before)
    run = adapt_decoder(net, samples, settings, device, report)
    net.eval()
    after = agreement(net, held_out, held_targets, device) if held_out else None
    return Teaching(
        photos=len(samples),
        steps=run.steps,
        seconds=run.seconds,
        labelled_share=round(float(np.mean(labelled)), 4),
        held_out_photos=len(held_out),
        held_out_agreement_before=None if before is None else round(before, 4),
        held_out_agreement_after=None if after is None else round(after, 4),
        train_agreement_before=run.labelled_accuracy_before,
        train_agreement_after=run.labelled_accuracy_after,
    )


def adapt_decoder(net: Any, samples: list, settings: TeachSettings, device: str, report=None) -> Adaptation:
    """``engine.ipsa.adapt.adapt`` with the encoder left as it is: the scene's few photos teach
    the decoder and heads (20 % faster a step on 2 cores, and the ImageNet features are not
    worn down by a few hundred crops)."""
    frozen = [p for p in net.encoder.parameters() if p.requires_grad]
    for p in frozen:
        p.requires_grad_(False)
    try:
        return adapt(
            net,
            samples,
            AdaptSettings(settings.steps, settings.lr, settings.batch, settings.crop, settings.seed),
            device,
            report,
        )
    finally:
        for p in frozen:
            p.requires_grad_(True)


def predicted_photos(
    net: Any,
    views: list[TeachView],
    output_side: int,
    device: str = "cpu",
    progress: Optional[Callable[[int, int], None]] = None,
) -> list[PhotoProbabilities]:
    """The network's element and damage probabilities of each view, at a long side of at most
    ``output_side``, with the camera at that size (what ``fuse_photo_probabilities`` takes)."""
    photos = []
    with torch.inference_mode():
        for index, view in enumerate(views):
            if progress is not None:
                progress(index, len(views))
            probs = predict(net, view.image, device)
            element, damage = (resize_probabilities(probs[h], output_side) for h in ("element", "damage"))
            h, w = element.shape[1:]
            photos.append(PhotoProbabilities(view.camera.scaled(w, h), element, damage))
    return photos


def teach_view(name: str, image: np.ndarray, camera: PinholeCamera, side: int) -> TeachView:
    """A photo at a long side of at most ``side`` with its camera scaled to match."""
    small = shrink(image, side)
    return TeachView(name, small, camera.scaled(small.shape[1], small.shape[0]))
