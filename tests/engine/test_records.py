"""engine/records.py: what the stages write for each other reads back as it was written, and a damaged
file is OUTPUT_DAMAGED naming it (the cameras' records are tested in test_camera.py)."""

import dataclasses
import json

import numpy as np
import pytest

from engine.errors import EngineError
from engine.records import (
    SOURCE_FIELD,
    Adaptation,
    DepthPhoto,
    DepthSet,
    DraftRecord,
    DraftSet,
    FieldSummary,
    HeldOutScore,
    IngestJournal,
    IngestPhoto,
    IngestRecord,
    IngestSet,
    IpsaSummary,
    JournalLine,
    MeshArrays,
    MeshObject,
    MeshSummary,
    RejectedPhoto,
    SetRef,
    SetScale,
    SfmSummary,
    StageSets,
    Teaching,
    TextureObject,
    TextureSummary,
)


def photo(name: str, scale: float = 0.5) -> IngestPhoto:
    return IngestPhoto(
        f"/photos/{name}",
        name,
        "JPEG",
        8,
        4000,
        3000,
        1,
        24.0,
        None,
        "Canon",
        "EOS",
        "a" * 64,
        "b" * 64,
        f"images/east-wall/{name.replace(' ', '_')}.png",
        2000,
        1500,
        scale,
        None,
    )


def test_the_ingest_record_reads_back_what_it_wrote(tmp_path):
    record = IngestRecord(
        (
            IngestSet(
                "east-wall",
                "East wall",
                "/photos",
                (photo("a b.jpg"), photo("c.jpg", 1.0)),
                (RejectedPhoto("/photos/d.jpg", "TOO_SMALL", "100x80 px is too small"),),
            ),
        )
    )
    path = record.write(tmp_path)
    assert path.name == "ingest.json" and json.loads(path.read_text())["totals"] == {"used": 2, "rejected": 1}
    again = IngestRecord.read(tmp_path)
    assert again == record and (again.used, again.rejected) == (2, 1)
    east = again.set("east-wall")
    assert east.ref == SetRef("east-wall", "East wall")
    assert east.source_names() == {"a_b.jpg.png": "a b.jpg", "c.jpg.png": "c.jpg"}
    assert east.working_scales() == {"a_b.jpg.png": 0.5, "c.jpg.png": 1.0}
    with pytest.raises(KeyError, match="no photo set 'west'"):
        again.set("west")


def test_a_stage_manifest_names_its_sets_and_a_damaged_one_says_so(tmp_path):
    manifest = StageSets("depth", ({"id": "a", "name": "A", "maps": 3}, {"id": "b", "name": "B", "maps": 0}))
    assert manifest.write(tmp_path) == tmp_path / "depth.json"
    again = StageSets.read(tmp_path, "depth")
    assert again.refs == [SetRef("a", "A"), SetRef("b", "B")] and again.summary("b")["maps"] == 0
    (tmp_path / "mesh.json").write_text('{"schema": 1, "sets": [{"id": "a"}]}', encoding="utf-8")
    with pytest.raises(EngineError) as caught:
        StageSets.read(tmp_path, "mesh")
    assert caught.value.code == "OUTPUT_DAMAGED" and str(tmp_path / "mesh.json") in caught.value.message


def test_the_depth_record_lists_the_maps_that_were_made(tmp_path):
    (tmp_path / "depth.json").write_text(
        json.dumps(
            {
                "id": "s",
                "name": "S",
                "held_out": ["c.png"],
                "photos": [
                    {"name": "a.png", "map": "maps/a.npz", "neighbours": ["b.png"], "valid_share": 0.7},
                    {"name": "b.png", "map": None},
                ],
            }
        ),
        encoding="utf-8",
    )
    depth = DepthSet.read(tmp_path)
    assert depth.names == ["a.png"] and depth.map_paths() == [tmp_path / "maps" / "a.npz"]
    assert depth.held_out == ("c.png",) and depth.photos[0].neighbours == ("b.png",)


def test_a_mesh_object_keeps_its_faces_out_of_its_json():
    entry = MeshObject("column_01", "element", "column", 3, 1, 4, "", 1.25, 0.9, 0.1, np.array([4, 5, 6, 7]))
    data = entry.to_json()
    assert "face_index" not in data and list(data)[:3] == ["name", "kind", "label"]
    again = MeshObject.from_json(json.loads(json.dumps(data)), np.array([4, 5, 6, 7], np.int32))
    assert again == entry and again.face_index.dtype == np.int64


def test_the_depth_record_reads_back_what_the_stage_wrote(tmp_path):
    made = DepthPhoto("a.png", "maps/a.npz", ("b.png",), 0.81, 0.9, 0.75, (384, 256), 2.1, 0.8, 0.62)
    none = DepthPhoto("b.png", None, ("a.png",), seconds=1.5)
    record = DepthSet(tmp_path, (made, none), ("c.png",), "s", "S", 0.81, 4.2, "cpu")
    (tmp_path / "depth.json").write_text(json.dumps(record.to_json()), encoding="utf-8")
    again = DepthSet.read(tmp_path)
    assert again == record and json.loads((tmp_path / "depth.json").read_text())["maps"] == 1
    assert again.photos[1].prior_seconds is None and again.photos[0].size == (384, 256)


def test_the_sfm_field_and_texture_summaries_read_back_what_they_wrote():
    sfm = SfmSummary(
        "s", "S", 11, 12, 1, "exhaustive", 66, True, 0.46, 5.2, 4120, "metres",
        SetScale("markers", 0.012, 0.004, (3, 7), ""), {"x.png": "too few matches"}, {"map": 3.5},
    )  # fmt: skip
    assert SfmSummary.from_json(json.loads(json.dumps(sfm.to_json()))) == sfm and sfm.metres
    field = FieldSummary(
        "s", "S", ("a.png", "b.png"), ("c.png",), 28.1, 0.91, (HeldOutScore("c.png", 28.1, 0.91),), 0.5,
        "cpu", 600, 95.0, 4.0, 0, True, 25.9, 15.0, None, "proposal", 9, 9, ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0)),
    )  # fmt: skip
    again = FieldSummary.from_json(json.loads(json.dumps(field.to_json())))
    assert again == field and again.held_out == ("c.png",) and again.scores[0].psnr == 28.1
    # a field.json from before the split was recorded: its held-out photos are its evaluation views
    old = {k: v for k, v in field.to_json().items() if k != "held_out"}
    assert FieldSummary.from_json(old).held_out == ("c.png",)
    texture = TextureSummary(
        "s", "S", 9, (TextureObject("wall_01", 512, 900, 700, 0.97, {"color": "wall_01_color.png"}, 0.4, 1.2),),
        0.97, ((1.0, 0.98, 1.02),), 3.3,
    )  # fmt: skip
    assert TextureSummary.from_json(json.loads(json.dumps(texture.to_json()))) == texture


def test_a_malformed_summary_is_output_damaged_naming_its_file_and_field(tmp_path):
    StageSets("sfm", ({"id": "a", "name": "A", "registered": "many"},)).write(tmp_path)
    with pytest.raises(EngineError) as caught:
        StageSets.read(tmp_path, "sfm").parsed(SfmSummary.from_json)
    assert caught.value.code == "OUTPUT_DAMAGED" and str(tmp_path / "sfm.json") in caught.value.message


def test_the_mesh_arrays_read_back_what_they_wrote_and_a_missing_array_is_named(tmp_path):
    rng = np.random.default_rng(0)
    faces = rng.integers(0, 10, (6, 3))
    arrays = MeshArrays(
        vertices=rng.random((10, 3)).astype(np.float32).astype(np.float64),
        faces=faces,
        element=np.array([1, 1, 2, 2, 5, 5], np.uint8),
        damage=np.zeros(6, np.uint8),
        element_confidence=np.full(6, 0.9, np.float32),
        damage_probability=np.full(6, 0.1, np.float32),
        face_rgb=np.full((6, 3), 0.5, np.float32),
        measured=np.array([True, True, False, True, False, True]),
        source=np.array([0, 0, SOURCE_FIELD, 0, 2, 0], np.uint8),
        scene_from_unit=np.diag([2.0, 2.0, 2.0, 1.0]),
        object_faces=(np.array([0, 1]), np.array([2, 3, 4, 5])),
    )
    assert arrays.write(tmp_path) == tmp_path / "mesh.npz"
    again = MeshArrays.read(tmp_path)
    assert np.array_equal(again.vertices, arrays.vertices) and again.faces.dtype == np.int64
    assert [f.tolist() for f in again.object_faces] == [[0, 1], [2, 3, 4, 5]]
    assert again.measured.dtype == bool and int((again.source == SOURCE_FIELD).sum()) == 1
    with np.load(tmp_path / "mesh.npz") as archive:
        kept = {k: archive[k] for k in archive.files if k != "element_confidence"}
    np.savez(tmp_path / "mesh.npz", **kept)
    with pytest.raises(EngineError) as caught:
        MeshArrays.read(tmp_path)
    assert caught.value.code == "OUTPUT_DAMAGED" and "element_confidence" in caught.value.message


def test_the_ingest_journal_keeps_whole_lines_and_drops_a_line_cut_short(tmp_path):
    path = tmp_path / IngestJournal.FILE
    taken = JournalLine("east-wall", "a b.jpg", photo=photo("a b.jpg"))
    refused = JournalLine("east-wall", "d.jpg", rejected=RejectedPhoto("/photos/d.jpg", "UNREADABLE", "not an image"))
    with open(path, "w", encoding="utf-8") as stream:
        IngestJournal.append(stream, taken)
        IngestJournal.append(stream, refused)
        stream.write('{"set": "east-wall", "source_name": "e.jpg", "sta')  # a crash mid-line
    done = IngestJournal.read(path)
    assert done == {("east-wall", "a b.jpg"): taken, ("east-wall", "d.jpg"): refused}


def test_the_mesh_summary_reads_back_what_it_wrote_with_its_objects_faces_left_to_the_arrays():
    wall = MeshObject("wall_01", "element", "wall", 2, 1, 4, "", 1.25, 0.9, 0.1, np.array([4, 5, 6, 7]))
    summary = MeshSummary(
        "s", "S", "mvs", 192, (190, 120, 80), 40000, 30000, 15100, 3, 2, 51.2, 0.04, (wall,), 0.93, 0.07,
        {"fusion": 12.5}, 12, {"views": 1, "mean_filled_share": 0.1, "per_view": []}, None,
        Teaching(9, 150, 20.7, 0.81, 2, 0.9, 0.95, 0.88, 0.97, 5, 0.0012), None,
    )  # fmt: skip
    data = json.loads(json.dumps(summary.to_json()))
    assert "face_index" not in data["objects"][0] and data["lattice"] == [190, 120, 80]
    again = MeshSummary.from_json(data)
    assert again == summary and again.objects[0].face_index.size == 0  # the faces are mesh.npz's


def test_the_ipsa_summary_and_its_adaptation_read_back_what_they_wrote():
    summary = IpsaSummary(
        "s", "S", 12, "cpu", 0.41, 1, Adaptation(1, 40, 6.2, 0.52, 0.93), 384, 0.5,
        {"wall": 0.61, "ground": 0.2}, {"crack": 0.01},
    )  # fmt: skip
    data = json.loads(json.dumps(summary.to_json()))
    assert data["adaptation"]["steps"] == 40 and data["probabilities"] == "probs"  # the folders beside it
    assert IpsaSummary.from_json(data) == summary
    unadapted = IpsaSummary.from_json({**data, "adaptation": None})
    assert unadapted.adaptation is None and unadapted.element_share == {"wall": 0.61, "ground": 0.2}


def test_a_draft_set_keeps_each_draft_as_the_package_carries_it(tmp_path):
    column = {
        "primitive": "cylinder", "center": [0.0, 0.0, 1.2], "axis": [0.0, 0.0, 1.0], "radius": 0.21,
        "height": 2.4, "lean_deg": 0.3, "outlier_share": 0.04, "measured_share": 0.9,
        "deviation": {"rms": 0.004, "max": 0.011, "within_share": 0.96, "tolerance": 0.01},
    }  # fmt: skip
    failed = DraftRecord("wall_02", "wall", 2, {"primitive": "plane", "failed": "too few points"})
    drafted = DraftSet("s", "S", "metres", 0.01, (DraftRecord("column_01", "column", 1, column), failed), 0.8)
    data = json.loads(json.dumps(drafted.to_json()))
    assert data["drafts"][0]["object"] == "column_01" and data["drafts"][0]["radius"] == 0.21
    again = DraftSet.from_json(data)
    assert again == drafted and [d.object for d in again.fitted] == ["column_01"]
    assert again.drafts[0].rms == 0.004 and again.drafts[1].failed == "too few points"
    # a draft with neither a deviation nor a reason is damaged, named
    broken = {**data, "drafts": [{k: v for k, v in data["drafts"][0].items() if k != "deviation"}]}
    StageSets("drafts", (broken,)).write(tmp_path)
    with pytest.raises(EngineError) as caught:
        StageSets.read(tmp_path, "drafts").parsed(DraftSet.from_json)
    assert caught.value.code == "OUTPUT_DAMAGED" and "'deviation'" in caught.value.message


def test_a_stage_record_reads_back_and_an_older_or_cut_one_is_handled(tmp_path):
    from engine.records import StageOutcome, StageRecord

    outcome = StageOutcome("sfm.json", {"sets": {"east": 12}})
    record = StageRecord("sfm", "ab12", "0.1.0", "2026-12-25T05:00:00+0000", 3.5, False, {"version": 4}, outcome)
    listed = dataclasses.replace(record, files={"sfm.json": [120, "ff00"]})
    listed.write(tmp_path)
    written = json.loads((tmp_path / "record.json").read_text())
    assert written["outputs"] == {"manifest": "sfm.json", "sets": {"east": 12}} and written["files"]["sfm.json"] == [
        120,
        "ff00",
    ]
    assert StageRecord.read(tmp_path, "sfm") == listed
    assert StageRecord.read(tmp_path, "mesh") is None  # another stage's record is not this one's
    # a record written before files were listed and before outputs named their manifest
    older = {k: v for k, v in written.items() if k != "files"} | {"outputs": {"sets": {"east": 12}}}
    (tmp_path / "record.json").write_text(json.dumps(older))
    again = StageRecord.read(tmp_path, "sfm")
    assert again is not None and again.files is None and again.outputs.manifest == "record.json"
    for damaged in (
        '{"stage": "sfm"',
        '{"stage": "sfm"}',
        "[1, 2]",
        '{"stage": "sfm", "fingerprint": "a", "outputs": 3}',
    ):
        (tmp_path / "record.json").write_text(damaged)
        assert StageRecord.read(tmp_path, "sfm") is None, damaged
