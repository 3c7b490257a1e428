"""The column search over a draft surface (issue 34, engine/extract/cues.py): a slender
column beside a tall wall is found, a wall's rounded corner (a door's jamb, a pier's
edge) is not, and the jamb a portal's column stands beside is not a second column."""

import numpy as np
import pytest

from engine.extract.cues import CueConfig, vertical_cylinders
from engine.extract.surface import face_areas, face_normals

UP = np.array([0.0, 0.0, 1.0])
STEP = 0.04


def _extrude(outline: np.ndarray, height: float, closed: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """A vertical surface over a 2D ``outline`` [P, 2] (x, y), ``STEP`` high rows, faces
    wound so their normals point to the outline's right (-y for an outline along +x)."""
    rows = np.arange(0.0, height + 1e-9, STEP)
    ring = len(outline)
    vertices = np.array([[x, y, z] for z in rows for x, y in outline])
    columns = ring if closed else ring - 1
    i, j = np.meshgrid(np.arange(columns), np.arange(len(rows) - 1), indexing="xy")
    a, b = (j * ring + i).ravel(), (j * ring + (i + 1) % ring).ravel()
    faces = np.concatenate([np.stack([a, b + ring, b], 1), np.stack([a, a + ring, b + ring], 1)])
    return vertices, faces


def _line(start, end) -> np.ndarray:
    start, end = np.asarray(start, float), np.asarray(end, float)
    count = max(2, int(np.ceil(np.linalg.norm(end - start) / STEP)) + 1)
    return start + np.linspace(0, 1, count)[:, None] * (end - start)


def _arc(centre, radius, from_deg, to_deg) -> np.ndarray:
    count = max(3, int(np.ceil(np.radians(abs(to_deg - from_deg)) * radius / STEP)) + 1)
    angles = np.radians(np.linspace(from_deg, to_deg, count))
    return np.asarray(centre) + radius * np.stack([np.cos(angles), np.sin(angles)], 1)


def _join(*parts) -> tuple[np.ndarray, np.ndarray]:
    vertices, faces, offset = [], [], 0
    for v, f in parts:
        vertices.append(v)
        faces.append(f + offset)
        offset += len(v)
    return np.concatenate(vertices), np.concatenate(faces)


def _column(centre, radius, height) -> tuple[np.ndarray, np.ndarray]:
    """A closed cylinder's side, normals out."""
    v, f = _extrude(_arc(centre, radius, 0, 360)[:-1], height, closed=True)
    return v, f[:, ::-1]


def _cylinders(vertices, faces, noise_m: float = 0.0, seed: int = 0):
    """The search's cylinders, every vertex first moved by a horizontal offset of ``noise_m``
    standard deviation (a draft surface: its faces' normals tilt by 10-20 degrees)."""
    if noise_m:
        offset = np.random.default_rng(seed).normal(0.0, noise_m, (len(vertices), 3))
        vertices = vertices + offset * [1.0, 1.0, 0.0]
    normals = face_normals(vertices, faces)
    areas = face_areas(vertices, faces)
    heights = vertices[faces].mean(1) @ UP
    vertical = np.abs(normals @ UP) < 0.35
    return vertical_cylinders(
        vertices[faces].mean(1), normals, areas, UP, vertical, float(np.ptp(heights)), CueConfig()
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_slender_column_beside_a_tall_wall_is_found(seed):
    # a wall 8 m wide and 8 m high; 0.6 m before it the front half of a column of 0.12 m
    # radius, 1.2 m high (what the photos see of it): every cell of the wall's line of votes
    # outweighs the column's, so the strongest cells alone never make it a candidate
    wall = _extrude(_line((-4.0, 0.0), (4.0, 0.0)), 8.0)
    column = _extrude(_arc((1.0, -0.6), 0.12, 180, 360)[::-1], 1.2)
    vertices, faces = _join(wall, column)
    found = _cylinders(vertices, faces, noise_m=0.006, seed=seed)
    assert len(found) == 1
    assert found[0].radius == pytest.approx(0.12, rel=0.15)
    assert np.linalg.norm(found[0].centre - [-0.6, -1.0]) < 0.03  # (y, -x): the search's (up x X, up x (up x X)) frame


@pytest.mark.parametrize(("rounding", "seed"), [(0.06, 0), (0.06, 1), (0.12, 0), (0.12, 1)])
def test_a_rounded_corner_of_a_wall_is_not_a_column(rounding, seed):
    # an L of two walls 1.5 m long meeting in a corner rounded to ``rounding``: its faces lie
    # on a circle over 90 degrees and its walls run on straight past it
    r = rounding
    outline = np.concatenate(
        [_line((-1.5, 0.0), (-r, 0.0))[:-1], _arc((-r, r), r, -90, 0)[:-1], _line((0.0, r), (0.0, 1.5))]
    )
    vertices, faces = _extrude(outline, 3.0)
    assert _cylinders(vertices, faces, noise_m=0.008, seed=seed) == []


@pytest.mark.parametrize("seed", [0, 1])
def test_a_roll_moulding_beside_a_column_is_not_a_second_column(seed):
    # a column of 0.16 m radius against a wall, its back fused to the wall as a draft surface
    # fuses it, and 0.1 m beside it a roll moulding of 0.05 m radius running up the wall: a
    # cylinder too, but closer to the column than the column's diameter
    r, bead, axis = 0.16, 0.05, 0.0
    bead_axis = axis + r + 0.1 + bead
    outline = np.concatenate(
        [
            _line((-3.0, 0.0), (axis - r, 0.0))[:-1],
            _arc((axis, 0.0), r, 180, 360)[:-1] * [1, -1],
            _line((axis + r, 0.0), (bead_axis - bead, 0.0))[:-1],
            _arc((bead_axis, 0.0), bead, 180, 360)[:-1] * [1, -1],
            _line((bead_axis + bead, 0.0), (3.0, 0.0)),
        ]
    )
    vertices, faces = _extrude(outline, 3.0)
    found = _cylinders(vertices, faces, noise_m=0.004, seed=seed)
    assert len(found) == 1
    assert found[0].radius == pytest.approx(r, rel=0.15)
