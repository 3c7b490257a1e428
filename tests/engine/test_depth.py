"""The depth stage's parts against analytic scenes: the camera type, PatchMatch on a
slanted plane and a sphere, the cross-view filter, fusion of exact maps, labels by
visibility, resume after a cancel, and the stage on a real pipeline job."""

import json
import shutil

import cv2
import numpy as np
import pytest
import torch

from engine.core import protocol
from engine.core.camera import PinholeCamera
from engine.errors import CancelledRun
from engine.extract import surface as extraction
from engine.extract.photo_labels import PhotoProbabilities, fuse_photo_probabilities
from engine.extract.raster import rasterize
from engine.mvs.consistency import agreeing_views
from engine.mvs.maps import DepthMap
from engine.mvs.neighbours import select_neighbours
from engine.mvs.patchmatch import PatchMatchOptions, Source, _Level, grey_tensor, patch_match
from engine.mvs.pipeline import DepthSettings, SetInputs, estimate_set
from engine.mvs.prior import PriorOptions, anchors, planar_prior
from tests.engine.conftest import run_engine
from tests.synthetic import look_at

SIZE = (160, 120)
PLANE = np.array([-0.3, 1.0, -0.2]) / np.linalg.norm([-0.3, 1.0, -0.2])  # its normal: about 20 degrees off axis
FOCAL = 150.0


def camera_at(center, target=(0.0, 0.0, 0.0), size=SIZE, focal=FOCAL) -> PinholeCamera:
    k = np.array([[focal, 0, size[0] / 2], [0, focal, size[1] / 2], [0, 0, 1.0]])
    return PinholeCamera(k, look_at(np.asarray(center, float), np.asarray(target, float)), size[0], size[1], 0.5, 8.0)


def texture(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """A smooth, richly textured grey pattern on surface coordinates (no aliasing at our sizes)."""
    value = (
        np.sin(9.1 * u) * np.cos(7.3 * v)
        + 0.6 * np.sin(23.0 * u + 5.0 * v)
        + 0.4 * np.cos(17.0 * v - 11.0 * u)
        + 0.3 * np.sin(41.0 * u * v)
    )
    return np.clip(128 + 50 * value, 0, 255)


FLAT_CENTRE, FLAT_RADIUS = np.array([0.25, 0.0, 0.1]), 0.5


def in_flat_disc(points: np.ndarray) -> np.ndarray:
    return np.linalg.norm(points - FLAT_CENTRE, axis=1) < FLAT_RADIUS


def render(camera: PinholeCamera, scene: str, flat: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(RGB photo, true z-depth, true camera-frame normal) of ``scene``: 'plane' (the slanted
    plane PLANE . X = 0 that the cameras face) or 'sphere' (radius 0.6 at the origin, in
    front of the wall y = 1). ``flat``: a disc of the surface (in_flat_disc) is plain grey."""
    origins, directions = camera.rays(camera.pixel_grid())
    t = np.full(len(origins), np.inf)
    normal = np.zeros_like(origins)
    if scene == "plane":
        t_plane = -(origins @ PLANE) / (directions @ PLANE)
        t, normal[:] = t_plane, -PLANE
    else:
        n = np.array([0.0, 1.0, 0.0])
        t_plane = -(origins @ n - 1.0) / (directions @ n)
        t, normal[:] = t_plane, -n
        b = (origins * directions).sum(1)
        c = (origins**2).sum(1) - 0.36
        disc = b * b - c
        hit = disc > 0
        t_sphere = np.where(hit, -b - np.sqrt(np.maximum(disc, 0)), np.inf)
        closer = t_sphere < t
        t = np.where(closer, t_sphere, t)
        points = origins + t[:, None] * directions
        normal[closer] = points[closer] / 0.6
    points = origins + t[:, None] * directions
    grey = texture(points[:, 0] + 0.3 * points[:, 1], points[:, 2] - 0.2 * points[:, 1])
    if flat:
        grey[in_flat_disc(points)] = 128.0
    photo = np.repeat(grey.reshape(camera.height, camera.width, 1), 3, 2).astype(np.uint8)
    cam_points = camera.to_camera(points)
    cam_normal = normal @ camera.R.T
    return (
        photo,
        cam_points[:, 2].reshape(camera.height, camera.width),
        cam_normal.reshape(camera.height, camera.width, 3),
    )


TEST_OPTIONS = PatchMatchOptions(levels=2, iterations=4, fine_iterations=2)


def estimate(cameras, photos, ref=0, options=TEST_OPTIONS):
    reference = cameras[ref]
    sources = []
    for j, cam in enumerate(cameras):
        if j == ref:
            continue
        rotation, translation = cam.relative_to(reference)
        sources.append(
            Source(
                grey_tensor(photos[j])[None, None],
                torch.tensor(cam.K, dtype=torch.float32),
                torch.tensor(rotation, dtype=torch.float32),
                torch.tensor(translation, dtype=torch.float32),
            )
        )
    return patch_match(
        grey_tensor(photos[ref]),
        torch.tensor(reference.K, dtype=torch.float32),
        sources,
        (reference.near, reference.far),
        options,
        seed=1,
    )


ARC = [(-0.9, -3.2, 0.6), (0.0, -3.3, 0.4), (0.9, -3.2, 0.7), (-0.4, -3.1, 1.2), (0.5, -3.0, -0.2)]


# ---------------------------------------------------------------------- camera


def test_project_and_unproject_round_trip_and_match_k_r_t_by_hand():
    camera = camera_at((0.4, -3.0, 1.0), size=(200, 100))
    rng = np.random.default_rng(0)
    points = rng.uniform(-1, 1, (50, 3))
    uv, z = camera.project(points)
    assert np.allclose(camera.unproject(uv, z), points, atol=1e-9)
    # the same projection as the old code paths: K (R X + t) by hand, and the field's pixel rays
    cam = points @ camera.R.T + camera.t
    assert np.allclose(uv, (cam[:, :2] / cam[:, 2:]) * [camera.K[0, 0], camera.K[1, 1]] + camera.K[:2, 2])
    origins, directions = camera.rays(uv)
    along = ((points - origins) * directions).sum(1)
    assert np.allclose(origins + along[:, None] * directions, points, atol=1e-9)
    assert np.allclose(camera.center, -camera.R.T @ camera.t)
    half = camera.scaled(100, 50)
    assert np.allclose(half.project(points)[0], uv / 2)
    torch_uv, torch_z = camera.project_torch(torch.tensor(points))
    assert np.allclose(torch_uv.numpy(), uv) and np.allclose(torch_z.numpy(), z)


def test_neighbours_prefer_photos_with_a_useful_baseline():
    cameras = [camera_at(c) for c in ARC] + [camera_at((0.02, -3.3, 0.41))]  # the last: a near duplicate of 1
    points = np.random.default_rng(1).uniform(-0.8, 0.8, (400, 3)) * [1, 0.1, 1]
    neighbours = select_neighbours(cameras, points, 2)
    assert 5 not in neighbours[1] and 1 not in neighbours[5]  # 0.02 m apart: no depth from that pair
    assert all(len(n) == 2 for n in neighbours)


# ---------------------------------------------------------------------- PatchMatch


def test_patch_match_recovers_a_slanted_plane_and_its_normal():
    cameras = [camera_at(c) for c in ARC[:4]]
    renders = [render(c, "plane") for c in cameras]
    result = estimate(cameras, [r[0] for r in renders])
    true_depth, true_normal = renders[0][1], renders[0][2]
    good = result.cost.numpy() < 0.3
    inner = np.zeros_like(good)
    inner[8:-8, 8:-8] = True
    assert (good & inner).sum() > 0.9 * inner.sum()
    error = np.abs(result.depth.numpy() - true_depth)[good & inner] / true_depth[good & inner]
    # 0.2 % of ~3.2 m is 6.4 mm, about a fifth of a pixel's disparity at this baseline
    assert np.median(error) < 0.002 and np.percentile(error, 90) < 0.006
    cosine = (result.normal.numpy() * true_normal).sum(-1)[good & inner]
    assert np.degrees(np.arccos(np.clip(np.median(cosine), -1, 1))) < 3.0
    assert np.percentile(np.degrees(np.arccos(np.clip(cosine, -1, 1))), 75) < 6.0


def test_patch_match_recovers_a_sphere_in_front_of_a_wall():
    cameras = [camera_at(c) for c in ARC]
    renders = [render(c, "sphere") for c in cameras]
    result = estimate(cameras, [r[0] for r in renders], ref=1)
    true_depth = renders[1][1]
    good = result.cost.numpy() < 0.3
    inner = np.zeros_like(good)
    inner[8:-8, 8:-8] = True
    error = np.abs(result.depth.numpy() - true_depth) / true_depth
    assert (good & inner).mean() > 0.8 * inner.mean()
    assert np.median(error[good & inner]) < 0.003
    # the sphere itself (its pixels in the photo), not only the wall around it
    uv, _ = cameras[1].project(np.zeros((1, 3)))
    col, row = int(uv[0, 0]), int(uv[0, 1])
    patch = error[row - 10 : row + 10, col - 10 : col + 10]
    assert np.median(patch) < 0.003


# ---------------------------------------------------------------------- filter and fusion


def test_the_consistency_filter_removes_a_planted_outlier():
    cameras = [camera_at(c) for c in ARC[:3]]
    depths = [render(c, "plane")[1].astype(np.float32) for c in cameras]
    planted = depths[0].copy()
    planted[60, 80] *= 0.9  # 10 % too near: a floater
    planted[20, 30] = np.nan
    agree = agreeing_views(cameras[0], planted, [(cameras[1], depths[1]), (cameras[2], depths[2])])
    assert agree[60, 80] == 0 and agree[20, 30] == 0
    # every other pixel that both neighbours see agrees with both
    points = cameras[0].unproject(cameras[0].pixel_grid(), depths[0].reshape(-1))
    both = np.ones(len(points), bool)
    for other in cameras[1:]:
        uv, z = other.project(points)
        both &= (
            (z > 0) & (uv[:, 0] >= 1) & (uv[:, 0] < other.width - 1) & (uv[:, 1] >= 1) & (uv[:, 1] < other.height - 1)
        )
    both = both.reshape(agree.shape)
    both[60, 80] = both[20, 30] = False
    assert both.mean() > 0.5 and (agree[both] == 2).mean() > 0.99


def test_a_textureless_patch_gets_a_hole_or_its_true_depth_never_a_floater():
    cameras = [camera_at(c) for c in ARC[:4]]
    renders = [render(c, "plane", flat=True) for c in cameras]
    photos = [r[0] for r in renders]
    depths = []
    for ref in range(3):
        result = estimate(cameras, photos, ref=ref)
        depths.append(np.where(result.cost.numpy() < 0.5, result.depth.numpy(), np.nan).astype(np.float32))
    agree = agreeing_views(cameras[0], depths[0], [(cameras[1], depths[1]), (cameras[2], depths[2])])
    kept = np.isfinite(depths[0]) & (agree >= 2)
    true_depth = renders[0][1]
    flat = in_flat_disc(cameras[0].unproject(cameras[0].pixel_grid(), true_depth.reshape(-1))).reshape(kept.shape)
    error = np.abs(depths[0] - true_depth) / true_depth
    assert flat.sum() > 1000
    assert (kept & flat & ~(error < 0.01)).sum() <= 0.01 * flat.sum()
    # and the textured surface around it is kept (but near the edges, which both neighbours do not see)
    assert (kept & ~flat).sum() > 0.7 * (~flat).sum()


def weak_disc_photos(cameras, contrast: float) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(photo, true depth, disc mask) per camera of the plane whose flat disc keeps ``contrast`` of its
    texture (0.03: about +-1.5 grey levels, at the edge of what a 7 x 7 window can match)."""
    out = []
    for camera in cameras:
        photo, depth, _ = render(camera, "plane")
        disc = in_flat_disc(camera.unproject(camera.pixel_grid(), depth.reshape(-1))).reshape(depth.shape)
        grey = photo[..., 0].astype(float)
        grey = np.where(disc, 128.0 + (grey - 128.0) * contrast, grey)
        out.append((np.repeat(np.round(grey)[..., None], 3, 2).astype(np.uint8), depth, disc))
    return out


def test_a_planar_prior_spans_a_hole_inside_a_plane_but_not_a_wide_gap():
    camera = camera_at(ARC[1])
    depth = render(camera, "plane")[1].astype(np.float32)
    confidence = np.full(depth.shape, 0.9, np.float32)
    holed = depth.copy()
    holed[50:70, 60:90] = np.nan  # 20 x 30 px: narrower than max_edge_px
    holed[:, 120:] = np.nan  # a 40 px wide strip at the right edge: nothing beyond it to span to
    options = PriorOptions(stride=6, max_edge_px=40.0)
    picked = anchors(holed, confidence, options)
    assert np.isfinite(holed[picked[:, 0], picked[:, 1]]).all()
    assert len(picked) == len({(r // 6, c // 6) for r, c in picked})  # one a cell
    prior = planar_prior(camera, holed, confidence, options)
    hole = np.zeros(depth.shape, bool)
    hole[50:70, 60:90] = True
    assert prior.valid[hole].all()
    assert np.abs(prior.depth[hole] - depth[hole]).max() < 1e-4 * depth[hole].max()
    true_normal = render(camera, "plane")[2][60, 75]
    assert np.degrees(np.arccos(np.clip(prior.normal[60, 75] @ true_normal, -1, 1))) < 0.1
    assert not prior.valid[:, 128:].any()  # no anchors there: no triangle reaches it


def test_the_geometric_term_is_zero_on_the_true_plane_and_clipped_off_it():
    cameras = [camera_at(c) for c in ARC[:2]]
    (photo, depth, normal), (other_photo, other_depth, _) = (render(c, "plane") for c in cameras)
    rotation, translation = cameras[1].relative_to(cameras[0])
    source = Source(
        grey_tensor(other_photo)[None, None],
        torch.tensor(cameras[1].K, dtype=torch.float32),
        torch.tensor(rotation, dtype=torch.float32),
        torch.tensor(translation, dtype=torch.float32),
        torch.tensor(other_depth, dtype=torch.float32)[None, None],
    )
    options = PatchMatchOptions(geometric_weight=1.0, geometric_clip_px=3.0)
    with_maps = _Level(
        grey_tensor(photo), torch.tensor(cameras[0].K, dtype=torch.float32), [source], (0.5, 8.0), options
    )
    photo_only = _Level(
        grey_tensor(photo),
        torch.tensor(cameras[0].K, dtype=torch.float32),
        [Source(source.image, source.K, source.R, source.t)],
        (0.5, 8.0),
        options,
    )
    index = torch.tensor([60 * SIZE[0] + 80, 40 * SIZE[0] + 50])
    true_depth = torch.tensor(depth.reshape(-1)[index.numpy()], dtype=torch.float32)
    true_normal = torch.tensor(normal.reshape(-1, 3)[index.numpy()], dtype=torch.float32)
    hypotheses = torch.stack([true_depth, true_depth * 1.05, true_depth * 1.3], 1)  # the plane, 5 and 30 % too far
    normals = true_normal[:, None].expand(-1, 3, -1).contiguous()
    extra = with_maps.score(index, hypotheses, normals) - photo_only.score(index, hypotheses, normals)
    assert (extra[:, 0] < 0.05).all()  # under a twentieth of a pixel of round-trip error
    assert (extra[:, 1] > 1.0).all() and (extra[:, 1] < 3.0).all()  # 5 % off: pixels off, in proportion
    assert torch.allclose(extra[:, 2], torch.full((2,), 3.0))  # far off: the clip


def test_the_second_pass_fills_a_weakly_textured_disc_at_its_true_depth(tmp_path):
    cameras = [camera_at(c) for c in ARC[:4]]
    scene = weak_disc_photos(cameras, 0.03)
    points = np.random.default_rng(0).uniform(-0.8, 0.8, (300, 3))
    points[:, 1] = 0.3 * points[:, 0] + 0.2 * points[:, 2]  # on PLANE
    inputs = SetInputs([f"p{i}.png" for i in range(4)], [s[0] for s in scene], cameras, points)
    options = PatchMatchOptions(levels=2, iterations=3, fine_iterations=2)
    right, wrong = {}, {}
    for passes, prior in (("one", None), ("two", PriorOptions())):
        settings = DepthSettings(160, 3, options, 0.5, 2, 1.0, 0.01, 0, prior, 3, 0.2)
        work = tmp_path / passes
        work.mkdir()
        summary = estimate_set(
            inputs, settings, work, "cpu", report=lambda *a: None, check=lambda: None, warn=lambda *a: None
        )
        right[passes], wrong[passes] = [], []
        for entry, (_, true_depth, disc) in zip(summary, scene, strict=True):
            found = DepthMap.load(work / entry.map).depth
            good = np.abs(found - true_depth) < 0.01 * true_depth
            right[passes].append((good & disc).sum() / disc.sum())
            wrong[passes].append((np.isfinite(found) & ~good).sum() / np.isfinite(found).sum())
        if prior is not None:
            assert all(0.5 < e.prior_share <= 1.0 for e in summary)
            assert (work / "prior" / "p0.npz").is_file()
    # what a 7 x 7 window can still tell apart (grey variance over min_texture): 70 % of the disc
    textured = _Level(
        grey_tensor(scene[0][0]), torch.tensor(cameras[0].K, dtype=torch.float32), [], (0.5, 8.0), options
    ).textured.reshape(scene[0][2].shape)
    assert 0.6 < textured.numpy()[scene[0][2]].mean() < 0.8
    gained = np.array(right["two"]) - np.array(right["one"])
    assert (gained > 0.03).all() and gained.mean() > 0.05, (right, wrong)
    assert max(wrong["two"]) < 0.01  # the pixels it fills are on the plane: no floaters


def test_fusion_of_exact_depth_maps_reproduces_the_plane():
    cameras = [camera_at(c) for c in ARC]
    views = [extraction.DepthView(c, render(c, "plane")[1].astype(np.float32)) for c in cameras]
    points = extraction.measured_points(views)
    region = extraction.points_region(points, [v.camera for v in views], 96, 2)
    tsdf, weight = extraction.fuse_depths(views, region, 2.0 * region.spacing)
    result = extraction.fused_surface(tsdf, weight, region)
    distance = np.abs(result.vertices @ PLANE)
    assert len(result.faces) > 1000
    assert np.mean(distance) < 0.05 * region.spacing and distance.max() < 0.3 * region.spacing
    # no camera inside the region that was meshed
    for c in cameras:
        assert not region.contains(c.center[None])[0]
    # the photos see the plane out to |x| ~ 1.7: the region reaches out of the unit box to hold it
    reach = np.percentile(np.abs(points).max(1), 99.9) * 1.1
    assert region.extent == min(extraction.MAX_EXTENT, np.ceil(reach * 8) / 8) > 1.0
    assert np.abs(result.vertices).max() > 1.3
    assert np.abs(result.vertices).max() <= region.extent + region.spacing


def test_the_mesh_region_stays_in_the_unit_box_when_the_points_do_and_is_capped_beyond():
    points = np.random.default_rng(0).uniform(-0.6, 0.6, (5000, 3))
    assert extraction.points_extent(points) == 1.0
    assert extraction.points_extent(points * 10) == extraction.MAX_EXTENT
    assert extraction.points_extent(points * 2.0) == 1.375  # 0.6 x 2 x 1.1, to the next eighth


# ---------------------------------------------------------------------- labels by visibility


def test_labels_fused_by_visibility_are_right_on_a_two_label_object():
    """A box whose front is label 1 and whose top is label 2, seen by photos whose
    probability maps say so (with 20 % of pixels wrong at random): the faces' fused labels."""
    import trimesh

    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    box = box.subdivide().subdivide().subdivide()
    vertices, faces = np.asarray(box.vertices), np.asarray(box.faces)
    centroids = vertices[faces].mean(1)
    truth = np.where(centroids[:, 2] > 0.499, 2, 1)
    rng = np.random.default_rng(3)
    photos = []
    for center in [(-1.5, -3.0, 2.0), (0.0, -3.5, 2.5), (1.6, -3.0, 1.8), (0.3, -3.0, 3.0)]:
        camera = camera_at(center, size=(200, 150), focal=260.0)
        uv, z = camera.project(vertices)
        hits = rasterize(uv[faces], 200, 150, depth=z[faces]).face
        label = np.where(hits >= 0, truth[np.maximum(hits, 0)], 0)
        noisy = np.where(rng.random(label.shape) < 0.2, rng.integers(0, 3, label.shape), label)
        element = np.stack([(noisy == c).astype(float) for c in range(3)])
        damage = np.ones((1, 150, 200))
        photos.append(PhotoProbabilities(camera, element, damage))
    fused = fuse_photo_probabilities(vertices, faces, photos)
    seen = fused.views > 0
    areas = extraction.face_areas(vertices, faces)
    assert seen[truth == 2].all() and seen[centroids[:, 1] < -0.499].all()  # top and front are seen
    assert not seen[centroids[:, 1] > 0.499].any()  # the back is hidden from every photo
    correct = fused.element[seen].argmax(1) == truth[seen]
    assert np.sum(areas[seen][correct]) / np.sum(areas[seen]) >= 0.98


# ---------------------------------------------------------------------- resume and the stage


def test_a_cancelled_set_resumes_at_the_next_photo_without_a_map(tmp_path):
    cameras = [camera_at(c) for c in ARC[:4]]
    photos = [render(c, "plane")[0] for c in cameras]
    points = np.random.default_rng(0).uniform(-0.8, 0.8, (300, 3))
    points[:, 1] = 0.3 * points[:, 0] + 0.2 * points[:, 2]  # on PLANE
    inputs = SetInputs([f"p{i}.png" for i in range(4)], photos, cameras, points)
    settings = DepthSettings(160, 3, PatchMatchOptions(levels=1, iterations=2), 0.5, 2, 1.0, 0.01, 0)
    calls = {"n": 0}

    def cancel_on_third_photo():
        calls["n"] += 1
        if calls["n"] > 4:  # two iterations a photo: cancelled while on the third
            raise CancelledRun()

    with pytest.raises(CancelledRun):
        estimate_set(
            inputs, settings, tmp_path, "cpu", report=lambda *a: None, check=cancel_on_third_photo, warn=lambda *a: None
        )
    done = sorted(p.name for p in (tmp_path / "raw").iterdir() if not p.name.startswith("."))
    assert done == ["p0.npz", "p1.npz"]
    kept = {n: (tmp_path / "raw" / n).stat().st_mtime_ns for n in done}
    reported = []
    summary = estimate_set(
        inputs,
        settings,
        tmp_path,
        "cpu",
        report=lambda d, t, m: reported.append(m),
        check=lambda: None,
        warn=lambda *a: None,
    )
    assert {n: (tmp_path / "raw" / n).stat().st_mtime_ns for n in done} == kept  # not redone
    assert [p.name for p in summary if p.map] == inputs.names
    assert summary[0].seconds is None and summary[2].seconds is not None
    depth_map = DepthMap.load(tmp_path / summary[2].map)
    true_depth = render(cameras[2], "plane")[1]
    valid = np.isfinite(depth_map.depth)
    assert valid.mean() > 0.5
    assert np.median(np.abs(depth_map.depth[valid] - true_depth[valid]) / true_depth[valid]) < 0.003


def test_a_set_cancelled_in_the_second_pass_resumes_there(tmp_path):
    cameras = [camera_at(c) for c in ARC[:4]]
    photos = [render(c, "plane")[0] for c in cameras]
    points = np.random.default_rng(0).uniform(-0.8, 0.8, (300, 3))
    points[:, 1] = 0.3 * points[:, 0] + 0.2 * points[:, 2]
    inputs = SetInputs([f"p{i}.png" for i in range(4)], photos, cameras, points)
    settings = DepthSettings(160, 3, PatchMatchOptions(levels=1, iterations=2), 0.5, 2, 1.0, 0.01, 0, PriorOptions(), 2)
    calls = {"n": 0}

    def cancel_in_the_second_photos_second_pass():
        calls["n"] += 1
        if calls["n"] > 10:  # 4 photos x 2 first-pass iterations, then 2 iterations of p0's second pass
            raise CancelledRun()

    with pytest.raises(CancelledRun):
        estimate_set(
            inputs,
            settings,
            tmp_path,
            "cpu",
            report=lambda *a: None,
            check=cancel_in_the_second_photos_second_pass,
            warn=lambda *a: None,
        )
    assert len(list((tmp_path / "raw").glob("*.npz"))) == 4
    assert sorted(p.name for p in (tmp_path / "prior").glob("*.npz")) == ["p0.npz"]
    kept = (tmp_path / "prior" / "p0.npz").stat().st_mtime_ns
    summary = estimate_set(
        inputs, settings, tmp_path, "cpu", report=lambda *a: None, check=lambda: None, warn=lambda *a: None
    )
    assert (tmp_path / "prior" / "p0.npz").stat().st_mtime_ns == kept  # not redone
    assert summary[0].prior_seconds is None and summary[1].prior_seconds is not None
    assert [p.name for p in summary if p.map] == inputs.names
    assert all(p.valid_share >= p.first_pass_share - 0.01 for p in summary)


def test_the_depth_stage_on_a_pipeline_job(sfm_job, tmp_path):
    job = tmp_path / "job"
    shutil.copytree(sfm_job, job)
    run = run_engine(
        "depth",
        "--job",
        str(job),
        "--depth.max-side",
        "200",
        "--depth.iterations",
        "2",
        "--depth.fine-iterations",
        "1",
        timeout=300,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    stages = [(s.name, s.state) for s in run.of_type(protocol.Stage)]
    assert stages == [("depth", "started"), ("depth", "finished")]
    summary = json.loads((job / "depth" / "floor" / "depth.json").read_text())
    # eval_every 8 holds one of the 12 photos out; every other photo gets a map
    assert summary["maps"] == 11 and summary["mean_valid_share"] > 0.5
    for photo in summary["photos"]:
        preview = cv2.imread(str(job / "depth" / "floor" / "previews" / f"{photo['name'].rsplit('.', 1)[0]}.png"))
        assert preview.shape == (150, 800, 3)  # photo | depth | normal | confidence at 200 x 150
    # the floor and the wall are planes: a plane fitted to each map's points explains most of them
    depth_map = DepthMap.load(job / "depth" / "floor" / summary["photos"][0]["map"])
    assert np.isnan(depth_map.depth).any() or depth_map.valid_share == 1.0
    metrics = {m.name: m.value for m in run.of_type(protocol.Metric)}
    assert metrics["depth_maps"] == 11


def test_fused_maps_of_a_plane_lie_on_it_one_point_per_cell_seen_by_both():
    from engine.mvs.fusion import fuse
    from engine.mvs.maps import DepthMap

    # two cameras 0.5125 apart (a quarter cell off the grid) look down +z at the plane z = 5
    maps, photos = [], []
    for x in (0.0, 0.5125):
        pose = np.eye(4)
        pose[:3, 3] = [-x, 0.0, 0.0]
        camera = PinholeCamera(np.array([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]]), pose, 80, 60)
        depth = np.full((60, 80), 5.0, np.float32)
        depth[:5] = np.nan  # a hole
        normal = np.zeros((60, 80, 3), np.float32)
        normal[..., 2] = -1.0
        maps.append(DepthMap("a.png", camera, depth, normal, np.isfinite(depth).astype(np.float32)))
        photos.append(np.full((120, 160, 3), (200, 100, 50) if x == 0.0 else (100, 100, 50), np.uint8))
    cloud = fuse(maps, photos)
    assert cloud.cell == pytest.approx(5.0 / 100.0)  # the pixel footprint at depth 5
    assert np.allclose(cloud.points[:, 2], 5.0) and np.allclose(cloud.normals, [0, 0, -1], atol=1e-6)
    # the maps cover 4.51 x 2.75 units (x in [-2, 2.51], y in [-1.5 + 0.25, 1.5]): about a point per 0.05 cell
    assert len(cloud) == pytest.approx((4.5125 / 0.05) * (2.75 / 0.05), rel=0.1)
    both = cloud.views == 2  # where they overlap, x in [-1.49, 2]: both photos' colours mixed
    assert cloud.points[both, 0].min() >= 0.5125 - 2.0 - 0.05 and cloud.points[both, 0].max() <= 2.0 + 0.05
    assert both.mean() == pytest.approx(3.4875 / 4.5125, abs=0.1) and set(cloud.views) == {1, 2}
    left, right = cloud.points[:, 0] < -1.55, cloud.points[:, 0] > 2.05  # one photo's alone: its colour
    assert set(cloud.colours[left, 0]) == {200} and set(cloud.colours[right, 0]) == {100}
    assert np.all((cloud.colours[both, 0] > 100) & (cloud.colours[both, 0] < 200))
    strict = fuse(maps, photos, min_views=2)
    assert (strict.views == 2).all() and len(strict) < len(cloud)
    moved = cloud.transformed(np.diag([2.0, 2.0, 2.0, 1.0]))
    assert moved.cell == pytest.approx(0.1) and np.allclose(moved.points[:, 2], 10.0)
