"""Stage ``drafts``: restoration drafts, the clean primitive each scanned element implies.

Per photo set, per element object of the mesh stage whose label has a primitive
(``engine.drafts.elements``: column -> cylinder, wall / roof / ground -> plane patch,
beam / stele -> oriented box), a robust fit (RANSAC, then least squares) in the result
package's frame: z up, metres when the set is scaled. A cylinder's or plane's shape is
fitted to the faces the depth maps measured (not those filled from the field) when they hold
half the object's area. Each draft carries its parameters, its deviation statistics over
the object's area, the share the fit left out and the share that was measured.

Outputs in ``drafts/<set id>/done.json`` and ``drafts/drafts.json``: per set its units,
tolerance and drafts (``object`` names the mesh stage's object). The export stage puts
them into the manifest (each object's ``draft``) and the report (``drafts``).
"""

import time
from typing import TYPE_CHECKING, Any

import numpy as np

from ..config import DraftsConfig, command_line_text
from ..records import DraftRecord, DraftSet, StageOutcome, StageSets
from ..reporting import StageProgress
from . import outputs
from .per_set import SetRun, from_data, run_sets

if TYPE_CHECKING:
    from ..job import Job

NAME = "drafts"
VERSION = 3
DEPENDS: tuple[str, ...] = ("sfm", "mesh")


def inputs(job: "Job", cfg: DraftsConfig) -> dict[str, Any]:
    # the fits are made in the package's frame; the scales as the command line writes them (the
    # fingerprint of a job made when the option was a string)
    export = job.config.export
    return {"upright": export.upright, "typed_scale": command_line_text(export.typed_scale)}


def run(job: "Job", cfg: DraftsConfig, progress: StageProgress) -> StageOutcome:
    refs = outputs.stage_sets(job, "mesh").refs
    summaries = run_sets(
        job, progress, refs, lambda run: draft_set(run, cfg), from_data(DraftSet.from_json), keep_partial=False
    )
    return StageOutcome(StageSets.file_name(NAME), {"drafts": {s.id: len(s.drafts) for s in summaries}})


def draft_set(run: SetRun, cfg: DraftsConfig) -> DraftSet:
    from ..drafts.elements import PRIMITIVES, draft_of
    from ..extract.report import transform, units_of
    from ..extract.split import submesh

    started = time.monotonic()
    loaded = outputs.MeshSet.load(run.job, run.id)
    sfm_set, scale = outputs.packaged_set(run.job, outputs.sfm_summary(run.job, run.id))
    units = units_of(sfm_set)
    _, export_from_unit = loaded.package_frame(run.job, run.job.config.export.upright, scale)
    vertices = transform(export_from_unit, loaded.arrays.vertices)
    diagonal = float(np.linalg.norm(vertices.max(0) - vertices.min(0)))
    tolerance = cfg.tolerance if units == "metres" else cfg.tolerance_unscaled * diagonal
    measured = loaded.arrays.measured  # a depth map ends on the face (mesh source 0)
    elements = [o for o in loaded.objects if o.kind == "element" and o.label in PRIMITIVES]
    report = run.reporter(f"{run.name}: fitting draft {{done}} of {{total}}")
    drafts = []
    for n, entry in enumerate(elements):
        report(n, len(elements))
        object_vertices, object_faces = submesh(vertices, loaded.arrays.faces, entry.face_index)
        fit = draft_of(entry.label, object_vertices, object_faces, tolerance, measured=measured[entry.face_index])
        if fit is not None:
            drafts.append(DraftRecord(entry.name, entry.label, entry.instance, fit))
    drafted = DraftSet(run.id, run.name, units, tolerance, tuple(drafts), round(time.monotonic() - started, 2))
    if drafted.fitted:
        run.progress.metric("draft_rms", float(np.median([d.rms for d in drafted.fitted])))
    return drafted
