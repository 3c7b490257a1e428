"""Names the engine and the Blender add-on share: presets, devices, the stages a run can
stop after, a photo set's default name, the scale bar's syntax.

Standard library only, like ``protocol``: Blender's Python imports it (never the
engine's stack), so the panel offers exactly what the engine accepts and checks it
the same way.
"""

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
