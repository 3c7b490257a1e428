"""The job teaches the network (engine/extract/teach.py, issue 34 item 3): the mesh's labels
drawn into the photos, and a network fine-tuned on one column labelling its twin."""

import numpy as np
import pytest

from engine.core.camera import PinholeCamera
from engine.extract.teach import TeachSettings, TeachView, predicted_photos, pseudo_labels, teach
from engine.ipsa.data import IGNORE
from tests.synthetic import look_at

WALL, COLUMN, STELE = 2, 4, 11
LEFT, RIGHT = (-0.6, -0.35), (0.35, 0.6)  # the two columns' x ranges on the wall plane y = 0
SIZE = (192, 144)


def wall_mesh(n_x: int = 48, n_z: int = 30) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 2 x 1.5 wall in the plane y = 0, two quads a cell: (vertices, faces, the faces' centre x)."""
    xs, zs = np.linspace(-1, 1, n_x + 1), np.linspace(0, 1.5, n_z + 1)
    gx, gz = np.meshgrid(xs, zs, indexing="ij")
    vertices = np.stack([gx.ravel(), np.zeros(gx.size), gz.ravel()], 1)
    index = np.arange(gx.size).reshape(gx.shape)
    a, b, c, d = index[:-1, :-1].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel(), index[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return vertices, faces, vertices[faces].mean(1)[:, 0]


def in_column(x: np.ndarray, span: tuple[float, float]) -> np.ndarray:
    return (x >= span[0]) & (x <= span[1])


def camera(x: float) -> PinholeCamera:
    centre = np.array([x, -3.0, 0.75])
    w, h = SIZE
    k = np.array([[230.0, 0, w / 2], [0, 230.0, h / 2], [0, 0, 1]])
    return PinholeCamera.from_center(k, look_at(centre, np.array([0.3 * x, 0.0, 0.75]))[:3, :3], centre, w, h)


def photo(cam: PinholeCamera, rng: np.random.Generator) -> np.ndarray:
    """The wall seen by ``cam``: grey stone, two red fluted columns, sky around (RGB uint8)."""
    w, h = SIZE
    cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([(cols - cam.K[0, 2]) / cam.K[0, 0], (rows - cam.K[1, 2]) / cam.K[1, 1], np.ones_like(cols)], -1)
    rays = rays @ cam.R  # world directions
    t = -cam.center[1] / rays[..., 1]
    x, z = cam.center[0] + t * rays[..., 0], cam.center[2] + t * rays[..., 2]
    image = np.empty((h, w, 3))
    image[:] = (150, 190, 235)
    on_wall = (np.abs(x) <= 1) & (z >= 0) & (z <= 1.5)
    stone = 125 + 18 * np.sin(9 * x) * np.cos(13 * z) + rng.normal(0, 6, x.shape)
    image[on_wall] = np.stack([stone, stone * 0.95, stone * 0.85], -1)[on_wall]
    fluting = 25 * np.sin(2 * np.pi * x / 0.04)
    for span in (LEFT, RIGHT):
        column = on_wall & in_column(x, span)
        image[column] = np.stack([175 + fluting, 60 + 0.5 * fluting, 50 + 0.3 * fluting], -1)[column]
    return np.clip(image, 0, 255).astype(np.uint8)


def test_pseudo_labels_draw_the_faces_labels_and_leave_borders_and_untrusted_faces_out():
    vertices, faces, x = wall_mesh()
    labels = np.where(in_column(x, LEFT) | in_column(x, RIGHT), COLUMN, WALL).astype(np.uint8)
    trusted = ~in_column(x, RIGHT)
    cam = camera(0.0)
    out = pseudo_labels(vertices, faces, labels, trusted, cam, border_px=1)
    assert out.shape == (SIZE[1], SIZE[0]) and out.dtype == np.uint8
    u_left = cam.project(np.array([[-0.475, 0.0, 0.75]]))[0][0]
    u_right = cam.project(np.array([[0.475, 0.0, 0.75]]))[0][0]
    u_wall = cam.project(np.array([[0.0, 0.0, 0.75]]))[0][0]
    row = int(u_wall[1])
    assert out[row, int(u_left[0])] == COLUMN  # the trusted column
    assert out[row, int(u_right[0])] == IGNORE  # the untrusted twin teaches nothing
    assert out[row, int(u_wall[0])] == WALL
    assert out[2, SIZE[0] // 2] == IGNORE  # sky: no face
    # the border between the left column and the wall is left out on both sides
    u_edge = cam.project(np.array([[-0.35, 0.0, 0.75]]))[0][0]
    assert (out[row, int(u_edge[0]) - 1 : int(u_edge[0]) + 2] == IGNORE).all()
    labelled = out != IGNORE
    assert set(np.unique(out[labelled])) == {WALL, COLUMN}
    assert 0.3 < labelled.mean() < 0.95


@pytest.fixture(scope="module")
def network():
    from engine.ipsa.weights import load_weights
    from engine.stages.ipsa import DEFAULT_WEIGHTS

    net, _ = load_weights(DEFAULT_WEIGHTS, "cpu")
    return net


def test_one_element_taught_labels_its_twin(network):
    """The modeler set the left column to a class no facade network would guess (Set Label:
    stele) and the mesh is unsure of its twin on the right: the taught network labels the
    right one stele too, and the held-out photo agrees with the mesh more than before."""
    import copy

    from engine.extract.photo_labels import fuse_photo_probabilities

    rng = np.random.default_rng(3)
    vertices, faces, x = wall_mesh()
    labels = np.where(in_column(x, LEFT), STELE, WALL).astype(np.uint8)
    twin = in_column(x, RIGHT)
    views = [
        TeachView(f"p{i}.png", photo(camera(cx), rng), camera(cx)) for i, cx in enumerate(np.linspace(-1.2, 1.2, 6))
    ]
    train, held = views[:5], views[5:]
    net = copy.deepcopy(network)
    before = fuse_photo_probabilities(vertices, faces, predicted_photos(net, views, 96))
    before_share = float((before.element[twin].argmax(1) == STELE).mean())
    record = teach(net, train, held, vertices, faces, labels, ~twin, TeachSettings(steps=40, crop=96, batch=4), "cpu")
    assert record.photos == 5 and record.steps == 40 and record.held_out_photos == 1
    assert 0.3 < record.labelled_share < 0.95
    assert record.held_out_agreement_after > record.held_out_agreement_before
    assert record.held_out_agreement_after >= 0.9
    after = fuse_photo_probabilities(vertices, faces, predicted_photos(net, train, 96))
    share = float((after.element[twin].argmax(1) == STELE).mean())
    assert share >= 0.8 > before_share, (before_share, share)
    # the encoder was left as it was, and its parameters can learn again afterwards
    for mine, theirs in zip(net.encoder.parameters(), network.encoder.parameters()):
        assert mine.requires_grad and torch_equal(mine, theirs)


def torch_equal(a, b) -> bool:
    import torch

    return bool(torch.equal(a.detach(), b.detach()))
