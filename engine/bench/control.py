"""``python -m engine.bench control --scene DIR [--scene DIR2 ...] [--work W] [--until sfm|export]
[--no-control]``: sample sets laid with survey control markers (``tools/samples.py
--control-size-m``), placed by them or joined by them, against the truth.

Each ``--scene`` is one photo set of the job (several: the same scene photographed from different
sides, ``tools/samples.py --part``). The engine runs with ``--sfm.control-points gt/control.csv``
of the first scene (four control markers and one check marker in a survey grid with UTM-sized
coordinates, turned 25 degrees from the scene; ``gt/control.json`` holds that transform), or with
``--no-control`` without it, the sets then joined into the first set's frame by the markers they
share. Measured:

- the engine's own report: every control point's residual after the fit and the check point's
  distance from where the survey put it (the check point is not in the fit); each join's markers;
- against the truth, per set, in the site's frame (with control points: the survey grid less the
  origin the manifest records, no alignment; without: the first set's frame, aligned to the truth
  by the first set's cameras alone): the cameras' centres (mean and largest distance); with
  control points the frame's tilt from true vertical (the rotation between the placed cameras and
  the true ones, degrees) and its scale error; the sparse points' median distance to the true
  surface and the plumb of the largest vertical surface they lie on (the angle of the plane they
  span from vertical: the site frame's vertical measured on the surface, not through the cameras,
  whose centres also carry the focal length's error along the view);
- with ``--until export``: the manifest's frame, and each set's shipped surface's distance to the
  true surface in the package's frame (through the same alignment).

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
    parser.add_argument(
        "--scene", required=True, action="append", help="a sample set with gt/control.csv (tools/samples.py); repeat"
    )
    parser.add_argument("--work", help="folder for the job (default bench/work); reused")
    parser.add_argument("--until", default="export", choices=("sfm", "export"), help="run the engine this far")
    parser.add_argument("--preset", default="draft", help="the engine preset to run")
    parser.add_argument("--no-control", action="store_true", help="no control points: the sets joined by markers")
    parser.add_argument("--out", help="the JSON file to write (default bench/out/control-<scene>.json)")


def main(args: argparse.Namespace) -> int:
    scenes = [Path(s).resolve() for s in args.scene]
    truth_file = scenes[0] / "gt" / "control.json"
    if not truth_file.is_file():
        raise SystemExit(f"{truth_file} is missing: render the scene with tools/samples.py --control-size-m 0.2")
    work = Path(args.work or REPO / "bench" / "work").resolve()
    name = "+".join(s.name for s in scenes) + ("-joined" if args.no_control else "")
    job = work / f"control-{name}"
    truth = json.loads(truth_file.read_text(encoding="utf-8"))
    photos = [option for s in scenes for option in ("--photos", f"{s.name}={s / 'images'}")]
    control = [] if args.no_control else ["--sfm.control-points", str(scenes[0] / "gt" / "control.csv")]
    control += ["--sfm.control-crs", truth["crs"]] if control else []
    run_engine(job, *photos, "--preset", args.preset, "--until", args.until, *control, what=name)
    survey = None if args.no_control else np.asarray(truth["survey_from_scene"], float)
    result = measure(scenes, job, survey, args.until == "export")
    result["scene"] = name
    print_table(result)
    out = Path(args.out) if args.out else REPO / "bench" / "out" / f"control-{name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(f"wrote {out}")
    return 0


def _apply(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ m[:3, :3].T + m[:3, 3]


def measure(scenes: list[Path], job: Path, survey_from_scene: np.ndarray | None, exported: bool) -> dict[str, Any]:
    """Each set's cameras (and surface) in the site's frame against the truth; ``survey_from_scene``
    None: the site is the first set's frame, aligned to the truth by its cameras."""
    from ..records import SfmCameras, SfmSummary, SiteFrames, StageSets
    from .ground_truth import read_sample_truth

    summaries = StageSets.read(job / "sfm", "sfm").parsed(SfmSummary.from_json)
    site = SiteFrames.read(job / "sfm")
    truths = [read_sample_truth(s) for s in scenes]

    def site_from_set(set_id: str) -> np.ndarray | None:
        """The site's frame from a set's (its joins followed), None for a set left apart."""
        m = np.eye(4)
        while True:
            summary = next(s for s in summaries if s.id == set_id)
            join = site.join_of(set_id)
            if join is None:
                return m if summary.placed_by_control or set_id == summaries[0].id else None
            m, set_id = join.to_from_set @ m, join.to

    cameras = {s.id: SfmCameras.read(job / "sfm" / s.id) for s in summaries}
    control = summaries[0].control
    if survey_from_scene is not None:
        if control is None or not control.placed:
            raise SystemExit(f"the first set was not placed by the control points: {control.note if control else ''}")
        truth_from_site = np.linalg.inv(survey_from_scene) @ _translation(np.asarray(control.origin))
    else:  # the first set's frame, aligned to the truth by its cameras
        first = [c for c in cameras[summaries[0].id].images if c.registered]
        fit = align_similarity(
            np.array([c.camera().center for c in first]), np.array([truths[0].cameras[c.name].center for c in first])
        )
        truth_from_site = fit.matrix()
    rows = []
    for summary, truth in zip(summaries, truths):
        to_site = site_from_set(summary.id)
        row: dict[str, Any] = {"set": summary.id, "registered": summary.registered, "photos": summary.total}
        if to_site is None:
            rows.append({**row, "in_site": False, "why": site.separate.get(summary.id, "")})
            continue
        row.update(set_against_truth(job, summary.id, cameras[summary.id], truth, truth_from_site @ to_site))
        if survey_from_scene is None:
            row.pop("tilt_deg"), row.pop("scale_error")  # aligned to the truth by the cameras: nothing to say
        if exported:
            row.update(package_surface(job, summary.id, truth, truth_from_site))
        rows.append(row)
    result: dict[str, Any] = {"sets": rows, "joins": [j.to_json() for j in site.joins], "separate": site.separate}
    result.update(control_report(control))
    if exported:
        from ..core import package

        manifest = package.read_manifest(job / "export")
        result.update(manifest_frame=manifest.get("frame"), manifest_crs=manifest.get("crs"))
    return result


def control_report(control: Any) -> dict[str, Any]:
    """The engine's own report of the first set's fit: every point, the RMS and the largest residual."""
    if control is None:
        return {"points": []}
    return {
        "points": [p.to_json() for p in control.points],
        "origin": control.origin,
        "control_rms_m": control.rms_m("control"),
        "check_rms_m": control.rms_m("check"),
        "control_max_m": max((p.distance_m or 0.0) for p in control.points if p.role == "control"),
    }


def set_against_truth(job: Path, set_id: str, cameras: Any, truth: Any, truth_from_set: np.ndarray) -> dict[str, Any]:
    """One set in the truth's frame (through ``truth_from_set``): its cameras' distance, their
    tilt and scale against the true ones, and its sparse surface (``sparse_surface``)."""
    placed = [c for c in cameras.images if c.registered]
    ours = _apply(truth_from_set, np.array([c.camera().center for c in placed]))
    true = np.array([truth.cameras[c.name].center for c in placed])
    distance = np.linalg.norm(ours - true, axis=1)
    fit = align_similarity(ours, true)
    up = fit.rotation @ np.array([0.0, 0.0, 1.0])
    return {
        "in_site": True,
        "cameras_mean_m": float(distance.mean()),
        "cameras_max_m": float(distance.max()),
        "tilt_deg": float(np.degrees(np.arccos(np.clip(up[2], -1.0, 1.0)))),
        "scale_error": float(fit.scale - 1.0),
        **sparse_surface(job / "sfm" / set_id, truth, truth_from_set),
    }


def sparse_surface(folder: Path, truth: Any, truth_from_set: np.ndarray) -> dict[str, Any]:
    """The set's sparse points in the truth's frame: their median distance to the true surface, and
    the plumb of the largest vertical surface they lie on (the angle between the plane they span
    and the true one's, about a horizontal axis: how far from vertical the site's frame stands)."""
    from ..records import SPARSE_POINTS
    from ..sfm.outputs import read_points_ply
    from .surface_metrics import MeshDistance

    points = _apply(truth_from_set, read_points_ply(folder / SPARSE_POINTS)["xyz"])
    distance, face = MeshDistance(truth.vertices, truth.faces)(points)
    tri = truth.vertices[truth.faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    near = distance < 0.01
    vertical = near & (np.abs(normals[face, 2]) < 0.05)
    result: dict[str, Any] = {"sparse_median_m": float(np.median(distance))}
    if vertical.sum() < 50:
        return result
    # the most common vertical facing (the true faces of one plane share it exactly), and of the
    # points on faces facing so, those on the most common such plane (a coping's front is not the wall's)
    facing = normals[face[vertical]]
    kinds, counts = np.unique(np.round(facing, 3), axis=0, return_counts=True)
    main = kinds[np.argmax(counts)] / np.linalg.norm(kinds[np.argmax(counts)])
    along = facing @ main > np.cos(np.radians(1))
    offsets = np.round(tri[face[vertical][along]].mean(1) @ main, 3)
    values, counts = np.unique(offsets, return_counts=True)
    on = points[vertical][along][np.abs(offsets - values[np.argmax(counts)]) < 0.005]
    centred = on - on.mean(0)
    normal = np.linalg.svd(centred, full_matrices=False)[2][-1]
    result["plumb_deg"] = float(np.degrees(np.arcsin(abs(normal[2]))))
    result["plumb_points"] = len(on)
    return result


def _translation(offset: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = offset
    return m


def package_surface(job: Path, set_id: str, truth: Any, truth_from_site: np.ndarray) -> dict[str, Any]:
    """The shipped surface's distance to the true surface, in the package's frame brought to the
    truth's by ``truth_from_site`` (the package of a surveyed job is the site's frame; of a joined
    job, the first set's package frame stands in for it, see ``truth_from_package``)."""
    from ..stages import outputs
    from .surface_metrics import MeshDistance

    mesh = outputs.MeshSet.load(job, set_id)
    _, export_from_unit = mesh.package_frame(job, True)
    vertices = _apply(export_from_unit, mesh.arrays.vertices)
    first = outputs.stage_sets(job, "sfm").refs[0].id
    site_from_export = truth_from_package(job, first)
    distance, _ = MeshDistance(truth.vertices, truth.faces)(_apply(truth_from_site @ site_from_export, vertices))
    return {"surface_median_m": float(np.median(distance)), "surface_within_5mm": float((distance < 0.005).mean())}


def truth_from_package(job: Path, first: str) -> np.ndarray:
    """The site's frame from the package's: the first set's scene frame from its package frame (the
    identity for a surveyed set, whose package frame is the site's)."""
    from ..stages import outputs

    export_from_scene, _ = outputs.MeshSet.load(job, first).package_frame(job, True)
    return np.linalg.inv(export_from_scene)


def print_table(r: dict[str, Any]) -> None:
    mm = 1000.0
    print(f"control points, {r['scene']}" + (f": origin {r['origin']}" if "origin" in r else ": joined by markers"))
    if r["points"]:
        print(f"{'point':>6} {'role':>9} {'views':>5} {'dx mm':>7} {'dy mm':>7} {'dz mm':>7} {'dist mm':>8}")
    for p in r["points"]:
        if p["residual_m"] is None:
            print(f"{p['id']:>6} {p['role']:>9} {p['views']:>5} {'-':>7} {'-':>7} {'-':>7} {'-':>8}")
            continue
        dx, dy, dz = (mm * v for v in p["residual_m"])
        print(f"{p['id']:>6} {p['role']:>9} {p['views']:>5} {dx:7.2f} {dy:7.2f} {dz:7.2f} {mm * p['distance_m']:8.2f}")
    if "control_rms_m" in r and r["control_rms_m"] is not None:
        print(
            f"control rms {mm * r['control_rms_m']:.2f} mm (largest {mm * r['control_max_m']:.2f}), "
            f"check {mm * (r['check_rms_m'] or 0):.2f} mm"
        )
    for j in r["joins"]:
        print(f"joined {j['id']} to {j['to']} by markers {j['markers']} (rms {j['rms']:.6f} of its units)")
    columns = ("cams mm", 8), ("max mm", 7), ("tilt deg", 9), ("scale %", 8), ("plumb", 7), ("sparse", 7)
    columns += ("surf mm", 8), ("<5mm", 6)
    print(f"{'set':>14} {'photos':>7} " + " ".join(f"{name:>{width}}" for name, width in columns))
    for row in r["sets"]:
        head = f"{row['set']:>14} {row['registered']:>3}/{row['photos']:<3}"
        if not row["in_site"]:
            print(f"{head} not in the site's frame: {row['why']}")
            continue
        tilt = f"{row['tilt_deg']:9.4f}" if "tilt_deg" in row else f"{'-':>9}"
        scale = f"{100 * row['scale_error']:+8.3f}" if "scale_error" in row else f"{'-':>8}"
        surface = (
            f"{mm * row['surface_median_m']:8.2f} {100 * row['surface_within_5mm']:5.1f}%"
            if "surface_median_m" in row
            else f"{'-':>8} {'-':>6}"
        )
        plumb = f"{row['plumb_deg']:7.4f}" if "plumb_deg" in row else f"{'-':>7}"
        cams = f"{mm * row['cameras_mean_m']:8.2f} {mm * row['cameras_max_m']:7.2f}"
        print(f"{head} {cams} {tilt} {scale} {plumb} {mm * row['sparse_median_m']:7.2f} {surface}")
    if "manifest_frame" in r:
        print(f"package frame: {r['manifest_frame']}")
