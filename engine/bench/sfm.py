"""``python -m engine.bench sfm --scene DIR``: camera accuracy and time against pycolmap's defaults.

For a scene folder with ``images/`` and ``gt_cameras/`` (the Strecha format), runs
(a) Yingzao's pipeline up to the sfm stage through the real CLI and (b) the baseline,
pycolmap with every default (extract_features, match_exhaustive,
incremental_mapping), in the same process on the same machine. Both are compared with
the ground truth after a similarity alignment of the camera centres: registered
photos, camera-centre error (mean and max, mm), rotation error (deg), reprojection
error (px), wall time per step. Prints a table with ratios and writes JSON.
"""

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..core.camera import PinholeCamera
from ..core.geometry import align_similarity, camera_center, rotation_angle_deg
from .engine_run import REPO, run_engine
from .ground_truth import read_strecha_scene

HELP = "camera accuracy and time against pycolmap's defaults"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """This benchmark's command-line options (``python -m engine.bench sfm --help``)."""
    parser.add_argument("--scene", required=True, help="a folder with images/ and gt_cameras/ (Strecha format)")
    parser.add_argument("--preset", default="standard", help="the engine preset to measure")
    parser.add_argument("--out", help="the JSON file to write (default bench/out/sfm-<scene>.json)")
    parser.add_argument("--no-baseline", action="store_true", help="skip the pycolmap-defaults baseline")


def evaluate(poses: dict[str, np.ndarray], gt: dict[str, PinholeCamera]) -> dict[str, Any]:
    """Accuracy of estimated cam_from_world poses {gt image name: 4x4} against the ground truth."""
    names = sorted(n for n in poses if n in gt)
    result: dict[str, Any] = {"registered": len(names), "total": len(gt)}
    if len(names) < 3:
        return result
    estimated = np.array([camera_center(poses[n]) for n in names])
    truth = np.array([gt[n].center for n in names])
    sim = align_similarity(estimated, truth)
    errors_mm = np.linalg.norm(sim.apply(estimated) - truth, axis=1) * 1000.0
    rotation_errors = [
        rotation_angle_deg(poses[n][:3, :3] @ sim.rotation.T, gt[n].cam_from_world[:3, :3]) for n in names
    ]
    result.update(
        center_error_mean_mm=float(errors_mm.mean()),
        center_error_max_mm=float(errors_mm.max()),
        rotation_error_mean_deg=float(np.mean(rotation_errors)),
    )
    return result


def run_yingzao(scene: Path, preset: str, work: Path) -> dict[str, Any]:
    job = work / "job"
    started = time.monotonic()
    run_engine(
        job, "--photos", f"{scene.name}={scene / 'images'}", "--preset", preset, "--until", "sfm", what=str(scene)
    )
    wall = time.monotonic() - started
    from ..stages import outputs

    ingest = outputs.IngestOutputs.load(job)
    (photo_set,) = ingest.sets
    source_of = ingest.source_names(photo_set.id)
    (quality,) = outputs.sfm_sets(job)
    poses = {source_of[c.name]: c.cam_from_world for c in outputs.SfmSet.load(job, photo_set.id).registered}
    ingest_seconds = outputs.stage_record(job, "ingest").seconds
    seconds = {"ingest": ingest_seconds, **quality.seconds, "total": wall}
    return {
        "poses": poses,
        "reprojection_error_px": quality.mean_reprojection_error_px,
        "points": quality.points,
        "seconds": seconds,
    }


def run_baseline(scene: Path, work: Path) -> dict[str, Any]:
    import pycolmap

    database, images, out = work / "baseline.db", scene / "images", work / "baseline"
    seconds: dict[str, float] = {}
    started = time.monotonic()
    pycolmap.extract_features(database, images)
    seconds["extract"] = time.monotonic() - started
    step = time.monotonic()
    pycolmap.match_exhaustive(database)
    seconds["match"] = time.monotonic() - step
    step = time.monotonic()
    models = pycolmap.incremental_mapping(database, images, out)
    seconds["map"] = time.monotonic() - step
    seconds["total"] = time.monotonic() - started
    if not models:
        return {"poses": {}, "reprojection_error_px": float("nan"), "points": 0, "seconds": seconds}
    best = max(models.values(), key=lambda r: r.num_reg_images())
    poses = {}
    for image in best.images.values():
        if image.has_pose:
            pose = np.eye(4)
            pose[:3, :4] = image.cam_from_world().matrix()
            poses[image.name] = pose
    return {
        "poses": poses,
        "reprojection_error_px": float(best.compute_mean_reprojection_error()),
        "points": int(best.num_points3D()),
        "seconds": seconds,
    }


ROWS = [
    ("registered", "registered photos", "{:.0f}"),
    ("center_error_mean_mm", "camera centre error, mean (mm)", "{:.2f}"),
    ("center_error_max_mm", "camera centre error, max (mm)", "{:.2f}"),
    ("rotation_error_mean_deg", "rotation error, mean (deg)", "{:.3f}"),
    ("reprojection_error_px", "reprojection error (px)", "{:.3f}"),
    ("points", "sparse points", "{:.0f}"),
    ("seconds.extract", "time: features (s)", "{:.1f}"),
    ("seconds.match", "time: matching (s)", "{:.1f}"),
    ("seconds.map", "time: mapping (s)", "{:.1f}"),
    ("seconds.total", "time: total, wall (s)", "{:.1f}"),
]


def _lookup(result: dict[str, Any], key: str) -> float | None:
    value: Any = result
    for part in key.split("."):
        value = value.get(part) if isinstance(value, dict) else None
    return value


def table(scene: str, ours: dict[str, Any], base: dict[str, Any]) -> str:
    lines = [f"SfM benchmark: {scene}", f"{'':34} {'yingzao':>10} {'baseline':>10} {'ratio':>8}"]
    for key, label, fmt in ROWS:
        a, b = _lookup(ours, key), _lookup(base, key)
        ratio = f"{a / b:.2f}" if a is not None and b not in (None, 0) else ""
        shown = [fmt.format(v) if v is not None else "-" for v in (a, b)]
        lines.append(f"{label:34} {shown[0]:>10} {shown[1]:>10} {ratio:>8}")
    return "\n".join(lines)


def machine() -> dict[str, Any]:
    import os
    import platform

    import pycolmap

    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": len(os.sched_getaffinity(0)),
        "python": platform.python_version(),
        "pycolmap": pycolmap.__version__,
    }


def main(args: Any) -> int:
    scene = Path(args.scene).resolve()
    gt = read_strecha_scene(scene)
    work = Path(tempfile.mkdtemp(prefix="yingzao-bench-sfm-"))
    try:
        ours_raw = run_yingzao(scene, args.preset, work)
        base_raw = run_baseline(scene, work) if not args.no_baseline else {"poses": {}, "seconds": {}}
    finally:
        shutil.rmtree(work, ignore_errors=True)
    ours = {**evaluate(ours_raw["poses"], gt), **{k: v for k, v in ours_raw.items() if k != "poses"}}
    base = {**evaluate(base_raw["poses"], gt), **{k: v for k, v in base_raw.items() if k != "poses"}}
    print(table(scene.name, ours, base))
    out = Path(args.out) if args.out else REPO / "bench" / "out" / f"sfm-{scene.name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {"scene": str(scene), "preset": args.preset, "machine": machine(), "yingzao": ours, "baseline": base},
            indent=2,
        )
    )
    print(f"\nwritten: {out}")
    return 0
