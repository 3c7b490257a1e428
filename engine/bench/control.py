"""``python -m engine.bench control --scene DIR [--work W] [--until sfm|export]``: a sample laid
with survey control markers (``tools/samples.py --control-size-m``), placed by them, against the
truth.

The engine runs on the scene's photos with ``--sfm.control-points gt/control.csv`` (four control
markers and one check marker in a survey grid with UTM-sized coordinates, turned 25 degrees from
the scene; ``gt/control.json`` holds that transform). Measured:

- the engine's own report: every control point's residual after the fit and the check point's
  distance from where the survey put it (the check point is not in the fit);
- against the truth, in the package's frame (the survey grid less the origin the manifest
  records): the cameras' centres (mean and largest distance), the frame's tilt from true vertical
  (the rotation between the placed cameras and the true ones, degrees) and its scale error;
- with ``--until export``: the manifest's frame and origin, and the shipped surface's distance to
  the true surface in the package's frame (no alignment: the control points are the alignment).

Prints one table and writes JSON (``bench/out/control-<scene>.json``).
"""

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from ..core.geometry import align_similarity
from .engine_run import REPO, run_engine

HELP = "a sample placed by survey control points, against the truth"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """This benchmark's command-line options (``python -m engine.bench control --help``)."""
    parser.add_argument("--scene", required=True, help="a sample scene with gt/control.csv (tools/samples.py)")
    parser.add_argument("--work", help="folder for the job (default bench/work); reused")
    parser.add_argument("--until", default="export", choices=("sfm", "export"), help="run the engine this far")
    parser.add_argument("--preset", default="draft", help="the engine preset to run")
    parser.add_argument("--out", help="the JSON file to write (default bench/out/control-<scene>.json)")


def main(args: argparse.Namespace) -> int:
    scene = Path(args.scene).resolve()
    truth_file = scene / "gt" / "control.json"
    if not truth_file.is_file():
        raise SystemExit(f"{truth_file} is missing: render the scene with tools/samples.py --control-size-m 0.2")
    work = Path(args.work or REPO / "bench" / "work").resolve()
    job = work / f"control-{scene.name}"
    truth = json.loads(truth_file.read_text(encoding="utf-8"))
    run_engine(
        job,
        "--photos",
        f"{scene.name}={scene / 'images'}",
        "--preset",
        args.preset,
        "--until",
        args.until,
        "--sfm.control-points",
        str(scene / "gt" / "control.csv"),
        "--sfm.control-crs",
        truth["crs"],
        what=str(scene),
    )
    result = measure(scene, job, np.asarray(truth["survey_from_scene"], float), args.until == "export")
    print_table(scene.name, result)
    out = Path(args.out) if args.out else REPO / "bench" / "out" / f"control-{scene.name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(f"wrote {out}")
    return 0


def measure(scene: Path, job: Path, survey_from_scene: np.ndarray, exported: bool) -> dict[str, Any]:
    from ..records import SfmCameras, SfmSummary, StageSets
    from .ground_truth import read_sample_truth

    sets = StageSets.read(job / "sfm", "sfm").parsed(SfmSummary.from_json)
    summary = sets[0]
    control = summary.control
    if control is None or not control.placed:
        raise SystemExit(f"the set was not placed by the control points: {control.note if control else 'no fit'}")
    origin = np.asarray(control.origin)
    truth = read_sample_truth(scene)
    package_from_scene = survey_from_scene.copy()
    package_from_scene[:3, 3] -= origin

    def to_package(points: np.ndarray) -> np.ndarray:
        return points @ package_from_scene[:3, :3].T + package_from_scene[:3, 3]

    cameras = SfmCameras.read(job / "sfm" / summary.id)
    placed = [c for c in cameras.images if c.registered and c.name in truth.cameras]
    ours = np.array([c.camera().center for c in placed])
    true = to_package(np.array([truth.cameras[c.name].center for c in placed]))
    distance = np.linalg.norm(ours - true, axis=1)
    fit = align_similarity(ours, true)
    up = fit.rotation @ np.array([0.0, 0.0, 1.0])
    result: dict[str, Any] = {
        "scene": scene.name,
        "photos": summary.total,
        "registered": summary.registered,
        "origin": control.origin,
        "points": [p.to_json() for p in control.points],
        "control_rms_m": control.rms_m("control"),
        "check_rms_m": control.rms_m("check"),
        "control_max_m": max((p.distance_m or 0.0) for p in control.points if p.role == "control"),
        "cameras_mean_m": float(distance.mean()),
        "cameras_max_m": float(distance.max()),
        "tilt_deg": float(np.degrees(np.arccos(np.clip(up[2], -1.0, 1.0)))),
        "scale_error": float(fit.scale - 1.0),
    }
    if exported:
        result.update(package_surface(job, summary.id, truth, to_package))
    return result


def package_surface(job: Path, set_id: str, truth: Any, to_package: Any) -> dict[str, Any]:
    """The package's frame as the manifest states it, and the shipped surface's distance to the
    true surface in that frame."""
    from ..core import package
    from ..stages import outputs
    from .surface_metrics import MeshDistance

    manifest = package.read_manifest(job / "export")
    mesh = outputs.MeshSet.load(job, set_id)
    _, export_from_unit = mesh.package_frame(job, True)
    vertices = mesh.arrays.vertices @ export_from_unit[:3, :3].T + export_from_unit[:3, 3]
    distance, _ = MeshDistance(to_package(truth.vertices), truth.faces)(vertices)
    return {
        "manifest_frame": manifest.get("frame"),
        "manifest_crs": manifest.get("crs"),
        "surface_median_m": float(np.median(distance)),
        "surface_within_5mm": float((distance < 0.005).mean()),
    }


def print_table(scene: str, r: dict[str, Any]) -> None:
    mm = 1000.0
    print(f"control points, {scene}: {r['registered']}/{r['photos']} photos placed; origin {r['origin']}")
    print(f"{'point':>6} {'role':>9} {'views':>5} {'dx mm':>7} {'dy mm':>7} {'dz mm':>7} {'dist mm':>8}")
    for p in r["points"]:
        if p["residual_m"] is None:
            print(f"{p['id']:>6} {p['role']:>9} {p['views']:>5} {'-':>7} {'-':>7} {'-':>7} {'-':>8}")
            continue
        dx, dy, dz = (mm * v for v in p["residual_m"])
        print(f"{p['id']:>6} {p['role']:>9} {p['views']:>5} {dx:7.2f} {dy:7.2f} {dz:7.2f} {mm * p['distance_m']:8.2f}")
    print(
        f"control rms {mm * (r['control_rms_m'] or 0):.2f} mm (largest {mm * r['control_max_m']:.2f}), "
        f"check {mm * (r['check_rms_m'] or 0):.2f} mm"
    )
    print(
        f"against the truth: cameras {mm * r['cameras_mean_m']:.2f} mm mean, {mm * r['cameras_max_m']:.2f} mm largest; "
        f"tilt {r['tilt_deg']:.4f} deg; scale {100 * r['scale_error']:+.3f} %"
    )
    if "surface_median_m" in r:
        print(
            f"package frame: {r['manifest_frame']}; surface to truth {mm * r['surface_median_m']:.2f} mm median, "
            f"{100 * r['surface_within_5mm']:.1f} % within 5 mm"
        )
