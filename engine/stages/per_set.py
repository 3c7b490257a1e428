"""The loop every per-photo-set stage shares: one folder per set, finished sets kept, and
the one object a set's work gets (:class:`SetRun`)."""

import json
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, TypeVar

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


class SetSummary(Protocol):
    """What a stage's work on one set returns: a record of :mod:`engine.records` (``SfmSummary``,
    ``DepthSet``, ``FieldSummary``, ...), written as the set's ``<stage>.json``."""

    def to_json(self) -> dict[str, Any]: ...


Summary = TypeVar("Summary", bound=SetSummary)


def run_sets(
    job: "Job",
    progress: "StageProgress",
    sets: Sequence[SetRef],
    work_on: Callable[[SetRun], Summary],
    parse: Callable[[Path, dict[str, Any]], Summary],
    *,
    keep_partial: bool,
) -> list[Summary]:
    """Run ``work_on(SetRun)`` for every set not finished yet; write the stage's manifest
    (:class:`engine.records.StageSets`, ``<stage>.json``).

    Each set's summary goes into its folder as ``<stage>.json`` (what later stages read) and
    ``done.json``: a set is finished when its folder holds ``done.json`` and ``parse(folder,
    its JSON)`` reads it back; a rerun keeps it. A summary cut short, or one an older version
    wrote with other fields, has its set redone. An unfinished set's folder is wiped first
    unless ``keep_partial`` (a stage that resumes from a checkpoint inside it). Returns the
    summaries in set order.
    """
    summaries = []
    for ref in sets:
        work = progress.workdir / ref.id
        done = finished(work, parse)
        if done is not None:
            summaries.append(done)
            continue
        if work.exists() and not keep_partial:
            shutil.rmtree(work)
        work.mkdir(parents=True, exist_ok=True)
        summary = work_on(SetRun(job, ref, progress, work))
        data = summary.to_json()
        files.write_json(work / StageSets.file_name(progress.stage), data)  # what the later stages read
        files.write_json(work / DONE, data)
        summaries.append(summary)
    StageSets(progress.stage, tuple(s.to_json() for s in summaries)).write(progress.workdir)
    return summaries


DONE = "done.json"


def from_data(from_json: Callable[[dict[str, Any]], Summary]) -> Callable[[Path, dict[str, Any]], Summary]:
    """``run_sets``' parser for a record that does not need its folder (all but ``DepthSet``)."""
    return lambda _folder, data: from_json(data)


def finished(work: Path, parse: Callable[[Path, dict[str, Any]], Summary]) -> Summary | None:
    """The summary of a set finished before (its ``done.json`` read back), None when it is not."""
    marker = work / DONE
    if not marker.is_file():
        return None
    try:
        return parse(work, json.loads(marker.read_text(encoding="utf-8")))
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None  # cut short, or fields this version does not read: the set is redone
