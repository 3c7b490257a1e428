"""What the stages write for the stages after them, as typed records (issue 33).

Each record is a frozen dataclass that owns its file's name and reads and writes it: a stage
writes ``record.write(folder)``, a later stage or a benchmark reads ``Record.read(folder)``,
and libraries take the records, never a folder to open themselves. JSON goes through
``engine.files`` (whole-or-absent writes, OUTPUT_DAMAGED naming a missing or cut file);
a record whose fields do not parse is OUTPUT_DAMAGED too, with the file and the field.

The layers: ``engine.core`` (standard library and numpy) < ``engine.records`` < the
libraries (``sfm``, ``mvs``, ``field``, ``extract``, ...) < ``engine.stages``.
"""

import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Optional

import numpy as np

from . import files
from .core.camera import PinholeCamera


@dataclass(frozen=True)
class Distortion:
    """The camera the structure-from-motion estimated for a photo at its working size, before
    undistortion (a COLMAP model name and its parameters)."""

    model: str
    params: tuple[float, ...]
    width: int
    height: int

    def to_json(self) -> dict[str, Any]:
        return {"model": self.model, "params": list(self.params), "width": self.width, "height": self.height}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "Distortion":
        return cls(str(data["model"]), tuple(float(v) for v in data["params"]), int(data["width"]), int(data["height"]))


@dataclass(frozen=True)
class CameraRecord:
    """One photo of a set as the sfm stage records it: its undistorted pinhole camera in the scene
    frame (``K`` at the undistorted image's size, ``cam_from_world``, the z-depth range the
    sparse points it sees lie in), or why it did not register."""

    name: str  # the working image's name (ingest's)
    registered: bool
    reason: str = ""  # why it did not register
    file: str = ""  # the undistorted image, relative to the set's folder
    width: int = 0
    height: int = 0
    K: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)), compare=False)  # empty when not registered
    cam_from_world: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)), compare=False)
    center: np.ndarray = field(default_factory=lambda: np.zeros(0), compare=False)
    near: float = 0.0
    far: float = math.inf
    points_seen: int = 0
    distortion: Optional[Distortion] = None

    def camera(self) -> PinholeCamera:
        """The photo's pinhole camera in the scene frame."""
        self._require_pose()
        return PinholeCamera(self.K, self.cam_from_world, self.width, self.height, self.near, self.far)

    def unit_camera(self, unit_from_scene: np.ndarray) -> PinholeCamera:
        """The camera in the unit frame (the similarity ``unit_from_scene``): the same rotation, the
        centre and the depth range mapped."""
        self._require_pose()
        scale = float(np.cbrt(np.linalg.det(unit_from_scene[:3, :3])))
        center = unit_from_scene[:3, :3] @ self.center + unit_from_scene[:3, 3]
        return PinholeCamera.from_center(
            self.K, self.cam_from_world[:3, :3], center, self.width, self.height, self.near * scale, self.far * scale
        )

    def _require_pose(self) -> None:
        if not self.registered:
            raise ValueError(f"{self.name} did not register ({self.reason}): it has no camera")

    def to_json(self) -> dict[str, Any]:
        if not self.registered:
            return {"name": self.name, "registered": False, "reason": self.reason}
        return {
            "name": self.name,
            "registered": True,
            "file": self.file,
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "distortion": self.distortion.to_json() if self.distortion else None,
            "cam_from_world": self.cam_from_world.tolist(),
            "center": self.center.tolist(),
            "near": self.near,
            "far": self.far,
            "points_seen": self.points_seen,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "CameraRecord":
        if not data.get("registered"):
            return cls(str(data["name"]), False, str(data.get("reason", "not registered")))
        pose = np.asarray(data["cam_from_world"], float)
        center = np.asarray(data["center"], float) if "center" in data else -pose[:3, :3].T @ pose[:3, 3]
        distortion = Distortion.from_json(data["distortion"]) if data.get("distortion") else None
        return cls(
            str(data["name"]),
            True,
            "",
            str(data["file"]),
            int(data["width"]),
            int(data["height"]),
            np.asarray(data["K"], float),
            pose,
            center,
            float(data["near"]),
            float(data["far"]),
            int(data.get("points_seen", 0)),
            distortion,
        )


@dataclass(frozen=True)
class SfmCameras:
    """``sfm/<set>/cameras.json``: every photo of the set in ingest order (registered or why not)
    and the similarity between the scene frame (metres when scaled) and the unit box the field
    and the depth maps work in."""

    FILE: ClassVar[str] = "cameras.json"
    SCHEMA: ClassVar[int] = 1

    set_id: str
    units: str  # "metres" or "model"
    camera_model: str
    shared_intrinsics: bool
    unit_from_scene: np.ndarray = field(compare=False)
    scene_from_unit: np.ndarray = field(compare=False)
    images: tuple[CameraRecord, ...] = ()

    @property
    def registered(self) -> list[CameraRecord]:
        """The registered photos, in the order the field and depth stages use."""
        return [record for record in self.images if record.registered]

    @property
    def by_name(self) -> dict[str, CameraRecord]:
        return {record.name: record for record in self.registered}

    def __iter__(self) -> Iterator[CameraRecord]:
        return iter(self.images)

    def write(self, folder: Path) -> Path:
        path = Path(folder) / self.FILE
        files.write_json(
            path,
            {
                "schema": self.SCHEMA,
                "set": self.set_id,
                "units": self.units,
                "camera_model": self.camera_model,
                "shared_intrinsics": self.shared_intrinsics,
                "unit_from_scene": np.asarray(self.unit_from_scene).tolist(),
                "scene_from_unit": np.asarray(self.scene_from_unit).tolist(),
                "images": [record.to_json() for record in self.images],
            },
            indent=1,
        )
        return path

    @classmethod
    def read(cls, folder: Path) -> "SfmCameras":
        path = Path(folder) / cls.FILE
        data = files.read_json(path)
        try:
            return cls(
                str(data["set"]),
                str(data["units"]),
                str(data["camera_model"]),
                bool(data["shared_intrinsics"]),
                np.asarray(data["unit_from_scene"], float),
                np.asarray(data["scene_from_unit"], float),
                tuple(CameraRecord.from_json(entry) for entry in data["images"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise files.damaged(path, f"its field {exc} is missing or malformed") from None
