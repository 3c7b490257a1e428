"""The result package (docs/guide.md, "The result package"): ``manifest.json``, ``objects/*.glb``,
``textures/*.png``, ``report.json`` and ``report.csv``, and the check every reader
runs first: every path relative, inside the package and present.

Pure standard library, so that the add-on (Blender's Python) can import it too.
"""

import csv
import io
import json
import os
import tempfile
from pathlib import Path, PurePosixPath
from typing import Any

SCHEMA = 1
MANIFEST = "manifest.json"
REPORT = "report.json"  # the condition report, as the manifest's "report" names it
REPORT_CSV = "report.csv"


class PackageError(ValueError):
    """A result package that must not be read: the message names the file and the fix."""


def inside(root: Path, relative: str, what: str, resolved_root: Path | None = None) -> Path:
    """``root / relative`` after checking that ``relative`` is a relative path that stays
    inside ``root`` (``resolved_root``: ``root.resolve()``, when the caller has it);
    PackageError otherwise."""
    if not isinstance(relative, str) or not relative:
        raise PackageError(f"{root / MANIFEST}: {what} has no path")
    pure = PurePosixPath(relative.replace("\\", "/"))
    if pure.is_absolute() or relative.startswith(("/", "\\")) or (len(relative) > 1 and relative[1] == ":"):
        raise PackageError(
            f"{root / MANIFEST}: {what} {relative!r} is an absolute path; a result package "
            "holds only paths relative to its folder"
        )
    if ".." in pure.parts:
        raise PackageError(
            f"{root / MANIFEST}: {what} {relative!r} points outside the package; "
            "a result package only refers to files inside its own folder"
        )
    path = (root / pure).resolve()
    if not path.is_relative_to(resolved_root or root.resolve()):
        raise PackageError(
            f"{root / MANIFEST}: {what} {relative!r} resolves outside the package "
            "(a link?); copy the file into the package instead"
        )
    return path


def object_files(entry: dict[str, Any]) -> dict[str, str]:
    """{role: relative path} of one manifest object: its .glb and its textures."""
    files = {"glb": entry.get("glb", "")}
    for key, value in (entry.get("textures") or {}).items():
        files[f"texture {key}"] = value
    return files


def check_object(
    root: Path, entry: dict[str, Any], check_files: bool = True, resolved_root: Path | None = None
) -> dict[str, Path]:
    """{role: path} of one manifest object's files, each checked (inside the package,
    present); PackageError naming the object, the file and the fix."""
    paths = {}
    for role, relative in object_files(entry).items():
        target = inside(root, relative, f"object {entry.get('name', '?')!r} {role}", resolved_root)
        if check_files and not target.is_file():
            raise PackageError(
                f"{root / MANIFEST}: object {entry.get('name', '?')!r} {role} {relative!r} is missing; "
                "export the job again"
            )
        paths[role] = target
    return paths


def read_manifest(root: Path, check_files: bool = True, check_objects: bool = True) -> dict[str, Any]:
    """The package's manifest after every check; PackageError naming what is wrong.
    ``check_objects=False`` leaves the objects' files to :func:`check_object` (a reader
    that takes them one at a time)."""
    root = Path(root)
    path = root / MANIFEST
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise PackageError(f"{path} does not exist: not a result package (run the engine's export stage)") from None
    except (OSError, ValueError) as exc:
        raise PackageError(f"{path} is unreadable ({exc}); export the job again") from None
    if not isinstance(manifest, dict) or manifest.get("schema") != SCHEMA:
        found = manifest.get("schema") if isinstance(manifest, dict) else None
        raise PackageError(
            f"{path}: schema version {found!r}, this reader knows {SCHEMA}; "
            "use the add-on and engine of the same release"
        )
    if not isinstance(manifest.get("objects"), list):
        raise PackageError(f"{path}: no object list")
    for key in ("report", "report_csv"):
        if key in manifest:
            target = inside(root, manifest[key], key)
            if check_files and not target.is_file():
                raise PackageError(f"{path}: {key} {manifest[key]!r} is missing; export the job again")
    for camera in manifest.get("cameras", []):
        if camera.get("photo"):
            target = inside(root, camera["photo"], f"camera {camera.get('name', '?')!r} photo")
            if check_files and not target.is_file():
                raise PackageError(
                    f"{path}: camera {camera.get('name', '?')!r} photo {camera['photo']!r} is missing; "
                    "export the job again"
                )
    for entry in manifest.get("sets", []):
        for key, relative in (entry.get("exchange") or {}).items():
            if not isinstance(relative, str):
                continue  # a count, not a file
            target = inside(root, relative, f"set {entry.get('id', '?')!r} {key}")
            if check_files and not target.exists():
                raise PackageError(
                    f"{path}: set {entry.get('id', '?')!r} {key} {relative!r} is missing; export the job again"
                )
    if check_objects:
        resolved = root.resolve()
        for entry in manifest["objects"]:
            check_object(root, entry, check_files, resolved)
    return manifest


def write_json(path: Path, payload: Any) -> None:
    # whole or absent, under a unique temporary name (standalone, like engine/files.py's writes)
    fd, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as stream:
            stream.write(json.dumps(payload, indent=2))
        os.replace(temporary, path)
    except BaseException:
        if os.path.exists(temporary):
            os.unlink(temporary)
        raise


REPORT_COLUMNS = (
    "set",
    "object",
    "kind",
    "label",
    "instance",
    "parent",
    "units",
    "area",
    "centroid_x",
    "centroid_y",
    "centroid_z",
    "survey_x",
    "survey_y",
    "survey_z",
    "bbox_min_x",
    "bbox_min_y",
    "bbox_min_z",
    "bbox_max_x",
    "bbox_max_y",
    "bbox_max_z",
    "confidence",
    "damage_regions",
    "measured_share",
    "field_share",
)  # then per damage class its area and share, then the draft's columns


def report_csv(report: dict[str, Any]) -> str:
    """The report's objects as CSV rows: one per object (elements and damage regions), with
    each element's restoration draft (its primitive, dimensions and deviation) when it has one;
    ``survey_x/y/z``, the centroid in the survey's own coordinates, for a set placed by control points."""
    damages = report["damage_classes"]
    columns = list(REPORT_COLUMNS)
    for key in damages:
        columns += [f"{key}_area", f"{key}_share"]
    columns += [f"draft_{key}" for key in DRAFT_COLUMNS]
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(columns)
    for row in report["objects"]:
        values = [
            row["set"],
            row["name"],
            row["kind"],
            row["label"],
            row["instance"],
            row.get("parent", ""),
            report["units"],
            row["area"],
            *row["centroid"],
            *row.get("centroid_survey", ("", "", "")),
            *row["bbox_min"],
            *row["bbox_max"],
            row.get("confidence", ""),
            row.get("damage_regions", 0),
            row.get("measured_share", ""),
            row.get("field_share", ""),
        ]
        for key in damages:
            entry = row.get("damage", {}).get(key, {"area": 0.0, "share": 0.0})
            values += [entry["area"], entry["share"]]
        draft = draft_values(row.get("draft"))
        writer.writerow(values + [draft.get(key, "") for key in DRAFT_COLUMNS])
    return out.getvalue()


DRAFT_COLUMNS = (
    "primitive",
    "radius",
    "diameter",
    "height",
    "lean_deg",
    "size_x",
    "size_y",
    "size_z",
    "blocks",
    "normal_x",
    "normal_y",
    "normal_z",
    "thickness",
    "outline_area",
    "rms",
    "max",
    "within_share",
    "tolerance",
    "outlier_share",
    "measured_share",
)


def draft_values(draft: Any) -> dict[str, Any]:
    """One draft (an object's ``draft``, engine/core/primitives.py) as report.csv's draft columns."""
    if not isinstance(draft, dict) or "failed" in draft or "primitive" not in draft:
        return {}
    values: dict[str, Any] = {"primitive": draft["primitive"]}
    if "radius" in draft:
        values.update(radius=draft["radius"], diameter=2 * draft["radius"])
    values.update(
        {k: draft[k] for k in ("height", "lean_deg", "thickness", "outline_area") if draft.get(k) is not None}
    )
    for prefix, key in (("size", "size"), ("normal", "normal")):
        if isinstance(draft.get(key), list) and len(draft[key]) == 3:
            values.update({f"{prefix}_{axis}": v for axis, v in zip("xyz", draft[key])})
    if isinstance(draft.get("blocks"), list):
        values["blocks"] = len(draft["blocks"])
    deviation = draft.get("deviation") or {}
    values.update({k: deviation[k] for k in ("rms", "max", "within_share", "tolerance") if k in deviation})
    values.update({k: draft[k] for k in ("outlier_share", "measured_share") if draft.get(k) is not None})
    return values
