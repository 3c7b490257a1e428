"""Stage ``field``: an INeRF field (radiance + semantics) per photo set.

For every set the sfm stage placed: load the undistorted photos and cameras in the
unit box and the depth stage's maps of the training photos (the depth supervision, and
the region of interest the scene is contracted around: the box of what they measured),
hold out one photo in ``eval_every`` for evaluation (the names are recorded
in ``field.json``: ``train`` and ``held_out``, what the later stages read), train (checkpoints
every ``checkpoint_every`` steps and on cancel, so a rerun resumes at the saved step),
then render the held-out photos for PSNR/SSIM and previews.

Outputs in ``field/<set id>/``: ``field.pt`` (the weights with what rebuilds the
field, loadable with ``torch.load(weights_only=True)``), ``field.json`` (settings,
steps, time, held-out PSNR/SSIM per photo, the unit box), ``renders/`` (held-out
photo | render | depth | element labels, one PNG each); and ``field/field.json``.
"""

import shutil
import time
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .. import files
from ..config import FieldConfig
from ..errors import CancelledRun, EngineError
from ..records import FIELD_WEIGHTS, FieldSummary, HeldOutScore, StageOutcome, StageSets
from ..reporting import StageProgress
from . import outputs
from .per_set import SetRun, from_data, run_sets

if TYPE_CHECKING:
    from ..field.train import Evaluation, ViewRender
    from ..job import Job

NAME = "field"
VERSION = 2
# ingest: the user's file names (a set's label masks are named by them); ipsa: the labels the semantic
# head learns from; depth: the maps that supervise the field
DEPENDS: tuple[str, ...] = ("ingest", "sfm", "ipsa", "depth")


def inputs(job: "Job", cfg: FieldConfig) -> dict[str, Any]:
    """The label masks it reads (name, size, mtime), so that new labels retrain."""
    if not cfg.labels:
        return {}
    folder = Path(cfg.labels).expanduser()
    if not folder.is_dir():
        return {"labels": f"missing: {folder}"}
    files = sorted(p for p in folder.rglob("*.png") if p.is_file())
    return {"labels": [[str(p.relative_to(folder)), p.stat().st_size, int(p.stat().st_mtime)] for p in files]}


def run(job: "Job", cfg: FieldConfig, progress: StageProgress) -> StageOutcome:
    ingest = outputs.IngestOutputs.load(job)
    # an unfinished set's folder may hold the checkpoint of a cut-short run: kept
    refs = outputs.stage_sets(job, "sfm").refs
    summaries = run_sets(
        job,
        progress,
        refs,
        lambda run: train_set(run, cfg, ingest),
        from_data(FieldSummary.from_json),
        keep_partial=True,
    )
    return StageOutcome(StageSets.file_name(NAME), {"psnr": {s.id: s.psnr for s in summaries}})


def label_folder(run: SetRun, cfg: FieldConfig) -> tuple[Path | None, bool]:
    """(the folder of the set's label masks, whether they are named after the user's
    photos): ``field.labels`` when given, else the ipsa stage's predictions."""
    if not cfg.labels:
        return outputs.IpsaSet.load(run.job, run.id).labels_dir, False
    folder = Path(cfg.labels).expanduser()
    if not folder.is_dir():
        raise EngineError(
            "FIELD_BAD_LABELS",
            f"the label folder {folder} does not exist",
            "give --field.labels a folder of <photo>_element.png masks, or leave it empty",
        )
    return (folder / run.name if (folder / run.name).is_dir() else folder), True


def train_set(run: SetRun, cfg: FieldConfig, ingest: outputs.IngestOutputs) -> FieldSummary:
    from ..field.train import Trainer

    name = run.name
    sfm = outputs.SfmSet.load(run.job, run.id)
    held_out = sfm.held_out(cfg.eval_every)
    labels, named_by_user = label_folder(run, cfg)
    try:
        data = sfm.photo_set(held_out, labels, ingest.source_names(run.id) if named_by_user else None)
    except ValueError as exc:
        raise EngineError(
            "FIELD_BAD_LABELS" if labels else "FIELD_BAD_INPUT",
            str(exc),
            "label masks are single-channel 8-bit PNGs of taxonomy ids, named like the photos",
        ) from None
    if labels is not None and not data.has_labels:
        run.progress.warn(
            "FIELD_NO_LABELS",
            f"{name}: no label mask in {labels} matches a photo of the set "
            "(expected <photo>_element.png); training without labels",
        )
    if cfg.sampler == "proposal":
        data.attach_depths(depth_maps(run))
    if not cfg.labels and cfg.soft_labels:
        data.attach_probabilities(probability_maps(run, sfm))
    trainer = Trainer(data, cfg, run.device)
    checkpoint = run.work / "checkpoint.pt"
    last = train(trainer, cfg, checkpoint, run.progress, name)
    run.progress.update(0, len(data.eval_views), f"{name}: rendering held-out photos")
    started = time.monotonic()
    evaluation = trainer.evaluate(scale=cfg.eval_scale)
    eval_seconds = time.monotonic() - started
    if evaluation.views and not np.isfinite(evaluation.psnr):
        raise EngineError(
            "FIELD_DIVERGED",
            f"{name}: training diverged (the held-out renders are not numbers; "
            f"{trainer.skipped} of {trainer.step} steps were skipped)",
            f"rerun the field stage with a lower learning rate, e.g. --field.lr {cfg.lr / 3:g} --force",
        )
    save_field(trainer, data, cfg, evaluation, run.work)
    checkpoint.unlink(missing_ok=True)
    summary = set_summary(run, trainer, data, cfg, evaluation, eval_seconds, last)
    if evaluation.views:
        run.progress.metric("psnr", round(evaluation.psnr, 2), "dB")
        run.progress.metric("ssim", round(evaluation.ssim, 4))
    run.progress.metric("train_seconds", round(trainer.elapsed, 1), "s")
    return summary


def probability_maps(run: SetRun, sfm: outputs.SfmSet) -> dict:
    """The ipsa stage's stored probability maps of the set's photos, warped like the photos."""
    from ..field.data import read_probability_maps

    ipsa = outputs.IpsaSet.load(run.job, run.id)
    side = run.job.config.ipsa.output_side
    maps = {}
    for name, entry in sfm.by_name.items():
        path = ipsa.probabilities(name)
        if path is not None:
            maps[name] = read_probability_maps(path, entry, side)
    return maps


def depth_maps(run: SetRun) -> list:
    """The depth stage's maps of the set (none when the stage left no record for it)."""
    try:
        return outputs.depth_maps(run.job, run.id)
    except (OSError, ValueError, KeyError):
        run.progress.warn(
            "FIELD_NO_DEPTH",
            f"{run.name}: the depth stage left no maps; the field trains on the photos alone, around the sparse points",
        )
        return []


def set_summary(
    run: SetRun,
    trainer: Any,
    data: Any,
    cfg: FieldConfig,
    evaluation: "Evaluation",
    eval_seconds: float,
    last: dict[str, float],
) -> FieldSummary:
    """``field.json`` of one set (:class:`engine.records.FieldSummary`): the split it trained on,
    steps, time, held-out scores."""
    spec = trainer.spec
    return FieldSummary(
        id=run.id,
        name=run.name,
        train=tuple(data.views[i].name for i in data.train_views),
        held_out=tuple(data.views[i].name for i in data.eval_views),
        psnr=evaluation.psnr,
        ssim=evaluation.ssim,
        scores=tuple(HeldOutScore(r.view, r.psnr, r.ssim) for r in evaluation.views),
        eval_scale=cfg.eval_scale,
        device=run.device,
        steps=trainer.step,
        train_seconds=round(trainer.elapsed, 1),
        eval_seconds=round(eval_seconds, 1),
        skipped_steps=trainer.skipped,
        labels=bool(data.has_labels),
        final_train_psnr=last.get("psnr"),
        samples_per_ray=last.get("samples_per_ray"),
        occupied_share=trainer.occupancy.occupied_share() if trainer.occupancy is not None else None,
        sampler=cfg.sampler,
        depth_views=data.depth_views,
        soft_label_views=data.soft_views,
        region=(tuple(spec.region_centre), tuple(spec.region_half)) if spec.contracted else None,
        scene_from_unit=data.scene_from_unit,
    )


def train(trainer: Any, cfg: FieldConfig, checkpoint: Path, progress: StageProgress, name: str) -> dict[str, float]:
    """Train to ``cfg.steps`` from the checkpoint if there is one, saving one every
    ``checkpoint_every`` steps and on cancel; the last step's figures."""
    if checkpoint.is_file():
        trainer.load_checkpoint(checkpoint)
        progress.warn("FIELD_RESUMED", f"{name}: resuming training at step {trainer.step} of {cfg.steps}")
    last: dict[str, float] = {}
    try:
        while trainer.step < cfg.steps:
            progress.check()
            last = trainer.train_step()
            if trainer.step % cfg.checkpoint_every == 0 and trainer.step < cfg.steps:
                trainer.save_checkpoint(checkpoint)
            progress.update(
                trainer.step,
                cfg.steps,
                f"{name}: training, PSNR {last['psnr']:.1f} dB, {last['samples_per_ray']:.0f} samples/ray",
            )
    except CancelledRun:
        trainer.save_checkpoint(checkpoint)
        raise
    return last


def save_field(trainer: Any, data: Any, cfg: FieldConfig, evaluation: "Evaluation", work: Path) -> None:
    """``field.pt`` (what rebuilds the field) and the held-out renders' previews."""
    import torch

    renders = work / "renders"
    if renders.exists():
        shutil.rmtree(renders)
    renders.mkdir()
    for row in evaluation.views:
        write_preview(renders / f"{Path(row.view).stem}.png", row.render)
    sampling = trainer.sampling
    state = {
        "spec": asdict(trainer.spec),
        "n_coarse": sampling.n_coarse,
        "n_fine": sampling.n_fine,
        "sampler": sampling.mode,
        "n_proposal": list(sampling.n_proposal),
        "fields": {
            "coarse": trainer.coarse.state_dict(),
            **({"fine": trainer.fine.state_dict()} if trainer.fine is not trainer.coarse else {}),
        },
        # the proposal sampler's coarse module is the proposal density, not a field
        "proposal": trainer.proposal,
        "occupancy": trainer.occupancy.state_dict() if trainer.occupancy is not None else None,
        "scene_from_unit": torch.as_tensor(data.scene_from_unit),
    }
    with files.atomic_file(work / FIELD_WEIGHTS) as stream:
        torch.save(state, stream)


def write_preview(path: Path, render: "ViewRender") -> None:
    """photo | render | depth | element labels, side by side (RGB PNG)."""
    import cv2

    from ..core import taxonomy
    from ..image_files import write_image

    truth = render.target
    rgb = (render.rgb * 255 + 0.5).astype(np.uint8)
    from ..mvs.maps import colourise_depth

    # by inverse depth, as the depth stage's previews: the contracted field's far shell (the
    # background, hundreds of units away) does not flatten the subject into one colour
    valid = render.opacity > 0.5
    depth_rgb = colourise_depth(np.where(valid, render.depth, np.nan).astype(np.float32))
    tiles = [truth, rgb, depth_rgb]
    if render.semantic is not None:
        palette = np.array([c.colour for c in taxonomy.ELEMENTS], np.uint8)
        tiles.append(palette[render.semantic[..., : len(taxonomy.ELEMENTS)].argmax(-1)])
    write_image(path, cv2.cvtColor(np.concatenate(tiles, 1), cv2.COLOR_RGB2BGR))
