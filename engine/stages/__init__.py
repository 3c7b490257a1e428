"""The pipeline's stages, in order. Each is a module with the interface of
:class:`engine.stages.stage.Stage` (NAME, VERSION, DEPENDS, inputs, run).
"""

from ..core import names
from . import depth, drafts, export, field, ingest, ipsa, mesh, sfm, texture
from .stage import Stage

PIPELINE: tuple[Stage, ...] = (ingest, sfm, ipsa, depth, field, mesh, texture, drafts, export)
BY_NAME: dict[str, Stage] = {stage.NAME: stage for stage in PIPELINE}
assert tuple(BY_NAME) == names.STAGES, "engine/core/names.py lists the stages in pipeline order"
