"""``python -m engine.bench workers --job JOB [--set ID] [--counts 1,2]``: the depth stage's wall time
in this process and on Ray workers, and whether the maps are the same (issue 36, item 4).

A finished job's set (its SfM model and photos, as the depth stage reads them) goes through the
depth stage's work (``engine.mvs.pipeline.estimate_set``, both passes and the filter) once per
way of running it, each into a fresh folder:

- ``one process`` (``--workers 1``, the default): each photo in turn, with all of torch's threads;
- ``one process, 1 thread``: the same on one thread (what one Ray worker computes with);
- ``Ray, k workers`` for each k of ``--counts``: a local Ray instance of k CPUs (``--workers k``;
  with k = 1 a Ray instance all the same, the baseline of the Ray rows), one thread a task.

Each row: seconds for the set (the Ray instance started before; its start is its own column),
seconds per photo, the speed-up against ``one process``, and how many of the set's filtered maps
are bit for bit those of ``one process``. Prints one table and writes JSON
(``bench/out/workers-<job>.json``).
"""

import argparse
import json
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from .engine_run import REPO

HELP = "the depth stage's wall time in this process and on 1, 2, ... Ray workers; the maps compared"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """This benchmark's command-line options (``python -m engine.bench workers --help``)."""
    parser.add_argument("--job", required=True, help="a job whose sfm stage is done")
    parser.add_argument("--set", help="the photo set's id (default: the first)")
    parser.add_argument("--counts", default="1,2", help="Ray worker counts, comma-separated")
    parser.add_argument("--out", help="the JSON file to write (default bench/out/workers-<job>.json)")


def main(args: argparse.Namespace) -> int:
    import torch

    from ..job import Job
    from ..pool import Pool
    from ..stages.depth import depth_settings, set_inputs
    from ..workers import Workers, stop
    from .sfm import machine

    job = Job.open(Path(args.job).resolve())
    set_id = args.set or job.spec.photo_sets[0].id
    inputs, _held_out = set_inputs(job, set_id)
    settings = depth_settings(job.config.depth)
    work = REPO / "bench" / "work" / f"workers-{job.root.name}"
    threads = torch.get_num_threads()
    runs: list[tuple[str, Any, int]] = [("one process", None, threads), ("one process, 1 thread", None, 1)]
    runs += [(f"Ray, {k} worker{'s' if k > 1 else ''}", k, 1) for k in (int(c) for c in args.counts.split(","))]
    rows = []
    for label, count, task_threads in runs:
        torch.set_num_threads(threads if count else task_threads)
        started = time.monotonic()
        pool = Pool(Workers(count or 1), on_ray=count is not None)
        start_seconds = time.monotonic() - started
        folder = work / label.replace(" ", "-").replace(",", "")
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
        started = time.monotonic()
        records = estimate(inputs, settings, folder, pool)
        seconds = time.monotonic() - started
        stop()
        rows.append({"run": label, "workers": count, "threads_a_task": task_threads, "folder": str(folder)})
        rows[-1].update(seconds=round(seconds, 1), per_photo=round(seconds / len(records), 2))
        rows[-1].update(ray_start_seconds=round(start_seconds, 1) if count else None)
        print(f"{label:<26}{seconds:>8.1f} s", flush=True)
    torch.set_num_threads(threads)
    compare(rows)
    result = {"job": job.root.name, "set": set_id, "photos": len(inputs.names), "rows": rows, "machine": machine()}
    print_table(result)
    out = Path(args.out) if args.out else REPO / "bench" / "out" / f"workers-{job.root.name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(f"wrote {out}")
    return 0


def estimate(inputs: Any, settings: Any, folder: Path, pool: Any) -> list[Any]:
    from ..mvs.pipeline import estimate_set

    def report(done: int, total: int, text: str) -> None:
        return None

    return estimate_set(
        inputs, settings, folder, "cpu", report=report, check=lambda: None, warn=lambda *a: None, pool=pool
    )


def compare(rows: list[dict[str, Any]]) -> None:
    """Each row's speed-up against ``one process`` and its maps compared with that row's, bit for bit."""
    reference = next(r for r in rows if r["run"] == "one process")
    names = sorted(p.name for p in (Path(reference["folder"]) / "maps").glob("*.npz"))
    for row in rows:
        row["speedup"] = round(reference["seconds"] / row["seconds"], 2)
        same = 0
        for name in names:
            ours, theirs = (np.load(Path(r["folder"]) / "maps" / name) for r in (row, reference))
            same += all(np.array_equal(ours[k], theirs[k], equal_nan=ours[k].dtype.kind == "f") for k in ours.files)
        row["identical_maps"] = f"{same}/{len(names)}"


def print_table(result: dict[str, Any]) -> None:
    print(f"\n{result['job']} / {result['set']}: {result['photos']} photos, {result['machine']['cpus']} CPUs")
    print(f"{'run':<26}{'seconds':>9}{'per photo':>11}{'speed-up':>10}{'Ray start':>11}{'same maps':>11}")
    for r in result["rows"]:
        start = f"{r['ray_start_seconds']:.1f} s" if r["ray_start_seconds"] is not None else "-"
        print(
            f"{r['run']:<26}{r['seconds']:>9.1f}{r['per_photo']:>11.2f}{r['speedup']:>9.2f}x"
            f"{start:>11}{r['identical_maps']:>11}"
        )
