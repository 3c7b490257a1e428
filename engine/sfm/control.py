"""Survey control points: a photo set placed in the coordinates a survey measured.

The user gives a CSV of ArUco marker numbers and their coordinates (X, Y, Z in metres, Z up,
in a coordinate system the job names, e.g. ``EPSG:25833``); the sfm stage finds the markers in
the registered photos, triangulates their centres in the set's own frame and fits the
similarity (scale, rotation, translation; Umeyama's closed form) that carries those centres
onto the coordinates. Points marked ``check`` are left out of the fit and reported by how far
the fitted frame puts them from where the survey did, which is the honest measure of the
placement. A control point that disagrees with the others by more than the tolerance (a
marker moved or a coordinate mistyped) is left out while at least three others remain, and
reported.

Large coordinates (UTM eastings, national grids) lose their millimetres in the 32-bit floats
of meshes and of Blender: the package is in the survey's coordinates less an origin offset
(:func:`origin_of`, whole kilometres in X and Y; heights stay as surveyed), and records the
offset so that any reader can add it back.

CSV: one point per line, ``id, x, y, z`` and optionally a role (``control``, the default, or
``check``); a header line naming the columns (``id,x,y,z,role``; ``e``/``easting``,
``n``/``northing``, ``h``/``height``/``elevation`` are understood) is optional; ``#`` starts a
comment; the separator is a comma, a semicolon or a tab (with a semicolon or a tab, a decimal
comma is read as a point).
"""

import csv
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.geometry import Similarity, align_similarity
from ..records import ControlResidual

ROLES = ("control", "check")
_COLUMNS = {
    "id": ("id", "name", "marker", "point"),
    "x": ("x", "e", "east", "easting"),
    "y": ("y", "n", "north", "northing"),
    "z": ("z", "h", "height", "elevation", "up"),
    "role": ("role", "use", "type", "kind"),
}
ORIGIN_STEP_M = 1000.0  # the origin offset is whole kilometres
LARGE_M = 10000.0  # coordinates beyond this many metres get an offset


class ControlFileError(ValueError):
    """What is wrong with a control-point file, naming the file and the line."""


@dataclass(frozen=True)
class ControlPoint:
    id: str  # as the file writes it: an ArUco marker's number
    xyz: tuple[float, float, float]  # in the file's coordinates
    role: str  # "control" (fitted) or "check" (held out, reported)
    line: int  # where in the file

    @property
    def marker(self) -> int | None:
        """The ArUco number this point is the centre of; None for an id that is not a number."""
        return int(self.id) if self.id.isdigit() else None


@dataclass(frozen=True)
class ControlPoints:
    path: Path
    points: tuple[ControlPoint, ...]

    @property
    def origin(self) -> np.ndarray:
        return origin_of(np.array([p.xyz for p in self.points]))


def origin_of(xyz: np.ndarray) -> np.ndarray:
    """The offset the package's frame is shifted by: per axis, when any coordinate is beyond
    ``LARGE_M``, the mean rounded to whole kilometres; otherwise 0."""
    xyz = np.asarray(xyz, float).reshape(-1, 3)
    origin = np.zeros(3)
    for axis in range(3):
        if np.abs(xyz[:, axis]).max() > LARGE_M:
            origin[axis] = np.round(xyz[:, axis].mean() / ORIGIN_STEP_M) * ORIGIN_STEP_M
    return origin


def read_control_points(path: Path) -> ControlPoints:
    """The control points of ``path``; :class:`ControlFileError` naming the line that is wrong."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise ControlFileError(f"control-point file {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ControlFileError(f"control-point file {path} cannot be read ({exc})") from None
    lines = [(n, line) for n, line in enumerate(text.splitlines(), 1) if line.split("#", 1)[0].strip()]
    if not lines:
        raise ControlFileError(f"control-point file {path} holds no points")
    first = lines[0][1]
    delimiter = "\t" if "\t" in first else ";" if ";" in first else ","
    rows = [
        (n, [c.strip() for c in next(csv.reader(io.StringIO(line.split("#", 1)[0]), delimiter=delimiter))])
        for n, line in lines
    ]
    columns = _header(rows[0][1])
    if columns is not None:
        rows = rows[1:]
    else:
        columns = {"id": 0, "x": 1, "y": 2, "z": 3, "role": 4}
    points: list[ControlPoint] = []
    seen: dict[str, int] = {}
    for n, cells in rows:
        where = f"{path}, line {n}"

        def cell(key: str, cells=cells) -> str:
            index = columns.get(key)
            return cells[index] if index is not None and index < len(cells) else ""

        point_id = cell("id")
        if not point_id:
            raise ControlFileError(f"{where}: no point id")
        try:
            xyz = tuple(_number(cell(axis), delimiter) for axis in "xyz")
        except ValueError:
            raise ControlFileError(
                f"{where}: {point_id!r} needs three coordinates x, y, z in metres, got "
                f"{', '.join(repr(cell(a)) for a in 'xyz')}"
            ) from None
        role = (cell("role") or "control").lower()
        if role not in ROLES:
            raise ControlFileError(f"{where}: role {role!r} of {point_id!r} is not one of {', '.join(ROLES)}")
        if point_id in seen:
            raise ControlFileError(f"{where}: point {point_id!r} is listed twice (first on line {seen[point_id]})")
        seen[point_id] = n
        points.append(ControlPoint(point_id, xyz, role, n))  # type: ignore[arg-type]
    if not points:
        raise ControlFileError(f"control-point file {path} holds a header but no points")
    return ControlPoints(path, tuple(points))


def _header(cells: list[str]) -> dict[str, int] | None:
    """{column key: index} when ``cells`` is a header line; None when it is a point."""
    try:
        [_number(c, ";") for c in cells[1:4]]
        if len(cells) >= 4:
            return None
    except ValueError:
        pass
    names = [c.lower() for c in cells]
    found = {}
    for key, aliases in _COLUMNS.items():
        for index, name in enumerate(names):
            if name in aliases:
                found[key] = index
                break
    missing = [k for k in ("id", "x", "y", "z") if k not in found]
    if missing:
        raise ControlFileError(
            f"the header {', '.join(cells)!r} does not name the column(s) {', '.join(missing)}; "
            "write id,x,y,z (and role for check points)"
        )
    return found


def _number(text: str, delimiter: str) -> float:
    if delimiter != "," and "," in text and "." not in text:
        text = text.replace(",", ".")
    value = float(text)
    if not np.isfinite(value):
        raise ValueError(text)
    return value


# ---------------------------------------------------------------------- the fit


@dataclass(frozen=True)
class ControlFit:
    """The fit of one set to the control points."""

    local_from_model: Similarity | None  # None: the set could not be placed (``note`` says why)
    points: tuple[ControlResidual, ...]
    note: str = ""

    def rms(self, role: str) -> float | None:
        d = [p.distance_m for p in self.points if p.role == role and p.distance_m is not None]
        return float(np.sqrt(np.mean(np.square(d)))) if d else None


def fit_control(centres: dict[int, tuple[np.ndarray, int]], control: ControlPoints, tolerance_m: float) -> ControlFit:
    """Fit the set's marker ``centres`` ({marker: (centre in the set's frame, views)}) to the
    control points, in the package's frame (the file's coordinates less ``control.origin``)."""
    origin = control.origin
    target = {p.id: np.asarray(p.xyz, float) - origin for p in control.points}
    seen = {p.id: centres[p.marker] for p in control.points if p.marker is not None and p.marker in centres}
    used = [p.id for p in control.points if p.role == "control" and p.id in seen]
    left_out: list[str] = []

    def fit(ids: list[str]) -> Similarity:
        return align_similarity(np.array([seen[i][0] for i in ids]), np.array([target[i] for i in ids]))

    def result(similarity: Similarity | None, point: ControlPoint) -> ControlResidual:
        if point.id not in seen:
            return ControlResidual(point.id, "not seen", None, 0)
        centre, views = seen[point.id]
        role = "left out" if point.id in left_out else point.role
        if similarity is None:
            return ControlResidual(point.id, role, None, views)
        residual = similarity.apply(centre[None])[0] - target[point.id]
        return ControlResidual(point.id, role, tuple(round(float(r), 6) for r in residual), views)  # type: ignore[arg-type]

    controls = sum(p.role == "control" for p in control.points)
    if len(used) < 3:
        missing = [p.id for p in control.points if p.role == "control" and p.id not in seen]
        note = (
            f"{len(used)} of the {controls} control points were seen in two or more registered photos "
            f"(three are needed); not seen: {', '.join(missing) or 'none'}"
        )
        return ControlFit(None, tuple(result(None, p) for p in control.points), note)
    spread = np.linalg.svd(np.array([target[i] for i in used]) - np.mean([target[i] for i in used], 0))[1]
    if spread[1] < 0.02 * spread[0]:
        note = f"the control points seen ({', '.join(used)}) lie on a line; one more off that line is needed"
        return ControlFit(None, tuple(result(None, p) for p in control.points), note)
    # Leave out the point that disagrees most with the others, while it disagrees by more than the
    # tolerance and at least three others remain (a marker moved, a coordinate mistyped).
    while len(used) >= 4:
        worst, distance = None, tolerance_m
        for i in used:
            others = [j for j in used if j != i]
            d = float(np.linalg.norm(fit(others).apply(seen[i][0][None])[0] - target[i]))
            if d > distance:
                worst, distance = i, d
        if worst is None:
            break
        used.remove(worst)
        left_out.append(worst)
    similarity = fit(used)
    return ControlFit(similarity, tuple(result(similarity, p) for p in control.points))


def marker_centres(corners3d: dict[int, np.ndarray], observations: list, projections: dict) -> dict:
    """{marker number: (its centre, the mean of its four triangulated corners ``corners3d`` in the
    set's frame; the registered photos it was seen in)}."""
    views: dict[int, int] = {}
    for obs in observations:
        if obs.image in projections:
            views[obs.marker_id] = views.get(obs.marker_id, 0) + 1
    return {m: (corners.mean(0), views[m]) for m, corners in corners3d.items()}
