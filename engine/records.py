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
import json
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, ClassVar, Optional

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


@dataclass(frozen=True)
class SetScale:
    """How a set's frame was scaled: ``source`` "markers", "scale_bar", "typed distance" (the user
    typed a distance, ``export.typed-scale``) or "unscaled"."""

    source: str = "unscaled"
    metres_per_unit: Optional[float] = None
    relative_uncertainty: Optional[float] = None  # one standard error, as a fraction of the scale
    markers: tuple[int, ...] = ()  # the marker ids the scale came from
    note: str = ""

    def to_json(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "markers": list(self.markers)}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "SetScale":
        return cls(
            str(data.get("source", "unscaled")),
            data.get("metres_per_unit"),
            data.get("relative_uncertainty"),
            tuple(int(m) for m in data.get("markers", ())),
            str(data.get("note", "")),
        )


@dataclass(frozen=True)
class ControlResidual:
    """One survey point of ``sfm.control-points`` as a set's fit found it."""

    id: str
    role: str  # "control" (fitted), "check" (held out), "left out" (disagreed with the others), "not seen"
    residual_m: Optional[tuple[float, float, float]]  # where the fitted frame puts it less the survey's
    views: int  # the registered photos its marker was triangulated from

    @property
    def distance_m(self) -> Optional[float]:
        return math.dist(self.residual_m, (0.0, 0.0, 0.0)) if self.residual_m is not None else None

    def to_json(self) -> dict[str, Any]:
        residual = list(self.residual_m) if self.residual_m is not None else None
        distance = round(self.distance_m, 6) if self.distance_m is not None else None
        return {"id": self.id, "role": self.role, "residual_m": residual, "distance_m": distance, "views": self.views}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "ControlResidual":
        residual = data.get("residual_m")
        return cls(
            str(data["id"]),
            str(data["role"]),
            tuple(float(r) for r in residual) if residual is not None else None,  # type: ignore[arg-type]
            int(data.get("views", 0)),
        )


@dataclass(frozen=True)
class SetControl:
    """How a set was placed in the survey's coordinates (``sfm.control-points``): the package's
    frame is those coordinates less ``origin``; ``placed`` False keeps the set in its own frame
    (``note`` says why)."""

    file: str
    crs: str
    origin: tuple[float, float, float]
    placed: bool
    points: tuple[ControlResidual, ...]
    note: str = ""

    def rms_m(self, role: str) -> Optional[float]:
        found = [p.distance_m for p in self.points if p.role == role and p.distance_m is not None]
        return math.sqrt(sum(d * d for d in found) / len(found)) if found else None

    def to_json(self) -> dict[str, Any]:
        rms = {f"{role}_rms_m": self.rms_m(role) for role in ("control", "check")}
        return {
            "file": self.file,
            "crs": self.crs,
            "origin": list(self.origin),
            "placed": self.placed,
            **{k: round(v, 6) if v is not None else None for k, v in rms.items()},
            "points": [p.to_json() for p in self.points],
            "note": self.note,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "SetControl":
        return cls(
            str(data["file"]),
            str(data.get("crs", "")),
            tuple(float(v) for v in data["origin"]),  # type: ignore[arg-type]
            bool(data["placed"]),
            tuple(ControlResidual.from_json(p) for p in data.get("points", ())),
            str(data.get("note", "")),
        )


@dataclass(frozen=True)
class SfmSummary:
    """One set's entry in ``sfm/sfm.json``: how its reconstruction went (the quality figures the
    report and the benchmarks give), its units and scale."""

    id: str
    name: str
    registered: int
    total: int
    models: int  # the separate models mapping made (the largest is kept)
    matching: str  # "exhaustive", "sequential" or "retrieval"
    pairs: int
    shared_intrinsics: bool
    mean_reprojection_error_px: float
    mean_track_length: float
    points: int
    units: str  # "metres" or "model"
    scale: SetScale
    unregistered: dict[str, str]  # photo: why it was not placed
    seconds: dict[str, float]  # per step
    control: Optional[SetControl] = None  # the fit to survey control points, when the job gives some
    # the ArUco markers seen in two or more registered photos: (number, its four corners [4, 3] in the
    # set's frame, in OpenCV's order)
    markers: tuple[tuple[int, tuple[tuple[float, float, float], ...]], ...] = ()

    @property
    def placed_by_control(self) -> bool:
        """Whether the set's frame is the survey's coordinates (less the control origin)."""
        return self.control is not None and self.control.placed

    @property
    def ref(self) -> "SetRef":
        return SetRef(self.id, self.name)

    @property
    def metres(self) -> bool:
        return self.units == "metres"

    def to_json(self) -> dict[str, Any]:
        control = self.control.to_json() if self.control is not None else None
        markers = {str(m): [[round(v, 7) for v in corner] for corner in corners] for m, corners in self.markers}
        return {**dataclasses.asdict(self), "scale": self.scale.to_json(), "control": control, "markers": markers}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "SfmSummary":
        return cls(
            id=str(data["id"]),
            name=str(data["name"]),
            registered=int(data["registered"]),
            total=int(data["total"]),
            models=int(data.get("models", 1)),
            matching=str(data.get("matching", "")),
            pairs=int(data.get("pairs", 0)),
            shared_intrinsics=bool(data.get("shared_intrinsics", False)),
            mean_reprojection_error_px=float(data["mean_reprojection_error_px"]),
            mean_track_length=float(data.get("mean_track_length", 0.0)),
            points=int(data["points"]),
            units=str(data.get("units", "model")),
            scale=SetScale.from_json(data.get("scale") or {}),
            unregistered={str(k): str(v) for k, v in (data.get("unregistered") or {}).items()},
            seconds={str(k): float(v) for k, v in (data.get("seconds") or {}).items()},
            control=SetControl.from_json(data["control"]) if data.get("control") else None,
            markers=tuple(
                (int(m), tuple((float(c[0]), float(c[1]), float(c[2])) for c in corners))
                for m, corners in (data.get("markers") or {}).items()
            ),
        )


@dataclass(frozen=True)
class SetJoin:
    """A set brought into another set's frame by the photos or the markers both saw (``sfm/site.json``)."""

    id: str
    to: str  # the set whose frame it joins (itself in the site's frame)
    to_from_set: np.ndarray  # 4x4 similarity: the ``to`` set's scene frame from this set's
    markers: tuple[int, ...]  # the markers the fit used (none when it joined by photos)
    rms_m: float  # the markers' corners' (or the photos' centres') distance after the fit, the ``to`` set's units
    photos: tuple[str, ...] = ()  # the photos both sets placed that the fit used, by their names in this set

    def to_json(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "to": self.to,
            "to_from_set": np.round(self.to_from_set, 12).tolist(),
            "markers": list(self.markers),
            "photos": list(self.photos),
            "rms": round(self.rms_m, 9),
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "SetJoin":
        return cls(
            str(data["id"]),
            str(data["to"]),
            np.asarray(data["to_from_set"], float),
            tuple(int(m) for m in data["markers"]),
            float(data["rms"]),
            tuple(str(p) for p in data.get("photos", ())),
        )


@dataclass(frozen=True)
class SiteFrames:
    """``sfm/site.json``: which sets the sfm stage joined into one frame by shared photos or markers
    (``engine.sfm.site``), and why the others stay in their own."""

    FILE: ClassVar[str] = "site.json"

    joins: tuple[SetJoin, ...]
    separate: dict[str, str]  # set id: why it stays in its own frame

    def join_of(self, set_id: str) -> Optional[SetJoin]:
        return next((j for j in self.joins if j.id == set_id), None)

    def write(self, folder: Path) -> None:
        payload = {"joins": [j.to_json() for j in self.joins], "separate": self.separate}
        files.write_json(folder / self.FILE, payload)

    @classmethod
    def read(cls, folder: Path) -> "SiteFrames":
        """The stage's joins; none for a job whose sfm stage ran before sets were joined."""
        path = folder / cls.FILE
        if not path.is_file():
            return cls((), {})

        def parse(data: dict[str, Any]) -> "SiteFrames":
            return cls(
                tuple(SetJoin.from_json(j) for j in data.get("joins", ())),
                {str(k): str(v) for k, v in (data.get("separate") or {}).items()},
            )

        return _parsed(path, parse)


# Files that stay in their own formats, named once here: the sfm stage's sparse points (binary PLY,
# engine.sfm.outputs) and the field stage's weights (torch, engine.extract.field_io). The mesh
# stage's arrays are :class:`MeshArrays`.
SPARSE_POINTS = "points.ply"
FIELD_WEIGHTS = "field.pt"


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
    folder: Optional[Path] = field(default=None, compare=False)  # where it was read from

    @staticmethod
    def file_name(stage: str) -> str:
        return f"{stage}.json"

    def parsed(self, parse: Callable[[dict[str, Any]], Any]) -> list[Any]:
        """Each set's summary as a typed record (``parse``, e.g. :meth:`SfmSummary.from_json`);
        OUTPUT_DAMAGED naming the file and the field when one does not parse."""
        path = (self.folder or Path(".")) / self.file_name(self.stage)
        try:
            return [parse(summary) for summary in self.sets]
        except (KeyError, TypeError, ValueError) as exc:
            raise files.damaged(path, f"its field {exc} is missing or malformed") from None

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
        return cls(stage, tuple(sets), Path(folder))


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
class JournalLine:
    """A line of ``photos.jsonl``, the resumable record of one photo read: taken or refused."""

    set: str
    source_name: str
    photo: IngestPhoto | None = None
    rejected: RejectedPhoto | None = None

    def to_json(self) -> dict[str, Any]:
        head = {"set": self.set, "source_name": self.source_name}
        if self.photo is not None:
            return {**head, "status": "used", **self.photo.to_json()}
        assert self.rejected is not None
        r = self.rejected
        return {**head, "status": "rejected", "source": r.source, "code": r.code, "reason": r.reason}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "JournalLine":
        """KeyError or TypeError on a line that is not one (a line cut short: the photo is read again)."""
        if data["status"] == "used":
            return cls(data["set"], data["source_name"], photo=IngestPhoto.from_json(data))
        return cls(
            data["set"], data["source_name"], rejected=RejectedPhoto(data["source"], data["code"], data["reason"])
        )


class IngestJournal:
    """``.ingest.partial/photos.jsonl``: the ingest stage's resumable record, a :class:`JournalLine`
    per photo read, appended and flushed as each is done."""

    FILE: ClassVar[str] = "photos.jsonl"

    @staticmethod
    def append(stream: IO[str], line: JournalLine) -> None:
        stream.write(json.dumps(line.to_json(), ensure_ascii=False) + "\n")
        stream.flush()

    @staticmethod
    def read(path: Path) -> dict[tuple[str, str], JournalLine]:
        """The photos a cut-short run read, by (set, file name); a line cut short by a crash is left
        out (that photo is read again)."""
        done: dict[tuple[str, str], JournalLine] = {}
        for text in path.read_text(encoding="utf-8").splitlines():
            try:
                line = JournalLine.from_json(json.loads(text))
            except (ValueError, KeyError, TypeError):
                continue
            done[(line.set, line.source_name)] = line
        return done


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
    the set's folder, None when the photo got none). Shares are of the map's pixels; the seconds and
    the second pass' figures are None where that pass did not run in this job (resumed, or off)."""

    name: str
    map: Optional[str]
    neighbours: tuple[str, ...] = ()
    valid_share: float = 0.0  # after the filter across photos (of the second pass' maps, when it ran)
    raw_share: float = 0.0  # before it
    first_pass_share: float = 0.0  # the first pass' map after the filter
    size: tuple[int, int] = (0, 0)  # the map's width and height
    seconds: Optional[float] = None  # the first pass
    prior_seconds: Optional[float] = None  # the second pass
    prior_share: Optional[float] = None  # of the pixels the second pass searched, those with a plane prior

    def to_json(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "neighbours": list(self.neighbours), "size": list(self.size)}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "DepthPhoto":
        size = data.get("size") or (0, 0)
        return cls(
            str(data["name"]),
            data.get("map"),
            tuple(data.get("neighbours", ())),
            float(data.get("valid_share", 0.0)),
            float(data.get("raw_share", 0.0)),
            float(data.get("first_pass_share", 0.0)),
            (int(size[0]), int(size[1])),
            data.get("seconds"),
            data.get("prior_seconds"),
            data.get("prior_share"),
        )


@dataclass(frozen=True)
class DepthSet:
    """``depth/<set>/depth.json``: the set's depth maps and the photos held out of them."""

    folder: Path
    photos: tuple[DepthPhoto, ...]
    held_out: tuple[str, ...]
    id: str = ""
    name: str = ""
    mean_valid_share: float = 0.0  # over the photos with a map
    seconds: float = 0.0
    device: str = ""

    @property
    def names(self) -> list[str]:
        """The photos that have a map."""
        return [p.name for p in self.photos if p.map]

    def map_paths(self) -> list[Path]:
        return [self.folder / p.map for p in self.photos if p.map]

    def to_json(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "name": self.name,
            "photos": [p.to_json() for p in self.photos],
            "held_out": list(self.held_out),
            "maps": len(self.names),
            "mean_valid_share": self.mean_valid_share,
            "seconds": self.seconds,
            "device": self.device,
        }

    @classmethod
    def from_json(cls, folder: Path, data: dict[str, Any]) -> "DepthSet":
        return cls(
            Path(folder),
            tuple(DepthPhoto.from_json(p) for p in data["photos"]),
            tuple(data.get("held_out", ())),
            str(data.get("id", "")),
            str(data.get("name", "")),
            float(data.get("mean_valid_share", 0.0)),
            float(data.get("seconds", 0.0)),
            str(data.get("device", "")),
        )

    @classmethod
    def read(cls, folder: Path) -> "DepthSet":
        return _parsed(Path(folder) / StageSets.file_name("depth"), lambda data: cls.from_json(folder, data))


# ---------------------------------------------------------------------- field


@dataclass(frozen=True)
class HeldOutScore:
    """A held-out photo's render by the field, scored against the photo."""

    view: str
    psnr: float
    ssim: float

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "HeldOutScore":
        return cls(str(data["view"]), float(data["psnr"]), float(data["ssim"]))


@dataclass(frozen=True)
class FieldSummary:
    """``field/<set>/field.json``: the split the field trained on (the train / held-out split every
    later stage reads from here), how the training went and the held-out scores (NaN for none)."""

    id: str
    name: str
    train: tuple[str, ...]
    held_out: tuple[str, ...]
    psnr: float  # the held-out photos' mean
    ssim: float
    scores: tuple[HeldOutScore, ...]
    eval_scale: float  # the held-out photos were rendered at this share of their size
    device: str
    steps: int
    train_seconds: float
    eval_seconds: float
    skipped_steps: int
    labels: bool  # trained with label masks
    final_train_psnr: Optional[float]
    samples_per_ray: Optional[float]
    occupied_share: Optional[float]
    sampler: str
    depth_views: int  # photos whose depth maps guided the sampling
    soft_label_views: int  # photos whose network probabilities were the labels
    region: Optional[tuple[tuple[float, float, float], tuple[float, float, float]]]  # contracted: (centre, half)
    scene_from_unit: np.ndarray = field(compare=False, default_factory=lambda: np.eye(4))

    def to_json(self) -> dict[str, Any]:
        region = None if self.region is None else {"centre": list(self.region[0]), "half": list(self.region[1])}
        return {
            "id": self.id,
            "name": self.name,
            "device": self.device,
            "steps": self.steps,
            "train_seconds": self.train_seconds,
            "eval_seconds": self.eval_seconds,
            "skipped_steps": self.skipped_steps,
            "train": list(self.train),
            "held_out": list(self.held_out),
            "train_photos": len(self.train),
            "labels": self.labels,
            "final_train_psnr": self.final_train_psnr,
            "samples_per_ray": self.samples_per_ray,
            "occupied_share": self.occupied_share,
            "sampler": self.sampler,
            "depth_views": self.depth_views,
            "soft_label_views": self.soft_label_views,
            "region": region,
            "eval": {
                "psnr": self.psnr,
                "ssim": self.ssim,
                "scale": self.eval_scale,
                "views": [dataclasses.asdict(v) for v in self.scores],
            },
            "scene_from_unit": np.asarray(self.scene_from_unit, float).tolist(),
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "FieldSummary":
        evaluation = data.get("eval") or {}
        scores = tuple(HeldOutScore.from_json(v) for v in evaluation.get("views", ()))
        # a field.json from before the split was recorded names its held-out photos as its evaluation views
        held_out = tuple(data["held_out"]) if "held_out" in data else tuple(v.view for v in scores)
        region = data.get("region")
        return cls(
            id=str(data["id"]),
            name=str(data["name"]),
            train=tuple(data.get("train", ())),
            held_out=held_out,
            psnr=float(evaluation.get("psnr", math.nan)),
            ssim=float(evaluation.get("ssim", math.nan)),
            scores=scores,
            eval_scale=float(evaluation.get("scale", 1.0)),
            device=str(data.get("device", "")),
            steps=int(data.get("steps", 0)),
            train_seconds=float(data.get("train_seconds", 0.0)),
            eval_seconds=float(data.get("eval_seconds", 0.0)),
            skipped_steps=int(data.get("skipped_steps", 0)),
            labels=bool(data.get("labels", False)),
            final_train_psnr=data.get("final_train_psnr"),
            samples_per_ray=data.get("samples_per_ray"),
            occupied_share=data.get("occupied_share"),
            sampler=str(data.get("sampler", "")),
            depth_views=int(data.get("depth_views", 0)),
            soft_label_views=int(data.get("soft_label_views", 0)),
            region=None if not region else (tuple(region["centre"]), tuple(region["half"])),
            scene_from_unit=np.asarray(data.get("scene_from_unit", np.eye(4)), float),
        )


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


@dataclass(frozen=True)
class RegionCheck:
    """One damage region the mesh stage checked (``engine.extract.damage.check_damage``): its class,
    faces, share of the set's area, mean probability, the measures (``contrast`` is infinite where
    nothing undamaged surrounds it: JSON null), whether it stayed, and the ``reason`` it went."""

    damage_class: str  # "class" in the JSON
    faces: int
    area_share: float
    probability: float
    contrast: float
    thinness: float
    relief: float
    carved: bool
    kept: bool
    reason: Optional[str] = None

    def to_json(self) -> dict[str, Any]:
        data: dict[str, Any] = {"class": self.damage_class}
        data.update({f.name: getattr(self, f.name) for f in dataclasses.fields(self)[1:]})
        data["contrast"] = self.contrast if math.isfinite(self.contrast) else None
        if self.reason is None:
            del data["reason"]
        return data

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "RegionCheck":
        contrast = data.get("contrast")
        return cls(
            str(data["class"]),
            int(data["faces"]),
            float(data["area_share"]),
            float(data["probability"]),
            math.inf if contrast is None else float(contrast),
            float(data["thinness"]),
            float(data["relief"]),
            bool(data["carved"]),
            bool(data["kept"]),
            None if data.get("reason") is None else str(data["reason"]),
        )


@dataclass(frozen=True)
class DamageCheckSummary:
    """``mesh.json``'s ``damage_checks``: each damage region's check, and from them the regions
    found, how many stayed and how many went for each reason."""

    per_region: tuple[RegionCheck, ...]

    @property
    def regions(self) -> int:
        return len(self.per_region)

    @property
    def kept(self) -> int:
        return sum(r.kept for r in self.per_region)

    @property
    def gone(self) -> dict[str, int]:
        gone: dict[str, int] = {}
        for r in self.per_region:
            if not r.kept:
                gone[r.reason or ""] = gone.get(r.reason or "", 0) + 1
        return gone

    def counts(self) -> dict[str, Any]:
        """What the condition report shows: the counts without the regions."""
        return {"regions": self.regions, "kept": self.kept, "gone": self.gone}

    def to_json(self) -> dict[str, Any]:
        return {**self.counts(), "per_region": [r.to_json() for r in self.per_region]}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "DamageCheckSummary":
        return cls(tuple(RegionCheck.from_json(r) for r in data["per_region"]))


@dataclass(frozen=True)
class MeshSummary:
    """``mesh/<set>/mesh.json``: how the set's surface was made and labelled, and its objects (their
    faces are in :class:`MeshArrays`). ``field_fill``, ``geometry``, ``teaching`` and ``damage_checks``
    are the reports of the fill from the field, the shape cues, the network's teaching (a
    :class:`Teaching`) and the damage checks (a :class:`DamageCheckSummary`), None where they did
    not run; the fill and the cues are kept as those parts wrote them."""

    id: str
    name: str
    method: str  # mesh.method
    resolution: int
    lattice: tuple[int, int, int]
    raw_faces: int
    faces: int
    vertices: int
    floaters_removed: int
    holes_filled: int
    area_scene_units: float
    background_share: float
    objects: tuple[MeshObject, ...]
    measured_share: float
    field_share: float
    seconds: dict[str, float]  # per step
    corrected_faces: int = 0  # by the modeler's corrections
    field_fill: Optional[dict[str, Any]] = None
    geometry: Optional[dict[str, Any]] = None
    teaching: Optional["Teaching"] = None
    damage_checks: Optional[DamageCheckSummary] = None
    scene_from_unit: np.ndarray = field(compare=False, default_factory=lambda: np.eye(4))

    def to_json(self) -> dict[str, Any]:
        data = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return {
            **data,
            "lattice": list(self.lattice),
            "objects": [o.to_json() for o in self.objects],
            "teaching": None if self.teaching is None else self.teaching.to_json(),
            "damage_checks": None if self.damage_checks is None else self.damage_checks.to_json(),
            "scene_from_unit": np.asarray(self.scene_from_unit, float).tolist(),
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "MeshSummary":
        lattice = data.get("lattice") or (0, 0, 0)
        return cls(
            id=str(data["id"]),
            name=str(data["name"]),
            method=str(data.get("method", "")),
            resolution=int(data["resolution"]),
            lattice=(int(lattice[0]), int(lattice[1]), int(lattice[2])),
            raw_faces=int(data.get("raw_faces", 0)),
            faces=int(data["faces"]),
            vertices=int(data.get("vertices", 0)),
            floaters_removed=int(data.get("floaters_removed", 0)),
            holes_filled=int(data.get("holes_filled", 0)),
            area_scene_units=float(data.get("area_scene_units", 0.0)),
            background_share=float(data.get("background_share", 0.0)),
            objects=tuple(MeshObject.from_json(o, np.zeros(0, np.int64)) for o in data["objects"]),
            measured_share=float(data.get("measured_share", 0.0)),
            field_share=float(data.get("field_share", 0.0)),
            seconds={str(k): float(v) for k, v in (data.get("seconds") or {}).items()},
            corrected_faces=int(data.get("corrected_faces", 0)),
            field_fill=data.get("field_fill"),
            geometry=data.get("geometry"),
            teaching=None if data.get("teaching") is None else Teaching.from_json(data["teaching"]),
            damage_checks=None
            if data.get("damage_checks") is None
            else DamageCheckSummary.from_json(data["damage_checks"]),
            scene_from_unit=np.asarray(data.get("scene_from_unit", np.eye(4)), float),
        )


# Where a face of the surface comes from (``MeshArrays.source``).
SOURCE_MEASURED, SOURCE_FIELD, SOURCE_PATCHED = 0, 1, 2


@dataclass(frozen=True)
class MeshArrays:
    """``mesh/<set>/mesh.npz``: one set's labelled surface in the unit box, per face its labels,
    their confidences, the field's colour and where it comes from; the objects' faces
    (:class:`MeshObject`, from ``mesh.json``) as one index array with offsets."""

    FILE: ClassVar[str] = "mesh.npz"

    vertices: np.ndarray  # float64 [V, 3], unit box
    faces: np.ndarray  # int64 [F, 3]
    element: np.ndarray  # [F] element label ids (engine.core.taxonomy.ELEMENTS)
    damage: np.ndarray  # [F] damage label ids
    element_confidence: np.ndarray  # [F]
    damage_probability: np.ndarray  # [F]
    face_rgb: np.ndarray  # float32 [F, 3], the field's colour
    measured: np.ndarray  # bool [F]: a depth map ends on the face
    source: np.ndarray  # [F]: SOURCE_MEASURED, SOURCE_FIELD (the field's depth filled it), SOURCE_PATCHED
    scene_from_unit: np.ndarray  # float64 [4, 4]
    object_faces: tuple[np.ndarray, ...] = ()  # int64 face indices of each object, in mesh.json's order

    def write(self, folder: Path) -> Path:
        path = Path(folder) / self.FILE
        files.save_npz(
            path,
            vertices=self.vertices.astype(np.float32),
            faces=self.faces.astype(np.int32),
            element=self.element,
            damage=self.damage,
            element_confidence=self.element_confidence,
            damage_probability=self.damage_probability,
            face_rgb=self.face_rgb.astype(np.float32),
            measured=self.measured.astype(bool),
            source=self.source,
            object_faces=np.concatenate(self.object_faces or (np.zeros(0),)).astype(np.int32),
            object_offsets=np.cumsum([0] + [len(f) for f in self.object_faces]).astype(np.int64),
            scene_from_unit=np.asarray(self.scene_from_unit, np.float64),
        )
        return path

    @classmethod
    def read(cls, folder: Path) -> "MeshArrays":
        path = Path(folder) / cls.FILE
        arrays = files.load_npz(path)
        try:
            faces = arrays["faces"].astype(np.int64)
            offsets, flat = arrays["object_offsets"], arrays["object_faces"].astype(np.int64)
            return cls(
                vertices=arrays["vertices"].astype(np.float64),
                faces=faces,
                element=arrays["element"],
                damage=arrays["damage"],
                element_confidence=arrays["element_confidence"],
                damage_probability=arrays["damage_probability"],
                face_rgb=arrays["face_rgb"],
                measured=arrays["measured"].astype(bool),
                source=arrays["source"],
                scene_from_unit=np.asarray(arrays["scene_from_unit"], np.float64),
                object_faces=tuple(flat[offsets[n] : offsets[n + 1]] for n in range(len(offsets) - 1)),
            )
        except KeyError as exc:
            raise files.damaged(path, f"its array {exc} is missing") from None


# ---------------------------------------------------------------------- texture


@dataclass(frozen=True)
class TextureObject:
    """One object's baked atlas (``texture/<set>/<object>.npz`` and its maps' PNGs): ``maps`` names
    each map's file in the set's folder ("color", and with ``texture.label-maps`` "label", "damage")."""

    name: str
    size: int  # texels a side
    faces: int
    uv_vertices: int
    seen: float  # the share of its texels some photo sees (the rest: the field's colour)
    maps: dict[str, str]
    unwrap_seconds: float
    seconds: float

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "TextureObject":
        return cls(
            str(data["name"]),
            int(data["size"]),
            int(data.get("faces", 0)),
            int(data.get("uv_vertices", 0)),
            float(data["seen"]),
            {str(k): str(v) for k, v in data["maps"].items()},
            float(data.get("unwrap_seconds", 0.0)),
            float(data.get("seconds", 0.0)),
        )


@dataclass(frozen=True)
class TextureSummary:
    """``texture/<set>/texture.json``: the set's baked objects."""

    id: str
    name: str
    photos: int  # baked from
    objects: tuple[TextureObject, ...]
    seen: float  # over all objects, by texel area
    gains: tuple[tuple[float, float, float], ...]  # each photo's exposure gain per channel
    seconds: float

    def to_json(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "name": self.name,
            "photos": self.photos,
            "objects": [dataclasses.asdict(o) for o in self.objects],
            "seen": self.seen,
            "gains": [list(g) for g in self.gains],
            "seconds": self.seconds,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "TextureSummary":
        return cls(
            str(data["id"]),
            str(data["name"]),
            int(data.get("photos", 0)),
            tuple(TextureObject.from_json(o) for o in data["objects"]),
            float(data["seen"]),
            tuple((float(g[0]), float(g[1]), float(g[2])) for g in data.get("gains", ())),
            float(data.get("seconds", 0.0)),
        )


# ---------------------------------------------------------------------- the network's adaptation


def _share(value: Any) -> Optional[float]:
    return None if value is None else float(value)


@dataclass(frozen=True)
class Adaptation:
    """What fine-tuning IPSA on a set's labelled photos did (``engine.ipsa.adapt.adapt``): photos,
    steps, seconds, and the labelled-pixel accuracy on those photos before and after (a check that
    it fit, not a held-out score; None where no pixel was labelled)."""

    photos: int
    steps: int
    seconds: float
    labelled_accuracy_before: Optional[float]
    labelled_accuracy_after: Optional[float]

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "Adaptation":
        return cls(
            int(data["photos"]),
            int(data["steps"]),
            float(data["seconds"]),
            _share(data.get("labelled_accuracy_before")),
            _share(data.get("labelled_accuracy_after")),
        )


@dataclass(frozen=True)
class Teaching:
    """``mesh.json``'s ``teaching``: the network taught by the mesh's labels drawn into the set's photos
    (``engine.extract.teach``): how many photos and steps, the labelled share of their pixels, the
    agreement with the mesh's labels of the train and held-out photos before and after, and (the mesh
    stage's) how many faces the labelling changed."""

    photos: int
    steps: int
    seconds: float
    labelled_share: float
    held_out_photos: int
    held_out_agreement_before: Optional[float]
    held_out_agreement_after: Optional[float]
    train_agreement_before: Optional[float] = None
    train_agreement_after: Optional[float] = None
    faces_changed: int = 0
    area_changed_share: float = 0.0

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "Teaching":
        return cls(
            int(data["photos"]),
            int(data["steps"]),
            float(data["seconds"]),
            float(data["labelled_share"]),
            int(data["held_out_photos"]),
            _share(data.get("held_out_agreement_before")),
            _share(data.get("held_out_agreement_after")),
            _share(data.get("train_agreement_before")),
            _share(data.get("train_agreement_after")),
            int(data.get("faces_changed", 0)),
            float(data.get("area_changed_share", 0.0)),
        )


@dataclass(frozen=True)
class IpsaSummary:
    """``ipsa/<set>/ipsa.json``: how the set's photos were segmented. Beside it the folders ``labels``
    (``<stem>_element.png`` / ``_damage.png``), ``probs`` (``<stem>.npz``) and ``previews``."""

    id: str
    name: str
    photos: int
    device: str
    seconds_per_photo: float
    user_labelled_photos: int
    adaptation: Optional[Adaptation]  # to the user's labelled photos; None when there were none
    output_side: int
    min_confidence: float
    element_share: dict[str, float]  # the mean share of a photo's pixels per element key
    damage_share: dict[str, float]

    def to_json(self) -> dict[str, Any]:
        data = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        adaptation = None if self.adaptation is None else self.adaptation.to_json()
        return {**data, "adaptation": adaptation, "labels": "labels", "probabilities": "probs", "previews": "previews"}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "IpsaSummary":
        adaptation = data.get("adaptation")
        return cls(
            str(data["id"]),
            str(data["name"]),
            int(data["photos"]),
            str(data.get("device", "cpu")),
            float(data["seconds_per_photo"]),
            int(data.get("user_labelled_photos", 0)),
            None if adaptation is None else Adaptation.from_json(adaptation),
            int(data["output_side"]),
            float(data["min_confidence"]),
            {str(k): float(v) for k, v in data.get("element_share", {}).items()},
            {str(k): float(v) for k, v in data.get("damage_share", {}).items()},
        )


# ---------------------------------------------------------------------- drafts


@dataclass(frozen=True)
class DraftRecord:
    """One element object's restoration draft. ``fit`` is the draft as the package carries it (the
    manifest's per-object ``draft``, an open format the add-on reads: ``primitive``, its parameters,
    ``deviation``, ``outlier_share``, ``measured_share``, or ``failed`` with the reason; written by
    ``engine.drafts.elements.draft_of``, read back by ``engine.core.primitives.primitive_of``)."""

    object: str  # the mesh stage's object name
    label: str
    instance: int
    fit: dict[str, Any]

    @property
    def primitive(self) -> str:
        return str(self.fit["primitive"])

    @property
    def failed(self) -> Optional[str]:
        """Why the fit failed, or None for a draft."""
        reason = self.fit.get("failed")
        return None if reason is None else str(reason)

    @property
    def rms(self) -> float:
        """The deviation's root mean square (NaN for a failed fit)."""
        return math.nan if self.failed else float(self.fit["deviation"]["rms"])

    def to_json(self) -> dict[str, Any]:
        return {"object": self.object, "label": self.label, "instance": self.instance, **self.fit}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "DraftRecord":
        fit = {k: v for k, v in data.items() if k not in ("object", "label", "instance")}
        if "primitive" not in fit:
            raise KeyError("primitive")
        if "failed" not in fit and "deviation" not in fit:
            raise KeyError("deviation")
        return cls(str(data["object"]), str(data["label"]), int(data["instance"]), fit)


@dataclass(frozen=True)
class DraftSet:
    """``drafts/<set>/drafts.json``: a set's drafts in the package's frame, their ``units`` (metres or
    scene units) and the tolerance their deviation counts within."""

    id: str
    name: str
    units: str
    tolerance: float
    drafts: tuple[DraftRecord, ...]
    seconds: float

    @property
    def fitted(self) -> list[DraftRecord]:
        return [d for d in self.drafts if d.failed is None]

    def to_json(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "name": self.name,
            "units": self.units,
            "tolerance": self.tolerance,
            "drafts": [d.to_json() for d in self.drafts],
            "seconds": self.seconds,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "DraftSet":
        return cls(
            str(data["id"]),
            str(data["name"]),
            str(data["units"]),
            float(data["tolerance"]),
            tuple(DraftRecord.from_json(d) for d in data["drafts"]),
            float(data.get("seconds", 0.0)),
        )


# ------------------------------------------------------------------ the runner's record of a stage


@dataclass(frozen=True)
class StageOutcome:
    """What a stage's ``run`` hands the runner (``engine.stages.stage.Stage``): the file in its folder
    that holds its result (the protocol's ``result`` message names it when the stage is the last one
    run) and a short summary for the people who read record.json (per-set counts and scores; no stage
    reads it, the records above carry what stages read)."""

    manifest: str
    summary: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"manifest": self.manifest, **self.summary}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "StageOutcome":
        summary = {k: v for k, v in data.items() if k != "manifest"}
        return cls(str(data.get("manifest", names.STAGE_RECORD)), summary)  # older records named none


@dataclass(frozen=True)
class StageRecord:
    """``<stage>/record.json``: what made a finished stage's outputs (the fingerprint, and the
    description it is the hash of: version, options, upstream fingerprints, inputs), when, and the
    sizes and hashes of its files (``engine.files.inventory``) that the next run checks."""

    FILE: ClassVar[str] = names.STAGE_RECORD

    stage: str
    fingerprint: str
    engine_version: str
    finished: str
    seconds: float
    resumed: bool
    made_from: dict[str, Any]
    outputs: StageOutcome
    files: Optional[dict[str, list[Any]]] = None  # None: written before files were listed

    def to_json(self) -> dict[str, Any]:
        data = {
            "stage": self.stage,
            "fingerprint": self.fingerprint,
            "engine_version": self.engine_version,
            "finished": self.finished,
            "seconds": self.seconds,
            "resumed": self.resumed,
            "made_from": self.made_from,
            "outputs": self.outputs.to_json(),
        }
        return data if self.files is None else {**data, "files": self.files}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "StageRecord":
        listed = data.get("files")
        return cls(
            str(data["stage"]),
            str(data["fingerprint"]),
            str(data.get("engine_version", "")),
            str(data.get("finished", "")),
            float(data.get("seconds", 0.0)),
            bool(data.get("resumed", False)),
            dict(data.get("made_from", {})),
            StageOutcome.from_json(dict(data.get("outputs", {}))),
            listed if isinstance(listed, dict) else None,
        )

    def write(self, folder: Path) -> Path:
        path = Path(folder) / self.FILE
        files.write_json(path, self.to_json())
        return path

    @classmethod
    def read(cls, folder: Path, stage: str) -> Optional["StageRecord"]:
        """The record of a finished stage, or None when it has none, or one that is cut short, does not
        parse or names another stage (the stage is then redone)."""
        try:
            data = json.loads((Path(folder) / cls.FILE).read_text(encoding="utf-8"))
            record = cls.from_json(data)
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return None
        return record if record.stage == stage else None
