"""Names the engine and the Blender add-on share: presets, devices, the stages a run can
stop after, a photo set's default name, the scale bar's syntax.

Standard library only, like ``protocol``: Blender's Python imports it (never the
engine's stack), so the panel offers exactly what the engine accepts and checks it
the same way.
"""

import json
from pathlib import Path

# (name, label, description); the engine's overrides per preset are in config.PRESETS
PRESETS = (
    ("draft", "Draft", "A laptop CPU: small working images, minutes rather than hours"),
    ("standard", "Standard", "Balanced detail and time"),
    ("high", "High", "Full detail, for a machine with a CUDA GPU"),
)
DEFAULT_PRESET = "draft"
DEVICES = (
    ("auto", "Auto", "A CUDA GPU when the engine finds one, else the CPU"),
    ("cpu", "CPU", "Always the CPU"),
    ("cuda", "CUDA", "A CUDA GPU; the run fails if there is none"),
)
# The pipeline's stages in order (engine/stages/__init__.py checks it against PIPELINE).
STAGES = ("ingest", "sfm", "ipsa", "depth", "field", "mesh", "texture", "drafts", "export")
# What the panel's Run menu offers: the stages a run may stop after, with what to check then.
STOP_AFTER = (
    ("ingest", "Photos Only", "Stop after reading and checking the photos"),
    ("sfm", "Cameras", "Stop after structure-from-motion, to check the cameras and the scale first"),
    ("ipsa", "Labels", "Stop after segmenting the photos, to check the label previews first"),
    ("depth", "Depth", "Stop after multi-view stereo, to check the depth-map previews first"),
    ("field", "Field", "Stop after training the radiance field, to check its held-out renders first"),
    ("mesh", "Mesh", "Stop after extracting the labelled surface, to check its preview first"),
)

GENERIC_FOLDER_NAMES = {"images", "image", "photos", "photo", "pictures", "jpg", "jpeg", "png", "tif", "raw"}


def default_set_name(folder: Path) -> str:
    """The folder's name, or its parent's for generic names (``site/images`` -> ``site``)."""
    if folder.name.lower() in GENERIC_FOLDER_NAMES and folder.parent.name:
        return folder.parent.name
    return folder.name or "photos"


def parse_scale_bar(ids: str) -> tuple[int, int] | None:
    """The two marker ids of a scale bar written "0,1" (spaces allowed), or None when the
    text is not two different non-negative whole numbers."""
    parts = [p.strip() for p in ids.split(",")]
    if len(parts) != 2 or not all(p.isdigit() for p in parts) or parts[0] == parts[1]:
        return None
    return int(parts[0]), int(parts[1])


def parse_typed_scale(text: str) -> dict[str, float] | None:
    """A typed scale written "SET=METRES_PER_UNIT" pairs, comma-separated (what the add-on's
    Scale from Distance records), as {set id: metres per unit}; {} for an empty text; None when
    it is not such pairs of a name and a positive number."""
    scales: dict[str, float] = {}
    for part in (p.strip() for p in text.split(",") if p.strip()):
        name, _, value = part.rpartition("=")
        try:
            factor = float(value)
        except ValueError:
            return None
        if not name.strip() or not factor > 0 or factor == float("inf"):
            return None
        scales[name.strip()] = factor
    return scales


# ------------------------------------------------------------------ job folders

# What a job folder may hold before it is a job: the lock, the logs and the add-on's
# stderr log are written before job.json. A folder holding anything else is the user's.
JOB_FILE = "job.json"
EVENTS_FILE = "events.jsonl"  # every protocol message of the job's runs
STAGE_RECORD = "record.json"  # in each finished stage's folder: its fingerprint, outputs and files
CORRECTIONS_FILE = "corrections.json"  # the modeler's label corrections (engine/corrections.py)
INGEST_RECORD = "ingest.json"  # in the ingest stage's folder: each set's used and rejected photos (engine/records.py)
JOB_BOOKKEEPING = frozenset({".lock", EVENTS_FILE, "engine.log", "engine-stderr.log", CORRECTIONS_FILE})
# Written by the desktop, not by the user: never a reason to refuse a folder.
DESKTOP_CLUTTER = frozenset({".DS_Store", "Thumbs.db", "desktop.ini"})


def job_folder_problem(folder: Path) -> str | None:
    """Why ``folder`` cannot be a job folder, or None: it is a job already, empty, or absent.

    A job folder is the engine's alone: it deletes and replaces the stage folders in it,
    so a folder that holds a user's files and no ``job.json`` is refused rather than used.
    """
    if not folder.exists():
        return None if not folder.is_symlink() else f"{folder} is a broken link"
    if not folder.is_dir():
        return f"{folder} is a file, not a folder"
    if (folder / JOB_FILE).exists():
        return None if is_our_job_file(folder) else f"{folder} holds a {JOB_FILE} that is not a Yingzao job's"
    try:
        others = sorted(
            p.name
            for p in folder.iterdir()
            if p.name not in JOB_BOOKKEEPING and p.name not in DESKTOP_CLUTTER and not _job_file_being_written(p.name)
        )
    except OSError as exc:
        return f"{folder} cannot be read ({exc.strerror})"
    if not others:
        return None
    shown = ", ".join(others[:3]) + (f" and {len(others) - 3} more" if len(others) > 3 else "")
    return f"{folder} is not empty and not a Yingzao job (it holds {shown})"


def _job_file_being_written(name: str) -> bool:
    """``.job.json.<random>.tmp``: the engine writing job.json (engine/files.py), which a second
    start that looks in the same moment must take for the job it is, not for a user's file."""
    return name.startswith(f".{JOB_FILE}.") and name.endswith(".tmp")


def is_our_job_file(folder: Path) -> bool:
    """Whether ``folder/job.json`` is the engine's: it reads as a job, or, damaged, sits beside
    the event log or a stage record that only the engine writes."""
    path = folder / JOB_FILE
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        if isinstance(data, dict) and "schema" in data and isinstance(data.get("spec"), dict):
            return True
    except (OSError, ValueError):
        pass
    if not path.is_file():
        return False
    return (folder / EVENTS_FILE).is_file() or any(folder.glob(f"*/{STAGE_RECORD}"))


def proposed_job_folder(folder: Path) -> Path:
    """A subfolder of ``folder`` that may be a job folder: ``yingzao-job``, ``yingzao-job-2``, ..."""
    candidate, n = folder / "yingzao-job", 2
    while job_folder_problem(candidate) is not None:
        candidate, n = folder / f"yingzao-job-{n}", n + 1
    return candidate


# ------------------------------------------------------------------ set names


def set_name_problem(name: str) -> str | None:
    """Why ``name`` cannot name a photo set, or None. The command line writes a set as
    ``NAME=FOLDER``, so a name holds no '=', and does not start with '-' (an option)."""
    stripped = name.strip()
    if not stripped:
        return "a photo set has no name; name each set, e.g. 'east wall'"
    if "=" in stripped:
        return f"the photo set name {stripped!r} holds '='; use letters, digits, spaces and - _ . ( )"
    if stripped.startswith("-"):
        return f"the photo set name {stripped!r} starts with '-'; start it with a letter or a digit"
    if any(ord(c) < 32 or c == "\x7f" for c in stripped):
        return f"the photo set name {stripped!r} holds a control character (a tab or a line break)"
    if len(stripped) > 120:
        return f"the photo set name {stripped[:40]!r}... is {len(stripped)} characters long; 120 at most"
    return None
