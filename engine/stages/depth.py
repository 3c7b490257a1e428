"""Stage ``depth``: dense multi-view stereo, a depth, normal and confidence map per photo.

Per photo set, every training photo (the field's held-out photos stay out, as from
every stage that makes geometry) is matched against its best neighbours from the SfM
model by PatchMatch with slanted planes (engine/mvs/patchmatch.py), then each map keeps
the depths that its neighbours' maps agree with (engine/mvs/consistency.py). A second
pass (``depth.refine-iterations``) moves only the pixels that filter left without depth,
drawn towards the planes their reliable surroundings span (ACMP's planar prior,
engine/mvs/prior.py) and towards agreeing with the neighbours' first-pass maps (ACMM's
geometric consistency); the filter runs again on its maps. Regions too flat to match
stay holes, never floaters. Each photo of a pass is a task (engine/workers.py): one after
the other in this process, or ``--workers N`` at once on Ray, with the same maps.

Outputs in ``depth/<set id>/``: ``maps/<photo>.npz`` (engine/mvs/maps.py),
``previews/<photo>.png`` (photo | depth | normal | confidence), ``raw/`` and ``prior/`` (the
unfiltered maps of each pass: a cancelled run resumes at the next photo without one),
``depth.json`` (per photo: ``valid_share`` kept, ``first_pass_share``, ``prior_share``, seconds).
"""

from typing import TYPE_CHECKING, Any

from ..config import DepthConfig
from ..errors import EngineError
from ..records import DepthSet, StageOutcome, StageSets
from ..reporting import StageProgress
from . import outputs
from .per_set import SetRun, run_sets

if TYPE_CHECKING:
    from ..job import Job
    from ..mvs.pipeline import DepthSettings, SetInputs

NAME = "depth"
VERSION = 3  # 2: the second pass (planar priors, geometric consistency); 3: maps the same on any thread count
DEPENDS: tuple[str, ...] = ("sfm",)
MIN_MAPS = 3


def inputs(job: "Job", cfg: DepthConfig) -> dict[str, Any]:
    return {"eval_every": job.config.field.eval_every}


def run(job: "Job", cfg: DepthConfig, progress: StageProgress) -> StageOutcome:
    refs = outputs.stage_sets(job, "sfm").refs
    summaries = run_sets(job, progress, refs, lambda run: depth_set(run, cfg), DepthSet.from_json, keep_partial=True)
    maps = {ref.id: len(summary.names) for ref, summary in zip(refs, summaries, strict=True)}
    return StageOutcome(StageSets.file_name(NAME), {"maps": maps})


def depth_set(run: SetRun, cfg: DepthConfig) -> DepthSet:
    import time

    from ..mvs.pipeline import estimate_set
    from ..pool import Pool

    started = time.monotonic()
    inputs_, held_out = set_inputs(run.job, run.id)
    settings = depth_settings(cfg)
    photos = estimate_set(
        inputs_,
        settings,
        run.work,
        run.device,
        report=lambda done, total, text: run.progress.update(done, total, f"{run.name}: {text}"),
        check=run.progress.check,
        warn=run.progress.warn,
        pool=Pool(run.job.spec.pool_workers, run.device),
    )
    made = [p for p in photos if p.map]
    if len(made) < MIN_MAPS:
        missing = ", ".join(p.name for p in photos if not p.map) or "none"
        raise EngineError(
            "DEPTH_TOO_FEW_MAPS",
            f"{run.name}: multi-view stereo found depth for {len(made)} of {len(photos)} "
            f"photos (without depth: {missing})",
            "take more photos that overlap each other by more than half, from a few steps apart",
        )
    summary = DepthSet(
        run.work,
        tuple(photos),
        tuple(held_out),
        run.id,
        run.name,
        mean_valid_share=round(sum(p.valid_share for p in made) / len(made), 4),
        seconds=round(time.monotonic() - started, 2),
        device=run.device,
    )
    run.progress.metric("depth_maps", len(made))
    run.progress.metric("depth_valid_share", summary.mean_valid_share)
    return summary


def set_inputs(job: "Job", set_id: str) -> tuple["SetInputs", list[str]]:
    """A set's training photos, their cameras and the sparse points, as the library takes them, and the
    names of the photos held out (the field's: no stage that makes geometry sees them)."""
    from ..mvs.pipeline import SetInputs

    sfm = outputs.SfmSet.load(job, set_id)
    held_out = sfm.held_out(job.config.field.eval_every)
    data = sfm.photo_set(held_out)
    views = [data.views[i] for i in data.train_views]
    names = [v.name for v in views]
    return SetInputs(names, [v.image for v in views], [v.camera for v in views], data.points), held_out


def depth_settings(cfg: DepthConfig) -> "DepthSettings":
    """The multi-view stereo library's settings from the stage's options."""
    from ..mvs.patchmatch import PatchMatchOptions
    from ..mvs.pipeline import DepthSettings
    from ..mvs.prior import PriorOptions

    options = PatchMatchOptions(
        window=cfg.window,
        levels=cfg.levels,
        iterations=cfg.iterations,
        fine_iterations=cfg.fine_iterations,
        best_k=cfg.best_k,
        min_texture=cfg.min_texture,
    )
    return DepthSettings(
        cfg.max_side,
        cfg.neighbours,
        options,
        cfg.max_cost,
        cfg.min_consistent,
        cfg.max_reprojection_px,
        cfg.max_relative_depth,
        cfg.seed,
        prior=PriorOptions(weight=cfg.prior_weight) if cfg.refine_iterations > 0 else None,
        prior_iterations=cfg.refine_iterations,
        geometric_weight=cfg.geometric_weight,
    )
