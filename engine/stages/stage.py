"""The one interface every stage module has (issue 33), checked by the type checker (the
pipeline's tuple is typed with it) and by ``tests/engine/test_layout.py``.

A stage is a module, not a class: its functions are the orchestration, and what it needs
of a job it reads through ``engine.stages.outputs`` and ``engine.records``.

- ``NAME``: the stage's name (``engine.core.names.STAGES`` lists them in pipeline order);
- ``VERSION``: bumped when its outputs for the same inputs change, so old records are redone;
- ``DEPENDS``: the stages whose outputs it reads, all before it in the pipeline;
- ``inputs(job, cfg)``: what else its outputs depend on, JSON-able (folders' contents, weights);
- ``run(job, cfg, progress)``: writes into ``progress.workdir`` and returns its
  ``engine.records.StageOutcome`` (the file holding its result, and a summary for people), which
  the runner commits in the stage's ``record.json`` (``engine.records.StageRecord``).

``cfg`` is the stage's own section of the job's configuration (``engine.config``).
"""

from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

if TYPE_CHECKING:
    from ..job import Job
    from ..records import StageOutcome
    from ..reporting import StageProgress


@runtime_checkable
class Stage(Protocol):
    NAME: str
    VERSION: int
    DEPENDS: tuple[str, ...]

    def inputs(self, job: "Job", cfg: Any) -> dict[str, Any]: ...

    def run(self, job: "Job", cfg: Any, progress: "StageProgress") -> "StageOutcome": ...
