"""Reading ground-truth cameras (the Strecha ``.camera`` format)."""

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..core.camera import PinholeCamera

if TYPE_CHECKING:
    from ..core.geometry import Similarity


def read_strecha_camera(path: Path) -> PinholeCamera:
    """One ``<image>.camera`` file: K, distortion (zeros), R (world_from_camera), C, size.

    A world point X projects as x ~ K R^T (X - C); K uses the pixel-centre-at-0
    convention, shifted here by half a pixel to COLMAP's.
    """
    rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
    k = np.array(rows[0:3], float)
    world_from_camera = np.array(rows[4:7], float)
    center = np.array(rows[7], float)
    width, height = (int(v) for v in rows[8][:2])
    k[0, 2] += 0.5
    k[1, 2] += 0.5
    return PinholeCamera.from_center(k, world_from_camera.T, center, width, height)


def read_strecha_scene(scene: Path) -> dict[str, PinholeCamera]:
    """{image name: camera} for a folder with ``images/`` and ``gt_cameras/``."""
    cameras = {}
    for path in sorted((scene / "gt_cameras").glob("*.camera")):
        cameras[path.name.removesuffix(".camera")] = read_strecha_camera(path)
    if not cameras:
        raise FileNotFoundError(f"no ground-truth cameras (*.camera) in {scene / 'gt_cameras'}")
    return cameras


@dataclass(frozen=True)
class SampleTruth:
    """A sample scene's ground truth (``gt/`` of tools/samples.py), metres."""

    cameras: dict[str, PinholeCamera]  # by image name, metres
    vertices: np.ndarray  # [V, 3]
    faces: np.ndarray  # [F, 3]
    element: np.ndarray  # [F] taxonomy ids
    damage: np.ndarray  # [F]
    folder: Path

    def depth(self, name: str) -> np.ndarray:
        """z-depth [H, W] in metres of photo ``name`` (0 where nothing was hit)."""
        return np.load(self.folder / "depth" / f"{Path(name).stem}.npy")

    def visible_points(self, names: list[str] | None = None, stride: int = 2) -> np.ndarray:
        """Surface points [N, 3] the photos see: their depth maps back-projected (every
        ``stride``-th pixel)."""
        parts = []
        for name in names or sorted(self.cameras):
            camera = self.cameras[name]
            depth = self.depth(name)
            v, u = np.mgrid[0 : depth.shape[0] : stride, 0 : depth.shape[1] : stride]
            z = depth[v, u]
            hit = z > 0
            parts.append(camera.unproject(np.stack([u[hit] + 0.5, v[hit] + 0.5], 1), z[hit]))
        return np.concatenate(parts)


def read_sample_truth(scene: Path) -> SampleTruth:
    """The ``gt/`` folder of a sample scene: cameras.json and mesh.ply (binary, per-face
    element and damage ids)."""
    import json

    folder = scene / "gt"
    if not (folder / "mesh.ply").is_file():
        raise FileNotFoundError(
            f"{folder / 'mesh.ply'} is missing: {scene} is not a sample scene (tools/samples.py writes one)"
        )
    data = json.loads((folder / "cameras.json").read_text(encoding="utf-8"))
    cameras = {entry["name"]: PinholeCamera.from_record(entry) for entry in data["images"]}
    raw = (folder / "mesh.ply").read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end].decode("ascii").splitlines()
    n_vertices = int(next(h for h in header if h.startswith("element vertex")).split()[-1])
    n_faces = int(next(h for h in header if h.startswith("element face")).split()[-1])
    vertices = np.frombuffer(raw, "<f4", n_vertices * 3, end).reshape(-1, 3).astype(float)
    record = np.dtype([("n", "u1"), ("v", "<i4", 3), ("element", "u1"), ("damage", "u1")])
    faces = np.frombuffer(raw, record, n_faces, end + n_vertices * 12)
    if not (faces["n"] == 3).all():
        raise ValueError(f"{folder / 'mesh.ply'}: only triangles are expected")
    return SampleTruth(
        cameras, vertices, faces["v"].astype(np.int64), faces["element"].copy(), faces["damage"].copy(), folder
    )


def align_to_truth(manifest: dict, set_id: str, cameras: dict[str, PinholeCamera]) -> tuple["Similarity", float]:
    """The similarity taking a result package's frame (one set of it) onto the ground truth's,
    from the manifest's camera centres and the true ones (Umeyama), and the cameras' mean
    distance after it (metres)."""
    from ..core.geometry import align_similarity

    cams = [c for c in manifest["cameras"] if c["set"] == set_id and c["name"] in cameras]
    centres = np.array([PinholeCamera.from_record(c).center for c in cams])
    true_centres = np.array([cameras[c["name"]].center for c in cams])
    sim = align_similarity(centres, true_centres)
    return sim, float(np.linalg.norm(sim.apply(centres) - true_centres, axis=1).mean())
