"""The fusion volume a block at a time (engine/extract/blocks.py): the whole lattice's surface,
only the blocks the region reaches, views culled by the block's box, seams merged by edge."""

import numpy as np
from test_extract import sphere_field

from engine.core.camera import PinholeCamera
from engine.extract import blocks
from engine.extract import surface as extraction
from tests.field_scene import sphere_views


def test_blocks_give_the_surface_of_the_whole_lattice():
    saved = sphere_field()
    views = sphere_views(12, size=(64, 48))
    region = extraction.mesh_region(saved, [v.camera for v in views], 96, 2)
    depths = extraction.render_depths(saved, views, 1.0)
    band = 2 * region.spacing
    tsdf, weight = extraction.fuse_depths(depths, region, band)
    whole = extraction.fused_surface(tsdf, weight, region)
    cut = blocks.fused_blocks(depths, region, band, block=32)  # 97 points across: 3 blocks a side, 2 seams
    assert len(blocks.reaching_blocks(region, 32)) > 8
    assert len(cut.faces) == len(whole.faces)
    # vertices within 1e-4 of a cell of a lattice point are one there (measured: 4 of 10774)
    assert len(whole.vertices) - 10 <= len(cut.vertices) <= len(whole.vertices)
    from scipy.spatial import cKDTree

    apart, _ = cKDTree(whole.vertices).query(cut.vertices)
    assert apart.max() < 1e-4 * region.spacing  # float32 rounding of the contour's vertices
    assert abs(cut.area - whole.area) < 1e-6 * whole.area
    # the seams are closed: as many boundary loops (the uncovered poles' rims) as the whole lattice's
    assert len(extraction.boundary_loops(cut.faces)) == len(extraction.boundary_loops(whole.faces))


def test_only_the_blocks_the_region_reaches_are_visited():
    mask = np.zeros((8, 8, 8), bool)
    mask[0, 0, 0] = True  # one coarse cell in the box's corner
    region = extraction.Region(mask, np.full(3, -1.0), 2.0 / 128, (129, 129, 129))
    reached = blocks.reaching_blocks(region, 32)
    assert [tuple(r) for r in reached] == [(0, 0, 0)]  # of 64 blocks; the cell is 16 lattice cells wide
    mask[0, 0, 0], mask[3, 0, 0] = False, True  # cells 48-64 along x: blocks 32 and 64 (its last point)
    assert sorted(tuple(r) for r in blocks.reaching_blocks(region, 32)) == [(32, 0, 0), (64, 0, 0)]


def test_a_view_is_culled_only_when_the_whole_box_is_outside_it():
    camera = PinholeCamera.look_at(
        np.array([0.0, -3.0, 0.0]), np.zeros(3), np.array([[100, 0, 50], [0, 100, 40], [0, 0, 1.0]]), 100, 80
    )
    assert blocks.sees_box(camera, np.full(3, -0.1), np.full(3, 0.1))  # in front, in view
    assert not blocks.sees_box(camera, np.array([-0.1, -4.0, -0.1]), np.array([0.1, -3.5, 0.1]))  # behind
    assert not blocks.sees_box(camera, np.array([5.0, -1.0, -0.1]), np.array([6.0, 0.0, 0.1]))  # off to a side
    # a box larger than the view, no corner inside the image, still seen
    assert blocks.sees_box(camera, np.array([-20.0, 5.0, -20.0]), np.array([20.0, 6.0, 20.0]))


def test_seam_vertices_merge_by_their_lattice_edge_and_inner_vertices_never():
    lattice = np.array(
        [
            [10.0, 20.0, 30.25],  # on the z edge from (10, 20, 30)
            [10.0 + 4e-6, 20.0 - 3e-6, 30.25 + 2e-6],  # the same, rounded in another block
            [10.0, 20.25, 30.0],  # the y edge from the same point: another vertex
            [10.3, 20.4, 30.5],  # inside a cube (Lewiner's extra vertex)
            [10.3, 20.4, 30.5],
        ]
    )
    keys = blocks.edge_keys(lattice, (64, 64, 64))
    assert keys[0] == keys[1] and keys[0] != keys[2]
    assert keys[3] != keys[4] and keys[3] < 0 and len(set(keys.tolist())) == 4
