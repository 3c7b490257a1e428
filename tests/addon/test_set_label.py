"""Set Label in Blender without an engine run (real bpy; a hand-made package from
tools/packages.py): what it records, its undo step, the package frame of its face
centres, and the refusals that name what to do. The run that follows it is tested in
test_import.py."""

import json
import sys

import bpy
import numpy as np
import pytest
from conftest import REPO, edit_mode

sys.path.insert(0, str(REPO / "tools"))
import packages  # noqa: E402


@pytest.fixture
def imported(addon, tmp_path):
    manifest = packages.write_package(tmp_path / "job" / "export", elements=3, damage_every=1, cameras=0, drafts=True)
    scene = bpy.context.scene
    scene.yingzao.label_corrections, scene.yingzao.label_corrections_job = "[]", ""
    addon.importer.start(scene, tmp_path / "job")
    assert not addon.importer.finish().failed
    yield manifest, scene.yingzao.imported_collection
    if bpy.context.object is not None and bpy.context.object.mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    state = bpy.context.scene.yingzao  # nothing pending, nothing imported, for the tests after these
    state.label_corrections, state.label_corrections_job, state.label_corrections_request = "[]", "", ""
    addon.importer.remove_import(addon.importer.job_key(tmp_path / "job"))


def _only(obj) -> None:
    for other in bpy.context.scene.objects:
        other.select_set(False)
    if obj is not None:
        obj.select_set(True)
    bpy.context.view_layer.objects.active = obj


def _element(root, label: str):
    return next(o for o in root.all_objects if o.get("kind") == "element" and o.get("label") == label)


def test_a_whole_object_takes_its_label_and_colour_in_one_undo_step(addon, imported, tmp_path):
    manifest, root = imported
    wall = _element(root, "wall")
    _only(wall)
    assert bpy.ops.yingzao.set_label("EXEC_DEFAULT", True, label="stele") == {"FINISHED"}
    state = bpy.context.scene.yingzao
    assert wall["label"] == "stele" and wall["label_id"] == 11
    assert tuple(wall.color) == pytest.approx(addon.importer.label_colour("element", "stele"))
    assert addon.labels.pending(state) == [{"set": "set", "object": "wall_01", "label": "stele"}]
    assert state.label_corrections_job == addon.importer.job_key(tmp_path / "job")
    assert bpy.ops.ed.undo() == {"FINISHED"}
    state = bpy.context.scene.yingzao
    wall = _element(state.imported_collection, "wall")
    assert wall["label"] == "wall" and addon.labels.pending(state) == []


def test_selected_faces_are_kept_as_centres_in_the_package_frame(addon, imported):
    manifest, root = imported
    column = _element(root, "column")
    mesh = edit_mode(column)
    world = [column.matrix_world @ f.calc_center_median() for f in mesh.faces]
    cut = float(np.median([w.z for w in world]))
    for face, centre in zip(mesh.faces, world):
        face.select = centre.z > cut
    chosen = [list(c) for c in world if c.z > cut]
    assert bpy.ops.yingzao.set_label("EXEC_DEFAULT", True, label="ornament") == {"FINISHED"}
    assert column.mode == "OBJECT" and column["label"] == "column"  # faces only: the object keeps its label
    (entry,) = addon.labels.pending(bpy.context.scene.yingzao)
    assert entry["object"] == "column_01" and entry["label"] == "ornament"
    # the import sits at the package's coordinates (no typed scale): centres in world = package frame
    assert np.allclose(entry["points"], chosen, atol=1e-5)


def test_set_label_refuses_what_it_cannot_use(addon, imported):
    manifest, root = imported
    _only(None)
    with pytest.raises(RuntimeError, match="poll"):  # no active element object: the button is off
        bpy.ops.yingzao.set_label(label="column")
    draft = next(o for o in root.all_objects if o.get("kind") == "draft")
    wall = _element(root, "wall")
    _only(wall)
    draft.select_set(True)
    with pytest.raises(
        RuntimeError,
        match=rf"{draft.name} is not an element object of a Yingzao import "
        r"\(damage regions and drafts follow their elements\)",
    ):
        bpy.ops.yingzao.set_label(label="column")
    mesh = edit_mode(wall)
    for face in mesh.faces:
        face.select = False
    with pytest.raises(RuntimeError, match="No faces are selected: select the faces to relabel in Edit Mode"):
        bpy.ops.yingzao.set_label(label="column")
    assert addon.labels.pending(bpy.context.scene.yingzao) == []


def test_start_hands_the_pending_corrections_over_and_a_recorded_request_clears_them(addon, imported, tmp_path):
    manifest, root = imported
    state = bpy.context.scene.yingzao
    _only(_element(root, "beam"))
    assert bpy.ops.yingzao.set_label("EXEC_DEFAULT", True, label="column") == {"FINISHED"}
    job = tmp_path / "job"
    command = addon.engine_client.build_command(REPO / "python", job, state)
    request = json.loads(open(command[command.index("--corrections") + 1], encoding="utf-8").read())
    assert request["request"] == state.label_corrections_request and len(request["corrections"]) == 1
    # the engine recorded it (its corrections.json carries the request id): nothing is pending any more
    (job / "corrections.json").write_text(
        json.dumps(
            {
                "schema": 1,
                "corrections": [
                    {
                        "set": "set",
                        "label": "column",
                        "object": "beam_01",
                        "request": request["request"],
                        "centroids": [],
                    }
                ],
            }
        )
    )
    assert addon.labels.settle(state, job)
    assert addon.labels.pending(state) == [] and "--corrections" not in addon.engine_client.build_command(
        REPO / "python", job, state
    )
