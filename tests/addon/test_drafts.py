"""Restoration drafts in Blender: the Draft collection built from the manifest, and the
deviation map on each scanned object (real bpy; the package is tools/packages.py's, whose
drafts are near their boxes but not equal to them)."""

import importlib
import json
import math
import re
import sys

import bpy
import numpy as np
import pytest
from conftest import REPO, edit_mode
from mathutils import Vector

sys.path.insert(0, str(REPO / "tools"))
import packages  # noqa: E402


def signed_distance(draft: dict, points: np.ndarray) -> np.ndarray:
    """Written out here, independently of the engine's fit module."""
    if draft["primitive"] == "plane":
        return (points - draft["origin"]) @ np.array(draft["normal"])
    if draft["primitive"] == "cylinder":  # upright in these packages
        cx, cy, cz = draft["center"]
        radial = np.hypot(points[:, 0] - cx, points[:, 1] - cy) - draft["radius"]
        along = np.abs(points[:, 2] - cz) - draft["height"] / 2
        outside = np.hypot(np.maximum(radial, 0), np.maximum(along, 0))
        return outside + np.minimum(np.maximum(radial, along), 0)
    q = np.abs(points - draft["center"]) - np.array(draft["size"]) / 2  # axis-aligned here
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)


@pytest.fixture
def imported(addon, tmp_path):
    manifest = packages.write_package(tmp_path / "job" / "export", elements=3, damage_every=0, cameras=0, drafts=True)
    scene = bpy.context.scene
    scene.yingzao.deviation_range_mm = 20.0
    addon.importer.start(scene, tmp_path / "job")
    job = addon.importer.finish()
    assert job is not None and not job.failed, job.failed if job else None
    yield manifest, scene.yingzao.imported_collection
    bpy.context.scene.yingzao.show_deviation = False  # the scene itself: an undo may have replaced ``scene``


def test_the_draft_collection_holds_one_clean_primitive_per_fit(imported):
    manifest, root = imported
    (drafts,) = [c for c in root.children if c.get("yingzao_role") == "drafts"]
    assert drafts.hide_render and drafts.name == "site · Draft"
    by_source = {o["draft_of"]: o for o in drafts.objects}
    assert sorted(by_source) == sorted(o["id"] for o in manifest["objects"] if "draft" in o)
    for entry in manifest["objects"]:
        draft, obj = entry["draft"], by_source[entry["id"]]
        assert obj.name == f"{entry['name']} draft" and obj["label"] == entry["label"]
        assert obj["primitive"] == draft["primitive"] and obj.display_type == "WIRE"
        world = np.array([obj.matrix_world @ v.co for v in obj.data.vertices])
        sides = sorted(len(p.vertices) for p in obj.data.polygons)
        if draft["primitive"] == "cylinder":
            assert obj["radius"] == pytest.approx(draft["radius"]) and obj["diameter"] == pytest.approx(
                2 * draft["radius"]
            )
            assert sides == [4] * 32 + [32, 32]  # quads around, two n-gon caps
            radial = np.hypot(world[:, 0] - draft["center"][0], world[:, 1] - draft["center"][1])
            assert np.allclose(radial, draft["radius"], atol=1e-5)
            assert world[:, 2].max() - world[:, 2].min() == pytest.approx(draft["height"], abs=1e-5)
        elif draft["primitive"] == "box":
            assert sides == [4] * 6 and list(obj["size"]) == pytest.approx(draft["size"])
            assert world.max(0) - world.min(0) == pytest.approx(draft["size"], abs=1e-5)
        else:
            assert sides == [4] and obj["outline_area"] == pytest.approx(draft["outline_area"])
            assert np.allclose((world - draft["origin"]) @ np.array(draft["normal"]), 0, atol=1e-6)
            assert math.isclose(sum(p.area for p in obj.data.polygons), draft["outline_area"], rel_tol=1e-5)
            (polygon,) = obj.data.polygons
            assert np.allclose(np.array(obj.matrix_world.to_3x3() @ polygon.normal), draft["normal"], atol=1e-6)
        assert obj["deviation_rms"] == pytest.approx(draft["deviation"]["rms"])
        assert obj["units"] == "metres"


def test_each_scanned_object_carries_its_signed_deviation_and_colours(imported):
    manifest, root = imported
    scanned = {o["yingzao_id"]: o for o in root.all_objects if o.get("kind") == "element"}
    assert len(scanned) == 3
    for entry in manifest["objects"]:
        obj = scanned[entry["id"]]
        mesh = obj.data
        world = np.array([obj.matrix_world @ v.co for v in mesh.vertices])
        values = np.empty(len(mesh.vertices), np.float32)
        mesh.attributes["yz_deviation"].data.foreach_get("value", values)
        expected = signed_distance(entry["draft"], world)
        assert np.abs(values - expected).max() < 1e-5
        assert np.abs(expected).max() > 0.005  # the drafts differ from the boxes: a map to see
        colours = np.empty(len(mesh.vertices) * 4, np.float32)
        mesh.color_attributes["Deviation"].data.foreach_get("color", colours)
        colours = colours.reshape(-1, 4)
        t = np.clip(expected / 0.02, -1, 1)[:, None]  # +-20 mm: white on, red outside, blue inside
        want = np.where(t >= 0, 1 + t * (np.array([0.8, 0.02, 0.02]) - 1), 1 - t * (np.array([0.02, 0.1, 0.8]) - 1))
        assert np.abs(colours[:, :3] - want).max() < 1e-5
        assert mesh.color_attributes.active_color.name == "Deviation"


def test_the_deviation_toggle_and_range(imported):
    manifest, root = imported
    scene = bpy.context.scene
    state = scene.yingzao
    assert state.has_drafts
    state.show_deviation = True
    assert scene.display.shading.color_type == "VERTEX"
    state.show_deviation = False
    assert scene.display.shading.color_type == "TEXTURE"
    beam = next(o for o in root.all_objects if o.get("label") == "beam" and o.get("kind") == "element")
    entry = next(e for e in manifest["objects"] if e["id"] == beam["yingzao_id"])
    world = np.array([beam.matrix_world @ v.co for v in beam.data.vertices])
    expected = signed_distance(entry["draft"], world)
    state.deviation_range_mm = 5.0  # repaints: a 2 % smaller box leaves the corners 5 mm+ outside
    colours = np.empty(len(world) * 4, np.float32)
    beam.data.color_attributes["Deviation"].data.foreach_get("color", colours)
    red = expected >= 0.005
    assert red.any() and np.allclose(colours.reshape(-1, 4)[red, :3], (0.8, 0.02, 0.02))


def test_the_elevation_of_a_wall_is_orthographic_at_the_typed_scale(imported, tmp_path):
    manifest, root = imported
    scene = bpy.context.scene
    wall = next(o for o in root.all_objects if o.get("label") == "wall" and o.get("kind") == "element")
    draft = next(e for e in manifest["objects"] if e["id"] == wall["yingzao_id"])["draft"]
    scene.yingzao.job_dir_used = str(tmp_path / "job")
    engine_before = scene.render.engine
    for obj in scene.objects:
        obj.select_set(False)
    bpy.context.view_layer.objects.active = wall
    assert bpy.ops.yingzao.elevation(mm_per_pixel=2.0) == {"FINISHED"}
    (out,) = (tmp_path / "job" / "elevations").glob("*.png")
    assert out.name == f"{bpy.path.clean_name(wall.name)}.png"
    camera = bpy.data.objects[f"Elevation {wall.name}"]
    assert camera.data.type == "ORTHO" and camera["mm_per_pixel"] == 2.0
    looking = camera.matrix_world.to_3x3() @ Vector((0.0, 0.0, -1.0))
    assert np.allclose(np.array(looking), -np.array(draft["normal"]), atol=1e-6)  # faces the plane
    assert np.allclose(np.array(camera.matrix_world.to_3x3() @ Vector((0.0, 1.0, 0.0))), draft["v_axis"], atol=1e-6)
    image = bpy.data.images.load(str(out), check_existing=False)
    width, height = image.size
    pixels = np.empty(width * height * 4, np.float32)
    image.pixels.foreach_get(pixels)
    bpy.data.images.remove(image)
    assert camera.data.ortho_scale / max(width, height) == pytest.approx(0.002)  # 2 mm per pixel
    outline = np.array(draft["outline_uv"])
    assert width == round((outline[:, 0].ptp()) * 1.12 / 0.002)  # the outline and a 6 % margin each side
    pixels = pixels.reshape(height, width, 4)[::-1, :, :3]  # rows top first
    footer = pixels[int(0.9 * height) :]
    assert footer.min() < 0.05 and footer.max() > 0.95  # the black and white scale bar
    assert scene.render.engine == engine_before and "yz elevation caption" not in bpy.data.objects
    wall_draft = next(o for o in root.all_objects if o.get("draft_of") == wall["yingzao_id"])
    assert wall_draft.hide_render is False  # put back after the render hid it
    column = next(o for o in root.all_objects if o.get("label") == "column" and o.get("kind") == "element")
    bpy.context.view_layer.objects.active = column
    with pytest.raises(RuntimeError, match="drafted as a cylinder, not a plane"):
        bpy.ops.yingzao.elevation(mm_per_pixel=2.0)


def test_a_surveyed_import_keeps_its_origin_and_its_elevation_gives_survey_heights(addon, tmp_path):
    crs = {"code": "EPSG:25833", "origin": [500000.0, 5601000.0, 200.0], "sets": ["set"], "file": "cp.csv"}
    manifest = packages.write_package(
        tmp_path / "job" / "export", elements=1, damage_every=0, cameras=0, drafts=True, crs=crs
    )
    scene = bpy.context.scene
    addon.importer.start(scene, tmp_path / "job")
    job = addon.importer.finish()
    assert job is not None and not job.failed, job.failed if job else None
    root = scene.yingzao.imported_collection
    assert root["crs"] == "EPSG:25833" and list(root["crs_origin"]) == [500000.0, 5601000.0, 200.0]
    elevation = importlib.import_module(addon.__name__ + ".elevation")
    draft = manifest["objects"][0]["draft"]
    # the wall is the package's first box, 0.5 m on z = 0; its plane draft's outline spans about that
    low, high = (
        float(v)
        for v in re.fullmatch(
            r"from (\S+) to (\S+) m high \(EPSG:25833\)", elevation._survey_heights(draft, root)
        ).groups()
    )
    assert low == pytest.approx(200.0, abs=0.03) and high == pytest.approx(200.5, abs=0.03)
    scene.yingzao.job_dir_used = str(tmp_path / "job")
    wall = next(o for o in root.all_objects if o.get("label") == "wall" and o.get("kind") == "element")
    for obj in scene.objects:
        obj.select_set(False)
    bpy.context.view_layer.objects.active = wall
    assert bpy.ops.yingzao.elevation(mm_per_pixel=5.0) == {"FINISHED"}
    root.pop("crs_origin")
    assert elevation._survey_heights(draft, root) == ""


def test_the_panels_typed_scale_makes_the_elevation_and_one_undo_takes_it_back(imported, tmp_path):
    manifest, root = imported
    scene = bpy.context.scene
    wall = next(o for o in root.all_objects if o.get("label") == "wall" and o.get("kind") == "element")
    scene.yingzao.job_dir_used = str(tmp_path / "job")
    earlier = bpy.data.objects.get(f"Elevation {wall.name}")  # the test before made one
    if earlier is not None:
        bpy.data.objects.remove(earlier)
    bpy.context.view_layer.objects.active = wall
    scene.yingzao.elevation_mm_per_pixel = 2.0  # typed in the panel, beside the button
    assert bpy.ops.ed.undo_push(message="before the elevation") == {"FINISHED"}
    before = set(bpy.data.objects.keys())
    assert bpy.ops.yingzao.elevation() == {"FINISHED"}  # the button passes nothing: the panel's value
    camera = bpy.data.objects[f"Elevation {wall.name}"]
    (out,) = (tmp_path / "job" / "elevations").glob("*.png")
    image = bpy.data.images.load(str(out), check_existing=False)
    width, height = image.size
    bpy.data.images.remove(image)
    assert camera["mm_per_pixel"] == 2.0 and camera.data.ortho_scale / max(width, height) == pytest.approx(0.002)
    name = f"Elevation {wall.name}"
    assert bpy.ops.ed.undo() == {"FINISHED"}  # one step (and every Python reference is stale after it)
    assert set(bpy.data.objects.keys()) == before and name not in before  # the camera is gone again


def _select_two(obj, first: int, second: int) -> float:
    """Edit Mode on ``obj`` with only vertices ``first`` and ``second`` selected; their world distance."""
    import bmesh

    mesh = edit_mode(obj)
    mesh.verts.ensure_lookup_table()
    for v in mesh.verts:
        v.select = False
    mesh.verts[first].select = mesh.verts[second].select = True
    bmesh.update_edit_mesh(obj.data)
    return ((obj.matrix_world @ mesh.verts[first].co) - (obj.matrix_world @ mesh.verts[second].co)).length


def test_scale_from_a_typed_distance_rescales_the_set_undoably_and_survives_a_reimport(addon, tmp_path):
    manifest = packages.write_package(
        tmp_path / "job" / "export", elements=3, damage_every=2, cameras=2, units="unscaled", drafts=True
    )
    scene = bpy.context.scene
    state = scene.yingzao
    addon.importer.start(scene, tmp_path / "job")
    assert not addon.importer.finish().failed
    root = state.imported_collection
    beam = next(o for o in root.all_objects if o.get("label") == "beam" and o.get("kind") == "element")
    before = {
        o.name: (np.array([o.matrix_world @ v.co for v in o.data.vertices]), o.get("area", 0.0))
        for o in root.all_objects
        if o.type == "MESH"
    }
    cameras = {o.name: o.matrix_world.translation.copy() for o in root.all_objects if o.type == "CAMERA"}
    areas = [r.area for r in state.results]
    beam_before = before[beam.name][0]
    measured = _select_two(beam, 0, 1)
    # 2 m per unit; pressed in the panel, the operator pushes an undo step (from Python: undo=True)
    assert bpy.ops.yingzao.scale_from_distance("EXEC_DEFAULT", True, distance_mm=2000.0 * measured) == {"FINISHED"}
    assert beam.mode == "OBJECT"
    for obj in root.all_objects:
        if obj.type == "MESH":
            world = np.array([obj.matrix_world @ v.co for v in obj.data.vertices])
            assert np.allclose(world, 2.0 * before[obj.name][0], atol=1e-5), obj.name
            assert obj.get("area", 0.0) == pytest.approx(4.0 * before[obj.name][1]) and tuple(obj.scale) == (1, 1, 1)
            assert obj.get("units", "metres") == "metres"
        elif obj.type == "CAMERA":
            assert np.allclose(obj.matrix_world.translation, 2.0 * cameras[obj.name], atol=1e-6)
    assert [r.area for r in state.results] == pytest.approx([4.0 * a for a in areas])
    assert state.imported_units == "metres" and state.scale_source == "DISTANCE"
    name, factor = state.typed_scale.split("=")
    assert name == "set" and float(factor) == pytest.approx(2.0, rel=1e-6)
    assert state.typed_scale_job == addon.importer.job_key(tmp_path / "job")
    column_draft = next(o for o in root.all_objects if o.get("kind") == "draft" and o["primitive"] == "cylinder")
    entry = next(e for e in manifest["objects"] if e["id"] == column_draft["draft_of"])
    assert column_draft["radius"] == pytest.approx(2.0 * entry["draft"]["radius"])
    assert json.loads(column_draft["yz_draft"])["center"] == pytest.approx([2.0 * x for x in entry["draft"]["center"]])
    scanned = next(o for o in root.all_objects if o.get("yingzao_id") == entry["id"])
    world = np.array([scanned.matrix_world @ v.co for v in scanned.data.vertices])
    values = np.empty(len(world), np.float32)
    scanned.data.attributes["yz_deviation"].data.foreach_get("value", values)
    scaled = {
        **entry["draft"],
        "center": [2.0 * x for x in entry["draft"]["center"]],
        "radius": 2.0 * entry["draft"]["radius"],
        "height": 2.0 * entry["draft"]["height"],
    }
    assert np.abs(values - signed_distance(scaled, world)).max() < 1e-5
    # the engine gets the scale at the next Start
    command = addon.engine_client.build_command(REPO / "python", tmp_path / "job", state)
    assert command[command.index("--export.typed-scale") + 1] == state.typed_scale
    # one undo step back: the unscaled import and the panel as they were
    assert bpy.ops.ed.undo() == {"FINISHED"}
    state = bpy.context.scene.yingzao
    root = state.imported_collection
    beam = next(o for o in root.all_objects if o.get("label") == "beam" and o.get("kind") == "element")
    assert np.allclose([beam.matrix_world @ v.co for v in beam.data.vertices], before[beam.name][0], atol=1e-6)
    assert state.typed_scale == "" and state.imported_units == "unscaled"
    assert bpy.ops.ed.redo() == {"FINISHED"}
    state = bpy.context.scene.yingzao
    assert state.typed_scale.startswith("set=2.0")
    # a re-import of the (still unscaled) package applies the typed scale again
    addon.importer.start(bpy.context.scene, tmp_path / "job")
    job = addon.importer.finish()
    assert not job.failed and "typed scale applied to set" in job.message
    root = state.imported_collection
    beam = next(o for o in root.all_objects if o.get("label") == "beam" and o.get("kind") == "element")
    assert np.allclose([beam.matrix_world @ v.co for v in beam.data.vertices], 2.0 * beam_before, atol=1e-5)
    state.scale_source, state.typed_scale, state.typed_scale_job = "NONE", "", ""


def test_scale_from_distance_refuses_what_it_cannot_use(addon, tmp_path):
    packages.write_package(tmp_path / "job" / "export", elements=1, damage_every=0, cameras=0, units="unscaled")
    scene = bpy.context.scene
    addon.importer.start(scene, tmp_path / "job")
    assert not addon.importer.finish().failed
    wall = next(o for o in scene.yingzao.imported_collection.all_objects if o.get("kind") == "element")
    _select_two(wall, 0, 0)  # one vertex only
    with pytest.raises(RuntimeError, match=r"Select exactly two vertices whose true distance you know \(1 are "):
        bpy.ops.yingzao.scale_from_distance(distance_mm=1000.0)
    _select_two(wall, 0, 1)
    with pytest.raises(RuntimeError, match="type the true distance between the two vertices"):
        bpy.ops.yingzao.scale_from_distance(distance_mm=0.0)
    bpy.ops.object.mode_set(mode="OBJECT")
