"""``python -m engine.bench fusion --job JOB [--set ID] [--resolutions 192,384,576]``: the fusion
volume's memory and time, the whole lattice against blocks (issue 36, item 3).

A finished job's depth maps (the depth stage's) are fused as the mesh stage fuses them
(``mesh.method mvs``: the region their points fill, the truncation of ``mesh.truncation``
cells) at each lattice resolution twice, each in a fresh process: the whole lattice over the
region's bounds (``surface.fuse_depths`` + ``surface.fused_surface``, as before blocks) and a
block at a time (``blocks.fused_blocks``, what the mesh stage runs). Measured: the process's
peak resident memory above what it held with the depth maps loaded, seconds, faces, the
lattice's points, and how far the two surfaces' vertices are apart (they should be the same
surface).

Prints one table and writes JSON (``bench/out/fusion-<job>.json``).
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

from .engine_run import REPO

HELP = "the fusion volume's peak memory and time, whole lattice against blocks"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """This benchmark's command-line options (``python -m engine.bench fusion --help``)."""
    parser.add_argument("--job", required=True, help="a job whose depth stage is done")
    parser.add_argument("--set", help="the photo set's id (default: the first)")
    parser.add_argument("--resolutions", default="192,384,576", help="mesh.resolution values, comma-separated")
    parser.add_argument("--one", choices=("whole", "blocks"), help=argparse.SUPPRESS)  # one run, in its own process
    parser.add_argument("--resolution", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--surface", help=argparse.SUPPRESS)
    parser.add_argument("--out", help="the JSON file to write (default bench/out/fusion-<job>.json)")


def main(args: argparse.Namespace) -> int:
    job = Path(args.job).resolve()
    set_id = args.set or json.loads((job / "depth" / "depth.json").read_text())["sets"][0]["id"]
    if args.one:
        print(json.dumps(fuse_once(job, set_id, args.one, args.resolution, Path(args.surface))))
        return 0
    rows = []
    for resolution in (int(r) for r in args.resolutions.split(",")):
        runs = {mode: in_process(job, set_id, mode, resolution) for mode in ("whole", "blocks")}
        apart = vertex_offset(runs["whole"].pop("surface"), runs["blocks"].pop("surface"))
        rows.append({"resolution": resolution, **{f"{m}_{k}": v for m, r in runs.items() for k, v in r.items()}})
        rows[-1]["vertices_apart_cells"] = apart
        print_row(rows[-1])
    result = {"job": job.name, "set": set_id, "rows": rows, "cpus": len(os.sched_getaffinity(0))}
    print_table(result)
    out = Path(args.out) if args.out else REPO / "bench" / "out" / f"fusion-{job.name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(f"wrote {out}")
    return 0


def in_process(job: Path, set_id: str, mode: str, resolution: int) -> dict[str, Any]:
    """One fusion in a fresh process (its peak memory is its own): its figures and surface file."""
    surface = REPO / "bench" / "work" / f"fusion-{job.name}-{mode}-{resolution}.npz"
    surface.parent.mkdir(parents=True, exist_ok=True)
    command = [sys.executable, "-m", "engine.bench", "fusion", "--job", str(job), "--set", set_id]
    command += ["--one", mode, "--resolution", str(resolution), "--surface", str(surface)]
    done = subprocess.run(command, cwd=REPO, capture_output=True, text=True, check=True)
    return {**json.loads(done.stdout.strip().splitlines()[-1]), "surface": str(surface)}


def fuse_once(job: Path, set_id: str, mode: str, resolution: int, surface_file: Path) -> dict[str, Any]:
    """The set's depth maps fused at ``resolution``, whole or in blocks; the surface saved."""
    import torch

    from ..config import MeshConfig
    from ..extract import surface as extraction
    from ..extract.blocks import fused_blocks
    from ..stages import outputs

    torch.set_grad_enabled(False)
    depths = [extraction.DepthView(m.camera, m.depth) for m in outputs.depth_maps(job, set_id)]
    cfg = MeshConfig()
    region = extraction.points_region(
        extraction.measured_points(depths), [d.camera for d in depths], resolution, cfg.min_views
    )
    band = cfg.truncation * region.spacing
    before = reset_peak()
    started = time.monotonic()
    if mode == "whole":
        tsdf, weight = extraction.fuse_depths(depths, region, band, cfg.band_stretch)
        surface = extraction.fused_surface(tsdf, weight, region)
    else:
        surface = fused_blocks(depths, region, band, cfg.band_stretch)
    seconds = time.monotonic() - started
    peak = _status_kib("VmHWM")
    np.savez(surface_file, vertices=surface.vertices, faces=surface.faces, spacing=region.spacing)
    return {
        "seconds": seconds,
        "memory_gib": (peak - before) / 2**20,
        "faces": len(surface.faces),
        "lattice_points": int(np.prod(region.counts)),
    }


def _status_kib(key: str) -> int:
    """A figure of /proc/self/status in KiB (Linux): VmRSS now, VmHWM the peak."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    raise KeyError(key)


def reset_peak() -> int:
    """The resident memory now (KiB), the process's peak reset to it (Linux's clear_refs 5)."""
    import gc

    gc.collect()
    Path("/proc/self/clear_refs").write_text("5")
    return _status_kib("VmRSS")


def vertex_offset(first: str, second: str) -> float:
    """The largest distance from a vertex of one surface to the other's nearest vertex, in cells."""
    from scipy.spatial import cKDTree

    a, b = np.load(first), np.load(second)
    distance, _ = cKDTree(a["vertices"]).query(b["vertices"])
    return float(distance.max() / float(a["spacing"]))


HEADER = (
    f"{'resolution':>10} {'lattice':>12} {'whole GiB':>9} {'blocks GiB':>10} {'ratio':>6} "
    f"{'whole s':>8} {'blocks s':>8} {'faces':>9} {'faces':>9} {'apart':>8}"
)


def print_row(r: dict[str, Any]) -> None:
    ratio = r["whole_memory_gib"] / max(r["blocks_memory_gib"], 1e-6)
    print(
        f"{r['resolution']:>10} {r['whole_lattice_points']:>12} {r['whole_memory_gib']:>9.2f} "
        f"{r['blocks_memory_gib']:>10.2f} {ratio:>6.1f} {r['whole_seconds']:>8.1f} {r['blocks_seconds']:>8.1f} "
        f"{r['whole_faces']:>9} {r['blocks_faces']:>9} {r['vertices_apart_cells']:>8.1e}",
        flush=True,
    )


def print_table(result: dict[str, Any]) -> None:
    print(f"\nfusion: {result['job']} / {result['set']}, {result['cpus']} CPUs (memory above the loaded depth maps)")
    print(HEADER)
    for row in result["rows"]:
        print_row(row)
