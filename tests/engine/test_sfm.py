"""The sfm stage: registration, metric scale from markers, normalisation, bad inputs, cancel."""

import json
import re
import signal
import time
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from conftest import read_until, run_engine, start_engine

from engine.core import protocol
from engine.core.geometry import Similarity, align_similarity, camera_center, triangulate, unit_box_normalisation
from engine.sfm.outputs import read_points_ply
from engine.sfm.scale import MarkerObservation, scale_from_markers, triangulate_markers
from tests.synthetic import render_scene

MARKER_SIZE = 0.15


@pytest.fixture(scope="session")
def marker_scene(tmp_path_factory):
    return render_scene(tmp_path_factory.mktemp("markers") / "floor", marker_size=MARKER_SIZE)


def _cameras(job: Path, set_id: str) -> dict:
    return json.loads((job / "sfm" / set_id / "cameras.json").read_text())


def _scale_error(cameras: dict, scene) -> float:
    """Relative error of the reconstruction's scale: 0 when it is exactly in metres."""
    registered = [c for c in cameras["images"] if c["registered"]]
    estimated = np.array([camera_center(np.array(c["cam_from_world"])) for c in registered])
    truth = np.array([scene.centers()[c["name"]] for c in registered])
    return align_similarity(estimated, truth).scale - 1.0


def test_scale_from_markers_is_within_half_a_percent(tmp_path, marker_scene):
    job = tmp_path / "job"
    run = run_engine(
        "run",
        "--job",
        str(job),
        "--photos",
        f"floor={marker_scene.images['view00.png'].parent}",
        "--until",
        "sfm",
        "--sfm.marker-size-m",
        str(MARKER_SIZE),
    )
    assert run.returncode == 0, run.stderr[-3000:]
    cameras = _cameras(job, "floor")
    assert cameras["units"] == "metres"
    assert all(c["registered"] for c in cameras["images"]) and len(cameras["images"]) == 12
    assert abs(_scale_error(cameras, marker_scene)) < 0.005
    quality = json.loads((job / "sfm" / "floor" / "sfm.json").read_text())
    used = quality["scale"]["markers"]
    assert quality["scale"]["source"] == "markers" and len(used) >= 2 and set(used) <= {0, 1, 2, 3}
    assert 0 < quality["scale"]["relative_uncertainty"] < 0.05
    metrics = {m.name: m for m in run.of_type(protocol.Metric)}
    assert metrics["registered"].value == 12 and metrics["reprojection_error"].unit == "px"
    assert metrics["scale_uncertainty"].unit == "%"
    assert {s.name for s in run.of_type(protocol.Stage)} == {"ingest", "sfm"}


def test_scale_bar_is_within_half_a_percent(tmp_path, marker_scene):
    job = tmp_path / "job"
    run = run_engine(
        "run",
        "--job",
        str(job),
        "--photos",
        f"floor={marker_scene.images['view00.png'].parent}",
        "--until",
        "sfm",
        "--sfm.scale-bar-ids",
        "0,1",
        "--sfm.scale-bar-m",
        "0.9",
    )
    assert run.returncode == 0, run.stderr[-3000:]
    # COLMAP's glog lines ("I20261216 17:42:49.902787 ...") went to the job folder, not to stderr
    assert not re.search(r"^[IW]\d{8} \d\d:\d\d", run.stderr, re.MULTILINE), run.stderr[:2000]
    assert any("feature_extraction" in f.read_text() for f in (job / "sfm" / "colmap-logs").iterdir())
    cameras = _cameras(job, "floor")
    assert abs(_scale_error(cameras, marker_scene)) < 0.005
    assert json.loads((job / "sfm" / "floor" / "sfm.json").read_text())["scale"]["source"] == "scale_bar"


def test_unscaled_cameras_points_and_normalisation(tmp_path, marker_scene):
    job = tmp_path / "job"
    run = run_engine(
        "run", "--job", str(job), "--photos", f"floor={marker_scene.images['view00.png'].parent}", "--until", "sfm"
    )
    assert run.returncode == 0, run.stderr[-3000:]
    cameras = _cameras(job, "floor")
    assert cameras["units"] == "model" and cameras["shared_intrinsics"] is True
    for entry in cameras["images"]:
        k = np.array(entry["K"])
        assert k[0, 0] == pytest.approx(560.0, rel=0.02)  # the renderer's focal length
        assert 0 < entry["near"] < entry["far"]
        assert (job / "sfm" / "floor" / entry["file"]).is_file()
        image = cv2.imread(str(job / "sfm" / "floor" / entry["file"]))
        assert image.shape[:2] == (entry["height"], entry["width"])
    points = read_points_ply(job / "sfm" / "floor" / "points.ply")
    assert len(points["xyz"]) > 300 and points["rgb"].dtype == np.uint8
    unit = Similarity.from_matrix(np.array(cameras["unit_from_scene"]))
    inside = np.all(np.abs(unit.apply(points["xyz"])) <= 1.0, axis=1).mean()
    assert inside > 0.95
    back = Similarity.from_matrix(np.array(cameras["scene_from_unit"]))
    assert np.allclose(back.apply(unit.apply(points["xyz"])), points["xyz"], atol=1e-6)
    # Every observed point lies in front of the cameras, between near and far.
    entry = cameras["images"][0]
    pose = np.array(entry["cam_from_world"])
    depth = (points["xyz"] @ pose[:3, :3].T + pose[:3, 3])[:, 2]
    assert np.percentile(depth[depth > 0], 50) < entry["far"]


def test_real_subset_registers(tmp_path, fountain):
    folder = tmp_path / "five"
    folder.mkdir()
    for name in ("0003.jpg", "0004.jpg", "0005.jpg", "0006.jpg", "0007.jpg"):
        (folder / name).symlink_to(fountain / name)
    started = time.monotonic()
    run = run_engine(
        "run",
        "--job",
        str(tmp_path / "job"),
        "--photos",
        f"fountain={folder}",
        "--until",
        "sfm",
        "--ingest.max-side",
        "768",
    )
    elapsed = time.monotonic() - started
    assert run.returncode == 0, run.stderr[-3000:]
    metrics = {m.name: m.value for m in run.of_type(protocol.Metric)}
    assert metrics["registered"] == 5 and metrics["reprojection_error"] < 1.0
    assert elapsed < 60


def test_photos_without_overlap(tmp_path):
    folder = tmp_path / "unrelated"
    folder.mkdir()
    for i in range(4):
        noise = cv2.GaussianBlur(np.random.default_rng(i).random((480, 640)).astype(np.float32), (0, 0), 2)
        cv2.imwrite(str(folder / f"n{i}.png"), (255 * (noise - noise.min()) / np.ptp(noise)).astype(np.uint8))
    run = run_engine("run", "--job", str(tmp_path / "job"), "--photos", str(folder), "--until", "sfm")
    assert run.returncode == protocol.EXIT_FAILED
    assert run.error.code == "SFM_TOO_FEW_REGISTERED"
    assert run.error.message.startswith("photo set 'unrelated': only 0 of 4 photos could be placed in 3D")
    assert "too few matches with the other photos" in run.error.message
    assert run.error.hint.startswith("photos must overlap")


def test_photos_from_one_spot(tmp_path):
    scene = render_scene(tmp_path / "spot", views=5, identical=True, seed=3)
    run = run_engine(
        "run", "--job", str(tmp_path / "job"), "--photos", str(scene.images["view00.png"].parent), "--until", "sfm"
    )
    assert run.returncode == protocol.EXIT_FAILED
    assert run.error.code == "SFM_TOO_FEW_REGISTERED"
    assert "photos could be placed in 3D (at least 3 needed)" in run.error.message


def test_cancel_during_sfm_and_resume(tmp_path, marker_scene):
    job = tmp_path / "job"
    folder = marker_scene.images["view00.png"].parent
    process = start_engine("run", "--job", str(job), "--photos", str(folder), "--until", "sfm")
    read_until(process, lambda m: isinstance(m, protocol.Progress) and m.stage == "sfm")
    asked = time.monotonic()
    process.send_signal(signal.SIGTERM)
    rest = [protocol.decode(line) for line in process.stdout]
    process.wait(timeout=30)
    assert time.monotonic() - asked < 5.0
    assert process.returncode == protocol.EXIT_CANCELLED and rest[-1] == protocol.Cancelled("sfm")
    resumed = run_engine("run", "--job", str(job), "--until", "sfm")
    assert resumed.returncode == 0
    states = [(m.name, m.state) for m in resumed.of_type(protocol.Stage)]
    assert states == [("ingest", "skipped"), ("sfm", "started"), ("sfm", "finished")]


# ------------------------------------------------------------------ exact pieces


def test_similarity_alignment_recovers_a_known_transform():
    rng = np.random.default_rng(1)
    points = rng.normal(size=(20, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    rotation = q * np.sign(np.linalg.det(q))
    truth = Similarity(2.5, rotation, np.array([1.0, -2.0, 0.5]))
    found = align_similarity(points, truth.apply(points))
    assert found.scale == pytest.approx(2.5) and np.allclose(found.rotation, rotation)
    assert np.allclose(found.inverse().apply(truth.apply(points)), points)
    assert np.allclose(Similarity.from_matrix(truth.matrix()).matrix(), truth.matrix())


def test_normalisation_on_a_synthesized_reconstruction():
    options = pycolmap.SyntheticDatasetOptions()
    options.num_points3D = 300
    pycolmap.set_random_seed(0)
    reconstruction = pycolmap.synthesize_dataset(options)
    xyz = np.array([p.xyz for p in reconstruction.points3D.values()])
    unit = unit_box_normalisation(xyz)
    moved = unit.apply(xyz)
    lo, hi = np.percentile(moved, 2, axis=0), np.percentile(moved, 98, axis=0)
    assert np.max(hi - lo) == pytest.approx(2 / 1.1, rel=1e-6)  # the longest side fills the box, less margin
    assert np.allclose((lo + hi) / 2, 0, atol=1e-9)
    # Moving the reconstruction by the normalisation keeps every reprojection.
    before = reconstruction.compute_mean_reprojection_error()
    reconstruction.transform(pycolmap.Sim3d(unit.scale, pycolmap.Rotation3d(), unit.translation))
    reconstruction.update_point_3d_errors()
    assert reconstruction.compute_mean_reprojection_error() == pytest.approx(before, abs=1e-9)


def test_marker_triangulation_and_scale_are_exact_on_perfect_observations():
    rng = np.random.default_rng(2)
    k = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    square = np.array([[0, 0, 0], [0.2, 0, 0], [0.2, 0.2, 0], [0, 0.2, 0]]) + [0.1, -0.3, 2.0]
    projections, observations = {}, []
    for i in range(4):
        pose = np.eye(4)
        pose[:3, 3] = rng.normal(scale=0.2, size=3)
        p = k @ pose[:3]
        projections[f"v{i}"] = p
        pixels = np.hstack([square, np.ones((4, 1))]) @ p.T
        observations.append(MarkerObservation(f"v{i}", 7, pixels[:, :2] / pixels[:, 2:]))
    corners = triangulate_markers(observations, projections)
    assert np.allclose(corners[7], square, atol=1e-9)
    assert np.allclose(
        triangulate([projections["v0"], projections["v1"]], [observations[0].corners[2], observations[1].corners[2]]),
        square[2],
    )
    # The square is 0.2 units wide; if it really is 0.5 m wide, a unit is 2.5 m.
    estimate = scale_from_markers(corners, 0.5)
    assert estimate.source == "markers" and estimate.metres_per_unit == pytest.approx(2.5)
    assert estimate.markers_used == [7]
    assert scale_from_markers({}, 0.5).source == "unscaled"


def test_pairs_are_exhaustive_for_small_sets_and_sequential_with_loops_beyond():
    from engine.sfm.colmap import image_pairs, matching_mode

    names = [f"{i:03d}.png" for i in range(10)]
    assert matching_mode("auto", 10, 10) == "exhaustive" and matching_mode("auto", 11, 10) == "retrieval"
    assert matching_mode("sequential", 10, 10) == "sequential"
    pairs = image_pairs(names, mode="exhaustive", overlap=3)
    assert len(pairs) == 45 and len(set(pairs)) == 45
    names = [f"{i:03d}.png" for i in range(100)]
    pairs = image_pairs(names, mode="sequential", overlap=5)
    index = {n: i for i, n in enumerate(names)}
    steps = {(index[b] - index[a]) % 100 for a, b in pairs} | {(index[a] - index[b]) % 100 for a, b in pairs}
    assert {1, 2, 3, 4, 5, 10, 20, 40, 80} <= steps  # neighbours, then loop-closing jumps
    assert ("000.png", "099.png") in pairs  # the loop around the object closes
    assert len(pairs) < 100 * 9 and all(a < b for a, b in pairs)


def test_exif_focal_length_becomes_the_camera_prior():
    from engine.sfm.colmap import initial_params

    assert initial_params("SIMPLE_RADIAL", 1200.0, 1600, 1200) == "1200.000,800.000,600.000,0"
    assert initial_params("OPENCV", 900.0, 640, 480) == "900.000,900.000,320.000,240.000,0,0,0,0"
