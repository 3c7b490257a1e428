"""The whole flow in Blender: Start on a rendered sample, every stage, the automatic
import, and the imported scene checked against the package the engine wrote; plus
re-import, refused packages, the results box's operators and a saved .blend."""

import json
import shutil
import sys
from pathlib import Path

import bpy
import numpy as np
import pytest
from bpy_extras.object_utils import world_to_camera_view
from conftest import REPO, describe, drain_until, edit_mode
from mathutils import Vector

sys.path.insert(0, str(REPO / "tools"))
import packages  # noqa: E402

# Small depth maps, a field of 150 steps and a coarse extraction: the whole flow in about 3.5 minutes.
TINY = (
    "--field.steps 150 --field.batch-rays 1024 --field.s3im-patch-height 32 --field.levels 3 "
    "--field.finest-resolution 48 --field.eval-every 6 --field.eval-scale 0.25 --field.checkpoint-every 1000 "
    "--mesh.resolution 64 --mesh.depth-scale 0.25 --mesh.max-faces 4000 --texture.texels 150000 "
    "--texture.max-size 256 --depth.max-side 200 --depth.iterations 2 --depth.fine-iterations 1 "
    "--mesh.teach-steps 4 --ipsa.adapt-crop 128"
)
STAGES = ["ingest", "sfm", "ipsa", "depth", "field", "mesh", "texture", "drafts", "export"]


def read_pixels(path: Path) -> np.ndarray:
    """A PNG decoded by Blender, independently of any material (rows bottom first)."""
    image = bpy.data.images.load(str(path), check_existing=False)
    try:
        pixels = np.empty(image.size[0] * image.size[1] * 4, np.float32)
        image.pixels.foreach_get(pixels)
        return pixels.reshape(image.size[1], image.size[0], 4)
    finally:
        bpy.data.images.remove(image)


def image_pixels(image) -> np.ndarray:
    pixels = np.empty(image.size[0] * image.size[1] * 4, np.float32)
    image.pixels.foreach_get(pixels)
    return pixels.reshape(image.size[1], image.size[0], 4)


def imported_meshes(root) -> list:
    """The scanned objects (not their restoration drafts, not the point clouds)."""
    return [o for o in root.all_objects if o.type == "MESH" and o.get("kind") in ("element", "damage")]


@pytest.fixture(scope="module")
def pipeline(addon, bracket_photos, tmp_path_factory):
    """Start on the 24-photo bracket sample, run to the end through the panel's
    operators and the drain/import ticks the timers would run; what happened."""
    addon.engine_client.shutdown()
    state = bpy.context.scene.yingzao
    state.photo_sets.clear()
    state.messages.clear()
    state.status, state.run_until, state.preset, state.device = "IDLE", "all", "draft", "cpu"
    state.scale_source = "NONE"
    state.job_dir = str(tmp_path_factory.mktemp("flow") / "job")
    state.engine_options = TINY
    assert bpy.ops.yingzao.photo_set_add(directory=str(bracket_photos), name="bracket") == {"FINISHED"}
    assert bpy.ops.yingzao.start() == {"FINISHED"}
    stages = []

    def record():
        if state.stage and (not stages or stages[-1] != state.stage):
            stages.append(state.stage)

    # Cancel in the middle of the field, as a modeler would, then Start resumes the job.
    drain_until(
        addon,
        lambda: state.stage == "field" and state.done >= 20 or state.status != "RUNNING",
        timeout=420,
        on_drain=record,
    )
    assert state.status == "RUNNING", describe(state)
    assert bpy.ops.yingzao.cancel() == {"FINISHED"}
    drain_until(addon, lambda: state.status not in ("RUNNING", "CANCELLING"), timeout=60, on_drain=record)
    cancelled = (state.status, state.status_text, addon.importer.current())
    assert bpy.ops.yingzao.start() == {"FINISHED"}
    drain_until(addon, lambda: state.status != "RUNNING", timeout=420, on_drain=record)
    assert state.status == "FINISHED", describe(state)
    warnings = [m.message for m in addon.engine_client.active_run().messages if type(m).__name__ == "WarningMessage"]
    resumed = [(m.name, m.state) for m in addon.engine_client.active_run().messages if type(m).__name__ == "Stage"]
    finished = addon.importer.finish()
    state.engine_options = ""
    return {
        "job": Path(state.job_dir),
        "stages": stages,
        "import": finished,
        "cancelled": cancelled,
        "resumed": resumed,
        "warnings": warnings,
    }


def test_start_runs_every_stage_and_imports_the_result(pipeline):
    state = bpy.context.scene.yingzao
    # cancelled during the field: nothing imported then; Start resumed from the field
    status, text, pending_import = pipeline["cancelled"]
    assert status == "CANCELLED" and text == "Cancelled during field; Start resumes from there"
    assert pending_import is None or Path(pending_import.job_dir).resolve() != pipeline["job"].resolve()  # earlier test
    assert pipeline["resumed"][:4] == [
        ("ingest", "skipped"),
        ("sfm", "skipped"),
        ("ipsa", "skipped"),
        ("depth", "skipped"),
    ]
    assert pipeline["resumed"][4:] == [(name, when) for name in STAGES[4:] for when in ("started", "finished")]
    assert any(text.startswith("bracket: resuming training at step ") for text in pipeline["warnings"])
    stages = pipeline["stages"]  # the resumed run passes the finished stages as skipped, quickly
    assert stages[:4] == STAGES[:4] and stages[-4:] == STAGES[-4:] and set(stages) == set(STAGES)
    assert pipeline["import"] is not None and not pipeline["import"].failed
    assert state.import_status == "IMPORTED"
    manifest = json.loads((pipeline["job"] / "export" / "manifest.json").read_text())
    assert len(imported_meshes(state.imported_collection)) == len(manifest["objects"]) >= 1
    assert state.imported_collection.name == "Yingzao bracket"


def test_the_panel_keeps_the_whole_log_the_device_and_the_sets_photo_count(addon, pipeline):
    state = bpy.context.scene.yingzao
    assert state.device_found == "cpu"
    (photo_set,) = state.photo_sets
    assert (photo_set.photos_used, photo_set.photos_rejected, photo_set.rejected_reasons) == (24, 0, "")
    texts = [m.text for m in state.messages]  # the resumed run's log, whole: more than the status box shows
    assert len(texts) > addon.properties.STATUS_MESSAGES and texts[0] == "Engine 0.1.0 on cpu"
    assert "ingest: already done, skipped" in texts and any(t.startswith("export: finished in") for t in texts)
    # the stage previews open from the panel (Advanced): every depth preview of the job, as images
    previews = sorted((pipeline["job"] / "depth" / "bracket" / "previews").glob("*.png"))
    assert bpy.ops.yingzao.open_previews(stage="depth") == {"FINISHED"}
    loaded = {Path(i.filepath).resolve() for i in bpy.data.images if i.filepath}
    assert previews and set(p.resolve() for p in previews) <= loaded


def test_the_import_matches_the_package(pipeline):
    state = bpy.context.scene.yingzao
    job = pipeline["job"]
    manifest = json.loads((job / "export" / "manifest.json").read_text())
    root = state.imported_collection
    assert root.name in bpy.context.scene.collection.children
    by_id = {o["yingzao_id"]: o for o in imported_meshes(root)}
    assert sorted(by_id) == sorted(e["id"] for e in manifest["objects"])
    # one child collection per label, with that label's objects; the cameras in their own
    labels = {e["label"] for e in manifest["objects"] if e["kind"] == "element"}
    children = {c.get("label") or c["yingzao_role"]: c for c in root.children}
    assert set(children) == labels | {"cameras", "drafts", "points"} | (
        {"damage"} if any(e["kind"] == "damage" for e in manifest["objects"]) else set()
    )
    for label in labels:
        assert sorted(o["yingzao_id"] for o in children[label].objects) == sorted(
            e["id"] for e in manifest["objects"] if e["label"] == label and e["kind"] == "element"
        )
    for entry in manifest["objects"]:
        obj = by_id[entry["id"]]
        for key in ("set", "kind", "label", "label_id", "instance", "parent", "faces"):
            assert obj[key] == entry[key], key
        assert obj["area"] == pytest.approx(entry["area"]) and obj["confidence"] == pytest.approx(entry["confidence"])
        assert obj["units"] == manifest["units"] == "unscaled"
        for damage, value in entry.get("damage", {}).items():
            assert obj[f"damage_{damage}_share"] == pytest.approx(value["share"])
        assert len(obj.data.polygons) == entry["faces"]
        world = np.array([obj.matrix_world @ v.co for v in obj.data.vertices])
        assert world.min(0) == pytest.approx(entry["bbox_min"], abs=1e-4)
        assert world.max(0) == pytest.approx(entry["bbox_max"], abs=1e-4)
        assert obj.data.uv_layers.active is not None
        # the material's image is the baked texture, pixel for pixel
        material = obj.active_material
        (node,) = [n for n in material.node_tree.nodes if n.type == "TEX_IMAGE" and n.label == "Baked colour"]
        bsdf = next(n for n in material.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
        assert bsdf.inputs["Base Color"].links[0].from_node == node
        baked = job / "texture" / entry["set"] / f"{entry['name']}_color.png"
        expected = read_pixels(baked)
        assert Path(bpy.path.abspath(node.image.filepath)).is_file()
        got = image_pixels(node.image)
        assert got.shape == expected.shape and np.abs(got - expected).max() < 1e-6
        assert got[..., :3].std() > 0.02  # a real texture, not a flat fill
    # the cameras: the photo's projection is Blender's
    cameras = [o for o in root.all_objects if o.type == "CAMERA"]
    assert sorted(c["photo"] for c in cameras) == sorted(c["name"] for c in manifest["cameras"])
    scene = bpy.context.scene
    point = np.array(next(iter(by_id.values()))["centroid"])
    for entry in manifest["cameras"][:5]:
        camera = next(c for c in cameras if c["photo"] == entry["name"])
        scene.render.resolution_x, scene.render.resolution_y = entry["width"], entry["height"]
        scene.render.resolution_percentage = 100
        camera_point = np.array(entry["cam_from_world"]) @ [*point, 1.0]
        pixel = np.array(entry["K"]) @ camera_point[:3]
        u, v = pixel[0] / pixel[2], pixel[1] / pixel[2]
        ndc = world_to_camera_view(scene, camera, Vector(point))
        assert ndc.x * entry["width"] == pytest.approx(u, abs=0.05)
        assert (1 - ndc.y) * entry["height"] == pytest.approx(v, abs=0.05)  # Blender's y is up


def test_auto_import_off_leaves_the_scene_alone(addon, pipeline):
    state = bpy.context.scene.yingzao
    prefs = addon.extension.preferences()
    before = addon.importer.current()
    prefs.auto_import = False
    try:
        state.job_dir = str(pipeline["job"])
        state.engine_options = TINY
        assert bpy.ops.yingzao.start() == {"FINISHED"}
        drain_until(addon, lambda: state.status != "RUNNING", timeout=120)
        assert state.status == "FINISHED", describe(state)
        texts = [m.text for m in state.messages]
        assert "export: already done, skipped" in texts
        assert addon.importer.current() is before  # no new import began
    finally:
        prefs.auto_import = True
        state.engine_options = ""


def _counts(key: str) -> dict:
    pools = {
        "objects": bpy.data.objects,
        "meshes": bpy.data.meshes,
        "materials": bpy.data.materials,
        "images": bpy.data.images,
        "collections": bpy.data.collections,
        "cameras": bpy.data.cameras,
    }
    return {name: sum(1 for d in pool if d.get("yingzao_job") == key) for name, pool in pools.items()}


def test_reimport_leaves_one_copy(addon, pipeline):
    state = bpy.context.scene.yingzao
    state.job_dir_used = str(pipeline["job"])
    key = addon.importer.job_key(pipeline["job"])
    first = _counts(key)
    # three maps per scanned object's material (the drafts' meshes have none), a photo per camera
    assert first["objects"] > 0 and 3 * first["materials"] < 3 * first["meshes"]
    assert first["images"] == 3 * first["materials"] + first["cameras"] and first["cameras"] > 0
    assert bpy.ops.yingzao.import_result() == {"FINISHED"}
    assert not addon.importer.finish().failed
    assert _counts(key) == first
    roots = [c for c in bpy.data.collections if c.get("yingzao_job") == key and c["yingzao_role"] == "root"]
    assert len(roots) == 1 and roots[0].name == "Yingzao bracket"


def _select_faces(obj, which) -> int:
    """Edit Mode on ``obj`` with the faces ``which(centre)`` selected (world centres); how many."""
    import bmesh

    mesh = edit_mode(obj)
    for face in mesh.faces:
        face.select = bool(which(obj.matrix_world @ face.calc_center_median()))
    bmesh.update_edit_mesh(obj.data)
    return sum(f.select for f in mesh.faces)


def _elements(manifest: dict) -> list[dict]:
    return [e for e in manifest["objects"] if e["kind"] == "element"]


def test_set_label_on_an_object_and_a_face_group_survives_start_reimport_and_undo(addon, pipeline):
    state = bpy.context.scene.yingzao
    job = pipeline["job"]
    before = json.loads((job / "export" / "manifest.json").read_text())
    root = state.imported_collection
    scanned = sorted((o for o in root.all_objects if o.get("kind") == "element"), key=lambda o: -o["area"])
    whole = next(o for o in scanned if o["label"] in ("beam", "bracket_set", "ground"))
    part = next(o for o in scanned if o is not whole and o["label"] != whole["label"])
    whole_entry = next(e for e in before["objects"] if e["id"] == whole["yingzao_id"])
    # a whole object (Object Mode), one undo step
    for other in bpy.context.scene.objects:
        other.select_set(False)
    whole.select_set(True)
    bpy.context.view_layer.objects.active = whole
    assert bpy.ops.yingzao.set_label("EXEC_DEFAULT", True, label="column") == {"FINISHED"}
    assert whole["label"] == "column" and len(addon.labels.pending(state)) == 1
    # the upper half of another object's faces (Edit Mode)
    heights = np.array([(part.matrix_world @ v.co).z for v in part.data.vertices])
    middle = float(np.median(heights))
    selected = _select_faces(part, lambda centre: centre.z > middle)
    assert selected > 0
    assert bpy.ops.yingzao.set_label("EXEC_DEFAULT", True, label="ornament") == {"FINISHED"}
    assert part.mode == "OBJECT" and part["label"] != "ornament"  # a face group: the object keeps its label
    corrections = addon.labels.pending(bpy.context.scene.yingzao)
    assert [c["label"] for c in corrections] == ["column", "ornament"] and len(corrections[1]["points"]) == selected
    assert "points" not in corrections[0] and corrections[0]["object"] == whole_entry["name"]
    assert bpy.ops.ed.undo() == {"FINISHED"}  # the face group's step
    assert [c["label"] for c in addon.labels.pending(bpy.context.scene.yingzao)] == ["column"]
    assert bpy.ops.ed.redo() == {"FINISHED"}
    state = bpy.context.scene.yingzao
    assert len(addon.labels.pending(state)) == 2
    # Start: the engine records them, labels again, re-splits, re-drafts, reports; the import follows
    command = addon.engine_client.build_command(REPO / "python", job, state)
    request = Path(command[command.index("--corrections") + 1])
    assert json.loads(request.read_text())["corrections"] == addon.labels.pending(state)
    state.job_dir = str(job)
    state.engine_options = TINY
    try:
        assert bpy.ops.yingzao.start() == {"FINISHED"}
        drain_until(addon, lambda: state.status != "RUNNING", timeout=300)
        assert state.status == "FINISHED", describe(state)
        finished = addon.importer.finish()
        assert finished is not None and not finished.failed
    finally:
        state.engine_options = ""
    assert addon.labels.pending(state) == [] and state.label_corrections_request == ""  # the job holds them
    recorded = json.loads((job / "corrections.json").read_text())["corrections"]
    assert [c["label"] for c in recorded] == ["column", "ornament"]
    after = json.loads((job / "export" / "manifest.json").read_text())
    near = min(
        (e for e in _elements(after) if e["label"] == "column"),
        key=lambda e: np.linalg.norm(np.subtract(e["centroid"], whole_entry["centroid"])),
    )
    # the relabelled object is a column object whole; where it touches a column it joins it (the
    # ground or a bracket set the column stands on or carries), never more than the two together
    columns_before = sum(e["area"] for e in _elements(before) if e["label"] == "column")
    assert whole_entry["area"] * 0.95 <= near["area"] <= (whole_entry["area"] + columns_before) * 1.05, (
        near["area"],
        whole_entry["area"],
        columns_before,
    )
    assert near["draft"]["primitive"] == "cylinder"  # the draft follows the label
    ornaments = [e for e in _elements(after) if e["label"] == "ornament" and e["centroid"][2] > middle]
    assert ornaments, [(e["label"], e["centroid"]) for e in _elements(after)]
    report = json.loads((job / "export" / "report.json").read_text())
    assert any(r["object"] == near["id"] and r["primitive"] == "cylinder" for r in report["drafts"])
    # a re-import keeps them: they are the job's now
    assert bpy.ops.yingzao.import_result() == {"FINISHED"}
    assert not addon.importer.finish().failed
    labels_now = {
        o["yingzao_id"]: o["label"] for o in state.imported_collection.all_objects if o.get("kind") == "element"
    }
    assert labels_now[near["id"]] == "column"


def test_a_package_pointing_outside_or_missing_a_texture_is_refused_and_the_scene_kept(addon, pipeline, tmp_path):
    state = bpy.context.scene.yingzao
    job = tmp_path / "bad"
    shutil.copytree(pipeline["job"] / "export", job / "export")
    manifest_path = job / "export" / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    name = manifest["objects"][0]["name"]
    objects_before = len(bpy.data.objects)

    manifest["objects"][0]["glb"] = "../../secret.glb"
    manifest_path.write_text(json.dumps(manifest))
    addon.importer.start(bpy.context.scene, job)
    assert addon.importer.finish().failed == (
        f"{manifest_path}: object {name!r} glb '../../secret.glb' points "
        "outside the package; a result package only refers to files inside "
        "its own folder"
    )
    assert state.import_status == "FAILED" and state.import_message.startswith(str(manifest_path))

    manifest["objects"][0]["glb"] = f"objects/{manifest['objects'][0]['id']}.glb"
    manifest_path.write_text(json.dumps(manifest))
    texture = manifest["objects"][-1]["textures"]["color"]
    (job / "export" / texture).unlink()
    addon.importer.start(bpy.context.scene, job)
    last = manifest["objects"][-1]["name"]
    assert addon.importer.finish().failed == (
        f"{manifest_path}: object {last!r} texture color {texture!r} is missing; export the job again"
    )
    # nothing of the failed imports is left; the earlier import is untouched
    assert len(bpy.data.objects) == objects_before
    assert _counts(addon.importer.job_key(job))["objects"] == 0
    assert state.imported_collection is not None
    assert state.imported_collection.name in bpy.context.scene.collection.children


def test_the_import_is_built_off_scene_in_small_steps(addon, tmp_path):
    manifest = packages.write_package(tmp_path / "job" / "export", elements=6, damage_every=2, cameras=3)
    scene = bpy.context.scene
    job = addon.importer.start(scene, tmp_path / "job")
    ticks = 0
    while not addon.importer.step(budget_s=0.0):
        ticks += 1
        if job.done < job.total:  # still building: nothing of it is in the scene yet
            assert addon.importer.imported_root(addon.importer.job_key(tmp_path / "job"), scene) is None
    assert not job.failed and job.done == job.total == len(manifest["objects"]) + 1
    assert ticks >= 5 * len(manifest["objects"])  # read, vertices, loops, faces, uvs: each its own tick
    assert addon.importer.imported_root(addon.importer.job_key(tmp_path / "job"), scene) is not None


def test_results_box_rows_selection_damage_toggle_and_colour_by_label(addon, tmp_path):
    manifest = packages.write_package(tmp_path / "job" / "export", elements=6, damage_every=2, cameras=2)
    scene = bpy.context.scene
    state = scene.yingzao
    state.job_dir_used = str(tmp_path / "job")
    assert bpy.ops.yingzao.import_result() == {"FINISHED"}
    assert not addon.importer.finish().failed
    rows = [(r.kind, r.key, r.count) for r in state.results]
    assert rows == [("element", "wall", 2), ("element", "column", 2), ("element", "beam", 2), ("damage", "crack", 3)]
    cracks = [e for e in manifest["objects"] if e["kind"] == "damage"]
    crack_row = state.results[3]
    assert crack_row.area == pytest.approx(sum(e["area"] for e in cracks), rel=1e-6)
    elements = sum(e["area"] for e in manifest["objects"] if e["kind"] == "element")
    assert crack_row.share == pytest.approx(crack_row.area / elements, rel=1e-6)

    assert bpy.ops.yingzao.select_result(index=1) == {"FINISHED"}
    assert sorted(o["yingzao_id"] for o in bpy.context.selected_objects) == ["set-column_01", "set-column_02"]
    assert bpy.ops.yingzao.select_result(index=3) == {"FINISHED"}
    assert sorted(o["yingzao_id"] for o in bpy.context.selected_objects) == sorted(e["id"] for e in cracks)

    (damage,) = [c for c in state.imported_collection.children if c["yingzao_role"] == "damage"]
    state.show_damage = False
    assert damage.hide_viewport and damage.hide_render
    assert bpy.ops.yingzao.select_result(index=3) == {"FINISHED"}
    assert not bpy.context.selected_objects  # hidden objects are not selected
    state.show_damage = True
    assert not damage.hide_viewport

    state.color_by_label = True
    assert scene.display.shading.color_type == "OBJECT"
    column = next(o for o in state.imported_collection.all_objects if o.get("label") == "column")
    assert tuple(column.color) == pytest.approx(addon.importer.srgb_to_linear((200, 40, 40)))
    state.color_by_label = False
    assert scene.display.shading.color_type == "TEXTURE"
    # the cameras look where the manifest says: the principal point is off-centre by (10, -10) px
    camera = next(
        o
        for o in state.imported_collection.all_objects
        if o.type == "CAMERA" and o["photo"] == manifest["cameras"][0]["name"]
    )
    assert camera.data.lens == pytest.approx(350.0 * 36.0 / 400.0)
    assert camera.data.shift_x == pytest.approx(-10 / 400) and camera.data.shift_y == pytest.approx(-10 / 400)


def test_the_import_is_one_undo_step(addon, tmp_path):
    manifest = packages.write_package(tmp_path / "job" / "export", elements=4, damage_every=2, cameras=2)
    key = addon.importer.job_key(tmp_path / "job")
    assert bpy.ops.ed.undo_push(message="before the import") == {"FINISHED"}
    before = set(bpy.data.objects.keys())
    addon.importer.start(bpy.context.scene, tmp_path / "job")
    assert not addon.importer.finish().failed
    imported = _counts(key)
    assert imported["objects"] == len(manifest["objects"]) + 2
    assert bpy.ops.ed.undo() == {"FINISHED"}  # one step back: the whole import, not one object of it
    assert _counts(key) == {name: 0 for name in imported} and set(bpy.data.objects.keys()) == before
    assert bpy.ops.ed.redo() == {"FINISHED"}
    assert _counts(key) == imported


def test_a_saved_blend_keeps_the_import(addon, tmp_path):
    packages.write_package(tmp_path / "job" / "export", elements=3, damage_every=3, cameras=2)
    scene = bpy.context.scene
    prefs = addon.extension.preferences()
    prefs.pack_textures = True
    try:
        scene.yingzao.job_dir_used = str(tmp_path / "job")
        assert bpy.ops.yingzao.import_result() == {"FINISHED"}
        assert not addon.importer.finish().failed
    finally:
        prefs.pack_textures = False
    root_name = scene.yingzao.imported_collection.name
    expected = {
        o.name: (o["area"], o["label"], len(o.data.polygons))
        for o in scene.yingzao.imported_collection.all_objects
        if o.type == "MESH"
    }
    colour = next(o for o in scene.yingzao.imported_collection.all_objects if o.type == "MESH").active_material
    pixels = image_pixels(colour.node_tree.nodes["Baked colour"].image)
    blend = tmp_path / "saved.blend"
    assert bpy.ops.wm.save_as_mainfile(filepath=str(blend)) == {"FINISHED"}
    shutil.rmtree(tmp_path / "job")  # packed: the .blend needs nothing else
    assert bpy.ops.wm.open_mainfile(filepath=str(blend)) == {"FINISHED"}
    scene = bpy.context.scene
    assert scene.yingzao.imported_collection.name == root_name
    got = {
        o.name: (o["area"], o["label"], len(o.data.polygons))
        for o in scene.yingzao.imported_collection.all_objects
        if o.type == "MESH"
    }
    assert got == expected
    obj = next(o for o in scene.yingzao.imported_collection.all_objects if o.type == "MESH")
    image = obj.active_material.node_tree.nodes["Baked colour"].image
    assert image.packed_file is not None
    assert np.abs(image_pixels(image) - pixels).max() < 1e-6
    assert [r.kind for r in scene.yingzao.results].count("damage") == 1


def _png_size(path: Path) -> tuple[int, int]:
    import struct

    with open(path, "rb") as stream:
        header = stream.read(24)
    return struct.unpack(">II", header[16:24])


@pytest.fixture
def new_blend():
    """An empty .blend for the test, and an empty one again after it (its objects' names stay
    out of the tests that follow)."""
    assert bpy.ops.wm.read_homefile(use_empty=True) == {"FINISHED"}
    yield bpy.context.scene
    bpy.ops.wm.read_homefile(use_empty=True)


def test_blenders_own_gltf_importer_opens_the_sets_one_file_textured(addon, pipeline, new_blend, tmp_path):
    manifest = json.loads((pipeline["job"] / "export" / "manifest.json").read_text())
    (set_entry,) = manifest["sets"]
    alone = tmp_path / "alone.glb"  # one file, nothing beside it
    shutil.copyfile(pipeline["job"] / "export" / set_entry["exchange"]["glb"], alone)
    assert bpy.ops.import_scene.gltf(filepath=str(alone)) == {"FINISHED"}
    meshes = {o.name: o for o in bpy.context.scene.objects if o.type == "MESH"}
    entries = {e["id"]: e for e in manifest["objects"]}
    assert sorted(meshes) == sorted(entries)
    for name, obj in meshes.items():
        assert obj["label"] == entries[name]["label"] and obj["area"] == pytest.approx(entries[name]["area"])
        assert len(obj.data.polygons) == entries[name]["faces"]
        (texture,) = [n for n in obj.active_material.node_tree.nodes if n.type == "TEX_IMAGE"]
        assert texture.image.packed_file is not None  # carried inside the .glb
        colour = pipeline["job"] / "export" / entries[name]["textures"]["color"]
        assert tuple(texture.image.size) == _png_size(colour)


def test_file_import_opens_a_package_copied_anywhere_in_a_new_blend(addon, pipeline, new_blend, tmp_path):
    copied = tmp_path / "from a colleague" / "bracket package"
    shutil.copytree(pipeline["job"] / "export", copied)
    manifest = json.loads((copied / "manifest.json").read_text())
    assert any(f is addon.operators.menu_import for f in bpy.types.TOPBAR_MT_file_import._dyn_ui_initialize())
    assert hasattr(bpy.types, "YINGZAO_FH_package")
    scene = new_blend
    assert scene.yingzao.job_dir_used == "" and len(scene.objects) == 0  # no run, no earlier import
    with pytest.raises(RuntimeError, match=r"report\.json is not a Yingzao package: pick the manifest\.json"):
        bpy.ops.yingzao.import_package(filepath=str(copied / "report.json"))
    prefs = addon.extension.preferences()
    prefs.import_photo_planes = True
    try:
        assert bpy.ops.yingzao.import_package(filepath=str(copied / "manifest.json")) == {"FINISHED"}
        job = addon.importer.finish()
    finally:
        prefs.import_photo_planes = False
    assert job is not None and not job.failed, job.failed
    root = scene.yingzao.imported_collection
    assert root["package"] == str(copied) and root["yingzao_job"] == str(copied.resolve())
    assert sorted(o["yingzao_id"] for o in imported_meshes(root)) == sorted(e["id"] for e in manifest["objects"])
    cameras = {o["photo"]: o for o in root.all_objects if o.type == "CAMERA"}
    assert sorted(cameras) == sorted(c["name"] for c in manifest["cameras"])
    for entry in manifest["cameras"]:  # each camera shows the photo it took, from inside the copied package
        (background,) = cameras[entry["name"]].data.background_images
        assert cameras[entry["name"]].data.show_background_images
        assert Path(background.image.filepath).resolve() == (copied / entry["photo"]).resolve()
        assert tuple(background.image.size) == (entry["width"], entry["height"])
        # and, asked for, a plane in front of it that its photo covers exactly, seen through it
        (plane,) = cameras[entry["name"]].children
        assert plane.active_material.node_tree.nodes["Image Texture"].image == background.image
        pose, k = np.array(entry["cam_from_world"]), np.array(entry["K"])
        corners = np.array([tuple(plane.matrix_world @ v.co) for v in plane.data.vertices])
        seen = (corners @ pose[:3, :3].T + pose[:3, 3]) @ k.T
        assert np.allclose(
            seen[:, :2] / seen[:, 2:],
            [[0, 0], [entry["width"], 0], [entry["width"], entry["height"]], [0, entry["height"]]],
            atol=0.01,
        )  # float32 vertices
        assert seen[0, 2] == pytest.approx(plane["depth"], rel=1e-5) and plane["depth"] > 0
    # the dense and the sparse points, hidden at first, drawn as points with their colours
    (set_entry,) = manifest["sets"]
    (holder,) = [c for c in root.children if c["yingzao_role"] == "points"]
    layer = next(
        lc for lc in bpy.context.view_layer.layer_collection.children[root.name].children if lc.collection == holder
    )
    assert layer.hide_viewport and holder.hide_render
    layer.hide_viewport = False
    depsgraph = bpy.context.evaluated_depsgraph_get()
    clouds = {o["kind"]: o for o in holder.objects}
    expected = {
        "dense points": set_entry["exchange"]["points"],
        "sparse points": set_entry["exchange"]["colmap_counts"]["points"],
    }
    assert sorted(clouds) == sorted(expected)
    for kind, count in expected.items():
        geometry = clouds[kind].evaluated_get(depsgraph).evaluated_geometry()
        assert len(geometry.pointcloud.points) == count == clouds[kind]["points"] > 0
        assert "Col" in geometry.pointcloud.attributes
    low = np.min([e["bbox_min"] for e in manifest["objects"]], 0)
    high = np.max([e["bbox_max"] for e in manifest["objects"]], 0)
    dense = np.array([v.co for v in clouds["dense points"].data.vertices])
    inside = np.all((dense >= low - 0.05 * (high - low)) & (dense <= high + 0.05 * (high - low)), 1)
    assert inside.mean() > 0.95  # the cloud lies where the surface is
