"""The labelling over the mesh (issue 34): the graph cut against exhaustive search, the
border prices, the ground plane, the surface's cues on a portal of known labels, and
labels and objects that come out whole even where the photos are confidently wrong."""

import itertools
import json
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh

from engine import corrections
from engine.bench.labels import element_table, true_elements
from engine.core import protocol
from engine.errors import EngineError
from engine.extract import ground
from engine.extract.cues import apply_cues, surface_cues
from engine.extract.graphcut import alpha_expansion, energy
from engine.extract.labels import border_prices, face_adjacency, label_faces
from engine.extract.split import split_objects
from engine.extract.surface import face_areas, face_normals
from tests.engine.conftest import INGEST, run_engine
from tests.photos import make_photos
from tests.portal_scene import CAMERAS, ID, UP, portal

NO_DAMAGE = np.array([1.0, 0.0, 0.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def scene():
    vertices, faces, truth = portal()
    return vertices, faces, truth, face_areas(vertices, faces), surface_cues(vertices, faces, UP, CAMERAS)


def _label(p, vertices, faces):
    return label_faces(
        p,
        np.tile(NO_DAMAGE, (len(faces), 1)),
        vertices,
        faces,
        smoothing=4,
        min_island_share=0.0005,
        damage_threshold=0.5,
        min_damage_share=0.0002,
    )


def _share(areas, mask, of):
    return float(areas[mask & of].sum() / areas[of].sum())


@pytest.mark.parametrize("labels", [2, 3])
def test_alpha_expansion_finds_the_minimum_two_labels_exactly_three_within_twice(labels):
    rng = np.random.default_rng(labels)
    for _ in range(40):
        n = 7
        pairs = np.array([(i, j) for i in range(n) for j in range(i + 1, n) if rng.random() < 0.4] or [(0, 1)])
        weights = 1.5 * rng.random(len(pairs))
        unary = 2.0 * rng.random((n, labels))
        found = energy(unary, pairs, weights, alpha_expansion(unary, pairs, weights, candidates=np.arange(labels)))
        best = min(energy(unary, pairs, weights, np.array(c)) for c in itertools.product(range(labels), repeat=n))
        assert found <= 2 * best + 1e-9
        if labels == 2:
            assert found == pytest.approx(best, abs=1e-9)


def test_a_border_along_a_crease_costs_a_fifth_of_one_across_a_flat_face():
    box = trimesh.creation.box()
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    prices = border_prices(v, f, face_adjacency(f))
    mean_length = (6 * np.sqrt(2) + 12) / 18  # 6 diagonals inside the sides, 12 box edges
    crease = 0.2 + 0.8 * np.exp(-((90 / 30) ** 2))
    assert sorted(set(np.round(prices, 9))) == pytest.approx([crease / mean_length, np.sqrt(2) / mean_length])


def test_the_ground_plane_is_found_under_the_portal_and_not_under_a_bracket_in_the_air(scene):
    vertices, faces, truth, areas, _ = scene
    c, n = vertices[faces].mean(1), face_normals(vertices, faces)
    plane = ground.fit_ground_plane(c, n, areas, UP)
    assert plane is not None and plane.normal @ UP > 0.999 and abs(plane.offset) < 0.01
    block = trimesh.creation.box((0.6, 0.6, 0.6))
    block.apply_translation((0, 0, 1.5))
    v, f = np.asarray(block.vertices), np.asarray(block.faces)
    assert ground.fit_ground_plane(v[f].mean(1), face_normals(v, f), face_areas(v, f), UP) is None


def test_a_sheet_the_field_filled_under_the_paving_does_not_veto_its_ground_plane(scene):
    """Herz-Jesus-P8: the field's depth filled holes under the paving with a wavy sheet a few bands
    down (4 % of the area, all of it inferred); counted as standing below the plane, it vetoed it."""
    vertices, faces, truth, areas, _ = scene
    sheet = trimesh.creation.box((1.2, 1.2, 0.002))
    sheet.apply_translation((0, 0, -0.25))
    sv, sf = np.asarray(sheet.vertices), np.asarray(sheet.faces)
    v = np.concatenate([vertices, sv])
    f = np.concatenate([faces, sf + len(vertices)])
    c, n, a = v[f].mean(1), face_normals(v, f), face_areas(v, f)
    under = np.arange(len(f)) >= len(faces)
    assert a[under].sum() > 0.04 * a.sum()
    assert ground.fit_ground_plane(c, n, a, UP) is None  # the sheet counts: vetoed
    plane = ground.fit_ground_plane(c, n, a, UP, inferred=under)
    assert plane is not None and plane.normal @ UP > 0.999 and abs(plane.offset) < 0.01
    # what the photos measured below still vetoes it
    assert ground.fit_ground_plane(c, n, a, UP, inferred=np.zeros(len(f), bool)) is None


def test_each_cue_lies_on_its_element(scene):
    vertices, faces, truth, areas, cues = scene
    expected = {"ground": "ground", "wall": "wall", "recess": "opening", "column": "column"}
    for cue, key in expected.items():
        on = cues.values[cue] > 0.5
        assert _share(areas, truth == ID[key], on) == pytest.approx(1.0, abs=0.005), cue
        if cue != "ground":  # and covers nearly all of it (the wall but its jambs and lintel)
            assert _share(areas, on, truth == ID[key]) > (0.85 if cue == "wall" else 0.95), cue
    paving = cues.values["ground"] > 0.5
    steps = cues.values["steps"] > 0.5
    assert _share(areas, paving, truth == ID["ground"]) > 0.75  # the rest: steps, the door's sill
    assert _share(areas, truth == ID["ground"], steps) > 0.7  # treads and risers (and the wall's foot)
    assert _share(areas, paving | steps, truth == ID["ground"]) > 0.88  # not: some risers, the sill
    assert len(cues.cylinders) == 1
    assert cues.cylinders[0].radius / cues.span == pytest.approx(0.2 / 3.5, rel=0.05)
    assert np.linalg.norm(cues.cylinders[0].centre - [1.2, -1.2]) < 0.02  # (x, y) in the (up x X, up x (up x X)) frame


def test_the_shape_alone_labels_the_portal_and_decides_where_the_photos_are_unsure(scene):
    vertices, faces, truth, areas, cues = scene
    alone = _label(apply_cues(np.full((len(faces), 12), 1 / 12), cues), vertices, faces)
    assert _share(areas, alone.element == truth, np.ones(len(faces), bool)) > 0.97
    # photos sure it is all wall: the ground plane and the steps still win (a certainty) ...
    sure = np.zeros((len(faces), 12))
    sure[:, ID["wall"]], sure[:, ID["ornament"]] = 0.9, 0.1
    both = _label(apply_cues(sure, cues), vertices, faces)
    assert _share(areas, both.element == ID["ground"], truth == ID["ground"]) > 0.85
    # ... the column and the door's recess only make their class likelier: sure photos keep them
    for key in ("column", "opening"):
        assert _share(areas, both.element == ID["wall"], truth == ID[key]) > 0.99, key
    # photos unsure between wall, ornament, opening and column: the shape decides
    unsure = np.full((len(faces), 12), 0.02)
    unsure[:, ID["wall"]], unsure[:, ID["ornament"]] = 0.35, 0.25
    unsure[:, ID["opening"]], unsure[:, ID["column"]] = 0.1, 0.1
    both = _label(apply_cues(unsure / unsure.sum(1, keepdims=True), cues), vertices, faces)
    for key in ("column", "opening", "ground"):
        assert _share(areas, both.element == ID[key], truth == ID[key]) > 0.9, key
    photos_only = _label(sure, vertices, faces)
    assert (photos_only.element == ID["wall"]).all()  # without the cues, all wall: the cues did it


def test_every_element_is_one_object_of_its_label(scene):
    vertices, faces, truth, areas, cues = scene
    labels = _label(apply_cues(np.full((len(faces), 12), 1 / 12), cues), vertices, faces)
    objects = split_objects(labels.element, labels.damage, face_adjacency(faces), areas, groups=cues.groups())
    mesh_truth = SimpleNamespace(element=truth, faces=faces)
    table = element_table(
        objects, np.arange(len(faces)), areas, mesh_truth, true_elements(mesh_truth), 0.002 * areas.sum()
    )
    # paving and steps, the door's sill, the wall, the door, the column
    assert table["counts"] == {"matched": 5}, table["elements"]
    big = sorted(o.label for o in objects if o.area > 0.002 * areas.sum())
    assert big == ["column", "ground", "ground", "opening", "wall"]


def test_pieces_of_paving_on_one_plane_are_one_object_and_doors_stay_apart():
    element = np.array([1, 1, 7, 7])  # two paving pieces, two doors, none adjacent
    groups = {"ground": np.array([0, 0, -1, -1]), "wall": np.array([-1, -1, 0, 0]), "column": np.full(4, -1)}
    objects = split_objects(element, np.zeros(4, np.uint8), np.zeros((0, 2), np.int64), np.ones(4), groups=groups)
    assert [(o.name, list(o.faces)) for o in objects] == [
        ("ground_01", [0, 1]),
        ("opening_01", [2]),
        ("opening_02", [3]),
    ]
    alone = split_objects(element, np.zeros(4, np.uint8), np.zeros((0, 2), np.int64), np.ones(4))
    assert [o.name for o in alone] == ["ground_01", "ground_02", "opening_01", "opening_02"]


def test_cues_weigh_nothing_at_weight_zero_and_keep_probabilities_normalised(scene):
    _, faces, _, _, cues = scene
    p = np.random.default_rng(0).dirichlet(np.ones(12), len(faces))
    assert apply_cues(p, cues, 0.0) is p
    mixed = apply_cues(p, cues)
    assert np.allclose(mixed.sum(1), 1.0) and (mixed >= 0).all()


def test_a_correction_relabels_the_faces_it_was_made_on_and_the_later_one_wins(scene, tmp_path):
    vertices, faces, truth, _, _ = scene
    column = np.flatnonzero(truth == ID["column"])
    centroids = vertices[faces[column]].mean(1)
    entries = [
        {"set": "s", "label": "stele", "centroids": centroids.tolist()},
        {"set": "s", "label": "ornament", "centroids": centroids[:10].tolist()},
        {"set": "other", "label": "roof", "centroids": centroids.tolist()},
        {"set": "s", "label": "roof", "centroids": [[50.0, 50.0, 50.0]]},
    ]  # nowhere near a face
    element, changed = corrections.apply(entries, "s", vertices, faces, truth.copy(), radius=0.05)
    assert changed == len(column)
    assert (element[column[:10]] == ID["ornament"]).all() and (element[column[10:]] == ID["stele"]).all()
    assert (element[truth != ID["column"]] == truth[truth != ID["column"]]).all()


@pytest.mark.parametrize(
    "text, message",
    [
        ("{not json", "is not JSON"),
        ('{"corrections": {}}', 'has no list "corrections"'),
        ('{"corrections": [{"set": "s", "object": "wall_01"}]}', 'needs "set", "object" and "label" names'),
        ('{"corrections": [{"set": "s", "object": "wall_01", "label": "pagoda"}]}', "unknown element label 'pagoda'"),
        (
            '{"corrections": [{"set": "s", "object": "wall_01", "label": "wall", "points": [[1, 2]]}]}',
            "must be a list of \\[x, y, z\\]",
        ),
    ],
)
def test_a_bad_corrections_file_is_refused_naming_it(tmp_path, text, message):
    path = tmp_path / "fix.json"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(EngineError, match=message) as refused:
        corrections.read_request(path)
    assert refused.value.code == "CORRECTIONS_INVALID" and str(path) in refused.value.message


def test_corrections_before_any_surface_are_refused_by_the_cli_and_nothing_is_recorded(tmp_path):
    photos = tmp_path / "photos"
    make_photos(photos, 3)
    job = tmp_path / "job"
    assert run_engine("run", "--job", str(job), "--photos", f"site={photos}", *INGEST[1:]).returncode == 0
    request = tmp_path / "fix.json"
    request.write_text(
        json.dumps({"request": "r1", "corrections": [{"set": "site", "object": "wall_01", "label": "column"}]}),
        encoding="utf-8",
    )
    run = run_engine("run", "--job", str(job), "--corrections", str(request), "--until", "ingest")
    assert run.returncode == protocol.EXIT_FAILED and run.error.code == "CORRECTIONS_INVALID"
    assert run.error.message == "correction 1: photo set 'site' has no labelled surface in this job yet"
    assert run.error.hint == "run the job (Start) once before correcting labels"
    assert not (job / "corrections.json").exists()
