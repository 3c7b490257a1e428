"""The ground plane from the geometry (engine/extract/ground.py): found under a scene that
stands on paving, absent under a bracket set in the air, and weighed against the photos."""

import numpy as np
import pytest
import trimesh

from engine.extract import ground
from engine.extract.surface import face_areas, face_normals

UP = np.array([0.0, 0.0, 1.0])


def _faces(*meshes):
    joined = trimesh.util.concatenate(meshes)
    v, f = np.asarray(joined.vertices), np.asarray(joined.faces)
    return v[f].mean(1), face_normals(v, f), face_areas(v, f)


def _floor(size=4.0, tilt_deg=0.0):
    floor = trimesh.creation.box((size, size, 0.02))
    floor.apply_translation((0, 0, -0.01))
    floor = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(floor.vertices, floor.faces, 0.25))
    floor.apply_transform(trimesh.transformations.rotation_matrix(np.radians(tilt_deg), (1, 0, 0)))
    return floor


def _block(x, z, size=0.6):
    block = trimesh.creation.box((size, size, size))
    block.apply_translation((x, 0, z + size / 2))
    return block


@pytest.mark.parametrize("tilt_deg", [0.0, 4.0])
def test_the_plane_under_blocks_on_paving_is_found_and_only_the_paving_is_cued(tilt_deg):
    centroids, normals, areas = _faces(_floor(tilt_deg=tilt_deg), _block(-1.0, 0.0), _block(1.0, 0.0, 1.2))
    plane = ground.fit_ground_plane(centroids, normals, areas, UP)
    assert plane is not None
    assert np.degrees(np.arccos(plane.normal @ UP)) == pytest.approx(tilt_deg, abs=0.5)
    assert abs(plane.offset) < 0.02 and plane.share > 0.5
    width = 0.02 * np.ptp(centroids @ UP)
    cue = ground.ground_cue(centroids, normals, plane, width)
    on_floor = (np.abs(centroids @ plane.normal - plane.offset) < 0.015) & (normals @ plane.normal > 0.99)
    block_tops = (centroids[:, 2] > 0.5) & (normals[:, 2] > 0.99)
    assert cue[on_floor].min() == 1.0 and cue[block_tops].max() == 0.0
    assert cue[np.abs(normals[:, 2]) < 0.1].max() == 0.0  # the blocks' sides are no ground


def test_a_bracket_set_in_the_air_has_no_ground():
    centroids, normals, areas = _faces(_block(0.0, 1.0), _block(0.0, 1.6, 0.4), _block(0.7, 1.6, 0.4))
    assert ground.fit_ground_plane(centroids, normals, areas, UP) is None


def test_the_cue_outweighs_photos_that_call_the_paving_wall_and_leaves_the_rest():
    p = np.array([[0.1, 0.1, 0.7, 0.1] + [0.0] * 8, [0.0, 0.05, 0.9, 0.05] + [0.0] * 8])
    mixed = ground.apply_ground_cue(p, np.array([1.0, 0.0]), 0.8)
    assert ground.GROUND == 1
    assert mixed[0].argmax() == 1 and mixed[0, 1] == pytest.approx(0.82)
    assert np.allclose(mixed[1], p[1]) and np.allclose(mixed.sum(1), 1.0)
