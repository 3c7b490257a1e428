"""Running stages over a job: skip what is done, resume what was cut short.

A stage is skipped when its record's fingerprint matches the fingerprint of its
current inputs (its ``inputs()``, its configuration section, its version, and the
fingerprints of the stages it depends on), so a change anywhere upstream redoes
exactly the stages it affects. A stage whose files were damaged or deleted since it
finished (its record lists them with sizes and hashes) is redone, with a warning, rather
than skipped.
"""

import time
from typing import Any

from . import __version__
from .config import section_fingerprint_values
from .core import protocol
from .core.names import STAGE_RECORD
from .errors import EngineError
from .job import Job, fingerprint
from .records import StageRecord
from .reporting import Reporter, StageProgress
from .stages import BY_NAME, PIPELINE
from .stages.stage import Stage


def stage_fingerprint(job: Job, stage: Stage) -> tuple[str, dict[str, Any]]:
    cfg = getattr(job.config, stage.NAME)
    upstream = {}
    for name in stage.DEPENDS:
        record = job.record(name)
        if record is None:
            raise EngineError(
                "STAGE_NOT_READY",
                f"stage {stage.NAME!r} needs the outputs of {name!r}, which are not in {job.root}",
                f"run the whole pipeline (python -m engine run --job {job.root}) or the {name!r} stage first",
            )
        damage = job.damage(name, record)
        if damage is not None:
            raise EngineError(
                "OUTPUT_DAMAGED",
                f"stage {stage.NAME!r} reads the outputs of {name!r}, and {damage}",
                f"run the whole pipeline (python -m engine run --job {job.root}): it redoes {name!r} first",
            )
        upstream[name] = record.fingerprint
    description = {
        "stage": stage.NAME,
        "version": stage.VERSION,
        "config": section_fingerprint_values(cfg),
        "upstream": upstream,
        "inputs": stage.inputs(job, cfg),
    }
    return fingerprint(description), description


def run_stage(job: Job, stage: Stage, reporter: Reporter, *, force: bool = False) -> StageRecord:
    """Run one stage unless its outputs are current; returns its record."""
    reporter.cancel.raise_if_set()
    job.finish_commit(stage.NAME)
    stage_fp, description = stage_fingerprint(job, stage)
    record = job.record(stage.NAME)
    if not force and record is not None and record.fingerprint == stage_fp:
        damage = job.damage(stage.NAME, record)
        if damage is None:
            reporter.send(protocol.Stage(stage.NAME, "skipped"))
            return record
        reporter.send(protocol.WarningMessage("OUTPUT_DAMAGED", f"{damage}; redoing the {stage.NAME} stage"))
    elif not force and (job.stage_dir(stage.NAME) / STAGE_RECORD).exists() and record is None:
        record_file = job.stage_dir(stage.NAME) / STAGE_RECORD
        reporter.send(
            protocol.WarningMessage("OUTPUT_DAMAGED", f"{record_file} is damaged; redoing the {stage.NAME} stage")
        )
    reporter.send(protocol.Stage(stage.NAME, "started"))
    started = time.monotonic()
    workdir, resumed = job.begin_stage(stage.NAME, stage_fp)
    progress = StageProgress(stage.NAME, reporter, workdir, resumed)
    outputs = stage.run(job, getattr(job.config, stage.NAME), progress)
    seconds = round(time.monotonic() - started, 3)
    record = StageRecord(
        stage.NAME, stage_fp, __version__, time.strftime("%Y-%m-%dT%H:%M:%S%z"), seconds, resumed, description, outputs
    )
    job.commit_stage(stage.NAME, record)
    reporter.send(protocol.Stage(stage.NAME, "finished", seconds))
    return record


def run_pipeline(
    job: Job, reporter: Reporter, *, until: str | None = None, only: str | None = None, force: bool = False
) -> None:
    """Run the pipeline (or the single stage ``only``) and send the ``result``."""
    if only is not None:
        stages = [BY_NAME[only]]
    else:
        names = [s.NAME for s in PIPELINE]
        last = names.index(until) if until else len(names) - 1
        stages = list(PIPELINE[: last + 1])
    last_record = None
    for stage in stages:
        reporter.current_stage = stage.NAME
        last_record = run_stage(job, stage, reporter, force=force and stage is stages[-1])
    assert last_record is not None
    name = last_record.stage
    reporter.send(protocol.Result(str(job.stage_dir(name) / last_record.outputs.manifest), name))
