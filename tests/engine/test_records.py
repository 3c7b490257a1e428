"""engine/records.py: what the stages write for each other reads back as it was written, and a damaged
file is OUTPUT_DAMAGED naming it (the cameras' records are tested in test_camera.py)."""

import json

import numpy as np
import pytest

from engine.errors import EngineError
from engine.records import (
    DepthSet,
    IngestPhoto,
    IngestRecord,
    IngestSet,
    MeshObject,
    RejectedPhoto,
    SetRef,
    StageSets,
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
