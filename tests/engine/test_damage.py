"""Damage only where it is damage (engine/extract/damage.py, issue 34 item 5): a stain and
a crack stay; a crack-shaped blob, relief carving the photos are unsure of, a region on an
ornament and a region the colour of its wall go, each for its reason."""

import json

import numpy as np
import pytest

from engine.core import taxonomy
from engine.extract.damage import DamageChecks, check_damage, srgb_to_lab
from engine.extract.labels import face_adjacency
from engine.extract.surface import face_areas
from engine.records import DamageCheckSummary

NX, NZ, CELL = 80, 60, 0.025  # a 2 x 1.5 m wall of 2.5 cm cells, two triangles a cell
WALL, ORNAMENT = taxonomy.ELEMENT_BY_KEY["wall"].id, taxonomy.ELEMENT_BY_KEY["ornament"].id
CRACK, SPALLING, WEATHERING = (taxonomy.DAMAGE_BY_KEY[k].id for k in ("crack", "spalling", "weathering"))


def cell_faces(i0: int, i1: int, j0: int, j1: int) -> np.ndarray:
    """Both triangles of the cells i0 <= i < i1 (along x), j0 <= j < j1 (along z)."""
    i, j = np.meshgrid(np.arange(i0, i1), np.arange(j0, j1), indexing="ij")
    cells = (i * NZ + j).ravel()
    return np.concatenate([cells, cells + NX * NZ])


@pytest.fixture(scope="module")
def wall():
    rng = np.random.default_rng(0)
    xs, zs = np.arange(NX + 1) * CELL, np.arange(NZ + 1) * CELL
    gx, gz = np.meshgrid(xs, zs, indexing="ij")
    gy = np.zeros_like(gx)
    # relief carving: bosses 6 cm high over a 30 x 30 cm panel (cells 50-62, 35-47)
    panel = (gx >= 50 * CELL) & (gx <= 62 * CELL) & (gz >= 35 * CELL) & (gz <= 47 * CELL)
    gy[panel] = -0.06 * np.abs(np.sin(gx[panel] * 40) * np.sin(gz[panel] * 40))
    vertices = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], 1)
    index = np.arange(gx.size).reshape(gx.shape)
    a, b, c, d = index[:-1, :-1].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel(), index[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    rgb = np.clip(np.array([0.62, 0.58, 0.52]) + rng.normal(0, 0.01, (len(faces), 3)), 0, 1)
    element = np.full(len(faces), WALL, np.uint8)
    damage = np.zeros(len(faces), np.uint8)
    probability = np.zeros(len(faces))
    regions = {
        "stain": (cell_faces(5, 13, 5, 13), WEATHERING, 0.6, [0.35, 0.42, 0.30]),  # green-brown: moss
        "crack": (cell_faces(20, 21, 5, 30), CRACK, 0.6, [0.25, 0.24, 0.22]),  # one cell wide, 25 long
        "blob": (cell_faces(30, 36, 5, 11), CRACK, 0.6, [0.25, 0.24, 0.22]),  # dark, but no line
        "carving": (cell_faces(52, 61, 37, 46), SPALLING, 0.6, [0.50, 0.46, 0.40]),  # its shadows
        "ornament": (cell_faces(5, 13, 40, 48), SPALLING, 0.6, [0.45, 0.40, 0.35]),
        "same colour": (cell_faces(30, 38, 40, 48), SPALLING, 0.6, None),
    }
    for where, kind, p, colour in regions.values():
        damage[where], probability[where] = kind, p
        if colour is not None:
            rgb[where] = colour
    element[regions["ornament"][0]] = ORNAMENT
    return vertices, faces, rgb, element, damage, probability, regions


def checked(wall, probability=None):
    vertices, faces, rgb, element, damage, p, _ = wall
    return check_damage(
        vertices,
        faces,
        face_adjacency(faces),
        face_areas(vertices, faces),
        damage,
        p if probability is None else probability,
        rgb,
        element,
        DamageChecks(),
    )


def test_each_damage_region_stays_or_goes_for_its_reason(wall):
    regions = wall[-1]
    result, records = checked(wall)
    assert len(records) == len(regions)
    by_faces = {r.faces: r for r in records}
    expected = {
        "stain": None,
        "crack": None,
        "blob": "not a line",
        "carving": "carving or relief, the photos not sure",
        "ornament": "carving or relief, the photos not sure",
        "same colour": "its colour is its surroundings'",
    }
    for name, (where, kind, _, _) in regions.items():
        record = next(
            r
            for r in records
            if r.faces == len(where) and r.damage_class == taxonomy.DAMAGES[kind].key and r.reason == expected[name]
        )
        assert record.kept == (expected[name] is None), (name, record)
        assert (result[where] == (kind if record.kept else 0)).all(), name
    assert by_faces[len(regions["crack"][0])].thinness < 0.1
    carving = next(r for r in records if r.damage_class == "spalling" and r.relief > 0.03)
    assert carving.faces == len(regions["carving"][0])
    summary = DamageCheckSummary(tuple(records))
    assert (
        summary.regions == 6
        and summary.kept == 2
        and summary.gone
        == {
            "not a line": 1,
            "carving or relief, the photos not sure": 2,
            "its colour is its surroundings'": 1,
        }
    )
    # mesh.json carries it as it was written; the kept regions have no reason in the JSON
    data = json.loads(json.dumps(summary.to_json(), allow_nan=False))
    assert DamageCheckSummary.from_json(data) == summary
    assert [("reason" in r) for r in data["per_region"]] == [not r.kept for r in records]
    assert data["per_region"][0]["class"] == records[0].damage_class


def test_sure_photos_keep_damage_on_carving(wall):
    regions = wall[-1]
    probability = wall[5].copy()
    probability[regions["carving"][0]] = 0.9
    result, _ = checked(wall, probability)
    assert (result[regions["carving"][0]] == SPALLING).all()
    assert (result[regions["blob"][0]] == 0).all()  # a blob is no crack however sure


def test_lab_of_known_colours():
    lab = srgb_to_lab(np.array([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, 0.5, 0.5]]))
    assert np.allclose(lab[0], [100, 0, 0], atol=0.1) and np.allclose(lab[1], [0, 0, 0], atol=0.1)
    assert np.allclose(lab[2], [53.24, 80.09, 67.20], atol=0.2)  # sRGB red
    assert lab[3, 0] == pytest.approx(53.39, abs=0.1) and np.allclose(lab[3, 1:], 0, atol=0.05)
