"""Restoration-draft fits (engine/drafts/fit.py): exact primitives with 20 % outliers give back
their parameters; the signed deviation is the distance to the ideal surface."""

import numpy as np
import pytest
import trimesh

from engine.core.primitives import Blocks, Box, Cylinder, Plane, deviation
from engine.drafts.elements import draft_of
from engine.drafts.fit import Samples, block_frames, fit_blocks, fit_box, fit_cylinder, fit_plane, upright_frame


def rotation(axis, degrees):
    return trimesh.transformations.rotation_matrix(np.radians(degrees), axis)


def samples_with_outliers(mesh: trimesh.Trimesh, share: float = 0.2, seed: int = 3) -> Samples:
    """The mesh's surface samples plus ``share`` of the total as random oriented points around it."""
    clean = Samples.from_mesh(mesh.vertices, mesh.faces, count=16_000, seed=seed)
    rng = np.random.default_rng(seed)
    k = int(len(clean) * share / (1 - share))
    low, high = clean.points.min(0) - 0.3, clean.points.max(0) + 0.3
    normals = rng.normal(size=(k, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return Samples(
        np.vstack([clean.points, rng.uniform(low, high, (k, 3))]),
        np.vstack([clean.normals, normals]),
        np.concatenate([clean.weights, np.full(k, clean.weights[0])]),
    )


def test_mesh_samples_cover_the_surface_by_area():
    box = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    samples = Samples.from_mesh(box.vertices, box.faces, count=40_000)
    assert samples.weights.sum() == pytest.approx(box.area)
    top = samples.normals[:, 2] > 0.99
    assert top.mean() == pytest.approx(2.0 / box.area, abs=0.01)  # the 2 x 1 top of a 7 m2 box
    assert np.allclose(samples.points[top, 2], 0.25)


def test_a_leaning_column_with_outliers_gives_radius_height_and_lean():
    column = trimesh.creation.cylinder(radius=0.22, height=2.2, sections=256)
    column.apply_transform(trimesh.transformations.translation_matrix((0.3, -0.2, 1.1)) @ rotation((1, 0, 0), 1.5))
    fit = fit_cylinder(samples_with_outliers(column), tolerance=0.005)
    assert isinstance(fit, Cylinder)
    assert fit.radius == pytest.approx(0.22, rel=0.002)
    assert fit.height == pytest.approx(2.2, rel=0.005)
    assert fit.lean_deg == pytest.approx(1.5, abs=0.05)
    assert np.allclose(fit.center, (0.3, -0.2, 1.1), atol=0.005)
    assert fit.axis[2] > 0.99
    assert fit.stats.within == pytest.approx(0.8, abs=0.02)  # the outliers are the 20 % off the surface


def test_an_upright_column_has_no_lean():
    column = trimesh.creation.cylinder(radius=0.18, height=4.0, sections=256)
    fit = fit_cylinder(samples_with_outliers(column), tolerance=0.005)
    assert fit.lean_deg < 0.05
    assert fit.radius == pytest.approx(0.18, rel=0.002) and fit.height == pytest.approx(4.0, rel=0.005)


def test_a_columns_shape_comes_from_its_measured_faces_and_its_height_from_all():
    """The lower third of a column was not measured (a hole of the depth maps the field filled)
    and lies 4 mm inside it, as the field's depth did on the bracket sample: fitted to every face
    the radius comes out that much small; with the faces' measured flags it is exact, and the
    height still spans the filled part."""
    sections, rings = 256, np.linspace(0.0, 1.2, 25)
    angle = np.arange(sections) * 2 * np.pi / sections
    radius = np.where(rings < 0.42, 0.22 - 0.004, 0.22)  # the filled part: 4 mm inside
    vertices = np.concatenate(
        [np.stack([r * np.cos(angle), r * np.sin(angle), np.full(sections, z)], 1) for r, z in zip(radius, rings)]
    )
    i, k = np.meshgrid(np.arange(len(rings) - 1), np.arange(sections), indexing="ij")
    a, b = i * sections + k, i * sections + (k + 1) % sections
    faces = np.concatenate(
        [np.stack([a, b, b + sections], -1), np.stack([a, b + sections, a + sections], -1)], 1
    ).reshape(-1, 3)
    inferred = vertices[faces, 2].min(1) < 0.42  # the faces up to the ring at 0.45 m
    assert 0.3 < inferred.mean() < 0.4
    everything = fit_cylinder(Samples.from_mesh(vertices, faces, count=16_000), tolerance=0.005)
    assert everything.radius < 0.22 * (1 - 0.004)  # pulled in by the filled third
    samples = Samples.from_mesh(vertices, faces, count=16_000, measured=~inferred)
    assert samples.measured_share() == pytest.approx(0.65, abs=0.02)  # 0.78 of the 1.2 m
    fit = fit_cylinder(samples, tolerance=0.005)
    assert fit.radius == pytest.approx(0.22, rel=0.0005)
    assert fit.height == pytest.approx(1.2, rel=0.01)  # the filled part is within the tolerance: it counts
    # the draft records the measured share; under half measured, every face shapes the fit
    record = draft_of("column", vertices, faces, 0.005, measured=~inferred)
    assert record["measured_share"] == pytest.approx(samples.measured_share(), abs=0.01)
    assert record["radius"] == pytest.approx(0.22, rel=0.0005)
    mostly_inferred = draft_of("column", vertices, faces, 0.005, measured=inferred)
    assert mostly_inferred["radius"] == pytest.approx(everything.radius, rel=0.002)


def test_a_rotated_beam_with_outliers_gives_its_box():
    beam = trimesh.creation.box(extents=(3.2, 0.32, 0.36))
    turn = rotation((0, 0, 1), 17) @ rotation((1, 0, 0), 4)
    beam.apply_transform(trimesh.transformations.translation_matrix((0.5, 0.1, 2.38)) @ turn)
    fit = fit_box(samples_with_outliers(beam), tolerance=0.005)
    assert isinstance(fit, Box)
    assert np.allclose(fit.size, (3.2, 0.36, 0.32), rtol=0.005)  # longest first
    assert np.allclose(fit.center, (0.5, 0.1, 2.38), atol=0.005)
    assert abs(fit.axes[0] @ turn[:3, 0]) > np.cos(np.radians(0.2))  # the length runs along the beam
    assert np.linalg.det(fit.axes) == pytest.approx(1.0) and fit.faces_seen == (2, 2, 2)


def test_a_box_on_the_ground_takes_its_unseen_base_from_the_extent():
    slab = trimesh.creation.box(extents=(0.8, 0.19, 1.5))
    slab.apply_transform(trimesh.transformations.translation_matrix((0, 0, 0.75)))
    open_bottom = slab.faces[slab.face_normals[:, 2] > -0.5]  # the base is on the ground: never seen
    fit = fit_box(samples_with_outliers(trimesh.Trimesh(slab.vertices, open_bottom)), tolerance=0.005)
    assert np.allclose(fit.size, (1.5, 0.8, 0.19), rtol=0.01)
    assert fit.center[2] == pytest.approx(0.75, abs=0.01)
    assert fit.faces_seen == (1, 2, 2)  # the height's base face was never seen: that size is what was seen


def test_a_tilted_wall_plane_with_outliers():
    wall = trimesh.creation.box(extents=(4.0, 2.4, 1e-4)).subdivide()
    turn = rotation((1, 0, 0), 88) @ rotation((0, 1, 0), 3)
    wall.apply_transform(trimesh.transformations.translation_matrix((0, 0.03, 1.2)) @ turn)
    fit = fit_plane(samples_with_outliers(wall), tolerance=0.005)
    assert isinstance(fit, Plane)
    assert np.degrees(np.arccos(abs(fit.normal @ turn[:3, 2]))) < 0.05
    assert abs((fit.origin - (0, 0.03, 1.2)) @ fit.normal) < 1e-3


def test_deviation_is_the_signed_distance_to_the_ideal_surface():
    cylinder = Cylinder(np.zeros(3), np.array([0.0, 0.0, 1.0]), 0.5, 2.0)
    assert np.allclose(deviation(cylinder, [[0.6, 0, 0.3], [0, 0.45, -0.7], [0, 0, 0]]), [0.1, -0.05, -0.5])
    plane = Plane(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0]))
    assert np.allclose(deviation(plane, [[5, 5, 1.02], [0, 0, 0.9]]), [0.02, -0.1])
    box = Box(np.zeros(3), np.eye(3), np.array([2.0, 1.0, 0.5]))
    assert np.allclose(deviation(box, [[1.1, 0, 0], [0, 0, 0.2], [1.3, 0.9, 0]]), [0.1, -0.05, 0.5])


def test_degenerate_input_is_refused_with_a_message():
    flat = Samples(np.zeros((10, 3)), np.tile([0.0, 0.0, 1.0], (10, 1)), np.ones(10))
    with pytest.raises(ValueError, match="normals point in different directions"):
        fit_cylinder(flat, 0.01)
    with pytest.raises(ValueError, match="at least 3 surface samples"):
        fit_plane(flat.subset(np.arange(10) < 2), 0.01)


def union_samples(parts, count=60_000) -> Samples:
    """The surface samples of a union of boxes ((mesh, Box) pairs): none inside another block."""
    whole = trimesh.util.concatenate([mesh for mesh, _ in parts])
    samples = Samples.from_mesh(whole.vertices, whole.faces, count=count)
    return samples.subset(np.all([deviation(box, samples.points) > -1e-4 for _, box in parts], axis=0))


def turned_box(size, centre, transform):
    mesh = trimesh.creation.box(extents=size)
    mesh.apply_transform(trimesh.transformations.translation_matrix(centre) @ transform)
    return mesh, Box(np.array(centre, float), transform[:3, :3].T, np.array(size, float))


def test_a_bracket_set_splits_into_its_blocks():
    """The sample bracket's blocks (a lu dou, two crossing gong, four dou; turned 17 degrees): each
    comes out as one box of its size, the two gong each whole across the other, and the boxes
    cover the surface."""
    turn = np.radians(17)

    def placed(size, centre, angle):
        x, y, z = centre
        moved = (x * np.cos(turn) - y * np.sin(turn), x * np.sin(turn) + y * np.cos(turn), z)
        return turned_box(size, moved, rotation((0, 0, 1), np.degrees(angle + turn)))

    parts = [
        placed((0.56, 0.56, 0.22), (0, 0, 2.31), 0.0),
        placed((1.3, 0.14, 0.16), (0, 0, 2.5), 0.0),
        placed((1.3, 0.14, 0.16), (0, 0, 2.5), np.pi / 2),
    ]
    parts += [
        placed((0.2, 0.2, 0.12), (0.55 * np.cos(a), 0.55 * np.sin(a), 2.64), 0.0) for a in np.arange(4) * np.pi / 2
    ]
    fit = fit_blocks(union_samples(parts), tolerance=0.005)
    assert isinstance(fit, Blocks) and len(fit.boxes) == 7  # one box a block, the crossing gong both whole

    def found(size):
        return [b for b in fit.boxes if np.allclose(np.sort(b.size), np.sort(size), atol=0.014)]

    assert len(found((0.56, 0.56, 0.22))) == 1 and len(found((0.2, 0.2, 0.12))) == 4
    gong = found((1.3, 0.14, 0.16))
    assert len(gong) == 2 and abs(gong[0].axes[gong[0].size.argmax()] @ gong[1].axes[gong[1].size.argmax()]) < 1e-3
    assert all(np.linalg.norm(b.center - (0, 0, 2.5)) < 0.005 for b in gong)
    assert fit.stats.within >= 0.99
    assert all(
        abs(abs(b.axes[0] @ [np.cos(turn), np.sin(turn), 0]) - 1) < 1e-3
        or abs(b.axes[0] @ [0, 0, 1]) > 0.999
        or abs(abs(b.axes[0] @ [-np.sin(turn), np.cos(turn), 0]) - 1) < 1e-3
        for b in fit.boxes
    )  # every block in the bracket's own frame


def test_a_block_turned_out_of_the_set_is_one_box_in_its_own_frame():
    """A beam-like gong with an ang through it, turned 20 degrees about the gong's width: the ang
    gets a frame of its own and comes out as one box of its size, not a staircase in the set's."""
    parts = [
        turned_box((1.3, 0.14, 0.16), (0, 0, 2.5), np.eye(4)),
        turned_box((0.56, 0.56, 0.22), (0, 0, 2.31), np.eye(4)),
        turned_box((1.2, 0.14, 0.14), (0.5, 0, 2.62), rotation((0, 1, 0), 20)),
    ]
    samples = union_samples(parts)
    frames = block_frames(samples)
    ang_axes = parts[2][1].axes
    assert len(frames) == 2
    assert np.abs(frames[1] @ ang_axes.T).max(1) == pytest.approx(np.ones(3), abs=2e-4)  # within about 1 degree
    fit = fit_blocks(samples, tolerance=0.005)
    turned = [b for b in fit.boxes if np.abs(b.axes @ ang_axes.T).max(1).min() > 0.9998]
    long_ones = [b for b in turned if b.size.max() > 0.8]
    assert len(long_ones) == 1
    assert np.sort(long_ones[0].size) == pytest.approx([0.14, 0.14, 1.2], abs=0.015)
    assert fit.stats.within >= 0.9


def test_the_benchmark_matches_crossing_blocks_one_to_one_in_their_own_orientation():
    """Two crossing gong share a centre and a size: one fitted box along x matches the gong along
    x only, and a second along y is needed for the other; a box 20 degrees off matches neither."""
    from engine.bench.drafts import match_blocks

    along_x = {"name": "x", "center": [0, 0, 2.5], "size": [1.3, 0.14, 0.16], "axes": np.eye(3).tolist()}
    along_y = {
        "name": "y",
        "center": [0, 0, 2.5],
        "size": [1.3, 0.14, 0.16],
        "axes": rotation((0, 0, 1), 90)[:3, :3].T.tolist(),
    }
    fitted_x = {"center": np.array([0.01, 0, 2.5]), "axes": np.eye(3), "size": np.array([1.31, 0.15, 0.16])}
    matches = match_blocks([fitted_x], [along_x, along_y])
    assert [(t, f) for t, f, _ in matches] == [(0, 0)]
    assert matches[0][2] == pytest.approx([0.01, 0.01, 0.0])
    fitted_y = {
        "center": np.array([0, 0, 2.5]),
        "axes": np.eye(3)[[1, 0, 2]] * [[1], [-1], [1]],
        "size": np.array([1.3, 0.14, 0.16]),
    }
    assert [(t, f) for t, f, _ in match_blocks([fitted_x, fitted_y], [along_x, along_y])] == [(0, 0), (1, 1)]
    off = {
        "center": np.array([0, 0, 2.5]),
        "axes": rotation((0, 0, 1), 20)[:3, :3].T,
        "size": np.array([1.3, 0.14, 0.16]),
    }
    assert match_blocks([off], [along_x, along_y]) == []
    too_long = {**fitted_x, "size": np.array([1.33, 0.14, 0.16])}
    assert match_blocks([too_long], [along_x]) == []


def test_a_blocks_frame_is_turned_upright_and_stays_right_handed():
    turn = rotation((0, 0, 1), 25)[:3, :3].T
    down = turn * np.array([[1.0], [-1.0], [-1.0]])  # the same axes, the second and the vertical one reversed
    assert np.linalg.det(down) == pytest.approx(1.0)
    upright = upright_frame(down)
    assert upright[2] @ [0, 0, 1] == pytest.approx(1.0)
    assert np.linalg.det(upright) == pytest.approx(1.0)
    assert np.allclose(np.abs(upright), np.abs(turn))
    assert np.array_equal(upright_frame(turn), turn)


def test_the_benchmark_compares_a_column_with_the_part_the_photos_see():
    """Four level cameras at 1.5 m, 2 m from a 2 m column: their lowest rays fall 0.5 per unit
    of depth, and the lowest point two cameras see lies between them (45 degrees round, at depth
    2 - 0.2 cos 45), so the photographed height is 2 - (1.5 - 0.5 x 1.859) = 1.429 m; a part
    one camera alone sees does not count."""
    from engine.bench.drafts import photographed
    from engine.core.camera import PinholeCamera
    from tests.synthetic import look_at

    radius, height, size, focal = 0.2, 2.0, 100, 100.0
    k = np.array([[focal, 0, size / 2], [0, focal, size / 2], [0, 0, 1.0]])
    cameras = {
        f"{i}": PinholeCamera(
            k, look_at(np.array([2 * np.cos(a), 2 * np.sin(a), 1.5]), np.array([0.0, 0.0, 1.5])), size, size
        )
        for i, a in enumerate(np.arange(4) * np.pi / 2)
    }

    class Truth:  # the depth maps of the column alone, as a sample's gt/depth holds them
        def __init__(self, cameras):
            self.cameras = cameras

        def depth(self, name):
            camera = self.cameras[name]
            origins, directions = camera.rays(camera.pixel_grid())
            a = (directions[:, :2] ** 2).sum(1)
            b = (origins[:, :2] * directions[:, :2]).sum(1)
            c = (origins[:, :2] ** 2).sum(1) - radius**2
            t = (-b - np.sqrt(np.maximum(b * b - a * c, 0))) / a
            z = origins[:, 2] + t * directions[:, 2]
            hit = (b * b - a * c > 0) & (z >= 0) & (z <= height)
            depth = np.where(hit, camera.to_camera(origins + t[:, None] * directions)[:, 2], 0.0)
            return depth.reshape(size, size)

    column = {
        "primitive": "cylinder",
        "radius": radius,
        "height": height,
        "center": [0, 0, height / 2],
        "axis": [0, 0, 1],
    }
    seen = photographed(column, Truth(cameras))
    assert seen["height"] == pytest.approx(2 - (1.5 - 0.5 * (2 - 0.2 * np.cos(np.pi / 4))), abs=0.015)
    assert 0.2 < seen["share"] < 0.715  # at most the 1.43 m of 2 m the cameras see, less the grazing sides
    assert "height" not in photographed(column, Truth(cameras), min_views=3)
