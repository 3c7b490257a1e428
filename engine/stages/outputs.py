"""What each stage leaves for the stages after it, as typed objects.

The file layout of every stage's folder is known here and in the stage that writes it,
nowhere else: a later stage (and the benchmarks) asks ``SfmSet.load(job, set_id)``,
``FieldSet.load(job, set_id)``, ``MeshSet.load(job, set_id)`` ... for what it needs,
instead of opening JSON files by name. ``job`` is an ``engine.job.Job`` or the root
folder of one (the benchmarks read finished jobs by path).

The train / held-out split of a set is decided once, by :func:`held_out_names` (the
depth stage and the field stage, both from ``field.eval-every``), and recorded by the
field stage in its ``field.json`` (``train`` and ``held_out``): the stages after the
field read it from :class:`FieldSet` and never recompute it.
"""

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional, Union, cast

import numpy as np

from .. import files
from ..records import (
    FIELD_WEIGHTS,
    CameraRecord,
    DepthSet,
    DraftSet,
    FieldSummary,
    IngestRecord,
    IngestSet,
    MeshArrays,
    MeshObject,
    MeshSummary,
    SetJoin,
    SetScale,
    SfmCameras,
    SfmSummary,
    SiteFrames,
    StageRecord,
    StageSets,
    TextureSummary,
)

if TYPE_CHECKING:
    from ..extract.field_io import SavedField
    from ..field.data import PhotoSet
    from ..job import Job
    from ..mvs.maps import DepthMap

JobLike = Union["Job", Path, str]


def stage_folder(job: JobLike, stage: str) -> Path:
    """The finished folder of ``stage`` in ``job``."""
    if isinstance(job, (str, Path)):
        return Path(job) / stage
    return job.stage_dir(stage)


def stage_record(job: JobLike, stage: str) -> StageRecord:
    """A finished stage's ``record.json`` (what made it, how long it took); OUTPUT_DAMAGED naming the
    file when it is missing or does not parse."""
    folder = stage_folder(job, stage)
    record = StageRecord.read(folder, stage)
    if record is None:
        raise files.damaged(folder / StageRecord.FILE, f"the {stage} stage has not finished")
    return record


def read_json(path: Path) -> Any:
    """A stage output's JSON; OUTPUT_DAMAGED naming the file when it is missing or cut short."""
    return files.read_json(path)


def _parsed(path: Path, parse: Callable[[Any], Any]) -> Any:
    """A stage output's JSON as a typed record (``parse``); OUTPUT_DAMAGED naming the file and the
    field when one is missing or malformed."""
    data = files.read_json(path)
    try:
        return parse(data)
    except (KeyError, TypeError, ValueError) as exc:
        raise files.damaged(path, f"its field {exc} is missing or malformed") from None


def held_out_names(registered: list[str], every: int) -> list[str]:
    """The photos held out of training and of the depth stage's maps (for evaluation):
    one in ``every`` of the registered photos, in their order (``field.eval-every``)."""
    from ..field.data import holdout

    return [registered[i] for i in holdout(len(registered), every)]


# ---------------------------------------------------------------------- ingest


@dataclass
class IngestOutputs:
    """The ingest stage's photo sets (:class:`engine.records.IngestRecord`) and working images."""

    folder: Path
    record: IngestRecord

    @classmethod
    def load(cls, job: JobLike) -> "IngestOutputs":
        folder = stage_folder(job, "ingest")
        return cls(folder, IngestRecord.read(folder))

    @property
    def sets(self) -> tuple[IngestSet, ...]:
        return self.record.sets

    def images_dir(self, set_id: str) -> Path:
        return self.folder / "images" / set_id

    def source_names(self, set_id: str) -> dict[str, str]:
        """{working image name: the user's file name} of one set."""
        return self.record.set(set_id).source_names()

    def working_scales(self, set_id: str) -> dict[str, float]:
        """{working image name: its size over the photo's own size} of one set."""
        return self.record.set(set_id).working_scales()


def stage_sets(job: JobLike, stage: str) -> StageSets:
    """A per-set stage's manifest: each set's summary, in set order."""
    return StageSets.read(stage_folder(job, stage), stage)


# ---------------------------------------------------------------------- sfm


def sfm_sets(job: JobLike) -> list[SfmSummary]:
    """The sfm stage's per-set summaries, in set order."""
    return stage_sets(job, "sfm").parsed(SfmSummary.from_json)


def sfm_summary(job: JobLike, set_id: str) -> SfmSummary:
    """One set's sfm summary."""
    return SfmSummary.from_json(stage_sets(job, "sfm").summary(set_id))


@dataclass
class SfmSet:
    """One set's cameras (:class:`engine.records.SfmCameras`: per photo K, pose, depth range,
    distortion), undistorted images and sparse points."""

    folder: Path
    cameras: SfmCameras

    @classmethod
    def load(cls, job: JobLike, set_id: str) -> "SfmSet":
        folder = stage_folder(job, "sfm") / set_id
        return cls(folder, SfmCameras.read(folder))

    @property
    def registered(self) -> list[CameraRecord]:
        """The records of the registered photos, in the order the field and depth stages use."""
        return self.cameras.registered

    @property
    def by_name(self) -> dict[str, CameraRecord]:
        return self.cameras.by_name

    def held_out(self, every: int) -> list[str]:
        """The photos to hold out of training, one in ``every`` (``field.eval-every``)."""
        return held_out_names([e.name for e in self.registered], every)

    def photo_set(
        self, held_out: list[str], labels: Optional[Path] = None, source_names: Optional[dict[str, str]] = None
    ) -> "PhotoSet":
        """The views in the unit frame, ``held_out`` (names) kept out of training."""
        from ..field.data import load_sfm_set

        return load_sfm_set(self.folder, held_out=held_out, labels=labels, source_names=source_names)


# ---------------------------------------------------------------------- ipsa


@dataclass
class IpsaSet:
    folder: Path

    @classmethod
    def load(cls, job: JobLike, set_id: str) -> "IpsaSet":
        return cls(stage_folder(job, "ipsa") / set_id)

    @property
    def labels_dir(self) -> Optional[Path]:
        """The folder of ``<photo stem>_element.png`` / ``_damage.png`` masks, if any."""
        folder = self.folder / "labels"
        return folder if folder.is_dir() else None

    def probabilities(self, name: str) -> Optional[Path]:
        """The stored probability maps of photo ``name``, if the stage wrote them."""
        path = self.folder / "probs" / f"{Path(name).stem}.npz"
        return path if path.is_file() else None


# ---------------------------------------------------------------------- depth


def depth_set(job: JobLike, set_id: str) -> DepthSet:
    """One set's depth maps as the depth stage recorded them."""
    return DepthSet.read(stage_folder(job, "depth") / set_id)


def depth_maps(job: JobLike, set_id: str) -> list["DepthMap"]:
    """One set's depth maps, read."""
    from ..mvs.maps import DepthMap

    return [DepthMap.load(path) for path in depth_set(job, set_id).map_paths()]


# ---------------------------------------------------------------------- field


def field_sets(job: JobLike) -> list[FieldSummary]:
    return stage_sets(job, "field").parsed(FieldSummary.from_json)


@dataclass
class FieldSet:
    folder: Path
    summary: FieldSummary  # the set's field.json

    @classmethod
    def load(cls, job: JobLike, set_id: str) -> "FieldSet":
        folder = stage_folder(job, "field") / set_id
        return cls(folder, _parsed(folder / StageSets.file_name("field"), FieldSummary.from_json))

    @property
    def held_out(self) -> list[str]:
        """The photos the field never trained on (recorded by the field stage)."""
        return list(self.summary.held_out)

    def field(self, device: str = "cpu") -> "SavedField":
        from ..extract.field_io import load_field

        return load_field(self.folder / FIELD_WEIGHTS, device)


# ---------------------------------------------------------------------- mesh


@dataclass
class MeshSet:
    """One set's labelled surface: ``arrays`` (:class:`engine.records.MeshArrays`, ``mesh.npz``)
    and ``summary`` from ``mesh.json``, whose ``objects`` carry their faces."""

    folder: Path
    arrays: MeshArrays
    summary: MeshSummary  # mesh.json
    objects: list[MeshObject]  # its objects, each with its faces

    @classmethod
    def load(cls, job: JobLike, set_id: str) -> "MeshSet":
        return cls.read(stage_folder(job, "mesh") / set_id)

    @classmethod
    def read(cls, folder: Path) -> "MeshSet":
        arrays = MeshArrays.read(folder)
        summary = _parsed(folder / StageSets.file_name("mesh"), MeshSummary.from_json)
        if len(summary.objects) != len(arrays.object_faces):
            found = f"it has {len(arrays.object_faces)} objects, mesh.json {len(summary.objects)}"
            raise files.damaged(folder / MeshArrays.FILE, found)
        objects = [
            dataclasses.replace(o, face_index=faces)
            for o, faces in zip(summary.objects, arrays.object_faces, strict=True)
        ]
        return cls(folder, arrays, summary, objects)

    def ground_normal(self, vertices: np.ndarray, min_share: float = 0.05) -> Optional[np.ndarray]:
        """The area-weighted mean normal of the faces labelled ground (scene frame), when they are at
        least ``min_share`` of the surface and flat (their normals agree): the scene's up, for
        photo sets whose cameras cannot tell it (a sweep along a wall)."""
        from ..core.taxonomy import ELEMENT_BY_KEY
        from ..extract.surface import face_areas, face_normals

        element, faces = self.arrays.element, self.arrays.faces
        areas = face_areas(vertices, faces)
        ground = element == ELEMENT_BY_KEY["ground"].id
        if areas[ground].sum() < min_share * areas.sum():
            return None
        normals = face_normals(vertices, faces[ground])
        weights = areas[ground]
        mean = weights @ normals
        if np.linalg.norm(mean) < 0.9 * weights.sum():  # not flat enough (or normals both ways)
            return None
        return mean / np.linalg.norm(mean)

    def package_frame(self, job: JobLike, upright: bool, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """(export_from_scene, export_from_unit): the 4x4 transforms into the result
        package's frame (z up from the photos' mean up direction, lowest point at z = 0,
        centred in x and y; see ``export.upright``; then ``scale``, a typed scale's metres per
        unit; a set placed by control points is in their coordinates already), from the scene and
        from the unit box."""
        from ..extract.report import transform, upright_transform

        scene_from_unit = self.arrays.scene_from_unit
        export_from_scene = np.eye(4)
        join = site_join(job, self.folder.name)
        if join is not None and (stage_folder(job, "mesh") / join.to).is_dir():
            # joined to another set by the markers both saw: that set's package frame, through it
            reference = MeshSet.load(job, join.to)
            as_job = cast("Job", job)
            reference_scale = packaged_set(as_job, sfm_summary(job, join.to))[1] if hasattr(job, "config") else 1.0
            to_export, _ = reference.package_frame(job, upright, reference_scale)
            export_from_scene = to_export @ join.to_from_set
            return export_from_scene, export_from_scene @ scene_from_unit
        if sfm_summary(job, self.folder.name).placed_by_control:
            # the sfm stage put the set in the survey's coordinates (less the control origin): z is up
            # and the lengths are metres, as they are
            return export_from_scene, scene_from_unit
        if upright:
            rotations = [e.cam_from_world[:3, :3] for e in SfmSet.load(job, self.folder.name).registered]
            scene_vertices = transform(scene_from_unit, self.arrays.vertices)
            export_from_scene = upright_transform(rotations, scene_vertices, self.ground_normal(scene_vertices))
        export_from_scene = np.diag([scale, scale, scale, 1.0]) @ export_from_scene
        return export_from_scene, export_from_scene @ scene_from_unit


def site_join(job: JobLike, set_id: str) -> SetJoin | None:
    """How the sfm stage joined ``set_id`` into another set's frame (``sfm/site.json``); None for a
    set in its own frame (or the survey's)."""
    return SiteFrames.read(stage_folder(job, "sfm")).join_of(set_id)


def packaged_set(job: "Job", summary: SfmSummary) -> tuple[SfmSummary, float]:
    """A set's sfm summary (an entry of :func:`sfm_sets`) as the package sees it, and the factor
    its frame is scaled by: a set joined to another by shared markers is in that set's units (its
    scale source "joined to <set>"); a set without markers that the user gave a distance for
    (``export.typed-scale``) is in metres, its scale source "typed distance"; every other set is
    as the sfm stage left it (factor 1)."""
    join = site_join(job, summary.id)
    if join is not None:
        reference, _ = packaged_set(job, sfm_summary(job, join.to))
        scale = SetScale(f"joined to {join.to}", reference.scale.metres_per_unit, markers=join.markers)
        return dataclasses.replace(summary, units=reference.units, scale=scale), 1.0
    factor = job.config.export.scale_of(summary.id)
    if factor is None or summary.metres:
        return summary, 1.0
    return dataclasses.replace(summary, units="metres", scale=SetScale("typed distance", factor)), factor


def draft_sets(job: JobLike) -> list[DraftSet]:
    """The drafts stage's per-set summaries (units, tolerance, one record per fitted element);
    none for a job whose drafts stage has not run (a package exported before it existed)."""
    folder = stage_folder(job, "drafts")
    if not (folder / StageSets.file_name("drafts")).is_file():
        return []
    return stage_sets(job, "drafts").parsed(DraftSet.from_json)


# ---------------------------------------------------------------------- texture


@dataclass
class TextureSet:
    folder: Path
    summary: TextureSummary  # the set's texture.json

    @classmethod
    def load(cls, job: JobLike, set_id: str) -> "TextureSet":
        folder = stage_folder(job, "texture") / set_id
        return cls(folder, _parsed(folder / StageSets.file_name("texture"), TextureSummary.from_json))

    @property
    def maps(self) -> dict[str, dict[str, str]]:
        """{object name: {"color" | "label" | "damage": file name in ``folder``}}."""
        return {o.name: o.maps for o in self.summary.objects}

    def atlas(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vertices float64 [V, 3] unit frame, faces [F, 3], uvs [V, 2]) of object ``name``."""
        npz = files.load_npz(self.folder / f"{name}.npz")
        return npz["vertices"].astype(float), npz["faces"], npz["uvs"]
