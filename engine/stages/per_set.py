"""The loop every per-photo-set stage shares: one folder per set, finished sets kept."""

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any


def run_sets(workdir: Path, sets: list[dict[str, Any]], work_on: Callable[[dict[str, Any], Path], dict[str, Any]],
             manifest_name: str, *, keep_partial: bool) -> list[dict[str, Any]]:
    """Run ``work_on(photo_set, folder)`` for every set not finished yet; write the manifest.

    A set is finished when its folder holds ``done.json`` (its summary); a rerun keeps it.
    An unfinished set's folder is wiped first unless ``keep_partial`` (a stage that
    resumes from a checkpoint inside it). Returns the summaries in set order.
    """
    summaries = []
    for photo_set in sets:
        work = workdir / photo_set["id"]
        done_marker = work / "done.json"
        if done_marker.is_file():
            summaries.append(json.loads(done_marker.read_text(encoding="utf-8")))
            continue
        if work.exists() and not keep_partial:
            shutil.rmtree(work)
        work.mkdir(parents=True, exist_ok=True)
        summary = work_on(photo_set, work)
        done_marker.write_text(json.dumps(summary, indent=2), encoding="utf-8")
        summaries.append(summary)
    manifest = {"schema": 1, "sets": summaries}
    (workdir / manifest_name).write_text(json.dumps(manifest, indent=2), encoding="utf-8")
    return summaries
