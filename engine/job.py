"""The job folder: what a run reads, writes and resumes from.

Layout::

    JOB/job.json          the job's spec (photo sets, preset, device, overrides, workers), the
                          effective configuration and the versions that wrote it
    JOB/events.jsonl      every protocol message any run of this job sent
    JOB/engine.log        the engine's log
    JOB/<stage>/          a finished stage's outputs, with record.json (what made them)
    JOB/.<stage>.partial/ a stage in progress or cancelled: its checkpoint
    JOB/.lock             held (``portable.try_lock``) while an engine works on the job

The folder is the engine's alone (``names.job_folder_problem``): a run refuses a
non-empty folder that is not a job, and a stage refuses to replace a folder it did not
write (one without its ``record.json``). The lock is taken before anything in the folder
changes, so a refused second start changes nothing.

A stage's folder appears only complete: the stage writes into its partial folder,
which is renamed into place once the record is written. The record lists every file
the stage wrote with its size and a cheap hash; a stage whose files no longer match is
redone rather than skipped. A cancelled or crashed stage leaves its partial folder, and
the next run resumes from it when the inputs and configuration that made it are
unchanged; a crash inside the commit itself is finished by the next run.
"""

import contextlib
import hashlib
import json
import os
import re
import shutil
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from . import __version__
from .config import DEFAULT_PRESET, DEVICES, PRESETS, JobConfig, build_config, config_to_dict
from .core import portable
from .core.names import (
    EVENTS_FILE,
    JOB_FILE,
    STAGE_RECORD,
    default_set_name,
    job_folder_problem,
    proposed_job_folder,
    set_name_problem,
)
from .core.protocol import PROTOCOL_VERSION
from .errors import EngineError
from .files import check_inventory, inventory, os_error, user_paths, write_json
from .records import StageRecord
from .workers import Workers, check_workers

JOB_SCHEMA = 1


@dataclass
class PhotoSet:
    """One folder of photos of one part of a site, reconstructed on its own."""

    name: str  # what the user calls it, e.g. "east wall"
    path: str  # absolute folder path
    id: str = ""  # folder-safe and unique within the job; derived from the name
    labels: str = ""  # optional folder of the user's label masks for this set (absolute)


@dataclass
class JobSpec:
    """What the user asked for; everything else is derived from it."""

    photo_sets: list[PhotoSet]
    preset: str = DEFAULT_PRESET
    device: str = "auto"
    overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    # how the per-photo work runs (engine/workers.py): never part of a stage's fingerprint, since the
    # results are the same however the work is spread
    workers: int = 1
    cluster: str = ""

    @property
    def pool_workers(self) -> Workers:
        return Workers(self.workers, self.cluster)


def parse_photos_argument(text: str) -> PhotoSet:
    """``PATH`` or ``NAME=PATH`` (a path that itself contains '=' is taken whole)."""
    name, sep, path = text.partition("=")
    if not sep or not name.strip() or Path(text).expanduser().exists():
        name, path = "", text
    folder = Path(path).expanduser().resolve()
    return PhotoSet(name=name.strip() or default_set_name(folder), path=str(folder))


def attach_labels(photo_sets: list[PhotoSet], texts: list[str]) -> None:
    """Apply ``--labels [NAME=]FOLDER`` arguments: the folder of a set's own label masks
    (a bare FOLDER when the job has one set)."""
    for text in texts:
        name, sep, path = text.partition("=")
        if not sep or Path(text).expanduser().exists():
            name, path = "", text
        folder = Path(path).expanduser().resolve()
        if not folder.is_dir():
            raise EngineError(
                "PHOTOS_NOT_FOUND",
                f"the label folder {folder} does not exist",
                "give --labels NAME=FOLDER with a folder of <photo>_element.png masks or LabelMe .json",
            )
        if not name.strip():
            if len(photo_sets) != 1:
                raise EngineError(
                    "JOB_INVALID",
                    f"--labels {text}: the job has {len(photo_sets)} photo sets",
                    "name the set: --labels 'east wall=/path/to/labels'",
                )
            photo_sets[0].labels = str(folder)
            continue
        matches = [s for s in photo_sets if s.name.strip().lower() == name.strip().lower()]
        if not matches:
            raise EngineError(
                "JOB_INVALID",
                f"--labels {text}: no photo set is named {name.strip()!r}",
                f"photo sets: {', '.join(s.name for s in photo_sets)}",
            )
        matches[0].labels = str(folder)


def slugify(name: str) -> str:
    slug = re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")
    return slug[:48] or "set"


def assign_set_ids(photo_sets: list[PhotoSet]) -> None:
    """Give every set a unique id from its name; refuse two sets with the same name."""
    seen: dict[str, str] = {}
    for photo_set in photo_sets:
        key = photo_set.name.strip().lower()
        if key in seen:
            raise EngineError(
                "DUPLICATE_SET_NAME",
                f"two photo sets are named {photo_set.name!r} ({seen[key]} and {photo_set.path})",
                "give each photo set its own name, e.g. --photos 'east wall=/photos/east'",
            )
        seen[key] = photo_set.path
    used: set[str] = set()
    for photo_set in photo_sets:
        base = slugify(photo_set.name)
        candidate, n = base, 2
        while candidate in used:
            candidate, n = f"{base}-{n}", n + 1
        photo_set.id = candidate
        used.add(candidate)


def fingerprint(payload: Any) -> str:
    """A stable hash of a JSON-able description of a stage's inputs."""
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def check_photo_sets(photo_sets: list[PhotoSet]) -> None:
    """Refuse a set name the command line cannot carry, or a folder that is not one, before
    the job is written (a refused start leaves nothing)."""
    for photo_set in photo_sets:
        problem = set_name_problem(photo_set.name)
        if problem is not None:
            raise EngineError("JOB_INVALID", problem, "rename the photo set")
        folder = Path(photo_set.path)
        if not folder.is_dir():
            raise EngineError(
                "PHOTOS_NOT_FOUND",
                f"photo set {photo_set.name!r}: {folder} "
                + ("is a file, not a folder" if folder.exists() else "does not exist"),
                "choose the folder that holds the photos",
            )


def claim_folder(root: Path, photo_sets: list[PhotoSet] | None = None) -> None:
    """Refuse ``root`` as a job folder unless it is a job, empty or absent (see the module
    docstring), and unless it is outside every photo set's folder."""
    for photo_set in photo_sets or []:
        folder = Path(photo_set.path)
        if root == folder or folder.is_relative_to(root):
            raise EngineError(
                "JOB_FOLDER_NOT_EMPTY",
                f"the job folder {root} holds the photos of set {photo_set.name!r} ({folder})",
                f"choose a job folder outside the photos, e.g. {folder.parent / (folder.name + '-job')}",
            )
    problem = job_folder_problem(root)
    if problem is None:
        return
    if root.exists() and not root.is_dir():
        raise EngineError(
            "PATH_WRONG_KIND",
            f"the job folder {problem}",
            "give --job a folder path (an empty or new folder, or an earlier job)",
        )
    raise EngineError(
        "JOB_FOLDER_NOT_EMPTY",
        f"the job folder {problem}",
        f"choose an empty or new folder, e.g. {proposed_job_folder(root)}; the engine replaces "
        "what it writes in a job folder, so it never works in a folder of yours",
    )


@contextlib.contextmanager
def job_lock(root: Path) -> Iterator[None]:
    """Hold ``root``'s lock (creating the folder); JOB_BUSY if another engine process holds it.

    A folder this call created is removed again if it is still empty of a job at the end
    (a refused first start leaves nothing behind).
    """
    created = not root.exists()
    with user_paths(root):
        root.mkdir(parents=True, exist_ok=True)
        lock = open(root / ".lock", "a+")
    try:
        if not portable.try_lock(lock):
            lock.seek(0)
            holder = lock.read().strip() or "unknown"
            raise EngineError(
                "JOB_BUSY",
                f"another engine (pid {holder}) is working on {root}",
                "wait for it to finish or cancel it, or choose another job folder",
            ) from None
        lock.seek(0)
        lock.truncate()
        lock.write(str(os.getpid()))
        lock.flush()
        try:
            yield
        finally:
            portable.unlock(lock)
            if created and not (root / JOB_FILE).exists():
                with contextlib.suppress(OSError):
                    (root / ".lock").unlink()
                    root.rmdir()
    finally:
        lock.close()


class Job:
    """A job folder on disk; see the module docstring for its layout."""

    def __init__(self, root: Path, spec: JobSpec) -> None:
        self.root = root
        self.spec = spec
        self.config: JobConfig = build_config(spec.preset, spec.overrides)

    # ----------------------------------------------------------------- creation

    @property
    def job_file(self) -> Path:
        return self.root / JOB_FILE

    @property
    def events_file(self) -> Path:
        return self.root / EVENTS_FILE

    @property
    def log_file(self) -> Path:
        return self.root / "engine.log"

    @classmethod
    def open(cls, root: Path) -> "Job":
        """The existing job at ``root``; JOB_INVALID if there is none or it is broken."""
        job_file = root / JOB_FILE
        try:
            data = json.loads(job_file.read_text(encoding="utf-8"))
            spec_data = data["spec"]
            spec = JobSpec(
                photo_sets=[PhotoSet(**s) for s in spec_data["photo_sets"]],
                preset=spec_data["preset"],
                device=spec_data["device"],
                overrides=spec_data.get("overrides", {}),
                workers=spec_data.get("workers", 1),
                cluster=spec_data.get("cluster", ""),
            )
            check_workers(spec.workers, spec.cluster)
        except FileNotFoundError:
            raise EngineError(
                "JOB_INVALID",
                f"{job_file} does not exist",
                "create the job first: python -m engine run --job DIR --photos FOLDER",
            ) from None
        except OSError as exc:
            raise os_error(exc, job_file) from None
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise EngineError(
                "JOB_INVALID",
                f"{job_file} is unreadable ({type(exc).__name__}: {exc})",
                "run again with the job's --photos (the panel's Start does): the engine writes job.json anew and "
                "keeps every stage whose inputs are unchanged",
            ) from None
        if data.get("schema") != JOB_SCHEMA:
            raise EngineError(
                "JOB_INVALID",
                f"{job_file} has schema {data.get('schema')!r}, this engine reads {JOB_SCHEMA}",
                "start a new job folder with this engine version",
            )
        return cls(root, spec)

    @classmethod
    def create_or_update(
        cls,
        root: Path,
        photo_sets: list[PhotoSet] | None,
        preset: str | None,
        device: str | None,
        overrides: dict[str, dict[str, Any]],
        *,
        workers: int | None = None,
        cluster: str | None = None,
    ) -> "Job":
        """Open the job at ``root`` (creating it) and apply what the command line gives.

        Photo sets given replace the job's; options given are merged into its
        overrides. Stages whose inputs change are redone; the others are skipped.
        """
        root = root.expanduser().resolve()
        if (root / JOB_FILE).exists():
            try:
                spec = cls.open(root).spec
            except EngineError as broken:
                if broken.code != "JOB_INVALID" or not photo_sets:
                    raise
                spec = JobSpec(photo_sets=[])  # a damaged job.json: the command line says it all again
        elif not photo_sets:
            raise EngineError(
                "JOB_INVALID",
                f"{root} is not a job folder yet and no photo sets were given",
                "add one or more --photos FOLDER (or NAME=FOLDER) arguments",
            )
        else:
            spec = JobSpec(photo_sets=[])
        if photo_sets:
            check_photo_sets(photo_sets)
            assign_set_ids(photo_sets)
            spec.photo_sets = photo_sets
        if preset is not None:
            spec.preset = preset
        if device is not None:
            if device not in DEVICES:
                raise EngineError("JOB_INVALID", f"unknown device {device!r}", f"one of {DEVICES}")
            spec.device = device
        if workers is not None or cluster is not None:
            checked = check_workers(
                spec.workers if workers is None else workers, spec.cluster if cluster is None else cluster
            )
            spec.workers, spec.cluster = checked.count, checked.cluster
        if spec.preset not in PRESETS:
            raise EngineError("JOB_INVALID", f"unknown preset {spec.preset!r}", f"one of {', '.join(PRESETS)}")
        merged = {stage: dict(values) for stage, values in spec.overrides.items()}
        for stage, values in overrides.items():
            merged.setdefault(stage, {}).update(values)
        # Store coerced values (the command line gives strings).
        config = build_config(spec.preset, merged)
        spec.overrides = {
            stage: {name: getattr(getattr(config, stage), name) for name in values} for stage, values in merged.items()
        }
        job = cls(root, spec)
        job.save()
        return job

    def save(self) -> None:
        with user_paths(self.job_file):
            self.root.mkdir(parents=True, exist_ok=True)
            write_json(
                self.job_file,
                {
                    "schema": JOB_SCHEMA,
                    "engine_version": __version__,
                    "protocol": PROTOCOL_VERSION,
                    "updated": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                    "spec": asdict(self.spec),
                    "config": config_to_dict(self.config),
                },
            )

    # ------------------------------------------------------------------ locking

    def locked(self) -> contextlib.AbstractContextManager[None]:
        """Hold the job's lock; JOB_BUSY if another engine process holds it."""
        return job_lock(self.root)

    # ------------------------------------------------------------------- stages

    def stage_dir(self, stage: str) -> Path:
        return self.root / stage

    def partial_dir(self, stage: str) -> Path:
        return self.root / f".{stage}.partial"

    def record(self, stage: str) -> StageRecord | None:
        """The record of a finished stage, or None if it has not finished (or its record is damaged)."""
        return StageRecord.read(self.stage_dir(stage), stage)

    def damage(self, stage: str, record: StageRecord) -> str | None:
        """What is wrong with a finished stage's files (None: all there as written).

        Records written before files were listed are taken as they are.
        """
        return None if record.files is None else check_inventory(self.stage_dir(stage), record.files)

    def _ours(self, folder: Path, stage: str) -> bool:
        """Whether ``folder`` (a stage's final, partial or stale folder) was written by the engine."""
        if not folder.is_dir():
            return False
        # Our marker files, whole or damaged: a user's folder named like a stage holds neither.
        if (folder / ".fingerprint").is_file() or (folder / STAGE_RECORD).is_file():
            return True
        try:
            return not any(folder.iterdir())  # an empty folder holds nothing to lose
        except OSError:
            return False

    def _refuse_foreign(self, folder: Path, stage: str) -> None:
        if folder.exists() and not self._ours(folder, stage):
            raise EngineError(
                "JOB_FOLDER_CONFLICT",
                f"{folder} is not the engine's: the {stage} stage writes its outputs there",
                f"move {folder.name} out of the job folder {self.root} (nothing of yours is deleted); then run again",
            )

    def finish_commit(self, stage: str) -> None:
        """Complete a commit that a crash cut short (the partial folder holds its record)."""
        partial, final = self.partial_dir(stage), self.stage_dir(stage)
        if (partial / STAGE_RECORD).is_file() and not (partial / ".fingerprint").exists() and not final.exists():
            with user_paths(final):
                os.replace(partial, final)

    def begin_stage(self, stage: str, stage_fingerprint: str) -> tuple[Path, bool]:
        """The partial folder to work in, and whether it resumes an earlier attempt.

        A partial folder left by an attempt with other inputs is discarded; a folder of
        the user's where the stage writes is refused (JOB_FOLDER_CONFLICT), never removed.
        """
        partial = self.partial_dir(stage)
        for folder in (self.stage_dir(stage), partial, self.root / f".{stage}.stale"):
            self._refuse_foreign(folder, stage)
        marker = partial / ".fingerprint"
        with user_paths(partial):
            if partial.is_dir():
                if marker.is_file() and marker.read_text().strip() == stage_fingerprint:
                    for temporary in partial.rglob(".*.tmp"):  # a write a kill cut short (files.atomic_file)
                        temporary.unlink()
                    return partial, True
                shutil.rmtree(partial)
            partial.mkdir(parents=True)
            marker.write_text(stage_fingerprint + "\n")
        return partial, False

    def commit_stage(self, stage: str, record: StageRecord) -> Path:
        """List the partial folder's files in the record, write it there and move the folder into place."""
        partial = self.partial_dir(stage)
        final = self.stage_dir(stage)
        stale = self.root / f".{stage}.stale"
        for folder in (final, stale):
            self._refuse_foreign(folder, stage)
        with user_paths(partial):
            listed = replace(record, files=inventory(partial, skip=(STAGE_RECORD, ".fingerprint")))
            listed.write(partial)  # then the marker goes: the folder is never unmarked
            (partial / ".fingerprint").unlink(missing_ok=True)
        with user_paths(final):
            if stale.exists():
                shutil.rmtree(stale)
            if final.exists():
                os.replace(final, stale)
            os.replace(partial, final)
        shutil.rmtree(stale, ignore_errors=True)
        return final
