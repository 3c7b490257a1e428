"""The sfm stage's COLMAP model written as COLMAP text in another frame and at the
photos' own size, for the result package (engine/extract/exchange.py).

The model is the one the sfm stage solved (``sfm/<set id>/sparse``: the working images,
their working names, COLMAP's frame). Written out:

- poses and points under ``export_from_scene``, a similarity ``s R_e | t_e``: a world point
  ``X`` goes to ``s R_e X + t_e``, a camera ``x = R X + t`` becomes ``R' = R R_e^T``,
  ``t' = s t - R' t_e`` (the camera frame scales with the world, so nothing reprojects
  differently);
- every camera at its photo's original pixel size (the ingest stage's ``scale``): focal
  lengths, principal point and 2-D points divided by the scale, distortion unchanged; a
  shared camera whose photos were scaled differently becomes one camera per scale;
- each image under the user's own file name, a space written as ``_``: COLMAP's text format
  splits a line at spaces (``IMG 0001.JPG`` is ``IMG_0001.JPG`` there; the manifest's
  ``colmap_renamed`` lists such photos).

The text format is COLMAP's (``cameras.txt``, ``images.txt``, ``points3D.txt``, one
image's pose as ``QW QX QY QZ TX TY TZ``); rigs and frames are left for the reader to
make (one camera per rig, one image per frame).
"""

import re
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from .. import files
from ..cancel import restore_signal_handlers

restore_signal_handlers()  # importing pycolmap hands SIGTERM to glog (see engine/sfm/colmap.py)


def write_text_model(
    reconstruction: Any, folder: Path, export_from_scene: np.ndarray, names: dict[str, str], scales: dict[str, float]
) -> dict[str, int]:
    """Write ``reconstruction`` (a pycolmap.Reconstruction) into ``folder``; ``names`` and
    ``scales``: per working image name its source name and its working/original size ratio.
    Returns the counts written."""
    similarity = np.asarray(export_from_scene, float)
    scale = float(np.cbrt(np.linalg.det(similarity[:3, :3])))
    frame = (scale, similarity[:3, :3] / scale, similarity[:3, 3])
    registered = sorted((i for i in reconstruction.images.values() if i.has_pose), key=lambda i: i.name)
    camera_of, cameras = {}, []
    for image in registered:
        key = (image.camera_id, round(scales.get(image.name, 1.0), 9))
        if key not in camera_of:
            camera_of[key] = len(cameras) + 1
            cameras.append(_camera_line(camera_of[key], reconstruction.cameras[image.camera_id], key[1]))
    names = {working: colmap_name(source) for working, source in names.items()}
    image_lines, image_id_of = _image_lines(registered, frame, camera_of, names, scales)
    mean_scale = float(np.mean([scales.get(i.name, 1.0) for i in registered])) if registered else 1.0
    point_lines = _point_lines(reconstruction, frame, image_id_of, mean_scale)
    folder.mkdir(parents=True, exist_ok=True)
    for file_name, header, lines in (
        (
            "cameras.txt",
            [
                "Camera list with one line of data per camera:",
                "  CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
                f"Number of cameras: {len(cameras)}",
            ],
            cameras,
        ),
        (
            "images.txt",
            [
                "Image list with two lines of data per image:",
                "  IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
                "  POINTS2D[] as (X, Y, POINT3D_ID)",
                f"Number of images: {len(registered)}",
            ],
            image_lines,
        ),
        (
            "points3D.txt",
            [
                "3D point list with one line of data per point:",
                "  POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
                f"Number of points: {len(point_lines)}",
            ],
            point_lines,
        ),
    ):
        files.write_text(folder / file_name, _with_header(header, lines))
    return {"cameras": len(cameras), "images": len(registered), "points": len(point_lines)}


def _image_lines(
    registered: list, frame: tuple, camera_of: dict, names: dict[str, str], scales: dict[str, float]
) -> tuple[list[str], dict[int, int]]:
    """images.txt's two lines per image (its pose in the package's frame; its keypoints at the photo's own
    size), and {pycolmap image id: the file's image id}."""
    scale, rotation, translation = frame
    image_lines, image_id_of = [], {}
    for n, image in enumerate(registered, start=1):
        image_id_of[image.image_id] = n
        s_image = scales.get(image.name, 1.0)
        pose = image.cam_from_world().matrix()
        r_new = pose[:3, :3] @ rotation.T
        t_new = scale * pose[:3, 3] - r_new @ translation
        x, y, z, w = pycolmap.Rotation3d(r_new).quat
        camera = camera_of[(image.camera_id, round(s_image, 9))]
        image_lines.append(
            f"{n} {w:.12g} {x:.12g} {y:.12g} {z:.12g} {t_new[0]:.12g} {t_new[1]:.12g} "
            f"{t_new[2]:.12g} {camera} {names.get(image.name, image.name)}"
        )
        image_lines.append(
            " ".join(
                f"{p.xy[0] / s_image:.4f} {p.xy[1] / s_image:.4f} {p.point3D_id if p.has_point3D() else -1}"
                for p in image.points2D
            )
        )
    return image_lines, image_id_of


def _point_lines(reconstruction: Any, frame: tuple, image_id_of: dict[int, int], mean_scale: float) -> list[str]:
    """points3D.txt's line per point: in the package's frame, its error at the photos' own size."""
    scale, rotation, translation = frame
    point_lines = []
    for point_id, point in sorted(reconstruction.points3D.items()):
        xyz = scale * rotation @ np.asarray(point.xyz, float) + translation
        track = " ".join(
            f"{image_id_of[e.image_id]} {e.point2D_idx}" for e in point.track.elements if e.image_id in image_id_of
        )
        r, g, b = (int(c) for c in point.color)
        point_lines.append(
            f"{point_id} {xyz[0]:.9g} {xyz[1]:.9g} {xyz[2]:.9g} {r} {g} {b} {point.error / mean_scale:.6g} {track}"
        )
    return point_lines


def colmap_name(source: str) -> str:
    """A photo's name as COLMAP's text format can hold it: a space (any whitespace) becomes ``_``."""
    return re.sub(r"\s", "_", source)


def _camera_line(camera_id: int, camera: Any, working_scale: float) -> str:
    params = np.asarray(camera.params, float).copy()
    pixel_params = [*camera.focal_length_idxs(), *camera.principal_point_idxs()]
    params[pixel_params] /= working_scale
    width = int(round(camera.width / working_scale))
    height = int(round(camera.height / working_scale))
    return f"{camera_id} {camera.model.name} {width} {height} " + " ".join(f"{p:.12g}" for p in params)


def _with_header(comments: list[str], lines: list[str]) -> str:
    return "".join(f"# {c}\n" for c in comments) + "".join(f"{line}\n" for line in lines)
