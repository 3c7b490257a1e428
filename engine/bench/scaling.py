"""``python -m engine.bench scaling --scene DIR [--counts 30,60,120,240] [--exhaustive-up-to 60]
[--modes retrieval,exhaustive] [--shuffle] [--preset draft]``: how structure-from-motion grows
with the photo count (issue 36, item 3).

The scene is a sample rendered with many photos (``tools/samples.py --scene street --photos
240``); each count takes every k-th of its photos (the same street, photographed more densely),
linked into a folder of its own. With ``--shuffle`` the links' names are permuted, as when two
cameras or two campaigns share a folder and the names no longer follow the walk. Each count runs
the engine to the sfm stage once per pairing mode (``--sfm.matching``; exhaustive only up to
``--exhaustive-up-to`` photos: it grows with the square of the count). Measured per run:

- pairs matched, the seconds of retrieval, matching and mapping (the set's ``sfm.json``), and the
  whole run's wall time;
- the engine process's peak resident memory (``wait4``'s ``ru_maxrss``);
- photos registered, the cameras' distance from the truth after one similarity (mean, largest),
  and the sparse points' median distance to the true surface.

Prints one table (with the matching time per photo, whose flatness past 60 photos is what
"about linear" means) and writes JSON (``bench/out/scaling-<scene>.json``).
"""

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..core.geometry import align_similarity
from .engine_run import REPO
from .sfm import machine

HELP = "structure-from-motion's pairs, time, memory and accuracy as the photos grow"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """This benchmark's command-line options (``python -m engine.bench scaling --help``)."""
    parser.add_argument("--scene", required=True, help="a sample scene with many photos (tools/samples.py)")
    parser.add_argument("--counts", default="30,60,120,240", help="photo counts, comma-separated")
    parser.add_argument("--modes", default="retrieval,exhaustive", help="--sfm.matching values, comma-separated")
    parser.add_argument("--exhaustive-up-to", type=int, default=60, help="run exhaustive matching up to this count")
    parser.add_argument("--shuffle", action="store_true", help="names that do not follow the walk")
    parser.add_argument("--preset", default="draft", help="the engine preset to run")
    parser.add_argument("--work", help="folder for the jobs (default bench/work); reused")
    parser.add_argument("--out", help="the JSON file to write (default bench/out/scaling-<scene>.json)")


def main(args: argparse.Namespace) -> int:
    from .ground_truth import read_sample_truth

    scene = Path(args.scene).resolve()
    truth = read_sample_truth(scene)
    work = Path(args.work or REPO / "bench" / "work").resolve() / f"scaling-{scene.name}"
    photos = sorted((scene / "images").iterdir())
    rows = []
    for count in (int(c) for c in args.counts.split(",")):
        folder = link_photos(photos, count, work / f"photos-{count}{'-shuffled' if args.shuffle else ''}", args.shuffle)
        for mode in args.modes.split(","):
            if mode == "exhaustive" and count > args.exhaustive_up_to:
                continue
            job = work / f"job-{count}-{mode}{'-shuffled' if args.shuffle else ''}"
            row = {"photos": count, "mode": mode, **run_sfm(job, folder, mode, args.preset)}
            row.update(against_truth(job, truth))
            rows.append(row)
            print_row(row)
    result = {"scene": scene.name, "shuffled": args.shuffle, "preset": args.preset, "rows": rows, **machine()}
    print_table(result)
    out = Path(args.out) if args.out else REPO / "bench" / "out" / f"scaling-{scene.name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(f"wrote {out}")
    return 0


def link_photos(photos: list[Path], count: int, folder: Path, shuffle: bool) -> Path:
    """``count`` of ``photos`` (every k-th) linked into ``folder``; shuffled: named ``RANK_NAME``
    in a seeded random order."""
    chosen = photos[:: max(1, len(photos) // count)][:count]
    if len(chosen) < count:
        raise SystemExit(f"the scene has {len(photos)} photos, fewer than the {count} asked for")
    folder.mkdir(parents=True, exist_ok=True)
    order = np.random.default_rng(0).permutation(count) if shuffle else np.arange(count)
    for rank, photo in zip(order, chosen):
        link = folder / (f"{rank:03d}_{photo.name}" if shuffle else photo.name)
        if not link.exists():
            link.symlink_to(photo)
    return folder


def run_sfm(job: Path, folder: Path, mode: str, preset: str) -> dict[str, Any]:
    """The engine to the sfm stage with ``--sfm.matching mode``: its figures and peak memory."""
    command = [sys.executable, "-m", "engine", "run", "--job", str(job), "--json", "--photos", f"street={folder}"]
    command += ["--preset", preset, "--until", "sfm", "--sfm.matching", mode]
    started = time.monotonic()
    with open(job.parent / f"{job.name}.log", "w") as log:
        process = subprocess.Popen(command, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(process.pid, 0)
    process.returncode = os.waitstatus_to_exitcode(status)
    if process.returncode != 0:
        raise RuntimeError(f"the engine failed on {job.name}: see {job.parent / (job.name + '.log')}")
    summary = json.loads((job / "sfm" / "street" / "sfm.json").read_text(encoding="utf-8"))
    seconds = summary["seconds"]
    return {
        "matching": summary["matching"],
        "pairs": summary["pairs"],
        "retrieve_s": seconds.get("retrieve", 0.0),
        "match_s": seconds["match"],
        "map_s": seconds["map"],
        "wall_s": time.monotonic() - started,
        "peak_memory_gib": usage.ru_maxrss / 2**20,  # kilobytes on Linux
        "registered": summary["registered"],
    }


def against_truth(job: Path, truth: Any) -> dict[str, Any]:
    """The set's cameras and sparse points against the truth, after one similarity (Umeyama)."""
    from ..records import SfmCameras
    from .control import sparse_surface

    placed = [c for c in SfmCameras.read(job / "sfm" / "street").images if c.registered]
    ours = np.array([c.camera().center for c in placed])
    true = np.array([truth.cameras[c.name.split("_")[-1]].center for c in placed])
    fit = align_similarity(ours, true)
    distance = np.linalg.norm(fit.apply(ours) - true, axis=1)
    sparse = sparse_surface(job / "sfm" / "street", truth, fit.matrix())
    return {
        "cameras_mean_mm": float(distance.mean() * 1000),
        "cameras_max_mm": float(distance.max() * 1000),
        "sparse_median_mm": sparse["sparse_median_m"] * 1000,
    }


HEADER = (
    f"{'photos':>6} {'mode':>10} {'pairs':>6} {'retr s':>7} {'match s':>8} {'ms/photo':>9} {'map s':>7} "
    f"{'peak GiB':>8} {'reg':>4} {'cam mm':>7} {'max mm':>7} {'sparse mm':>9}"
)


def print_row(r: dict[str, Any]) -> None:
    per_photo = (r["retrieve_s"] + r["match_s"]) / r["photos"] * 1000
    print(
        f"{r['photos']:>6} {r['mode']:>10} {r['pairs']:>6} {r['retrieve_s']:>7.1f} {r['match_s']:>8.1f} "
        f"{per_photo:>9.0f} {r['map_s']:>7.1f} {r['peak_memory_gib']:>8.2f} {r['registered']:>4} "
        f"{r['cameras_mean_mm']:>7.2f} {r['cameras_max_mm']:>7.2f} {r['sparse_median_mm']:>9.2f}",
        flush=True,
    )


def print_table(result: dict[str, Any]) -> None:
    order = "shuffled names" if result["shuffled"] else "names in the order taken"
    print(f"\nscaling: {result['scene']}, {order}, preset {result['preset']}, {result['cpus']} CPUs")
    print(HEADER)
    for row in result["rows"]:
        print_row(row)
