"""Stage ``sfm``: cameras and sparse points for every photo set, in metres when markers say so.

Each photo set is reconstructed on its own (pycolmap: SIFT, exhaustive matching or, beyond
50 photos, the pairs retrieval chooses, incremental mapping, keep the largest model,
undistort), then scaled from ArUco markers or a scale bar when the job gives their size, and
normalised into the unit box the field works in.

Outputs in ``sfm/<set id>/``: ``sparse/`` (the COLMAP model with the original
cameras), ``undistorted/images/`` (pinhole images), ``cameras.json`` (per photo: K,
distortion, cam_from_world, size, near/far, or why it did not register),
``points.ply`` (sparse points with colours) and ``sfm.json`` (quality report); and
``sfm/sfm.json`` listing every set. A cancelled run resumes at the first set not done.
"""

import hashlib
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..config import SfmConfig
from ..core.geometry import Similarity
from ..errors import EngineError
from ..records import (
    SPARSE_POINTS,
    SetControl,
    SetScale,
    SfmCameras,
    SfmSummary,
    SiteFrames,
    StageOutcome,
    StageSets,
)
from ..reporting import StageProgress
from . import outputs
from .per_set import SetRun, from_data, run_sets

if TYPE_CHECKING:
    from ..job import Job
    from ..sfm.control import ControlPoints

NAME = "sfm"
VERSION = 1
DEPENDS: tuple[str, ...] = ("ingest",)
DATABASE = "database.db"  # the set's COLMAP feature and match database, in its work folder


def inputs(job: "Job", cfg: SfmConfig) -> dict[str, Any]:
    """The control-point file by content (everything else it reads is ingest's output, covered by
    ingest's fingerprint)."""
    if not cfg.control_points:
        return {}
    path = Path(cfg.control_points).expanduser()
    return {"control_points": hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else f"missing: {path}"}


def run(job: "Job", cfg: SfmConfig, progress: StageProgress) -> StageOutcome:
    from ..sfm import colmap

    colmap.route_logs(progress.workdir / "colmap-logs" / "colmap-")
    ingest = outputs.IngestOutputs.load(job)
    control = cfg.control()
    # an interrupted set starts over; finished sets are kept
    refs = [s.ref for s in ingest.sets]
    summaries = run_sets(
        job,
        progress,
        refs,
        lambda run: reconstruct_set(run, cfg, ingest, control),
        from_data(SfmSummary.from_json),
        keep_partial=False,
    )
    site = join_sets(progress.workdir, summaries, ingest, cfg.join_min_markers)
    site.write(progress.workdir)
    if len(summaries) > 1:
        for join in site.joins:
            progress.metric(f"joined_{join.id}_rms", join.rms_m)
        for set_id, why in site.separate.items():
            progress.warn("SFM_SET_SEPARATE", f"photo set {set_id!r} stays in its own frame: {why}")
    registered = {s.id: s.registered for s in summaries}
    return StageOutcome(StageSets.file_name(NAME), {"sets": registered, "joined": len(site.joins)})


def join_sets(
    workdir: Path, summaries: list[SfmSummary], ingest: outputs.IngestOutputs, min_markers: int
) -> SiteFrames:
    """The sets joined into the site's frame by the photos or the markers they share
    (``engine.sfm.site``), from each set's summary and cameras (in the stage's ``workdir``)."""
    from ..sfm import site

    evidence = []
    for summary in summaries:
        pixels = {p.name: p.pixel_sha256 for p in ingest.record.set(summary.id).photos}
        cameras = [c for c in SfmCameras.read(workdir / summary.id).images if c.registered]
        evidence.append(
            site.SetEvidence(
                summary.id,
                summary.placed_by_control,
                {m: np.asarray(corners, float) for m, corners in summary.markers},
                {pixels[c.name]: (c.cam_from_world[:3, :3], c.camera().center) for c in cameras if c.name in pixels},
                {pixels[c.name]: c.name for c in cameras if c.name in pixels},
            )
        )
    return site.join_sets(evidence, min_markers)


def reconstruct_set(
    run: SetRun, cfg: SfmConfig, ingest: outputs.IngestOutputs, control: "ControlPoints | None"
) -> SfmSummary:
    from ..sfm import colmap

    name, work = run.name, run.work
    image_dir = ingest.images_dir(run.id)
    priors = [
        colmap.PhotoPrior(p.name, p.width, p.height, p.focal_px, f"{p.camera_make} {p.camera_model}".strip())
        for p in ingest.record.set(run.id).photos
    ]
    share = {"yes": True, "no": False}.get(cfg.share_intrinsics, colmap.shared_intrinsics(priors))
    timings: dict[str, float] = {}
    models, mode, pairs = register(run, cfg, priors, share, image_dir, timings)
    best = max(models.values(), key=lambda r: r.num_reg_images()) if models else None
    names = [p.name for p in priors]
    reasons = unregistered_reasons(work / DATABASE, image_dir, names, best)
    check_registered(run, cfg, names, models, best, reasons)
    assert best is not None  # check_registered refuses a set with no model
    pinholes, estimate, placement, markers = write_model(run, cfg, best, image_dir, timings, control)
    units = "metres" if estimate.metres_per_unit is not None else "model"
    write_cameras(run, cfg, units, share, best, pinholes, reasons, names)
    quality = SfmSummary(
        id=run.id,
        name=name,
        registered=best.num_reg_images(),
        total=len(names),
        models=len(models),
        matching=mode,
        pairs=len(pairs),
        shared_intrinsics=share,
        mean_reprojection_error_px=float(best.compute_mean_reprojection_error()),
        mean_track_length=float(best.compute_mean_track_length()),
        points=int(best.num_points3D()),
        units=units,
        scale=SetScale(
            estimate.source,
            estimate.metres_per_unit,
            estimate.relative_uncertainty,
            tuple(estimate.markers_used),
            estimate.note,
        ),
        unregistered=reasons,
        seconds={k: round(v, 2) for k, v in timings.items()},
        control=placement,
        markers=markers,
    )
    report_metrics(run, cfg, quality, estimate, timings)
    return quality


def register(
    run: SetRun, cfg: SfmConfig, priors: list, share: bool, image_dir: Path, timings: dict[str, float]
) -> tuple[dict, str, list]:
    """Features, matches and incremental mapping (pycolmap): (models, matching mode, pairs)."""
    from ..sfm import colmap

    name, progress, work = run.name, run.progress, run.work

    def report(done: int, total: int, message: str) -> None:
        progress.update(done, total, f"{name}: {message}")

    # Small photos hold too few features at their own scale (measured: a 24-photo
    # 400x300 sample orbit registers 2 photos from octave 0 and all 24 from octave -1).
    long_side = max(max(p.width, p.height) for p in priors)
    first_octave = -1 if long_side < cfg.upsample_below_px else cfg.first_octave
    database = work / DATABASE
    names = [p.name for p in priors]
    timings["extract"] = colmap.extract(
        database,
        image_dir,
        priors,
        max_features=cfg.max_features,
        first_octave=first_octave,
        camera_model=cfg.camera_model,
        share=share,
        cancel=progress.cancel,
        report=report,
    )
    mode, pairs = pairs_to_match(cfg, database, names, timings)
    timings["match"] = colmap.match(database, pairs, work, cancel=progress.cancel, report=report)
    models, timings["map"] = colmap.map_images(
        database, image_dir, work / "models", total=len(names), seed=cfg.seed, cancel=progress.cancel, report=report
    )
    progress.check()
    return models, mode, pairs


def pairs_to_match(cfg: SfmConfig, database: Path, names: list[str], timings: dict[str, float]) -> tuple[str, list]:
    """The matching mode (``--sfm.matching``, ``auto`` resolved) and the pairs of ``names`` to
    match; retrieval reads the descriptors extracted into ``database`` (its time: ``retrieve``)."""
    from ..sfm import colmap, retrieval

    mode = colmap.matching_mode(cfg.matching, len(names), cfg.exhaustive_max_images)
    if mode != "retrieval":
        return mode, colmap.image_pairs(names, mode=mode, overlap=cfg.sequential_overlap)
    descriptors = colmap.read_descriptors(database, names, retrieval.DESCRIPTORS_PER_IMAGE, cfg.seed)
    found = retrieval.retrieval_pairs(
        descriptors, neighbours=cfg.retrieval_neighbours, sequential=cfg.retrieval_sequential, seed=cfg.seed
    )
    timings["retrieve"] = found.seconds
    return mode, [(names[a], names[b]) for a, b in found.pairs]


def check_registered(
    run: SetRun, cfg: SfmConfig, names: list[str], models: dict, best: Any, reasons: dict[str, str]
) -> None:
    """Warn of a split model and of photos left out; fail when too few photos are placed."""
    name, progress = run.name, run.progress
    registered = best.num_reg_images() if best is not None else 0
    if len(models) > 1:
        sizes = sorted((m.num_reg_images() for m in models.values()), reverse=True)
        progress.warn(
            "SFM_SPLIT_MODEL",
            f"photo set {name!r} split into {len(models)} separate models "
            f"({', '.join(map(str, sizes))} photos); keeping the largest. Add photos that "
            "bridge the parts to join them",
        )
    needed = max(3, int(np.ceil(cfg.min_registered_fraction * len(names))))
    if registered < needed:
        listed = "; ".join(f"{n}: {r}" for n, r in list(reasons.items())[:5])
        raise EngineError(
            "SFM_TOO_FEW_REGISTERED",
            f"photo set {name!r}: only {registered} of {len(names)} photos could be placed in 3D "
            f"(at least {needed} needed)" + (f"; {listed}" if listed else ""),
            "photos must overlap: take them a step apart (each pair sharing about two thirds of the view), "
            "moving around the subject rather than turning on the spot, in steady light",
        )
    for image_name, reason in reasons.items():
        progress.warn("PHOTO_NOT_REGISTERED", f"{name}: {image_name} was not placed: {reason}")


def write_model(
    run: SetRun, cfg: SfmConfig, best: Any, image_dir: Path, timings: dict[str, float], control: "ControlPoints | None"
) -> tuple[dict, Any, SetControl | None, tuple]:
    """Undistorted photos, the frame (the survey's coordinates when control points place the set,
    else metres when markers or a scale bar scale it, else the model's own), the sparse model in
    it, and the points' PLY: (pinhole cameras, scale estimate, the control fit, the markers' centres
    in the set's frame)."""
    import pycolmap

    from ..sfm import colmap, outputs

    name, progress, work = run.name, run.progress, run.work
    pinholes = colmap.pinhole_cameras(best)
    undistorted = work / "undistorted" / "images"
    timings["undistort"] = colmap.undistort(
        best,
        pinholes,
        image_dir,
        undistorted,
        cancel=progress.cancel,
        report=lambda d, t, m: progress.update(d, t, f"{name}: {m}"),
    )
    started = time.monotonic()
    projections = outputs.projection_matrices(best, pinholes)
    from ..sfm.scale import triangulate_markers

    observations = marker_sightings(cfg, projections, undistorted)
    corners3d = triangulate_markers(observations, projections)  # once, for the scale, the survey and the joins
    estimate = metric_scale(cfg, observations, projections, corners3d)
    placement, new_from_model = None, None
    if control is not None:
        placement, new_from_model = place_by_control(run, cfg, control, corners3d, observations, projections)
    timings["scale"] = time.monotonic() - started
    if new_from_model is not None:
        from ..sfm import scale

        ids = sorted(int(p.id) for p in placement.points if p.role == "control") if placement else []
        estimate = scale.ScaleEstimate("control points", new_from_model.scale, None, ids)
    elif estimate.metres_per_unit is not None:
        # Scaling about the origin keeps rotations and image coordinates; lengths become metres.
        new_from_model = Similarity(estimate.metres_per_unit, np.eye(3), np.zeros(3))
    moved = new_from_model or Similarity(1.0, np.eye(3), np.zeros(3))
    markers = tuple(
        (m, tuple((float(x), float(y), float(z)) for x, y, z in moved.apply(corners)))
        for m, corners in sorted(corners3d.items())
    )
    if new_from_model is not None:
        best.transform(
            pycolmap.Sim3d(
                new_from_model.scale, pycolmap.Rotation3d(new_from_model.rotation), new_from_model.translation
            )
        )
    sparse = work / "sparse"
    sparse.mkdir()
    best.write(sparse)
    xyz, rgb, error, track = outputs.points_array(best)
    outputs.write_points_ply(work / SPARSE_POINTS, xyz, rgb, error, track)
    return pinholes, estimate, placement, markers


def place_by_control(
    run: SetRun, cfg: SfmConfig, control: "ControlPoints", corners3d: dict, observations: list, projections: dict
) -> tuple[SetControl, Similarity | None]:
    """The set's fit to the control points, warnings for what the user should look at, and the
    transform into the package's frame (None when the set cannot be placed)."""
    from ..sfm.control import fit_control, marker_centres

    centres = marker_centres(corners3d, observations, projections)
    fit = fit_control(centres, control, cfg.control_tolerance_m)
    x, y, z = (float(v) for v in control.origin)
    placement = SetControl(
        str(control.path), cfg.control_crs, (x, y, z), fit.local_from_model is not None, fit.points, fit.note
    )
    name, progress = run.name, run.progress
    if fit.local_from_model is None:
        progress.warn(
            "SFM_CONTROL_NOT_PLACED",
            f"{name}: not placed in the control points' coordinates: {fit.note}; it stays in its own frame",
        )
        return placement, None
    for point in fit.points:
        if point.role == "left out":
            progress.warn(
                "SFM_CONTROL_LEFT_OUT",
                f"{name}: control point {point.id} was left out of the fit: it lies {point.distance_m:.3f} m from "
                "where the other points put it (the marker moved, or its coordinates are mistyped?)",
            )
        elif point.role == "control" and (point.distance_m or 0.0) > cfg.control_tolerance_m:
            progress.warn(
                "SFM_CONTROL_RESIDUAL",
                f"{name}: control point {point.id} is {point.distance_m:.3f} m off after the fit (more than "
                f"{cfg.control_tolerance_m} m); check its coordinates, or add points",
            )
    for role in ("control", "check"):
        rms = placement.rms_m(role)
        if rms is not None:
            progress.metric(f"{role}_rms", 1000 * rms, "mm")
    return placement, fit.local_from_model


def write_cameras(
    run: SetRun,
    cfg: SfmConfig,
    units: str,
    share: bool,
    best: Any,
    pinholes: dict,
    reasons: dict[str, str],
    names: list[str],
) -> None:
    """``cameras.json``: every photo's camera (registered or why not, in ingest order: ``names``) and
    the unit-box frame."""
    from ..sfm import outputs

    unit_from_scene = outputs.normalisation(best)
    SfmCameras(
        run.id,
        units,
        cfg.camera_model,
        share,
        unit_from_scene.matrix(),
        unit_from_scene.inverse().matrix(),
        tuple(outputs.camera_entries(best, pinholes, names, reasons)),
    ).write(run.work)


def report_metrics(run: SetRun, cfg: SfmConfig, quality: SfmSummary, estimate: Any, timings: dict[str, float]) -> None:
    name, progress = run.name, run.progress
    progress.metric("registered", quality.registered)
    progress.metric("registered_share", quality.registered / quality.total)
    progress.metric("reprojection_error", quality.mean_reprojection_error_px, "px")
    progress.metric("mean_track_length", quality.mean_track_length)
    progress.metric("points", quality.points)
    if estimate.metres_per_unit is not None:
        progress.metric("metres_per_unit", estimate.metres_per_unit, "m")
        if estimate.relative_uncertainty is not None and np.isfinite(estimate.relative_uncertainty):
            progress.metric("scale_uncertainty", 100 * estimate.relative_uncertainty, "%")
    elif cfg.marker_size_m > 0 or cfg.scale_bar_ids:
        progress.warn("SFM_UNSCALED", f"{name}: {estimate.note}; the model stays in model units")
    for step, seconds in timings.items():
        progress.metric(f"seconds_{step}", round(seconds, 2), "s")


def marker_sightings(cfg: SfmConfig, projections: dict, undistorted: Path) -> list:
    """The ArUco markers seen in the registered undistorted photos (for the scale, a scale bar,
    control points and joining sets; a second or two for a set)."""
    from ..sfm import scale

    images = {name: undistorted / name for name in projections}
    try:
        return scale.detect_markers(images, cfg.marker_dictionary, cfg.marker_min_px)
    except ValueError as exc:
        raise EngineError("SFM_BAD_SCALE", str(exc), "use an OpenCV name such as DICT_4X4_50") from None


def metric_scale(cfg: SfmConfig, observations: list, projections: dict, corners3d: dict) -> Any:
    """The scale estimate from the markers' sightings (``marker_sightings``) and their triangulated
    corners."""
    from ..sfm import scale

    if cfg.marker_size_m <= 0 and not cfg.scale_bar_ids:
        return scale.ScaleEstimate("unscaled", note="no markers or scale bar configured")
    if cfg.scale_bar_ids:
        first, second = cfg.scale_bar_ids  # two ids (SfmConfig.check)
        return scale.scale_from_bar(observations, projections, (first, second), cfg.scale_bar_m)
    return scale.scale_from_markers(corners3d, cfg.marker_size_m)


def unregistered_reasons(database: Path, image_dir: Path, names: list[str], best: Any) -> dict[str, str]:
    """{photo name: the likely reason} for every photo not in the kept model."""
    import cv2

    placed = {image.name for image in best.images.values() if image.has_pose} if best is not None else set()
    missing = [n for n in names if n not in placed]
    if not missing:
        return {}
    from ..sfm.colmap import verified_matches_per_image

    matches = verified_matches_per_image(database)

    def sharpness(name: str) -> float:
        gray = cv2.imread(str(image_dir / name), cv2.IMREAD_GRAYSCALE)
        return float(cv2.Laplacian(gray, cv2.CV_64F).var()) if gray is not None else 0.0

    measured = {name: sharpness(name) for name in names}
    reference = float(np.median(list(measured.values()))) or 1.0
    reasons = {}
    for name in missing:
        blur = measured[name]
        if blur < 0.35 * reference:
            reasons[name] = f"blurred (sharpness {blur:.0f}, the set's median is {reference:.0f})"
        elif matches.get(name, 0) < 100:
            reasons[name] = f"too few matches with the other photos ({matches.get(name, 0)} verified matches)"
        elif best is None:
            reasons[name] = "no two photos gave a reliable start (too little parallax between them)"
        else:
            reasons[name] = "matched, but in a separate part of the set that did not join the largest model"
    return reasons
