"""The engine's one camera type against the formulas the older code paths used (camera
dicts with K, rotation, centre; the texture bake's own camera; the field's pixel rays),
written out here by hand on a fixed camera so that a change in convention shows."""

import numpy as np
import pytest
import torch

from engine.core.camera import PinholeCamera, pixel_centres
from engine.errors import EngineError
from engine.extract.surface import coverage
from engine.field.data import View, camera_rays
from engine.field.occupancy import OccupancyGrid
from engine.records import CameraRecord, SfmCameras

K = np.array([[180.0, 0.0, 81.0], [0.0, 175.0, 59.5], [0.0, 0.0, 1.0]])
ANGLE = 0.3
ROTATION = np.array(
    [[np.cos(ANGLE), 0.0, -np.sin(ANGLE)], [0.0, 1.0, 0.0], [np.sin(ANGLE), 0.0, np.cos(ANGLE)]]
) @ np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # looking along +y, tilted
CENTER = np.array([0.2, -2.5, 0.3])
CAMERA = PinholeCamera.from_center(K, ROTATION, CENTER, 160, 120, 0.4, 4.0)


def test_the_camera_is_the_rotation_and_centre_it_was_made_from():
    assert np.allclose(CAMERA.R, ROTATION) and np.allclose(CAMERA.center, CENTER)
    assert np.allclose(CAMERA.t, -ROTATION @ CENTER)
    assert CAMERA.size == (160, 120) and (CAMERA.near, CAMERA.far) == (0.4, 4.0)


def test_projection_matches_the_old_dict_and_bake_formulas():
    points = np.random.default_rng(0).uniform([-1, -0.5, -1], [1, 1, 1], (200, 3))
    uv, z = CAMERA.project(points)
    cam = (points - CENTER) @ ROTATION.T  # the camera dicts' and bake.Camera's formula
    assert np.allclose(z, cam[:, 2])
    assert np.allclose(uv, cam[:, :2] / cam[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2])
    assert np.allclose(CAMERA.unproject(uv, z), points)
    torch_uv, torch_z = CAMERA.project_torch(torch.tensor(points, dtype=torch.float64))
    assert np.allclose(torch_uv.numpy(), uv) and np.allclose(torch_z.numpy(), z)


def test_points_behind_the_camera_land_far_outside_the_image():
    behind = CENTER - 2.0 * ROTATION[2]  # two units behind the camera on its optical axis
    points = np.stack([behind, behind + 0.1 * ROTATION[0]])  # and one off the axis
    uv, z = CAMERA.project(points, min_depth=1e-6)
    assert (z < 0).all() and np.abs(uv[1, 0] - K[0, 2]) > 1e4


def test_rays_match_the_old_pixel_rays():
    u, v = np.array([0.0, 40.0, 159.0]), np.array([0.0, 77.0, 119.0])
    rays = camera_rays(CAMERA, u, v)
    cam = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1], np.ones(3)], -1)
    length = np.linalg.norm(cam, axis=-1)
    directions = (cam / length[:, None]) @ ROTATION
    assert np.allclose(rays.directions.numpy(), directions, atol=1e-6)
    assert np.allclose(rays.origins.numpy(), np.broadcast_to(CENTER, (3, 3)), atol=1e-6)
    assert np.allclose(rays.near.numpy(), 0.4 * length) and np.allclose(rays.far.numpy(), 4.0 * length)
    # a ray's point at its near distance lies at z-depth near
    points = rays.origins.numpy() + rays.near.numpy()[:, None] * rays.directions.numpy()
    assert np.allclose(CAMERA.project(points)[1], 0.4, atol=1e-6)


def test_scaling_keeps_the_image_plane():
    half = CAMERA.scaled(80, 60)
    points = np.random.default_rng(1).uniform(-0.5, 0.5, (20, 3))
    assert np.allclose(half.project(points)[0], CAMERA.project(points)[0] / 2)
    assert half.scaled_to_side(40).size == (40, 30)


def test_coverage_and_occupancy_seed_agree_with_the_old_dict_formula():
    resolution = 16
    axis = (np.arange(resolution) + 0.5) * (2.0 / resolution) - 1.0
    centres = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    margin = 2.0 / resolution
    cam = (centres - CENTER) @ ROTATION.T
    z = cam[:, 2]
    depth = np.maximum(z, 1e-6)
    u, v = K[0, 0] * cam[:, 0] / depth + K[0, 2], K[1, 1] * cam[:, 1] / depth + K[1, 2]
    pad = margin * K[0, 0] / depth
    old = (u > -pad) & (u < 160 + pad) & (v > -pad) & (v < 120 + pad) & (z > 0.4 - margin) & (z < 4.0 + margin)
    assert 0 < old.sum() < len(old)
    assert np.array_equal(coverage([CAMERA], resolution).reshape(-1) > 0, old)
    grid = OccupancyGrid(resolution)
    grid.seed(torch.zeros(0, 3), [CAMERA])
    half_diagonal = margin * np.sqrt(3) / 2
    pad = half_diagonal * K[0, 0] / depth
    seen = (
        (z > -half_diagonal)
        & (u > -pad)
        & (u < 160 + pad)
        & (v > -pad)
        & (v < 120 + pad)
        & (z > 0.4 - half_diagonal)
        & (z < 4.0 + half_diagonal)
    )
    assert np.array_equal(grid.visible.reshape(-1).numpy(), seen)


def test_a_cameras_json_record_becomes_the_unit_frame_camera():
    unit_from_scene = np.eye(4)
    unit_from_scene[:3, :3] *= 0.5
    unit_from_scene[:3, 3] = [0.1, 0.0, -0.2]
    pose = np.eye(4)
    pose[:3, :3] = ROTATION
    pose[:3, 3] = -ROTATION @ (2 * CENTER)
    entry = CameraRecord.from_json(
        {
            "name": "a.png",
            "registered": True,
            "file": "undistorted/images/a.png",
            "K": K.tolist(),
            "cam_from_world": pose.tolist(),
            "center": (2 * CENTER).tolist(),
            "width": 160,
            "height": 120,
            "near": 0.8,
            "far": 8.0,
        }
    )
    camera = entry.unit_camera(unit_from_scene)
    assert np.allclose(camera.center, CENTER + [0.1, 0.0, -0.2]) and np.allclose(camera.R, ROTATION)
    assert (camera.near, camera.far) == pytest.approx((0.4, 4.0), rel=1e-12)  # det and cbrt round
    view = View("a.png", np.zeros((120, 160, 3), np.uint8), camera)
    assert view.size == camera.size


def test_the_sfm_cameras_record_reads_back_what_it_wrote(tmp_path):
    pose = np.eye(4)
    pose[:3, :3] = ROTATION
    pose[:3, 3] = -ROTATION @ CENTER
    entry = CameraRecord(
        "a b.png",
        True,
        file="undistorted/images/a b.png",
        width=160,
        height=120,
        K=K,
        cam_from_world=pose,
        center=CENTER,
        near=0.5,
        far=6.0,
        points_seen=42,
    )
    cameras = SfmCameras(
        "east-wall",
        "metres",
        "SIMPLE_RADIAL",
        True,
        np.eye(4),
        np.eye(4),
        (entry, CameraRecord("c.png", False, "too few matches")),
    )
    assert cameras.write(tmp_path) == tmp_path / "cameras.json"
    again = SfmCameras.read(tmp_path)
    assert [r.name for r in again.registered] == ["a b.png"] and again.images[1].reason == "too few matches"
    camera = again.by_name["a b.png"].camera()
    assert np.allclose(camera.K, K) and np.allclose(camera.center, CENTER) and (camera.near, camera.far) == (0.5, 6.0)
    with pytest.raises(ValueError, match="c.png did not register \\(too few matches\\)"):
        again.images[1].camera()


def test_a_damaged_cameras_record_names_its_file_and_field(tmp_path):
    (tmp_path / "cameras.json").write_text('{"set": "s", "units": "model"}', encoding="utf-8")
    with pytest.raises(EngineError) as caught:
        SfmCameras.read(tmp_path)
    assert caught.value.code == "OUTPUT_DAMAGED" and str(tmp_path / "cameras.json") in caught.value.message
    assert "'camera_model'" in caught.value.message


def test_look_at_projection_matrix_and_the_record_agree():
    camera = PinholeCamera.look_at([4.0, -3.0, 1.5], [0.0, 0.0, 0.5], K, 160, 120, near=0.5, far=9.0)
    uv, z = camera.project(np.array([[0.0, 0.0, 0.5]]))
    assert np.allclose(uv, [[K[0, 2], K[1, 2]]]) and z[0] == pytest.approx(np.linalg.norm([4.0, -3.0, 1.0]))
    assert abs(camera.R[0] @ [0.0, 0.0, 1.0]) < 1e-12 and camera.R[1] @ [0.0, 0.0, 1.0] < 0  # level x, y down
    points = np.array([[0.3, -0.2, 1.0], [1.0, 1.0, 0.0]])
    homogeneous = np.c_[points, np.ones(2)] @ camera.projection_matrix.T
    assert np.allclose(homogeneous[:, :2] / homogeneous[:, 2:], camera.project(points)[0])
    again = PinholeCamera.from_record(camera.to_record())
    assert np.allclose(again.cam_from_world, camera.cam_from_world) and again.size == (160, 120)
    with pytest.raises(ValueError, match="along the up direction"):
        PinholeCamera.look_at([0.0, 0.0, 3.0], [0.0, 0.0, 0.0], K, 160, 120)


def test_ray_lengths_turn_z_depth_into_distance():
    uv = pixel_centres(np.array([0, 80, 159]), np.array([0, 60, 119]))
    points = CAMERA.unproject(uv, np.full(3, 2.0))
    assert np.allclose(np.linalg.norm(points - CAMERA.center, axis=1), 2.0 * CAMERA.ray_lengths(uv))
