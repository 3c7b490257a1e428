"""The pycolmap steps of structure-from-motion, cut into cancellable, reported pieces.

pycolmap's calls run to the end once started, so the work is split: features are
extracted a batch of images at a time, pairs are matched a block at a time, and the
mapper gets a ``CancellationToken`` that a watcher thread cancels when the run's
CancelToken is set (pycolmap then raises InterruptedError within a second).
"""

import os
import threading
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from .. import files
from ..cancel import CancelToken, restore_signal_handlers
from ..errors import CancelledRun
from ..image_files import write_image

# Importing pycolmap installs glog's failure handler for SIGTERM (it prints a stack
# trace and kills the process): take SIGTERM back at once, and again before each call.
restore_signal_handlers()

Report = Callable[[int, int, str], None]  # (done, total, message)


def route_logs(prefix: Path) -> None:
    """COLMAP's own log (glog: hundreds of INFO lines a run) goes to files named
    ``<prefix><date>-<time>.<pid>`` instead of stderr, where only its errors still appear:
    the terminal keeps the engine's progress, the job folder keeps COLMAP's account."""
    prefix.parent.mkdir(parents=True, exist_ok=True)
    pycolmap.logging.alsologtostderr = False
    pycolmap.logging.logtostderr = False
    pycolmap.logging.set_log_destination(pycolmap.logging.INFO, str(prefix))


@dataclass
class PhotoPrior:
    """What ingest knows about one working image."""

    name: str  # file name inside the image folder
    width: int
    height: int
    focal_px: float | None  # EXIF focal length in working-image pixels, if known
    camera: str  # make + model ("" if unknown)


def worker_threads() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


@contextmanager
def colmap_token(cancel: CancelToken):
    """A pycolmap CancellationToken that follows ``cancel`` while the block runs."""
    if cancel.handles_signals:
        cancel.install_signal_handlers()  # pycolmap's glog takes SIGTERM over on import
    token = pycolmap.CancellationToken()
    done = threading.Event()

    def watch() -> None:
        while not done.wait(0.1):
            if cancel.is_set():
                token.cancel()
                return

    watcher = threading.Thread(target=watch, name="colmap-cancel", daemon=True)
    watcher.start()
    try:
        yield token
    except InterruptedError:
        raise CancelledRun(cancel.reason or "cancelled") from None
    finally:
        done.set()
        watcher.join()


def shared_intrinsics(priors: list[PhotoPrior]) -> bool:
    """One camera for the whole set: every photo has the same size and camera."""
    return len({(p.width, p.height, p.camera) for p in priors}) == 1


def extract(
    database: Path,
    image_dir: Path,
    priors: list[PhotoPrior],
    *,
    max_features: int,
    first_octave: int,
    camera_model: str,
    share: bool,
    cancel: CancelToken,
    report: Report,
) -> float:
    """SIFT features for every image into ``database``; returns seconds."""
    started = time.monotonic()
    options = pycolmap.FeatureExtractionOptions()
    options.sift.max_num_features = max_features
    options.sift.first_octave = first_octave
    options.num_threads = -1
    batch = max(2, worker_threads())
    names = [p.name for p in priors]
    report(0, len(names), "extracting features")
    for start in range(0, len(names), batch):
        cancel.raise_if_set()
        chunk = priors[start : start + batch]
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = camera_model
        if share and start > 0:
            reader.existing_camera_id = 1
        focal = chunk[0].focal_px
        if focal and (not share or start == 0):
            # A prior from EXIF: COLMAP starts from it and treats it as measured.
            reader.camera_params = initial_params(camera_model, focal, chunk[0].width, chunk[0].height)
        mode = pycolmap.CameraMode.SINGLE if share else pycolmap.CameraMode.PER_IMAGE
        with colmap_token(cancel) as token:
            pycolmap.extract_features(
                database,
                image_dir,
                image_names=[p.name for p in chunk],
                camera_mode=mode,
                reader_options=reader,
                extraction_options=options,
                device=pycolmap.Device.cpu,
                cancellation_token=token,
            )
        report(min(start + batch, len(names)), len(names), f"features: {chunk[-1].name}")
    return time.monotonic() - started


_PARAM_LAYOUT = {
    "SIMPLE_PINHOLE": "f,cx,cy",
    "PINHOLE": "f,f,cx,cy",
    "SIMPLE_RADIAL": "f,cx,cy,0",
    "RADIAL": "f,cx,cy,0,0",
    "OPENCV": "f,f,cx,cy,0,0,0,0",
}


def initial_params(camera_model: str, focal_px: float, width: int, height: int) -> str:
    """COLMAP's parameter string for ``camera_model`` from a focal length prior."""
    layout = _PARAM_LAYOUT[camera_model]
    values = {"f": f"{focal_px:.3f}", "cx": f"{width / 2:.3f}", "cy": f"{height / 2:.3f}", "0": "0"}
    return ",".join(values[key] for key in layout.split(","))


def matching_mode(matching: str, count: int, exhaustive_max: int) -> str:
    """The pairing a set of ``count`` photos gets from ``--sfm.matching``: ``auto`` is every pair
    up to ``exhaustive_max`` photos and retrieval beyond."""
    if matching != "auto":
        return matching
    return "exhaustive" if count <= exhaustive_max else "retrieval"


def image_pairs(names: list[str], *, mode: str, overlap: int) -> list[tuple[str, str]]:
    """The pairs to match, ``exhaustive`` (all pairs) or ``sequential``.

    Sequential pairs each image with its ``overlap`` successors and, quadratically
    further, with images 2^k steps ahead, which closes loops around an object when the
    names follow the walk (retrieval, :mod:`.retrieval`, does not need them to).
    """
    n = len(names)
    if mode == "exhaustive":
        return [(names[i], names[j]) for i in range(n) for j in range(i + 1, n)]
    pairs = set()
    for i in range(n):
        for step in range(1, overlap + 1):
            pairs.add((i, (i + step) % n))
        step = overlap * 2
        while step < n:
            pairs.add((i, (i + step) % n))
            step *= 2
    ordered = sorted({(min(a, b), max(a, b)) for a, b in pairs if a != b})
    return [(names[a], names[b]) for a, b in ordered]


def pair_list(pairs: list[tuple[str, str]]) -> str:
    """COLMAP's match list: one ``NAME1 NAME2`` line a pair, split at the space, so a name
    holds no white space (ingest names the working images so: ``working_name``)."""
    for name in (n for pair in pairs for n in pair):
        if not name or any(c.isspace() for c in name):
            raise ValueError(f"image name {name!r} cannot go into COLMAP's match list")
    return "".join(f"{a} {b}\n" for a, b in pairs)


def match(
    database: Path,
    pairs: list[tuple[str, str]],
    work: Path,
    *,
    cancel: CancelToken,
    report: Report,
    block: int | None = None,
) -> float:
    """Match and geometrically verify ``pairs``, a block at a time; returns seconds.

    Each call costs about half a second of set-up on 2 cores (measured: 55 pairs of
    fountain-P11 take 5.0 s in one block, 7.4 s in blocks of 24, 10.5 s in blocks of
    12), so blocks hold at least 100 pairs and a set is matched in at most 8 blocks.
    """
    started = time.monotonic()
    block = block or max(100, -(-len(pairs) // 8))
    report(0, len(pairs), "matching")
    options = pycolmap.FeatureMatchingOptions()
    options.num_threads = -1
    for start in range(0, len(pairs), block):
        cancel.raise_if_set()
        chunk = pairs[start : start + block]
        pair_file = work / "pairs.txt"
        files.write_text(pair_file, pair_list(chunk))
        pairing = pycolmap.ImportedPairingOptions()
        pairing.match_list_path = str(pair_file)
        with colmap_token(cancel) as token:
            pycolmap.match_image_pairs(
                database,
                matching_options=options,
                pairing_options=pairing,
                device=pycolmap.Device.cpu,
                cancellation_token=token,
            )
        report(start + len(chunk), len(pairs), f"matched {start + len(chunk)} of {len(pairs)} pairs")
    return time.monotonic() - started


def map_images(
    database: Path, image_dir: Path, out: Path, *, total: int, seed: int, cancel: CancelToken, report: Report
) -> tuple[dict[int, "pycolmap.Reconstruction"], float]:
    """Incremental mapping; every model found, and seconds. Progress counts registered images."""
    started = time.monotonic()
    options = pycolmap.IncrementalPipelineOptions()
    options.random_seed = seed
    options.num_threads = -1
    registered = [0]

    def next_image() -> None:
        registered[0] += 1
        report(min(registered[0] + 1, total), total, "registering images")

    report(0, total, "mapping")
    pycolmap.set_random_seed(seed)
    out.mkdir(parents=True, exist_ok=True)
    with colmap_token(cancel) as token:
        models = pycolmap.incremental_mapping(
            database, image_dir, out, options=options, next_image_callback=next_image, cancellation_token=token
        )
    return models, time.monotonic() - started


def verified_matches_per_image(database: Path) -> dict[str, int]:
    """{image name: inlier matches summed over its verified pairs}."""
    db = pycolmap.Database.open(database)
    try:
        names = {image.image_id: image.name for image in db.read_all_images()}
        counts = dict.fromkeys(names.values(), 0)
        pair_ids, geometries = db.read_two_view_geometries()
        for pair_id, geometry in zip(pair_ids, geometries):
            a, b = pycolmap.pair_id_to_image_pair(pair_id)
            inliers = len(geometry.inlier_matches)
            counts[names[a]] += inliers
            counts[names[b]] += inliers
        return counts
    finally:
        db.close()


def pinhole_cameras(model: "pycolmap.Reconstruction") -> dict[int, "pycolmap.Camera"]:
    """{camera id: the pinhole camera of its undistorted images} (COLMAP's choice of crop)."""
    options = pycolmap.UndistortCameraOptions()
    return {cid: pycolmap.undistort_camera(options, camera) for cid, camera in model.cameras.items()}


def undistort(
    model: "pycolmap.Reconstruction",
    pinholes: dict[int, "pycolmap.Camera"],
    image_dir: Path,
    out_dir: Path,
    *,
    cancel: CancelToken,
    report: Report,
) -> float:
    """Write every registered image undistorted to its pinhole camera; returns seconds.

    Our own remap (OpenCV, fast PNG) instead of pycolmap.undistort_images, which
    spends most of its time compressing PNGs and gives no progress.
    """
    started = time.monotonic()
    out_dir.mkdir(parents=True, exist_ok=True)
    maps: dict[int, tuple] = {}
    images = [image for image in model.images.values() if image.has_pose]
    for done, image in enumerate(images):
        cancel.raise_if_set()
        if image.camera_id not in maps:
            camera, pinhole = model.cameras[image.camera_id], pinholes[image.camera_id]
            u, v = np.meshgrid(np.arange(pinhole.width) + 0.5, np.arange(pinhole.height) + 0.5)
            rays = pinhole.cam_from_img(np.stack([u.ravel(), v.ravel()], 1))
            source = camera.img_from_cam(np.hstack([rays, np.ones((len(rays), 1))]), check_cheirality=False)
            map_x = (source[:, 0] - 0.5).reshape(pinhole.height, pinhole.width).astype(np.float32)
            map_y = (source[:, 1] - 0.5).reshape(pinhole.height, pinhole.width).astype(np.float32)
            maps[image.camera_id] = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)
        picture = cv2.imread(str(image_dir / image.name), cv2.IMREAD_COLOR)
        warped = cv2.remap(
            picture, *maps[image.camera_id], interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
        )
        write_image(out_dir / image.name, warped, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        report(done + 1, len(images), f"undistorted {image.name}")
    return time.monotonic() - started


def read_descriptors(database: Path, names: list[str], per_image: int, seed: int) -> list[np.ndarray]:
    """Up to ``per_image`` SIFT descriptors (float32 [m, 128]) of each of ``names`` from the
    database (none for a photo it lacks), a seeded random choice where a photo has more."""
    rng = np.random.default_rng(seed)
    db = pycolmap.Database.open(database)
    try:
        ids = {image.name: image.image_id for image in db.read_all_images()}
        out = []
        for name in names:
            data = np.asarray(db.read_descriptors(ids[name]).data) if name in ids else np.zeros((0, 128))
            if len(data) > per_image:
                data = data[np.sort(rng.choice(len(data), per_image, replace=False))]
            out.append(data.astype(np.float32))
        return out
    finally:
        db.close()
