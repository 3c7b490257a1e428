"""``python -m engine.bench depth --job JOB``: the depth stage's two passes on a job's photos,
against the first pass alone, in the same run.

The job's SfM output and its options (``depth.*``) are read; every set's training photos
(the field's held-out ones stay out, as in the stage) get depth maps twice in a temporary
folder: with ``depth.refine-iterations 0`` (the PatchMatch pass and the cross-view filter:
the baseline) and with the job's own second pass (planar priors and geometric consistency,
engine/mvs/prior.py), the first pass' maps shared. Per photo: the share of its pixels with a
kept depth, each pass' seconds, and the share the planar prior covered. Prints a table and
writes JSON (``bench/out/depth-<job name>.json``); ``--pictures DIR`` writes, per photo, the
photo | first pass | both passes depth maps.

Nothing in the job is changed.
"""

import argparse
import dataclasses
import json
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from .engine_run import REPO

HELP = "the depth stage's second pass against the first pass alone, on a finished job's photos"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """This benchmark's command-line options (``python -m engine.bench depth --help``)."""
    parser.add_argument("--job", required=True, help="a job whose sfm stage is done (python -m engine run)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--pictures", help="write photo | first pass | both passes PNGs here")
    parser.add_argument("--out", help="the JSON file to write (default bench/out/depth-<job>.json)")


def main(args: Any) -> int:
    from ..job import Job
    from ..stages import outputs
    from ..stages.depth import depth_settings

    job = Job.open(Path(args.job).resolve())
    settings = depth_settings(job.config.depth)
    if settings.prior is None:
        print("the job's depth.refine-iterations is 0: there is no second pass to measure")
        return 2
    rows: list[dict[str, Any]] = []
    for ref in outputs.stage_sets(job, "sfm").refs:
        sfm = outputs.SfmSet.load(job, ref.id)
        data = sfm.photo_set(sfm.held_out(job.config.field.eval_every))
        rows += _measure_set(ref.id, [data.views[i] for i in data.train_views], data.points, settings, args)
    _print(rows)
    out = Path(args.out) if args.out else REPO / "bench" / "out" / f"depth-{job.root.name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"job": str(job.root), "device": args.device, "photos": rows}, indent=2), "utf-8")
    print(f"wrote {out}")
    return 0


def _measure_set(set_id: str, views: list, points: Any, settings: Any, args: Any) -> list[dict[str, Any]]:
    """One set's photos through the first pass alone and through both passes (the first pass'
    maps shared): a row per photo and one for the set."""
    from ..mvs.maps import DepthMap
    from ..mvs.pipeline import SetInputs, estimate_set

    inputs = SetInputs([v.name for v in views], [v.image for v in views], [v.camera for v in views], points)
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="yingzao-bench-depth-") as folder:
        one, two = Path(folder) / "one", Path(folder) / "two"
        one.mkdir()
        two.mkdir()
        quiet: dict[str, Any] = {"report": lambda *a: None, "check": lambda: None, "warn": lambda *a: None}
        started = time.monotonic()
        first = estimate_set(inputs, dataclasses.replace(settings, prior=None), one, args.device, **quiet)
        first_seconds = time.monotonic() - started
        shutil.copytree(one / "raw", two / "raw", dirs_exist_ok=True)  # the same first pass
        started = time.monotonic()
        both = estimate_set(inputs, settings, two, args.device, **quiet)
        second_seconds = time.monotonic() - started
        for view, a, b in zip(views, first, both, strict=True):
            rows.append(
                {
                    "set": set_id,
                    "photo": view.name,
                    "first_pass_share": a.valid_share if a.map else None,
                    "both_passes_share": b.valid_share if b.map else None,
                    "prior_share": b.prior_share,
                    "first_pass_seconds": a.seconds,
                    "second_pass_seconds": b.prior_seconds,
                }
            )
            if args.pictures and a.map and b.map:
                _picture(Path(args.pictures), set_id, view, DepthMap.load(one / a.map), DepthMap.load(two / b.map))
    rows.append(
        {
            "set": set_id,
            "photo": "all (stage seconds)",
            "first_pass_share": _mean(rows, set_id, "first_pass_share"),
            "both_passes_share": _mean(rows, set_id, "both_passes_share"),
            "prior_share": _mean(rows, set_id, "prior_share"),
            "first_pass_seconds": round(first_seconds, 2),
            "second_pass_seconds": round(second_seconds, 2),
        }
    )
    return rows


def _mean(rows: list[dict[str, Any]], set_id: str, key: str) -> float | None:
    values = [r[key] for r in rows if r["set"] == set_id and r[key] is not None and not r["photo"].startswith("all")]
    return round(float(np.mean(values)), 4) if values else None


def _print(rows: list[dict[str, Any]]) -> None:
    def cell(value: Any, digits: str) -> str:
        return "-" if value is None else format(value, digits)

    print(f"{'set':<16}{'photo':<22}{'1st pass kept':>14}{'both kept':>11}{'prior':>7}{'1st s':>8}{'2nd s':>8}")
    for r in rows:
        print(
            f"{r['set']:<16}{r['photo']:<22}{cell(r['first_pass_share'], '.3f'):>14}"
            f"{cell(r['both_passes_share'], '.3f'):>11}{cell(r['prior_share'], '.2f'):>7}"
            f"{cell(r['first_pass_seconds'], '.2f'):>8}{cell(r['second_pass_seconds'], '.2f'):>8}"
        )
    print("(seconds: each photo's PatchMatch; the 'all' rows: the whole set, filters and previews included)")


def _picture(folder: Path, set_id: str, view: Any, first: Any, both: Any) -> None:
    import cv2

    from ..mvs.maps import colourise_depth

    folder.mkdir(parents=True, exist_ok=True)
    h, w = first.depth.shape
    photo = cv2.resize(view.image, (w, h), interpolation=cv2.INTER_AREA)
    lo, hi = np.nanpercentile(first.depth, [2, 98]) if np.isfinite(first.depth).any() else (0.0, 1.0)
    tiles = [photo] + [colourise_depth(np.clip(m.depth, lo, hi)) for m in (first, both)]
    cv2.imwrite(
        str(folder / f"{set_id}-{Path(view.name).stem}.png"), cv2.cvtColor(np.concatenate(tiles, 1), cv2.COLOR_RGB2BGR)
    )
