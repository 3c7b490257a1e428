"""What the stages write for the stages after them, as typed records (issue 33).

Each record is a frozen dataclass that owns its file's name and reads and writes it: a stage
writes ``record.write(folder)``, a later stage or a benchmark reads ``Record.read(folder)``,
and libraries take the records, never a folder to open themselves. JSON goes through
``engine.files`` (whole-or-absent writes, OUTPUT_DAMAGED naming a missing or cut file);
a record whose fields do not parse is OUTPUT_DAMAGED too, with the file and the field.

The layers: ``engine.core`` (standard library and numpy) < ``engine.records`` < the
libraries (``sfm``, ``mvs``, ``field``, ``extract``, ...) < ``engine.stages``.
"""

import dataclasses
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Optional

import numpy as np

from . import files
from .core import names
from .core.camera import PinholeCamera


def _parsed(path: Path, parse: Callable[[Any], Any]) -> Any:
    """``parse`` of the JSON file at ``path``; OUTPUT_DAMAGED naming the file and the field when a field
    is missing or malformed (and when the file is missing or cut short: ``engine.files.read_json``)."""
    data = files.read_json(path)
    try:
        return parse(data)
    except (KeyError, TypeError, ValueError) as exc:
        raise files.damaged(path, f"its field {exc} is missing or malformed") from None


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

        def parse(data: Any) -> Any:
            return cls(
                str(data["set"]),
                str(data["units"]),
                str(data["camera_model"]),
                bool(data["shared_intrinsics"]),
                np.asarray(data["unit_from_scene"], float),
                np.asarray(data["scene_from_unit"], float),
                tuple(CameraRecord.from_json(entry) for entry in data["images"]),
            )

        return _parsed(path, parse)


# Files that stay in their own formats, named once here: the sfm stage's sparse points (binary PLY,
# engine.sfm.outputs), the field stage's weights (torch, engine.extract.field_io) and the mesh
# stage's arrays (npz: vertices, faces, per-face labels and sources, the objects' faces).
SPARSE_POINTS = "points.ply"
FIELD_WEIGHTS = "field.pt"
MESH_ARRAYS = "mesh.npz"


# ---------------------------------------------------------------------- the photo sets


@dataclass(frozen=True)
class SetRef:
    """A photo set as every per-set stage names it: its id (its folders' name) and the user's name."""

    id: str
    name: str


@dataclass(frozen=True)
class StageSets:
    """``<stage>/<stage>.json``, the manifest of a stage that works set by set: the summary each set's
    work returned, in set order (``engine.stages.per_set.run_sets`` writes it)."""

    SCHEMA: ClassVar[int] = 1

    stage: str
    sets: tuple[dict[str, Any], ...]

    @staticmethod
    def file_name(stage: str) -> str:
        return f"{stage}.json"

    @property
    def refs(self) -> list[SetRef]:
        return [SetRef(str(s["id"]), str(s["name"])) for s in self.sets]

    def summary(self, set_id: str) -> dict[str, Any]:
        """One set's summary (KeyError naming the set when the stage has none)."""
        for summary in self.sets:
            if summary["id"] == set_id:
                return summary
        raise KeyError(f"the {self.stage} stage has no photo set {set_id!r}")

    def write(self, folder: Path) -> Path:
        path = Path(folder) / self.file_name(self.stage)
        files.write_json(path, {"schema": self.SCHEMA, "sets": list(self.sets)})
        return path

    @classmethod
    def read(cls, folder: Path, stage: str) -> "StageSets":
        path = Path(folder) / cls.file_name(stage)
        data = files.read_json(path)
        sets = data.get("sets") if isinstance(data, dict) else None
        if not isinstance(sets, list) or not all(isinstance(s, dict) and "id" in s and "name" in s for s in sets):
            raise files.damaged(path, "its sets (each with an id and a name) are missing or malformed")
        return cls(stage, tuple(sets))


@dataclass(frozen=True)
class IngestPhoto:
    """One photo the ingest stage took: the user's file, what is known of it, and its working copy
    (``file``, relative to the ingest folder; ``scale``: its size over the photo's own)."""

    source: str
    source_name: str
    format: str
    bit_depth: int
    original_width: int
    original_height: int
    orientation: int
    focal_mm: Optional[float]
    focal_35mm: Optional[float]
    camera_make: str
    camera_model: str
    sha256: str
    pixel_sha256: str
    file: str
    width: int
    height: int
    scale: float
    focal_px: Optional[float]  # at the working size, from the 35 mm equivalent focal length

    @property
    def name(self) -> str:
        """The working image's name (the sfm stage's and every later stage's name of the photo)."""
        return Path(self.file).name

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "IngestPhoto":
        known = {f.name for f in dataclasses.fields(cls)}
        values = {k: v for k, v in data.items() if k in known}
        values.setdefault("scale", 1.0)
        for optional in ("focal_mm", "focal_35mm", "focal_px"):
            values.setdefault(optional, None)
        return cls(**values)


@dataclass(frozen=True)
class RejectedPhoto:
    source: str
    code: str  # PHOTO_REJECTED's reason code: DUPLICATE, TOO_SMALL, UNREADABLE, ...
    reason: str


@dataclass(frozen=True)
class IngestSet:
    id: str
    name: str
    source: str  # the folder the user gave
    photos: tuple[IngestPhoto, ...]
    rejected: tuple[RejectedPhoto, ...]

    @property
    def ref(self) -> SetRef:
        return SetRef(self.id, self.name)

    def source_names(self) -> dict[str, str]:
        """{working image name: the user's file name}."""
        return {p.name: p.source_name for p in self.photos}

    def working_scales(self) -> dict[str, float]:
        """{working image name: its size over the photo's own size}."""
        return {p.name: p.scale for p in self.photos}


@dataclass(frozen=True)
class IngestRecord:
    """``ingest/ingest.json``: every photo set's photos taken (with their working copies) and refused."""

    FILE: ClassVar[str] = names.INGEST_RECORD
    SCHEMA: ClassVar[int] = 1

    sets: tuple[IngestSet, ...]

    @property
    def used(self) -> int:
        return sum(len(s.photos) for s in self.sets)

    @property
    def rejected(self) -> int:
        return sum(len(s.rejected) for s in self.sets)

    def set(self, set_id: str) -> IngestSet:
        for photo_set in self.sets:
            if photo_set.id == set_id:
                return photo_set
        raise KeyError(f"the ingest stage has no photo set {set_id!r}")

    def write(self, folder: Path) -> Path:
        path = Path(folder) / self.FILE
        sets = [
            {
                "id": s.id,
                "name": s.name,
                "source": s.source,
                "photos": [p.to_json() for p in s.photos],
                "rejected": [dataclasses.asdict(r) for r in s.rejected],
            }
            for s in self.sets
        ]
        files.write_json(
            path, {"schema": self.SCHEMA, "sets": sets, "totals": {"used": self.used, "rejected": self.rejected}}
        )
        return path

    @classmethod
    def read(cls, folder: Path) -> "IngestRecord":
        path = Path(folder) / cls.FILE

        def parse(data: Any) -> Any:
            return cls(
                tuple(
                    IngestSet(
                        str(s["id"]),
                        str(s["name"]),
                        str(s["source"]),
                        tuple(IngestPhoto.from_json(p) for p in s["photos"]),
                        tuple(RejectedPhoto(str(r["source"]), str(r["code"]), str(r["reason"])) for r in s["rejected"]),
                    )
                    for s in data["sets"]
                )
            )

        return _parsed(path, parse)


# ---------------------------------------------------------------------- depth


@dataclass(frozen=True)
class DepthPhoto:
    """One training photo's depth map as the depth stage recorded it (``map``: its file relative to
    the set's folder, None when the photo got none)."""

    name: str
    map: Optional[str]
    neighbours: tuple[str, ...] = ()
    valid_share: float = 0.0  # of its pixels, after the filter across photos
    raw_share: float = 0.0  # before it


@dataclass(frozen=True)
class DepthSet:
    """``depth/<set>/depth.json``: the set's depth maps and the photos held out of them."""

    folder: Path
    photos: tuple[DepthPhoto, ...]
    held_out: tuple[str, ...]

    @property
    def names(self) -> list[str]:
        """The photos that have a map."""
        return [p.name for p in self.photos if p.map]

    def map_paths(self) -> list[Path]:
        return [self.folder / p.map for p in self.photos if p.map]

    @classmethod
    def read(cls, folder: Path) -> "DepthSet":
        path = Path(folder) / StageSets.file_name("depth")

        def parse(data: Any) -> Any:
            photos = tuple(
                DepthPhoto(
                    str(p["name"]),
                    p.get("map"),
                    tuple(p.get("neighbours", ())),
                    float(p.get("valid_share", 0.0)),
                    float(p.get("raw_share", 0.0)),
                )
                for p in data["photos"]
            )
            return cls(Path(folder), photos, tuple(data.get("held_out", ())))

        return _parsed(path, parse)


# ---------------------------------------------------------------------- mesh


@dataclass(frozen=True)
class MeshObject:
    """One object of a set's labelled surface (``mesh/<set>/mesh.json``'s ``objects``): an element
    of one label and instance, or a damage region on one (``parent``); ``face_index``: its faces
    in the set's mesh (int64, from ``mesh.npz``)."""

    name: str
    kind: str  # "element" or "damage"
    label: str
    label_id: int
    instance: int
    faces: int
    parent: str  # a damage region's element ("" for an element)
    area_scene_units: float
    measured_share: float  # of its area, measured by the depth maps
    field_share: float  # of its area, filled from the field
    face_index: np.ndarray = field(compare=False, repr=False, default_factory=lambda: np.zeros(0, np.int64))

    def to_json(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "face_index"}

    @classmethod
    def from_json(cls, data: dict[str, Any], face_index: np.ndarray) -> "MeshObject":
        return cls(
            str(data["name"]),
            str(data["kind"]),
            str(data["label"]),
            int(data["label_id"]),
            int(data["instance"]),
            int(data["faces"]),
            str(data.get("parent", "")),
            float(data.get("area_scene_units", 0.0)),
            float(data.get("measured_share", 0.0)),
            float(data.get("field_share", 0.0)),
            np.asarray(face_index, np.int64),
        )
