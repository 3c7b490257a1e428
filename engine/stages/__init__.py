"""The pipeline's stages, in order.

Each stage is a module with ``NAME``, ``VERSION`` (bumped when its outputs for the
same inputs change), ``DEPENDS`` (the stages whose outputs it reads),
``inputs(job, cfg) -> dict`` (a JSON-able description of what its outputs depend on)
and ``run(job, cfg, progress) -> dict`` (writes into ``progress.workdir``, returns a
summary for the stage record).
"""

from types import ModuleType

from ..core import names
from . import depth, drafts, export, field, ingest, ipsa, mesh, sfm, texture

PIPELINE: tuple[ModuleType, ...] = (ingest, sfm, ipsa, depth, field, mesh, texture, drafts, export)
BY_NAME: dict[str, ModuleType] = {stage.NAME: stage for stage in PIPELINE}
assert tuple(BY_NAME) == names.STAGES, "engine/core/names.py lists the stages in pipeline order"
