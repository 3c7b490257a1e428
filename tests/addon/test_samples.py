"""Sample scenes: classes in the masks, determinism, self-consistent ground truth, SfM on them."""

import json
import subprocess
import time
from pathlib import Path

import bpy
import numpy as np
import pytest
from conftest import REPO, engine_python, render_sample

SIZE = (160, 120)
EXPECTED = {  # element classes every small render must show, and the only ones it may show
    "bracket": ({"background", "ground", "column", "bracket_set", "beam"}, set()),
    "wall": ({"background", "ground", "wall"}, {"roof"}),
    "stele": ({"background", "ground", "stele"}, {"ornament", "inscription"}),
    "street": ({"ground", "wall", "opening", "roof"}, {"background", "column", "beam", "ornament", "inscription"}),
    "portal": ({"ground", "wall", "column", "opening", "vegetation"}, {"background", "roof", "ornament"}),
}


def render(out: Path, scene: str, *, photos=3, size=SIZE, samples=1, seed=0, markers=0.0) -> dict:
    return render_sample(out, scene, photos=photos, size=size, samples=samples, seed=seed, markers=markers)


@pytest.fixture(scope="session")
def rendered(tmp_path_factory):
    cache: dict[str, Path] = {}

    def get(scene: str) -> Path:
        if scene not in cache:
            cache[scene] = tmp_path_factory.mktemp(scene) / "set"
            render(cache[scene], scene)
        return cache[scene]

    return get


def read_png(path: Path) -> np.ndarray:
    image = bpy.data.images.load(str(path), check_existing=False)
    try:
        image.colorspace_settings.name = "Non-Color"
        width, height = image.size
        pixels = np.empty(width * height * 4, np.float32)
        image.pixels.foreach_get(pixels)
        return np.round(pixels.reshape(height, width, 4)[::-1, :, 0] * 255).astype(np.uint8)
    finally:
        bpy.data.images.remove(image)


def read_mesh_ply(path: Path):
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end].decode().splitlines()
    n_verts = int(next(line.split()[-1] for line in header if line.startswith("element vertex")))
    n_faces = int(next(line.split()[-1] for line in header if line.startswith("element face")))
    verts = np.frombuffer(raw[end : end + 12 * n_verts], "<f4").reshape(-1, 3).astype(float)
    faces = np.frombuffer(
        raw[end + 12 * n_verts :], [("n", "u1"), ("v", "<i4", 3), ("element", "u1"), ("damage", "u1")], n_faces
    )
    return verts, faces["v"].astype(int), faces["element"], faces["damage"]


@pytest.mark.parametrize("scene", sorted(EXPECTED))
def test_masks_hold_exactly_the_expected_classes(addon, rendered, scene):
    from bl_ext.user_default.yingzao.engine.core import taxonomy  # the installed extension's taxonomy

    out = rendered(scene)
    manifest = json.loads((out / "manifest.json").read_text())
    cameras = json.loads((out / "gt" / "cameras.json").read_text())
    assert len(cameras["images"]) == 3 and len(list((out / "images").glob("*.png"))) == 3
    seen = set()
    for entry in cameras["images"]:
        element = read_png(out / "gt" / entry["element_mask"])
        damage = read_png(out / "gt" / entry["damage_mask"])
        assert element.shape == (SIZE[1], SIZE[0]) and damage.shape == element.shape
        assert damage[element == 0].max() == 0  # no damage on the sky
        seen |= {taxonomy.ELEMENTS[i].key for i in np.unique(element)}
        depth = np.load(out / "gt" / entry["depth"])
        assert depth.shape == element.shape and (depth[element == 0] == 0).all() and (depth[element > 0] > 0).all()
    must, may = EXPECTED[scene]
    assert must <= seen <= must | may, f"{scene}: saw {sorted(seen)}"
    assert set(manifest["element_pixel_share"]) == seen
    assert sum(manifest["element_pixel_share"].values()) == pytest.approx(1.0, abs=1e-3)


def test_wall_damage_regions(rendered):
    out = rendered("wall")
    regions = json.loads((out / "gt" / "damage.json").read_text())["regions"]
    classes = {r["class"] for r in regions}
    assert classes == {"crack", "spalling", "biological", "weathering"}
    for region in regions:
        assert region["area_m2"] > 0
        x, y, z = region["centroid_m"]
        assert -2.0 <= x <= 2.0 and -0.01 <= y <= 0.03 and 0.0 <= z <= 2.4  # on the wall's face
    # area-weighted means, not sums: the regions spread over the 4 x 2.4 m face
    xs, zs = [r["centroid_m"][0] for r in regions], [r["centroid_m"][2] for r in regions]
    assert max(xs) - min(xs) > 1.5 and max(zs) > 0.8
    assert sum(r["class"] == "crack" for r in regions) == 3
    spalled = [r for r in regions if r["class"] == "spalling"]
    assert all(0.01 < r["area_m2"] < 0.2 for r in spalled)  # holes of 11-16 cm radius


@pytest.mark.parametrize("scene", ["bracket", "wall"])
def test_element_truth_describes_the_ground_truth_mesh(rendered, scene):
    """gt/elements.json (what each primitive was built as) against gt/mesh.ply: every vertex
    of a cylinder lies on its circle and within its height, a box's within its size, a grid's on
    its plane; and the bracket's column and beam are the sizes the scene builds."""
    out = rendered(scene)
    elements = json.loads((out / "gt" / "elements.json").read_text())
    assert elements["units"] == "metres"
    verts, _, _, _ = read_mesh_ply(out / "gt" / "mesh.ply")
    by_name = {e["name"]: e for e in elements["elements"]}
    for entry in elements["elements"]:
        if entry["primitive"] == "cylinder":
            offset = verts - np.array(entry["center"])
            along = offset @ np.array(entry["axis"])
            radial = np.linalg.norm(offset - np.outer(along, entry["axis"]), axis=1)
            mine = (np.abs(along) <= entry["height"] / 2 + 1e-4) & (radial <= entry["radius"] + 1e-4)
            on_rim = mine & (np.abs(radial - entry["radius"]) < 1e-4)
            assert on_rim.sum() >= 2 * entry["segments"], entry["name"]
        elif entry["primitive"] == "box":
            local = (verts - np.array(entry["center"])) @ np.array(entry["axes"]).T
            corners = (np.abs(np.abs(local) - np.array(entry["size"]) / 2) < 1e-4).all(1)
            assert corners.sum() >= 8, entry["name"]
        else:
            distance = (verts - np.array(entry["origin"])) @ np.array(entry["normal"])
            assert (np.abs(distance) < 1e-5).sum() >= 4, entry["name"]
    if scene == "bracket":
        column, beam = by_name["column"], by_name["beam"]
        assert column["label"] == "column" and column["radius"] == 0.22 and column["height"] == 2.2
        assert np.allclose(column["center"], (0, 0, 1.1)) and np.allclose(column["axis"], (0, 0, 1))
        assert beam["label"] == "beam" and beam["size"] == pytest.approx([3.2, 0.32, 0.36])
    else:
        face = by_name["wall face"]
        assert face["label"] == "wall" and face["area"] == pytest.approx(9.6)
        assert np.allclose(np.abs(face["normal"]), (0, 1, 0), atol=1e-6)


def test_same_seed_same_scene(rendered, tmp_path):
    first = rendered("wall")
    again = tmp_path / "again"
    render(again, "wall")
    assert (again / "gt" / "mesh.ply").read_bytes() == (first / "gt" / "mesh.ply").read_bytes()
    for name in ("000_element.png", "002_damage.png"):
        assert (again / "gt" / "labels" / name).read_bytes() == (first / "gt" / "labels" / name).read_bytes()
    other = tmp_path / "other"
    render(other, "wall", seed=1)
    assert (other / "gt" / "mesh.ply").read_bytes() != (first / "gt" / "mesh.ply").read_bytes()


def _ray_triangles(origin, directions, v0, e1, e2):
    """Nearest hit (distance, triangle) of each ray, Moller-Trumbore, vectorised."""
    p = np.cross(directions[:, None, :], e2[None])
    det = np.einsum("tk,rtk->rt", e1, p)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origin[None, :] - v0
    u = np.einsum("tk,rtk->rt", s, p) * inv
    q = np.cross(s, e1)
    v = np.einsum("rk,tk->rt", directions, q) * inv
    t = np.einsum("tk,tk->t", e2, q)[None, :] * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6)
    t = np.where(hit, t, np.inf)
    best = t.argmin(axis=1)
    return t[np.arange(len(t)), best], best


@pytest.mark.parametrize("scene", ["bracket", "wall"])
def test_ground_truth_is_self_consistent(rendered, scene):
    """Projecting gt/mesh.ply with gt/cameras.json (our own ray caster, not Blender's)
    reproduces gt/labels and gt/depth."""
    out = rendered(scene)
    verts, tris, element, damage = read_mesh_ply(out / "gt" / "mesh.ply")
    v0, e1, e2 = verts[tris[:, 0]], verts[tris[:, 1]] - verts[tris[:, 0]], verts[tris[:, 2]] - verts[tris[:, 0]]
    rng = np.random.default_rng(0)
    agree = total = 0
    depth_errors = []
    for entry in json.loads((out / "gt" / "cameras.json").read_text())["images"]:
        k, pose = np.array(entry["K"]), np.array(entry["cam_from_world"])
        labels_e = read_png(out / "gt" / entry["element_mask"])
        labels_d = read_png(out / "gt" / entry["damage_mask"])
        depth = np.load(out / "gt" / entry["depth"])
        rows, cols = rng.integers(0, SIZE[1], 150), rng.integers(0, SIZE[0], 150)
        rays = np.stack([cols + 0.5, rows + 0.5, np.ones(len(rows))], 1) @ np.linalg.inv(k).T
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        origin = -pose[:3, :3].T @ pose[:3, 3]
        for start in range(0, len(rays), 25):
            chunk = slice(start, start + 25)
            distance, index = _ray_triangles(origin, rays[chunk] @ pose[:3, :3], v0, e1, e2)
            hit = np.isfinite(distance)
            want_e = np.where(hit, element[index], 0)
            want_d = np.where(hit, damage[index], 0)
            got_e, got_d = labels_e[rows[chunk], cols[chunk]], labels_d[rows[chunk], cols[chunk]]
            same = (want_e == got_e) & (want_d == got_d)
            agree += same.sum()
            total += len(same)
            both = same & hit
            depth_errors += list(np.abs(distance[both] * rays[chunk][both, 2] - depth[rows[chunk], cols[chunk]][both]))
    assert agree / total >= 0.99, f"{agree}/{total} pixels agree"
    assert np.max(depth_errors) < 1e-3  # metres


def read_rgb(path: Path) -> np.ndarray:
    image = bpy.data.images.load(str(path), check_existing=False)
    try:
        width, height = image.size
        pixels = np.empty(width * height * 4, np.float32)
        image.pixels.foreach_get(pixels)
        return pixels.reshape(height, width, 4)[::-1, :, :3]
    finally:
        bpy.data.images.remove(image)


def test_the_photos_show_what_the_labels_say(rendered):
    """Where the labels say sky, the rendered photo shows the sky's flat colour, and
    nowhere else (2 pixels of margin at outlines, for the pixel filter)."""
    out = rendered("bracket")
    for entry in json.loads((out / "gt" / "cameras.json").read_text())["images"]:
        photo = read_rgb(out / "images" / entry["name"])
        sky = read_png(out / "gt" / entry["element_mask"]) == 0
        colour = np.median(photo[sky], axis=0)
        looks_like_sky = np.abs(photo - colour).sum(axis=2) < 0.06  # 1 sample per pixel: some noise
        near_outline = np.zeros_like(sky)
        for dy in range(-2, 3):
            for dx in range(-2, 3):
                near_outline |= np.roll(sky, (dy, dx), axis=(0, 1)) != sky
        assert sky.sum() > 1000
        assert (looks_like_sky[sky & ~near_outline]).mean() > 0.97
        assert (looks_like_sky[~sky & ~near_outline]).mean() < 0.02


@pytest.mark.parametrize("scene", ["bracket", "wall"])
def test_default_sets_register_and_the_cameras_are_the_truth(tmp_path, scene, request):
    """The engine's SfM (pycolmap) places every photo of the default 24-photo 400x300
    bracket and wall sets, and its cameras match gt/cameras.json up to a similarity:
    the renders are what the ground truth says they are."""
    if scene == "bracket":
        out = request.getfixturevalue("bracket_sample")  # the same render as the whole-flow test's
    else:
        out = tmp_path / scene
        render(out, scene, photos=24, size=(400, 300), samples=8)
    job = tmp_path / "job"
    subprocess.run(
        [
            str(engine_python()),
            "-m",
            "engine",
            "run",
            "--job",
            str(job),
            "--photos",
            str(out / "images"),
            "--until",
            "sfm",
            "--json",
        ],
        cwd=REPO,
        check=True,
        capture_output=True,
    )
    cameras = json.loads(next((job / "sfm").glob("*/cameras.json")).read_text())
    assert all(c["registered"] for c in cameras["images"]) and len(cameras["images"]) == 24
    truth = {
        e["name"]: np.array(e["cam_from_world"])
        for e in json.loads((out / "gt" / "cameras.json").read_text())["images"]
    }
    estimated = np.array(
        [-np.array(c["cam_from_world"])[:3, :3].T @ np.array(c["cam_from_world"])[:3, 3] for c in cameras["images"]]
    )
    true = np.array([-truth[c["name"]][:3, :3].T @ truth[c["name"]][:3, 3] for c in cameras["images"]])
    # Similarity alignment (Umeyama), in numpy: the residual is what is left of the pose error.
    mu_e, mu_t = estimated.mean(0), true.mean(0)
    u, d, vt = np.linalg.svd((true - mu_t).T @ (estimated - mu_e) / len(true))
    sign = np.diag([1, 1, np.sign(np.linalg.det(u) * np.linalg.det(vt))])
    rotation = u @ sign @ vt
    scale = np.trace(np.diag(d) @ sign) / ((estimated - mu_e) ** 2).sum() * len(true)
    aligned = scale * (estimated - mu_e) @ rotation.T + mu_t
    assert np.linalg.norm(aligned - true, axis=1).mean() < 0.02  # metres, photos taken 2.4-2.6 m away


def test_the_operator_renders_and_adds_a_photo_set(addon, state, tmp_path):
    from bl_ext.user_default.yingzao.addon import sample_render

    assert bpy.ops.yingzao.sample_add(
        sample="stele", photos=3, width=96, height=72, samples=1, directory=str(tmp_path / "stele")
    ) == {"FINISHED"}
    started = time.monotonic()
    while sample_render.drain() is not None and time.monotonic() - started < 120:
        time.sleep(0.1)
    job = sample_render.current()
    assert job.finished and job.returncode == 0, (job.out / "render.log").read_text()[-2000:]
    assert (job.done, job.total) == (3, 3)
    (photo_set,) = [s for s in state.photo_sets if s.name == "sample stele"]
    assert Path(photo_set.path) == tmp_path / "stele" / "images"
    assert len(list(Path(photo_set.path).glob("*.png"))) == 3
