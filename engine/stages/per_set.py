"""The loop every per-photo-set stage shares: one folder per set, finished sets kept, and
the one object a set's work gets (:class:`SetRun`)."""

import json
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .. import files
from ..records import SetRef, StageSets

if TYPE_CHECKING:
    from ..job import Job
    from ..reporting import StageProgress


def torch_device(job: "Job") -> str:
    """ "cuda" or "cpu": the device the job asked for (``--device``), as torch names it."""
    from ..device import detect_device

    return "cuda" if detect_device(job.spec.device).startswith("cuda") else "cpu"


@dataclass
class SetRun:
    """One photo set's turn in a stage: the job, the set, the stage's progress (reporting and
    cancel) and the set's own folder."""

    job: "Job"
    set: SetRef
    progress: "StageProgress"
    work: Path

    @property
    def id(self) -> str:
        return self.set.id

    @property
    def name(self) -> str:
        return self.set.name

    @cached_property
    def device(self) -> str:
        return torch_device(self.job)

    def reporter(self, message: str) -> Callable[[int, int], None]:
        """A ``(done, total)`` progress callback that is also a cancellation point;
        ``message`` may use ``{done}`` and ``{total}``."""

        def report(done: int, total: int) -> None:
            self.progress.check()
            self.progress.update(done, total, message.format(done=done, total=total))

        return report


def run_sets(
    job: "Job",
    progress: "StageProgress",
    sets: Sequence[SetRef],
    work_on: Callable[[SetRun], dict[str, Any]],
    *,
    keep_partial: bool,
) -> list[dict[str, Any]]:
    """Run ``work_on(SetRun)`` for every set not finished yet; write the stage's manifest
    (:class:`engine.records.StageSets`, ``<stage>.json``).

    Each set's summary goes into its folder as ``<stage>.json`` (what later stages read) and
    ``done.json``: a set is finished when its folder holds ``done.json``; a rerun keeps it.
    An unfinished set's folder is wiped first unless ``keep_partial`` (a stage that
    resumes from a checkpoint inside it). Returns the summaries in set order.
    """
    summaries = []
    for ref in sets:
        work = progress.workdir / ref.id
        done_marker = work / "done.json"
        if done_marker.is_file():
            try:
                summaries.append(json.loads(done_marker.read_text(encoding="utf-8")))
                continue
            except (OSError, ValueError):
                pass  # a summary cut short: the set is redone
        if work.exists() and not keep_partial:
            shutil.rmtree(work)
        work.mkdir(parents=True, exist_ok=True)
        summary = work_on(SetRun(job, ref, progress, work))
        files.write_json(work / StageSets.file_name(progress.stage), summary)  # what the later stages read
        files.write_json(done_marker, summary)
        summaries.append(summary)
    StageSets(progress.stage, tuple(summaries)).write(progress.workdir)
    return summaries
