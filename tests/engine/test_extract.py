"""3D extraction: surfaces from fields, per-face labels, objects, baking, the package."""

import json
import shutil
import signal

import numpy as np
import pytest
import torch
from conftest import read_until, run_engine, start_engine

from engine.config import FieldConfig
from engine.core import gltf, package, protocol, taxonomy
from engine.core.camera import PinholeCamera
from engine.extract import bake, labels, split
from engine.extract import surface as extraction
from engine.extract.field_io import SavedField
from engine.extract.raster import rasterize
from engine.extract.report import upright_transform
from engine.field.data import View
from engine.field.render import Sampling
from engine.field.train import field_spec
from engine.files import inventory
from tests.field_scene import sphere_views
from tests.synthetic import look_at

RADIUS = 0.5


class AnalyticSphere(torch.nn.Module):
    """A solid sphere of radius 0.5 (density 2000 inside, half of it at the radius, the edge
    about 4 / ``sharpness`` wide), grey, labelled
    'column' on the upper half and 'wall' below."""

    def __init__(self, sharpness: float = 2000.0) -> None:
        super().__init__()
        self.spec = field_spec(FieldConfig())
        self.sharpness = sharpness

    def density(self, x):
        return 2000.0 * torch.sigmoid((RADIUS - x.norm(dim=-1)) * self.sharpness)

    def forward(self, x, d, semantic=True):
        out = {"sigma": self.density(x), "rgb": torch.full_like(x, 0.5)}
        if semantic:
            logits = torch.full((len(x), self.spec.n_semantic), -5.0)
            upper = x[:, 2] > 0
            logits[upper, taxonomy.element("column").id] = 5.0
            logits[~upper, taxonomy.element("wall").id] = 5.0
            logits[:, self.spec.n_elements] = 5.0  # damage: none
            out["semantic"] = logits
        return out


def sphere_field(sharpness: float = 2000.0) -> SavedField:
    model = AnalyticSphere(sharpness)
    return SavedField(model, model, None, np.eye(4), Sampling(96, 64, True), torch.device("cpu"))


def radii(surface: extraction.Surface) -> np.ndarray:
    return np.linalg.norm(surface.vertices, axis=1)


# ------------------------------------------------------------------ surfaces


def test_density_iso_surface_of_an_analytic_sphere_has_its_radius():
    saved = sphere_field(sharpness=100.0)  # smooth enough for the lattice (cell 0.021) to resolve
    views = sphere_views(8)
    region = extraction.mesh_region(saved, [v.camera for v in views], 96, 2)
    density = extraction.density_grid(saved, region)
    raw = extraction.marching_cubes(density, region.origin, region.spacing, 1000.0)
    # normals point out of the object
    outward = extraction.face_normals(raw.vertices, raw.faces) * raw.vertices[raw.faces].mean(1)
    surface = extraction.weld(raw)
    assert np.abs(radii(surface) - RADIUS).max() < 0.004
    assert (outward.sum(1) > 0).mean() > 0.99
    assert surface.area == pytest.approx(4 * np.pi * RADIUS**2, rel=0.02)


def test_fused_depths_of_an_analytic_sphere_have_its_radius():
    saved = sphere_field()
    views = sphere_views(12, size=(64, 48))
    region = extraction.mesh_region(saved, [v.camera for v in views], 96, 2)
    depths = extraction.render_depths(saved, views, 1.0)
    hit = np.isfinite(depths[0].depth)
    assert 0.1 < hit.mean() < 0.5  # the sphere fills part of each photo, the rest ends on nothing
    tsdf, weight = extraction.fuse_depths(depths, region, 2 * region.spacing)
    surface = extraction.fused_surface(tsdf, weight, region)
    # the band across the surface fuses the polar caps too, which the ring sees at grazing angles only
    assert surface.area > 0.95 * 4 * np.pi * RADIUS**2
    keep = extraction.consistent_faces(surface, depths, region.spacing, 3)
    assert 0.7 < keep.mean() < 0.8  # the poles, seen by fewer than three photos, go
    surface = extraction.weld(extraction.compact(extraction.Surface(surface.vertices, surface.faces[keep])))
    error = np.abs(radii(surface) - RADIUS)
    # lattice cell 0.021; the votes weighted by incidence: mean 0.13 cells (0.18 weighted equally)
    assert error.mean() < 0.15 * region.spacing and error.max() < 0.025
    # the ring of cameras sees the polar caps only at grazing angles: three quarters of the sphere
    assert 0.65 * 4 * np.pi * RADIUS**2 < surface.area < 1.02 * 4 * np.pi * RADIUS**2
    outward = extraction.face_normals(surface.vertices, surface.faces) * surface.vertices[surface.faces].mean(1)
    assert (outward.sum(1) > 0).mean() > 0.99


def test_a_fusion_vote_weighs_the_squared_cosine_of_its_pixels_incidence():
    """A camera facing a plane tilted 60 degrees: at the principal point the map's own normal
    makes 60 degrees with the ray, weight cos^2 = 0.25; a fronto-parallel plane weighs 1; a
    pixel with an unknown neighbour (a hole's or the map's border) weighs the floor."""
    camera = PinholeCamera(np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]]), np.eye(4), 64, 48)
    v, u = np.mgrid[0:48, 0:64]
    y = (v + 0.5 - 24) / 100.0
    # the plane z = 2 + y tan(60 deg) (camera frame): along a ray (x, y, 1) t, t = 2 / (1 - y tan 60)
    tilted = 2.0 / (1.0 - y * np.tan(np.radians(60)))
    weights = extraction.incidence_weights(camera, tilted)
    assert weights[24, 32] == pytest.approx(0.25, abs=0.01)
    flat = np.full((48, 64), 3.0)
    flat[10, 10] = np.nan
    weights = extraction.incidence_weights(camera, flat)
    assert weights[24, 32] == pytest.approx(1.0, abs=1e-3)
    assert weights[10, 11] == weights[0, 5] == pytest.approx(0.05)


def test_paving_seen_at_a_grazing_angle_fuses_whole_with_the_band_across_it():
    """Four cameras 0.35 above a plane look along it (incidence 66-80 degrees, as paving from standing
    height). With the truncation band along the rays the fused plane comes out in stripes (the lattice
    points beside it get no vote); stretched by 1 / cos(incidence) it is whole, as accurate."""
    k = np.array([[120.0, 0, 64], [0, 120.0, 48], [0, 0, 1]])
    views = []
    for x in (-0.3, -0.1, 0.1, 0.3):
        camera = PinholeCamera(
            k, look_at(np.array([x, -1.6, -0.15]), np.array([x * 0.5, 0.6, -0.5])), 128, 96, 0.05, 10.0
        )
        origins, directions = camera.rays(camera.pixel_grid())
        t = (-0.5 - origins[:, 2]) / directions[:, 2]
        points = origins + t[:, None] * directions
        on = (t > 0) & (np.abs(points[:, 0]) < 0.9) & (np.abs(points[:, 1]) < 0.9)
        depth = np.where(on, camera.to_camera(points)[:, 2], np.nan).reshape(96, 128).astype(np.float32)
        views.append(extraction.DepthView(camera, depth))
    cosines = extraction.incidence_cosines(views[0].camera, views[0].depth)
    assert 65 < np.degrees(np.arccos(np.median(cosines[cosines > 0]))) < 80
    region = extraction.points_region(extraction.measured_points(views), [v.camera for v in views], 128, 2)
    seen = np.isfinite(views[1].depth)
    covered, error = {}, {}
    for stretch in (1.0, 4.0):
        tsdf, weight = extraction.fuse_depths(views, region, 2 * region.spacing, stretch)
        surface = extraction.fused_surface(tsdf, weight, region)
        uv, z = views[1].camera.project(surface.vertices)
        raster = rasterize(uv[surface.faces], 128, 96, depth=z[surface.faces])
        covered[stretch] = ((raster.face >= 0) & seen).sum() / seen.sum()
        error[stretch] = np.abs(surface.vertices[:, 2] + 0.5).mean() / region.spacing
    assert covered[1.0] < 0.65 and covered[4.0] > 0.85, covered
    assert error[4.0] < 0.1 and error[4.0] < error[1.0] + 0.02, error


def test_far_votes_next_to_a_depth_edge_are_the_ones_marked():
    """A near square (depth 2) on a far background (depth 5): the background pixels within one
    pixel of the square are behind an edge, the square's own pixels and the rest are not."""
    depth = np.full((20, 20), 5.0, np.float32)
    depth[5:10, 5:10] = 2.0
    depth[15, 15] = np.nan
    edge = extraction.behind_edge(depth, truncation=0.1)
    ring = np.zeros((20, 20), bool)
    ring[4:11, 4:11] = True
    ring[5:10, 5:10] = False
    assert np.array_equal(edge, ring)


def test_where_measured_and_field_filled_votes_meet_the_measured_ones_set_the_surface():
    """Half the photos' maps of the sphere are measured, the other half come from a field whose
    depth lies 1.5 % short (in front of the sphere) and are marked as filled (confidence
    FIELD_WEIGHT): the fused sphere keeps the measured radius (measured: 0.05 cells out); with the
    filled maps at full weight it moves out by half a cell (0.48)."""
    saved = sphere_field()
    views = sphere_views(12, size=(64, 48))
    region = extraction.mesh_region(saved, [v.camera for v in views], 96, 2)
    exact = extraction.render_depths(saved, views, 1.0)

    def mean_radius(confidence):
        depths = [
            d
            if k % 2
            else extraction.DepthView(d.camera, d.depth * 0.985, np.full(d.depth.shape, confidence, np.float32))
            for k, d in enumerate(exact)
        ]
        tsdf, weight = extraction.fuse_depths(depths, region, 2 * region.spacing)
        surface = extraction.weld(extraction.fused_surface(tsdf, weight, region))
        return float(np.median(radii(surface)))

    measured_only = mean_radius(extraction.FIELD_WEIGHT)
    equal = mean_radius(1.0)
    assert abs(measured_only - RADIUS) < 0.1 * region.spacing
    assert equal - RADIUS > 0.2 * region.spacing  # what the weights prevent


def test_holes_in_the_maps_take_the_fields_depth_and_their_faces_are_marked_as_the_fields():
    """Maps of the sphere with a hole where multi-view stereo found nothing (the sphere's
    upper half in every photo): the field fills the hole, and the faces only the filled
    pixels end on are the field's (source = field); a view whose map disagrees with the
    field by 10 % is left as it is."""
    saved = sphere_field()
    views = sphere_views(12, size=(64, 48))
    exact = extraction.render_depths(saved, views, 1.0)
    maps = {}
    for view, rendered in zip(views, exact):
        depth = np.where(np.isfinite(rendered.depth), rendered.depth, np.nan).astype(np.float32)
        depth[:20] = np.nan  # the hole: the top rows
        maps[view.name] = extraction.DepthView(rendered.camera, depth)
    maps[views[5].name] = extraction.DepthView(exact[5].camera, maps[views[5].name].depth * 1.1)
    filled, only, records = extraction.field_filled_depths(saved, views, maps, 1.0)
    assert [r.view for r in records] == [v.name for v in views]
    first = filled[0].depth
    hole = np.isfinite(exact[0].depth[:20])
    assert hole.any() and np.isfinite(first[:20][hole]).all()
    assert np.allclose(first[:20][hole], exact[0].depth[:20][hole], rtol=1e-3)
    assert np.isnan(only[0].depth[20:]).all() and np.isfinite(only[0].depth[:20][hole]).all()
    assert np.all(filled[0].confidence[:20][hole] == extraction.FIELD_WEIGHT)
    assert np.all(filled[0].confidence[20:] == 1.0)
    assert records[5].filled_share == 0.0 and records[5].disagreement == pytest.approx(0.1, abs=0.01)
    assert np.isnan(only[5].depth).all()
    region = extraction.mesh_region(saved, [v.camera for v in views], 96, 2)
    tsdf, weight = extraction.fuse_depths(filled, region, 2 * region.spacing)
    surface = extraction.weld(extraction.fused_surface(tsdf, weight, region))
    measured = extraction.face_support(surface, list(maps.values()), region.spacing) >= 1
    from_field = ~measured & (extraction.face_support(surface, only, region.spacing) >= 1)
    centroids = surface.vertices[surface.faces].mean(1)
    assert from_field.mean() > 0.05 and measured.mean() > 0.3
    assert (centroids[from_field][:, 2] > 0).mean() > 0.9  # the filled faces are the upper part (the hole)
    # a field whose region of interest reaches (FILL_REACH times its half-size) to z = 0 fills
    # none of the upper hole
    import dataclasses

    reach = extraction.FILL_REACH
    saved.field.spec = dataclasses.replace(
        saved.field.spec, region_centre=(0.0, 0.0, -0.5 * reach), region_half=(1.0, 1.0, 0.5)
    )
    _, only, _ = extraction.field_filled_depths(saved, views, maps, 1.0)
    for view in only:
        pixels = np.isfinite(view.depth.reshape(-1))
        points = view.camera.unproject(view.camera.pixel_grid()[pixels], view.depth.reshape(-1)[pixels])
        assert (points[:, 2] <= 1e-6).all()
    assert sum(np.isfinite(v.depth).sum() for v in only) < 0.05 * np.isfinite(filled[0].depth[:20]).sum()


def test_floaters_go_and_small_holes_close():
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    speck = trimesh.creation.icosphere(subdivisions=1, radius=0.05)
    speck.apply_translation([3.0, 0, 0])
    both = trimesh.util.concatenate([sphere, speck])
    surface = extraction.Surface(np.asarray(both.vertices), np.asarray(both.faces))
    kept, removed = extraction.remove_small_components(surface, 0.01)
    assert removed == 1 and len(kept.faces) == len(sphere.faces)
    around = (kept.faces == 0).any(1)  # vertex 0 is one of the icosahedron's, five faces meet there
    holed = extraction.compact(extraction.Surface(kept.vertices, kept.faces[~around]))  # a hole of 5 edges
    loops = extraction.boundary_loops(holed.faces)
    assert [len(loop) for loop in loops] == [5]
    filled, count = extraction.fill_small_holes(holed, 8)
    assert count == 1 and extraction.boundary_loops(filled.faces) == []
    assert trimesh.Trimesh(filled.vertices, filled.faces).is_watertight
    assert extraction.fill_small_holes(holed, 4)[1] == 0  # larger than allowed: left open


def test_decimation_keeps_the_shape_within_the_budget():
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=5, radius=1.0)  # 20480 faces
    surface = extraction.decimate(extraction.Surface(np.asarray(sphere.vertices), np.asarray(sphere.faces)), 2000)
    assert 1800 <= len(surface.faces) <= 2000
    assert np.abs(radii(surface) - 1.0).max() < 0.02


# ------------------------------------------------------------------ labels and objects


def grid_mesh(nx: int, ny: int, size: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A flat nx x ny grid of squares (two triangles each) of side ``size`` in z = 0."""
    x, y = np.meshgrid(np.arange(nx + 1) * size, np.arange(ny + 1) * size, indexing="ij")
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)
    index = lambda i, j: i * (ny + 1) + j  # noqa: E731
    faces = []
    for i in range(nx):
        for j in range(ny):
            a, b, c, d = index(i, j), index(i + 1, j), index(i + 1, j + 1), index(i, j + 1)
            faces += [(a, b, c), (a, c, d)]
    return vertices, np.array(faces)


def test_splitting_a_two_label_mesh_gives_two_objects_with_their_areas():
    vertices, faces = grid_mesh(4, 2, 0.5)  # 2 m x 1 m
    centroids = vertices[faces].mean(1)
    element = np.where(centroids[:, 0] < 0.5, taxonomy.element("column").id, taxonomy.element("wall").id)
    damage = np.zeros(len(faces), int)
    crack = (centroids[:, 0] > 1.5) & (centroids[:, 1] < 0.5)
    damage[crack] = taxonomy.damage("crack").id
    objects = split.split_objects(element, damage, labels.face_adjacency(faces), extraction.face_areas(vertices, faces))
    assert [(o.name, o.kind, round(o.area, 9)) for o in objects] == [
        ("wall_01", "element", 1.5),
        ("column_01", "element", 0.5),
        ("crack_01", "damage", 0.25),
    ]
    assert objects[2].parent == "wall_01"


def test_two_separate_pieces_of_one_label_are_two_instances():
    left_v, left_f = grid_mesh(2, 2, 0.5)
    right_v = left_v + [5.0, 0, 0]
    vertices = np.concatenate([left_v, right_v, right_v[:1] + [0, 0, 0]])
    faces = np.concatenate([left_f, left_f + len(left_v)])
    element = np.full(len(faces), taxonomy.element("column").id)
    element[len(left_f) : len(left_f) + 2] = taxonomy.element("column").id
    objects = split.split_objects(
        element, np.zeros(len(faces), int), labels.face_adjacency(faces), extraction.face_areas(vertices, faces)
    )
    assert [(o.name, o.instance, len(o.faces)) for o in objects] == [("column_01", 1, 8), ("column_02", 2, 8)]


def test_smoothing_removes_speckles_but_keeps_large_regions():
    vertices, faces = grid_mesh(10, 10, 0.1)
    centroids = vertices[faces].mean(1)
    n = len(taxonomy.ELEMENTS)
    p = np.full((len(faces), n), 0.01)
    truth = np.where(centroids[:, 0] < 0.5, 4, 2)
    p[np.arange(len(faces)), truth] = 0.9
    rng = np.random.default_rng(0)
    noisy = rng.choice(len(faces), 12, replace=False)
    p[noisy] = 0.01
    p[noisy, 6] = 0.9  # isolated faces that say "beam"
    p /= p.sum(1, keepdims=True)
    damage_p = np.zeros((len(faces), len(taxonomy.DAMAGES)))
    damage_p[:, 0] = 1.0
    result = labels.label_faces(
        p, damage_p, vertices, faces, smoothing=2, min_island_share=0.01, damage_threshold=0.5, min_damage_share=0.001
    )
    assert (result.element == truth).all()
    assert (result.damage == 0).all()


class Cancelled(Exception):
    pass


def cancel_after(calls: int):
    """A progress callback that records its calls and raises on the ``calls``-th (a cancel)."""
    seen = []

    def progress(done, total):
        seen.append((done, total))
        if len(seen) == calls:
            raise Cancelled()

    progress.seen = seen
    return progress


def test_the_mesh_stages_labelling_steps_are_cancellation_points():
    """Labelling 133k faces ran for minutes without a cancellation point (SIGTERM was not
    honoured for 13 s): the field's labels go in chunks of faces, the photos' labels and the
    hole filling photo by photo, each step calling ``progress`` first."""
    from engine.extract.photo_labels import PhotoProbabilities, fuse_photo_probabilities

    saved = sphere_field(sharpness=100.0)
    views = sphere_views(4, size=(32, 24))
    region = extraction.mesh_region(saved, [v.camera for v in views], 32, 2)
    density = extraction.density_grid(saved, region)
    surface = extraction.weld(extraction.marching_cubes(density, region.origin, region.spacing, 1000.0))
    n = len(surface.faces)
    assert n > 1000
    whole = labels.query_faces(saved, surface.vertices, surface.faces, 0.01)
    progress = cancel_after(0)
    chunked = labels.query_faces(saved, surface.vertices, surface.faces, 0.01, progress=progress, chunk=250)
    assert progress.seen == [(start, n) for start in range(0, n, 250)]
    for key in ("rgb", "element", "damage"):
        assert np.allclose(getattr(chunked, key), getattr(whole, key), atol=1e-6)
    progress = cancel_after(2)
    with pytest.raises(Cancelled):
        labels.query_faces(saved, surface.vertices, surface.faces, 0.01, progress=progress, chunk=250)
    assert len(progress.seen) == 2
    photos = [
        PhotoProbabilities(
            v.camera,
            np.full((len(taxonomy.ELEMENTS), 24, 32), 1.0 / len(taxonomy.ELEMENTS)),
            np.full((len(taxonomy.DAMAGES), 24, 32), 1.0 / len(taxonomy.DAMAGES)),
        )
        for v in views
    ]
    progress = cancel_after(0)
    fused = fuse_photo_probabilities(surface.vertices, surface.faces, photos, progress=progress)
    assert progress.seen == [(i, 4) for i in range(4)] and fused.views.max() >= 1
    progress = cancel_after(3)
    with pytest.raises(Cancelled):
        fuse_photo_probabilities(surface.vertices, surface.faces, photos, progress=progress)
    exact = extraction.render_depths(saved, views, 1.0)
    maps = {
        v.name: extraction.DepthView(d.camera, np.where(np.isfinite(d.depth), d.depth, np.nan).astype(np.float32))
        for v, d in zip(views, exact)
    }
    progress = cancel_after(2)
    with pytest.raises(Cancelled):
        extraction.field_filled_depths(saved, views, maps, 1.0, progress=progress)
    assert progress.seen == [(0, 4), (1, 4)]


# ------------------------------------------------------------------ rasterising and baking


def test_rasterising_two_triangles_covers_every_pixel_once_and_keeps_the_nearer():
    square = np.array([[[0, 0], [8, 0], [8, 6]], [[0, 0], [8, 6], [0, 6]]], float)
    r = rasterize(square, 8, 6)
    assert (r.face >= 0).all()
    assert np.allclose(r.bary.sum(-1), 1.0, atol=1e-6)
    near = np.array([[[2, 1], [6, 1], [4, 5]]], float)
    both = np.concatenate([square, near])
    depth = np.array([[5.0] * 3, [5.0] * 3, [2.0] * 3])
    r = rasterize(both, 8, 6, depth=depth)
    assert r.face[3, 4] == 2 and r.depth[3, 4] == pytest.approx(2.0)
    assert r.face[0, 0] in (0, 1) and r.depth[0, 0] == pytest.approx(5.0)
    # the far triangle drawn last still loses
    r = rasterize(both[::-1], 8, 6, depth=depth[::-1])
    assert r.face[3, 4] == 0 and r.depth[3, 4] == pytest.approx(2.0)


def test_baking_a_plane_seen_by_one_photo_reproduces_its_pixels():
    import cv2

    rng = np.random.default_rng(1)
    photo = cv2.resize(rng.integers(0, 256, (12, 16, 3), dtype=np.uint8), (160, 120), interpolation=cv2.INTER_CUBIC)
    k = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])
    rotation = np.diag([1.0, -1.0, -1.0])  # looking straight down from above
    center = np.array([0.0, 0.0, 2.0])
    camera = View("top.png", photo, PinholeCamera.from_center(k, rotation, center, 160, 120, 0.1))
    vertices, faces = grid_mesh(8, 8, 0.125)
    vertices = vertices - [0.5, 0.5, 0.0]  # a 1 m square around the origin: 100 px in the photo's middle
    assert (extraction.face_normals(vertices, faces)[:, 2] > 0).all()
    depths = bake.depth_maps([camera], vertices, faces)
    atlas = bake.unwrap(vertices, faces, 512)
    baked = bake.bake(atlas, [camera], depths, np.ones((1, 3), np.float32), tolerance=0.01, top_views=3)
    assert baked.seen > 0.98
    image, covered = bake.render_textured(
        [{"vertices": atlas.vertices, "faces": atlas.faces, "uvs": atlas.uvs, "texture": baked.colour}], camera.camera
    )
    inner = np.zeros_like(covered)
    inner[14:106, 34:126] = True
    assert covered[inner].all()
    error = np.abs(image[inner] - photo[inner] / 255.0)
    assert error.mean() < 0.02 and np.percentile(error, 99) < 0.12


def test_exposure_gains_undo_a_brighter_photo():
    rng = np.random.default_rng(2)
    base = rng.integers(60, 200, (120, 160, 3)).astype(np.uint8)
    brighter = np.clip(base.astype(float) * 1.3, 0, 255).astype(np.uint8)
    k = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])
    rotation = np.diag([1.0, -1.0, -1.0])
    camera = PinholeCamera.from_center(k, rotation, [0.0, 0.0, 2.0], 160, 120, 0.1)
    cams = [View(f"{n}.png", img, camera) for n, img in enumerate((base, brighter))]
    vertices, faces = grid_mesh(8, 8, 0.25)
    vertices = vertices - [1.0, 1.0, 0.0]
    depths = bake.depth_maps(cams, vertices, faces)
    points = rng.uniform(-0.9, 0.9, (2000, 3)) * [1, 1, 0]
    normals = np.tile([0.0, 0.0, 1.0], (2000, 1))
    gains = bake.exposure_gains(cams, depths, points, normals, 0.01)
    assert gains[0] / gains[1] == pytest.approx(np.full(3, 1.3), rel=0.03)


# ------------------------------------------------------------------ files


def test_glb_round_trip(tmp_path):
    vertices, faces = grid_mesh(2, 1, 0.5)
    uvs = vertices[:, :2] / vertices[:, :2].max(0)
    gltf.write_glb(
        tmp_path / "a.glb",
        "wall_01",
        vertices,
        faces,
        uvs,
        texture_uri="../textures/a.png",
        extras={"label": "wall", "area": 0.5},
    )
    back = gltf.read_glb(tmp_path / "a.glb")
    assert back["name"] == "wall_01" and back["extras"] == {"label": "wall", "area": 0.5}
    assert np.allclose(back["vertices"], vertices, atol=1e-6) and (back["faces"] == faces).all()
    assert np.allclose(back["uvs"], uvs, atol=1e-6) and back["texture"] == "../textures/a.png"
    assert np.allclose(back["normals"], [0, 0, 1], atol=1e-6)
    raw = (tmp_path / "a.glb").read_bytes()
    assert raw[:4] == b"glTF" and int.from_bytes(raw[8:12], "little") == len(raw)
    (tmp_path / "bad.glb").write_bytes(b"nonsense")
    with pytest.raises(ValueError, match="bad.glb is not a glTF binary"):
        gltf.read_glb(tmp_path / "bad.glb")


def write_package(root, objects):
    root.mkdir(parents=True, exist_ok=True)
    (root / "report.json").write_text("{}")
    manifest = {"schema": package.SCHEMA, "objects": objects, "report": "report.json"}
    (root / package.MANIFEST).write_text(json.dumps(manifest))


def test_manifest_refuses_paths_outside_the_package(tmp_path):
    root = tmp_path / "export"
    (tmp_path / "outside.glb").write_bytes(b"x")
    write_package(root, [{"name": "wall_01", "glb": "../outside.glb", "textures": {}}])
    with pytest.raises(package.PackageError) as caught:
        package.read_manifest(root)
    assert str(caught.value) == (
        f"{root / 'manifest.json'}: object 'wall_01' glb '../outside.glb' points outside "
        "the package; a result package only refers to files inside its own folder"
    )
    write_package(root, [{"name": "wall_01", "glb": str(tmp_path / "outside.glb"), "textures": {}}])
    with pytest.raises(package.PackageError, match="is an absolute path"):
        package.read_manifest(root)
    (root / "objects").mkdir()
    (root / "objects" / "link.glb").symlink_to(tmp_path / "outside.glb")
    write_package(root, [{"name": "wall_01", "glb": "objects/link.glb", "textures": {}}])
    with pytest.raises(package.PackageError, match="resolves outside the package"):
        package.read_manifest(root)


def test_manifest_refuses_missing_files_and_other_schemas(tmp_path):
    root = tmp_path / "export"
    write_package(root, [{"name": "wall_01", "glb": "objects/wall_01.glb", "textures": {"color": "textures/w.png"}}])
    with pytest.raises(package.PackageError) as caught:
        package.read_manifest(root)
    assert str(caught.value) == (
        f"{root / 'manifest.json'}: object 'wall_01' glb 'objects/wall_01.glb' is missing; export the job again"
    )
    (root / "objects").mkdir()
    (root / "objects" / "wall_01.glb").write_bytes(b"x")
    with pytest.raises(package.PackageError, match="texture color 'textures/w.png' is missing"):
        package.read_manifest(root)
    (root / package.MANIFEST).write_text(json.dumps({"schema": 99, "objects": []}))
    with pytest.raises(package.PackageError, match="schema version 99, this reader knows 1"):
        package.read_manifest(root)
    with pytest.raises(package.PackageError, match="does not exist: not a result package"):
        package.read_manifest(tmp_path / "nowhere")


def level_camera(heading_deg: float, pitch_deg: float) -> np.ndarray:
    """cam_from_scene rotation of a camera without roll, looking along ``heading`` (from +x,
    about +z), pitched down by ``pitch``; rows: the camera's x, y (down in the image), z."""
    a, p = np.radians(heading_deg), np.radians(pitch_deg)
    forward = np.array([np.cos(a) * np.cos(p), np.sin(a) * np.cos(p), -np.sin(p)])
    right = np.array([np.sin(a), -np.cos(a), 0.0])
    return np.stack([right, np.cross(forward, right), forward])


def test_up_comes_from_level_cameras_whatever_their_pitch():
    from engine.extract.report import up_direction

    half_orbit = [level_camera(h, 20.0) for h in np.linspace(0, 180, 9)]  # all looking down 20 degrees
    assert np.allclose(up_direction(half_orbit), (0, 0, 1), atol=1e-9)
    mean_up = -np.mean([r[1] for r in half_orbit], axis=0)
    assert np.degrees(np.arccos(mean_up[2] / np.linalg.norm(mean_up))) > 5  # what the cameras' mean up says
    sweep = [level_camera(90.0, 12.0) for _ in range(6)]  # along a wall, one heading: pitch is not observable
    tilted = up_direction(sweep)
    assert np.degrees(np.arccos(tilted[2])) == pytest.approx(12.0, abs=1e-6) and abs(tilted[0]) < 1e-9
    ground = np.array([0.0, 0.0, 1.0])
    assert np.allclose(up_direction(sweep, ground), (0, 0, 1), atol=1e-9)
    assert np.allclose(up_direction(sweep, -ground), (0, 0, 1), atol=1e-9)  # the sign from the cameras


def test_upright_turns_the_cameras_up_to_plus_z_and_grounds_the_model():
    # cameras whose image "up" (-y) is the scene's +x
    tilt = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # rows: camera x, y, z in scene
    points = np.array([[0.0, 0.0, 0.0], [2.0, 1.0, 1.0], [1.0, -1.0, 3.0]])
    m = upright_transform([tilt, tilt], points)
    up = m[:3, :3] @ -tilt[1]
    assert np.allclose(up, [0, 0, 1])
    moved = points @ m[:3, :3].T + m[:3, 3]
    assert moved[:, 2].min() == pytest.approx(0.0)
    assert np.allclose((moved[:, :2].min(0) + moved[:, :2].max(0)) / 2, 0.0)
    assert np.allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3))


# ------------------------------------------------------------------ the stages, end to end

EXTRACT_ARGS = (
    "--field.steps",
    "150",
    "--field.batch-rays",
    "1024",
    "--field.s3im-patch-height",
    "32",
    "--field.levels",
    "3",
    "--field.finest-resolution",
    "48",
    "--field.eval-every",
    "6",
    "--field.eval-scale",
    "0.25",
    "--field.checkpoint-every",
    "1000",
    "--mesh.resolution",
    "64",
    "--mesh.depth-scale",
    "0.25",
    "--mesh.max-faces",
    "4000",
    "--texture.texels",
    "150000",
    "--texture.max-size",
    "256",
    "--mesh.keep-background",
    "true",
    "--depth.max-side",
    "200",
    "--depth.iterations",
    "2",
    "--depth.fine-iterations",
    "1",
    "--mesh.teach-steps",
    "12",
    "--ipsa.adapt-crop",
    "128",
)


@pytest.fixture(scope="module")
def extracted(sfm_job, tmp_path_factory):
    job = tmp_path_factory.mktemp("extract") / "job"
    shutil.copytree(sfm_job, job)
    run = run_engine("run", "--job", str(job), *EXTRACT_ARGS, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    return job, run


def test_the_pipeline_ends_in_a_checked_result_package(extracted):
    job, run = extracted
    stages = [(s.name, s.state) for s in run.of_type(protocol.Stage) if s.state != "skipped"]
    assert stages[-8:] == [
        ("mesh", "started"),
        ("mesh", "finished"),
        ("texture", "started"),
        ("texture", "finished"),
        ("drafts", "started"),
        ("drafts", "finished"),
        ("export", "started"),
        ("export", "finished"),
    ]
    (result,) = run.of_type(protocol.Result)
    assert result.path == str(job / "export" / "manifest.json") and result.stage == "export"
    manifest = package.read_manifest(job / "export")
    assert manifest["units"] == "unscaled" and manifest["up"] == "+Z"
    assert len(manifest["cameras"]) == 12 and {c["name"] for c in manifest["cameras"]} == {
        f"view{i:02d}.png" for i in range(12)
    }
    objects = manifest["objects"]
    assert objects and all(o["kind"] in ("element", "damage") for o in objects)
    mesh = json.loads((job / "mesh" / "floor" / "mesh.json").read_text())
    assert [o["name"] for o in mesh["objects"]] == [o["name"] for o in objects]
    for entry in objects:
        glb = gltf.read_glb(job / "export" / entry["glb"])
        assert glb["extras"]["label"] == entry["label"] and glb["extras"]["area"] == entry["area"]
        assert glb["texture"] == f"../{entry['textures']['color']}"
        assert glb["uvs"].min() >= 0 and glb["uvs"].max() <= 1 and len(glb["faces"]) == entry["faces"]
        assert np.allclose(glb["vertices"].min(0), entry["bbox_min"], atol=1e-4)
        assert set(entry["textures"]) == {"color", "label", "damage"}
    lowest = min(o["bbox_min"][2] for o in objects)
    assert lowest == pytest.approx(0.0, abs=1e-4)


def glb_document(path) -> dict:
    """The JSON chunk of a .glb, read with nothing of ours."""
    import struct

    raw = path.read_bytes()
    (length,) = struct.unpack_from("<I", raw, 12)
    return json.loads(raw[20 : 20 + length])


def test_each_set_exports_files_that_other_tools_open(extracted):
    import laspy
    import pycolmap
    import trimesh

    job, _ = extracted
    root = job / "export"
    manifest = package.read_manifest(root)
    (set_entry,) = manifest["sets"]
    files_of = set_entry["exchange"]
    objects = {o["id"]: o for o in manifest["objects"]}
    # one self-contained .glb: a node per object with its extras, every texture inside the file
    document = glb_document(root / files_of["glb"])
    assert [n["name"] for n in document["nodes"]] == list(objects)
    assert all("uri" not in image and "bufferView" in image for image in document["images"])
    assert [n["extras"]["label"] for n in document["nodes"]] == [o["label"] for o in objects.values()]
    scene = trimesh.load(root / files_of["glb"])
    assert sorted(scene.geometry) == sorted(objects)
    for name, geometry in scene.geometry.items():
        entry = objects[name]
        assert len(geometry.faces) == entry["faces"]
        texture = geometry.visual.material.baseColorTexture
        assert texture.size == tuple(png_size(root / entry["textures"]["color"]))
        y_up = geometry.vertices  # trimesh keeps glTF's y-up (x, z, -y): back to z-up
        z_up = np.stack([y_up[:, 0], -y_up[:, 2], y_up[:, 1]], 1)
        assert np.allclose(z_up.min(0), entry["bbox_min"], atol=1e-4)
    # OBJ + MTL: the same objects, textured, z-up as the package
    obj = trimesh.load(root / files_of["obj"])  # a geometry per material: one per object
    assert sorted(obj.geometry) == sorted(objects)
    for name, geometry in obj.geometry.items():
        assert len(geometry.faces) == objects[name]["faces"]
        assert geometry.visual.material.image.size == tuple(png_size(root / objects[name]["textures"]["color"]))
        assert np.allclose(geometry.bounds[0], objects[name]["bbox_min"], atol=1e-4)
    # the dense cloud: PLY and LAZ hold the same points, near the exported surface
    cloud = trimesh.load(root / files_of["points_ply"])
    laz = laspy.read(root / files_of["points_laz"])
    assert len(cloud.vertices) == laz.header.point_count == files_of["points"] > 1000
    assert np.abs(np.stack([laz.x, laz.y, laz.z], 1) - cloud.vertices).max() <= laz.header.scales.max()
    assert np.array_equal(np.asarray(laz.red) // 257, cloud.colors[:, 0])
    mesh = trimesh.util.concatenate([g for name, g in obj.geometry.items() if objects[name]["kind"] == "element"])
    sample = cloud.vertices[np.random.default_rng(0).choice(len(cloud.vertices), 2000, replace=False)]
    from scipy.spatial import cKDTree

    surface, _ = trimesh.sample.sample_surface(mesh, 200000, seed=0)
    distance, _ = cKDTree(surface).query(sample)
    diagonal = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
    assert np.median(distance) < 0.01 * diagonal and files_of["point_spacing"] < 0.02 * diagonal
    # COLMAP's own reader takes the model: cameras where the manifest has them, points reproject
    model = pycolmap.Reconstruction(str(root / files_of["colmap"]))
    cameras = {c["name"]: np.asarray(c["cam_from_world"]) for c in manifest["cameras"]}
    assert sorted(i.name for i in model.images.values()) == sorted(cameras)
    for image in model.images.values():
        expected = cameras[image.name]
        assert np.allclose(image.projection_center(), -expected[:3, :3].T @ expected[:3, 3], atol=1e-6)
        assert np.allclose(image.cam_from_world().rotation.matrix(), expected[:3, :3], atol=1e-6)
    errors = reprojection_errors(model)
    assert len(model.points3D) == files_of["colmap_counts"]["points"] > 50 and np.median(errors) < 1.0


def reprojection_errors(model) -> np.ndarray:
    return np.array(
        [
            np.linalg.norm(
                model.images[e.image_id].project_point(p.xyz) - model.images[e.image_id].points2D[e.point2D_idx].xy
            )
            for p in model.points3D.values()
            for e in p.track.elements
        ]
    )


def test_the_colmap_model_goes_to_the_photos_own_size_and_names(extracted, tmp_path):
    import pycolmap

    from engine.sfm.colmap_text import write_text_model

    job, _ = extracted
    solved = pycolmap.Reconstruction(str(job / "sfm" / "floor" / "sparse"))
    names = {i.name: f"IMG {n:04d}.JPG" for n, i in enumerate(solved.images.values())}
    scales = dict.fromkeys(names, 0.5)  # the working images were half the photos' size
    similarity = np.eye(4)
    similarity[:3, :3] = 2.0 * np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    similarity[:3, 3] = [1.0, 2.0, 3.0]
    counts = write_text_model(solved, tmp_path, similarity, names, scales)
    model = pycolmap.Reconstruction(str(tmp_path))
    assert counts == {"cameras": 1, "images": len(names), "points": len(solved.points3D)}
    (camera,), (original,) = model.cameras.values(), solved.cameras.values()
    assert (camera.width, camera.height) == (2 * original.width, 2 * original.height)
    assert camera.params[0] == pytest.approx(2 * original.params[0])
    for image in solved.images.values():
        moved = next(i for i in model.images.values() if i.name == names[image.name].replace(" ", "_"))
        expected = similarity[:3, :3] @ image.projection_center() + similarity[:3, 3]
        assert np.allclose(moved.projection_center(), expected, atol=1e-6)
    assert np.median(reprojection_errors(model)) == pytest.approx(2 * np.median(reprojection_errors(solved)), rel=1e-3)


def png_size(path) -> tuple[int, int]:
    from PIL import Image

    with Image.open(path) as image:
        return image.size


def test_the_mesh_labels_teach_the_network_which_labels_again(extracted):
    job, _ = extracted
    mesh = json.loads((job / "mesh" / "floor" / "mesh.json").read_text())
    field = json.loads((job / "field" / "floor" / "field.json").read_text())
    teaching = mesh["teaching"]
    held = len(field["held_out"])
    assert held >= 1 and teaching["held_out_photos"] == held and teaching["photos"] == 12 - held
    assert teaching["steps"] == 12 and teaching["seconds"] > 0
    assert 0.2 < teaching["labelled_share"] <= 1.0
    for key in (
        "held_out_agreement_before",
        "held_out_agreement_after",
        "train_agreement_before",
        "train_agreement_after",
    ):
        assert 0.0 <= teaching[key] <= 1.0, key
    assert 0 <= teaching["faces_changed"] <= mesh["faces"] and 0.0 <= teaching["area_changed_share"] <= 1.0
    checks = mesh["damage_checks"]
    assert (
        checks["regions"] == len(checks["per_region"])
        and checks["kept"] + sum(checks["gone"].values()) == checks["regions"]
    )
    # the condition report says both
    (quality,) = json.loads((job / "export" / "report.json").read_text())["quality"]
    assert quality["label_teaching"] == {
        k: teaching[k] for k in ("faces_changed", "held_out_agreement_before", "held_out_agreement_after")
    }
    assert quality["damage_checks"] == {k: v for k, v in checks.items() if k != "per_region"}


def test_every_element_with_a_primitive_gets_a_draft_in_the_package(extracted):
    from engine.core.primitives import PRIMITIVES, deviation, primitive_of

    job, _ = extracted
    manifest = package.read_manifest(job / "export")
    report = json.loads((job / "export" / "report.json").read_text())
    drafted = [o for o in manifest["objects"] if o["kind"] == "element" and o["label"] in PRIMITIVES]
    assert drafted, "the floor scene has walls or ground"
    assert {o["id"] for o in manifest["objects"] if "draft" in o} == {o["id"] for o in drafted if o["faces"] >= 8}
    fitted = [o for o in drafted if "draft" in o and "failed" not in o["draft"]]
    assert [r["object"] for r in report["drafts"]] == [o["id"] for o in fitted]
    for entry in fitted:
        draft = entry["draft"]
        assert draft["primitive"] == PRIMITIVES[entry["label"]]
        # the deviation statistics are those of the object's exported surface (its package frame)
        glb = gltf.read_glb(job / "export" / entry["glb"])
        distance = np.abs(deviation(primitive_of(draft), glb["vertices"]))
        assert np.median(distance) <= draft["deviation"]["max"] + 1e-9
        assert 0.0 <= draft["outlier_share"] <= 1.0 and draft["deviation"]["tolerance"] > 0
    import csv

    with open(job / "export" / "report.csv", newline="") as stream:
        csv_rows = {(row["set"], row["object"]): row for row in csv.DictReader(stream)}
    for entry in manifest["objects"]:
        row, draft = csv_rows[entry["set"], entry["name"]], entry.get("draft")
        if draft is None or "failed" in draft:
            assert row["draft_primitive"] == "" and row["draft_rms"] == ""
            continue
        assert row["draft_primitive"] == draft["primitive"]
        assert float(row["draft_rms"]) == pytest.approx(draft["deviation"]["rms"], rel=1e-9)
        if draft["primitive"] == "plane":
            assert [float(row[f"draft_normal_{a}"]) for a in "xyz"] == pytest.approx(draft["normal"])


def test_the_report_areas_add_up_to_the_mesh_area(extracted):
    job, _ = extracted
    report = json.loads((job / "export" / "report.json").read_text())
    (quality,) = report["quality"]
    elements = [o for o in report["objects"] if o["kind"] == "element"]
    # background kept as objects here, so element objects tile the whole surface
    assert sum(o["area"] for o in elements) == pytest.approx(quality["surface_area"], rel=1e-4)
    for o in elements:
        damaged = sum(v["area"] for v in o["damage"].values())
        assert damaged <= o["area"] + 1e-9
        for v in o["damage"].values():
            assert v["share"] == pytest.approx(v["area"] / o["area"], abs=1e-5)
    rows = (job / "export" / "report.csv").read_text().splitlines()
    assert rows[0].startswith("set,object,kind,label,instance,parent,units,area,")
    assert len(rows) == 1 + len(report["objects"])
    assert quality["held_out_psnr_db"] is not None and 0 < quality["texture_seen_share"] <= 1


def test_a_rerun_skips_the_finished_extraction(extracted, tmp_path):
    job, _ = extracted
    copy = tmp_path / "job"
    shutil.copytree(job, copy)
    run = run_engine("run", "--job", str(copy), *EXTRACT_ARGS, timeout=120)
    assert run.returncode == 0
    assert {s.name for s in run.of_type(protocol.Stage) if s.state != "skipped"} == set()
    rerun = run_engine("run", "--job", str(copy), *EXTRACT_ARGS, "--texture.max-size", "128", timeout=300)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    assert [s.name for s in rerun.of_type(protocol.Stage) if s.state == "finished"] == ["texture", "export"]
    # a typed scale (the add-on's Scale from Distance) redoes only the package: metres, lengths x 2.5
    before = package.read_manifest(copy / "export")
    before_report = json.loads((copy / "export" / "report.json").read_text())
    scaled = run_engine(
        "run",
        "--job",
        str(copy),
        *EXTRACT_ARGS,
        "--texture.max-size",
        "128",
        "--export.typed-scale",
        "floor=2.5",
        timeout=300,
    )
    assert scaled.returncode == 0, scaled.stderr[-2000:]
    assert [s.name for s in scaled.of_type(protocol.Stage) if s.state == "finished"] == ["drafts", "export"]
    after = package.read_manifest(copy / "export")
    report = json.loads((copy / "export" / "report.json").read_text())
    (set_entry,) = after["sets"]
    assert after["units"] == report["units"] == "metres" and set_entry["scale_source"] == "typed distance"
    assert set_entry["metres_per_unit"] == 2.5
    for old, new in zip(before["objects"], after["objects"]):
        assert new["area"] == pytest.approx(6.25 * old["area"], rel=1e-4)
        assert np.allclose(new["bbox_max"], 2.5 * np.array(old["bbox_max"]), atol=1e-4)
        assert gltf.read_glb(copy / "export" / new["glb"])["extras"]["units"] == "metres"
        if "draft" in new and "failed" not in new["draft"]:  # fitted again in metres: the absolute tolerance
            assert new["draft"]["deviation"]["tolerance"] == 0.005
    for old, new in zip(before_report["damage"]["floor"].values(), report["damage"]["floor"].values()):
        assert new["area"] == pytest.approx(6.25 * old["area"], rel=1e-4)
    for old, new in zip(before["cameras"], after["cameras"]):  # rigid poses, the same photo projection
        pose, old_pose = np.array(new["cam_from_world"]), np.array(old["cam_from_world"])
        assert np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-6)
        point = np.array([0.1, 0.2, 0.3, 1.0])
        a, b = old_pose @ point, pose @ np.append(2.5 * point[:3], 1.0)
        assert np.allclose(a[:2] / a[2], b[:2] / b[2], atol=1e-6)


def test_sigterm_while_labelling_cancels_the_mesh_stage_and_a_rerun_finishes_it(extracted, tmp_path):
    job, _ = extracted
    copy = tmp_path / "job"
    shutil.copytree(job, copy)
    args = (*EXTRACT_ARGS, "--mesh.smoothing", "3")  # a new mesh configuration: the stage runs again
    process = start_engine("run", "--job", str(copy), *args)
    read_until(
        process,
        lambda m: isinstance(m, protocol.Progress) and m.stage == "mesh" and "semantic field's labels" in m.message,
        timeout=300,
    )
    process.send_signal(signal.SIGTERM)
    rest = [protocol.decode(line) for line in process.stdout]
    process.wait(timeout=30)
    assert process.returncode == protocol.EXIT_CANCELLED and rest[-1] == protocol.Cancelled("mesh")
    assert not [m for m in rest if isinstance(m, protocol.Stage) and m.state == "finished"]
    rerun = run_engine("run", "--job", str(copy), *args, timeout=300)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    assert [s.name for s in rerun.of_type(protocol.Stage) if s.state == "finished"] == [
        "mesh",
        "texture",
        "drafts",
        "export",
    ]


def test_a_field_without_a_surface_is_a_clear_error():
    region = extraction.Region(np.ones((4, 4, 4), bool), np.full(3, -1.0), 0.5, (5, 5, 5))
    empty = np.ones((5, 5, 5), np.float32)
    with pytest.raises(ValueError, match=r"^the fused depth maps hold no surface \(no observed sign change\)$"):
        extraction.fused_surface(empty, np.ones_like(empty), region)
    with pytest.raises(ValueError, match="never crosses the surface level 50 in the region"):
        extraction.marching_cubes(np.zeros((5, 5, 5), np.float32), region.origin, 0.5, 50.0)


@pytest.fixture(scope="module")
def metric_job(tmp_path_factory):
    """The synthetic floor and wall with ArUco markers, through every stage in metres."""
    from tests.synthetic import render_scene

    root = tmp_path_factory.mktemp("metric")
    scene = render_scene(root / "floor", views=12, marker_size=0.15)  # 640 x 480: markers big enough to read
    job = root / "job"
    run = run_engine(
        "run",
        "--job",
        str(job),
        "--photos",
        f"floor={scene.images['view00.png'].parent}",
        "--sfm.marker-size-m",
        "0.15",
        *EXTRACT_ARGS,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    return job, scene


def test_a_scaled_job_exports_metres(metric_job):
    from engine.core.geometry import align_similarity

    job, scene = metric_job
    manifest = package.read_manifest(job / "export")
    assert manifest["units"] == "metres" and manifest["sets"][0]["scale_source"] == "markers"
    report = json.loads((job / "export" / "report.json").read_text())
    assert report["units"] == "metres"
    cameras = {c["name"]: np.asarray(c["cam_from_world"]) for c in manifest["cameras"]}
    names = sorted(cameras)
    ours = np.array([-cameras[n][:3, :3].T @ cameras[n][:3, 3] for n in names])
    truth = np.array([scene.centers()[n] for n in names])
    # the package is in metres: only a rigid move away from the true frame
    assert align_similarity(ours, truth).scale == pytest.approx(1.0, abs=0.01)
    areas = {}
    for entry in manifest["objects"]:
        glb = gltf.read_glb(job / "export" / entry["glb"])
        areas[entry["id"]] = extraction.face_areas(glb["vertices"], glb["faces"]).sum()
    for row in report["objects"]:
        if row["kind"] == "element":  # damage copies sit a little off the surface: not compared
            assert row["area"] == pytest.approx(areas[row["id"]], rel=1e-4)
    # the dense cloud is in metres too: moved onto the true frame, it lies on the floor and the wall
    import laspy

    from tests.synthetic import WALL_Y

    move = align_similarity(ours, truth)
    laz = laspy.read(job / "export" / manifest["sets"][0]["exchange"]["points_laz"])
    assert laz.header.scales.tolist() == [1e-4] * 3
    points = move.apply(np.stack([laz.x, laz.y, laz.z], 1))
    off_surface = np.minimum(np.abs(points[:, 2]), np.abs(points[:, 1] - WALL_Y))
    assert len(points) > 1000 and np.median(off_surface) < 0.01 and np.mean(off_surface < 0.05) > 0.95


def test_the_field_records_its_split_and_the_later_stages_follow_it(extracted, tmp_path):
    job, _ = extracted
    field = json.loads((job / "field" / "floor" / "field.json").read_text())
    depth = json.loads((job / "depth" / "floor" / "depth.json").read_text())
    # eval-every 6 of the 12 photos: the 4th and the 10th held out, by the depth stage and the field alike
    assert field["held_out"] == depth["held_out"] == ["view03.png", "view09.png"]
    assert field["train"] == [f"view{i:02d}.png" for i in range(12) if i not in (3, 9)]
    assert [row["view"] for row in field["eval"]["views"]] == field["held_out"]
    texture = json.loads((job / "texture" / "floor" / "texture.json").read_text())
    assert texture["photos"] == 10
    # the texture stage reads the split from the field's record, not from the configuration
    copy = tmp_path / "job"
    shutil.copytree(job, copy)
    record = copy / "field" / "floor" / "field.json"
    record.write_text(json.dumps({**field, "held_out": ["view00.png"]}))
    # an edit by hand is damage to the engine (its record lists every file's size and hash): list it anew
    stage_record = json.loads((copy / "field" / "record.json").read_text())
    (copy / "field" / "record.json").write_text(json.dumps({**stage_record, "files": inventory(copy / "field")}))
    run = run_engine("texture", "--job", str(copy), "--force", *EXTRACT_ARGS, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert json.loads((copy / "texture" / "floor" / "texture.json").read_text())["photos"] == 11


def test_the_same_job_on_two_local_ray_workers_gives_the_same_package(extracted, sfm_job, tmp_path):
    """Issue 36, item 4: the depth maps made on a local 2-CPU Ray instance, and everything after them,
    are the package made in one process, file for file."""
    job, _ = extracted
    other = tmp_path / "job"
    shutil.copytree(sfm_job, other)
    run = run_engine("run", "--job", str(other), *EXTRACT_ARGS, "--workers", "2", timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    ours, theirs = (
        sorted(p.relative_to(j / "export") for p in (j / "export").rglob("*") if p.is_file()) for j in (job, other)
    )
    assert ours == theirs and len(ours) > 10
    differ = [str(p) for p in ours if (job / "export" / p).read_bytes() != (other / "export" / p).read_bytes()]
    # the stage's own record (its timings) and the manifest's time of making, nothing else
    assert sorted(differ) == ["manifest.json", "record.json"]
    manifests = [json.loads((j / "export" / "manifest.json").read_text()) for j in (job, other)]
    for manifest in manifests:
        manifest.pop("created")
    assert manifests[0] == manifests[1]
    events = [json.loads(line) for line in (other / "events.jsonl").read_text().splitlines()]
    assert any("2 local Ray workers" in e.get("message", "") for e in events if e["type"] == "progress")
