"""The files the sfm stage leaves for later stages: cameras, points, normalisation.

Frames: the *scene* frame is the reconstruction's, in metres when a scale is known
(else in model units); the *unit* frame is the scene moved and scaled (no rotation)
so the photographed region fills the box [-1, 1]^3 that the field works in.
"""

from pathlib import Path

import numpy as np
import pycolmap

from .. import files
from ..cancel import restore_signal_handlers
from ..core.geometry import Similarity, unit_box_normalisation
from ..records import CameraRecord, Distortion

restore_signal_handlers()  # importing pycolmap hands SIGTERM to glog, which kills the process (see colmap.py)


def pose_matrix(image: "pycolmap.Image") -> np.ndarray:
    """cam_from_world as 4x4."""
    m = np.eye(4)
    m[:3, :4] = image.cam_from_world().matrix()
    return m


def intrinsics(camera: "pycolmap.Camera") -> np.ndarray:
    return np.asarray(camera.calibration_matrix(), dtype=float)


def projection_matrices(
    model: "pycolmap.Reconstruction", pinholes: dict[int, "pycolmap.Camera"]
) -> dict[str, np.ndarray]:
    """{image name: K [R|t] (3x4)} of every registered image, for its undistorted (pinhole) image."""
    result = {}
    for image in model.images.values():
        if image.has_pose:
            result[image.name] = intrinsics(pinholes[image.camera_id]) @ pose_matrix(image)[:3]
    return result


def points_array(reconstruction: "pycolmap.Reconstruction") -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(xyz [N, 3], rgb [N, 3] uint8, reprojection error [N] px, track length [N])."""
    points = list(reconstruction.points3D.values())
    if not points:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0), np.zeros(0, int)
    xyz = np.array([p.xyz for p in points], float)
    rgb = np.array([p.color for p in points], np.uint8)
    error = np.array([p.error for p in points], float)
    track = np.array([p.track.length() for p in points], int)
    return xyz, rgb, error, track


# One sparse point in points.ply (binary little-endian): position, colour, reprojection error, track length.
POINT_RECORD = np.dtype(
    [
        ("x", "<f4"),
        ("y", "<f4"),
        ("z", "<f4"),
        ("red", "u1"),
        ("green", "u1"),
        ("blue", "u1"),
        ("error", "<f4"),
        ("track", "<i4"),
    ]
)


def write_points_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray, error: np.ndarray, track: np.ndarray) -> None:
    """Binary little-endian PLY: x y z (float32), red green blue (uchar), error, track."""
    data = np.empty(len(xyz), POINT_RECORD)
    data["x"], data["y"], data["z"] = xyz.T if len(xyz) else ([], [], [])
    data["red"], data["green"], data["blue"] = rgb.T if len(rgb) else ([], [], [])
    data["error"], data["track"] = error, track
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(xyz)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        "property float error\nproperty int track\nend_header\n"
    )
    with files.atomic_file(path) as stream:
        stream.write(header.encode("ascii"))
        stream.write(data.tobytes())


def read_points_ply(path: Path) -> dict[str, np.ndarray]:
    """The arrays written by write_points_ply."""
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    count = int(next(line.split()[-1] for line in raw[:end].decode().splitlines() if line.startswith("element")))
    data = np.frombuffer(raw[end:], POINT_RECORD, count)
    return {
        "xyz": np.stack([data["x"], data["y"], data["z"]], 1).astype(float),
        "rgb": np.stack([data["red"], data["green"], data["blue"]], 1),
        "error": data["error"].astype(float),
        "track": data["track"].astype(int),
    }


def depth_range(
    reconstruction: "pycolmap.Reconstruction", image: "pycolmap.Image", fallback: tuple[float, float]
) -> tuple[float, float, int]:
    """(near, far, points seen) for one image from the depths of the points it observes."""
    pose = pose_matrix(image)
    xyz = [reconstruction.points3D[p.point3D_id].xyz for p in image.points2D if p.has_point3D()]
    if len(xyz) < 10:
        return fallback[0], fallback[1], len(xyz)
    depth = (np.asarray(xyz) @ pose[:3, :3].T + pose[:3, 3])[:, 2]
    depth = depth[depth > 0]
    if len(depth) < 10:
        return fallback[0], fallback[1], len(xyz)
    return float(np.percentile(depth, 1) * 0.8), float(np.percentile(depth, 99) * 1.25), len(xyz)


def camera_entries(
    reconstruction: "pycolmap.Reconstruction",
    pinholes: dict[int, "pycolmap.Camera"],
    all_names: list[str],
    reasons: dict[str, str],
) -> list[CameraRecord]:
    """Per photo of the set, in ingest order: the registered camera, or why it is missing.

    K, width and height are those of the undistorted image; ``distortion`` is the
    original camera that the SfM estimated.
    """
    by_name = {image.name: image for image in reconstruction.images.values() if image.has_pose}
    # A fallback depth range for images that see too few points: the scene's spread.
    xyz, *_ = points_array(reconstruction)
    centres = np.array([image.projection_center() for image in by_name.values()])
    extent = float(np.linalg.norm(xyz.max(0) - xyz.min(0))) if len(xyz) else 1.0
    spread = float(np.median(np.linalg.norm(centres - xyz.mean(0), axis=1))) if len(xyz) else 1.0
    fallback = (max(1e-3, spread - extent) * 0.5, (spread + extent) * 1.5)
    entries = []
    for name in all_names:
        image = by_name.get(name)
        if image is None:
            entries.append(CameraRecord(name, False, reasons.get(name, "not registered")))
            continue
        camera = pinholes[image.camera_id]
        original = reconstruction.cameras[image.camera_id]
        near, far, seen = depth_range(reconstruction, image, fallback)
        pose = pose_matrix(image)
        entries.append(
            CameraRecord(
                name,
                True,
                file=f"undistorted/images/{name}",
                width=int(camera.width),
                height=int(camera.height),
                K=intrinsics(camera),
                cam_from_world=pose,
                center=np.asarray(image.projection_center(), float),
                near=float(near),
                far=float(far),
                points_seen=int(seen),
                distortion=Distortion(
                    original.model.name,
                    tuple(float(v) for v in original.params),
                    int(original.width),
                    int(original.height),
                ),
            )
        )
    return entries


def normalisation(reconstruction: "pycolmap.Reconstruction") -> Similarity:
    xyz, *_ = points_array(reconstruction)
    centres = np.array([image.projection_center() for image in reconstruction.images.values() if image.has_pose])
    # Points are what the photos see; cameras alone would leave the subject off-centre.
    return unit_box_normalisation(xyz if len(xyz) >= 10 else centres)
