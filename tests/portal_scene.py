"""A small portal as a labelled mesh, for the labelling's tests (issue 34): paving with a
flight of three steps, a wall with a door recess, a free-standing column; z up, metres.

Built as connected height fields (the wall and its recess one surface, the paving and its
steps another) and a cylinder, every triangle about 5 cm, each with its true element.
"""

import numpy as np

from engine.core import taxonomy

ID = {c.key: c.id for c in taxonomy.ELEMENTS}
WALL_Y = 2.0  # the wall's face
RECESS = 0.3  # the door's depth behind it
DOOR_X, DOOR_Z = (-0.5, 0.5), (0.45, 2.45)  # the door stands on the top step
STEP_RISE, STEP_RUN, STEPS = 0.15, 0.3, 3
COLUMN = ((1.2, 1.2), 0.2, 2.6)  # centre (x, y), radius, height


def _grid(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Triangles [F, 3] of a (len(u) x len(v)) lattice of points numbered u-fastest."""
    nu = len(u)
    i, j = np.meshgrid(np.arange(nu - 1), np.arange(len(v) - 1), indexing="xy")
    a = (j * nu + i).ravel()
    return np.concatenate([np.stack([a, a + 1, a + nu + 1], 1), np.stack([a, a + nu + 1, a + nu], 1)])


def _steps_height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The paving (0) with the steps rising towards the door, in front of it."""
    under = (x >= DOOR_X[0] - 0.3) & (x <= DOOR_X[1] + 0.3)
    k = np.clip(np.floor((y - (WALL_Y - STEPS * STEP_RUN)) / STEP_RUN) + 1, 0, STEPS)
    return np.where(under & (y >= WALL_Y - STEPS * STEP_RUN), k * STEP_RISE, 0.0)


def portal(step: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices [V, 3], faces [F, 3], true element id per face)."""
    parts, labels = [], []
    # paving and steps: z = height(x, y), y from -1 to the wall
    x = np.arange(-2.0, 2.0 + 1e-9, step)
    y = np.arange(-1.0, WALL_Y - 1e-9 + step / 2, step)
    gx, gy = np.meshgrid(x, y, indexing="xy")
    ground = np.stack([gx.ravel(), gy.ravel(), _steps_height(gx, gy).ravel()], 1)
    parts.append((ground, _grid(x, y)))
    labels.append(np.full(len(parts[-1][1]), ID["ground"]))
    # the wall, with the door recessed: y = WALL_Y (+ RECESS inside the door), over (x, z)
    z = np.arange(0.0, 3.5 + 1e-9, step)
    wx, wz = np.meshgrid(x, z, indexing="xy")
    inside = (wx > DOOR_X[0]) & (wx < DOOR_X[1]) & (wz > DOOR_Z[0]) & (wz < DOOR_Z[1])
    wall = np.stack([wx.ravel(), (WALL_Y + RECESS * inside).ravel(), wz.ravel()], 1)
    faces = _grid(x, z)
    parts.append((wall, faces))
    back = (wall[faces][:, :, 1] > WALL_Y + RECESS / 2).all(1)
    corners = wall[faces]
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    sill = (np.abs(normal[:, 2]) > 0.5 * np.linalg.norm(normal, axis=1)) & (corners[:, :, 2].mean(1) < DOOR_Z[0] + step)
    threshold = sill  # the door's sill is floor (its lintel, facing down, stays wall)
    labels.append(np.where(back, ID["opening"], np.where(threshold, ID["ground"], ID["wall"])))
    # the column
    (cx, cy), radius, height = COLUMN
    angles = np.linspace(0, 2 * np.pi, int(round(2 * np.pi * radius / step)) + 1)[:-1]
    heights = np.arange(0.0, height + 1e-9, step)
    ring = len(angles)
    points = np.array([[cx + radius * np.cos(t), cy + radius * np.sin(t), h] for h in heights for t in angles])
    i, j = np.meshgrid(np.arange(ring), np.arange(len(heights) - 1), indexing="xy")
    a, b = (j * ring + i).ravel(), (j * ring + (i + 1) % ring).ravel()
    faces = np.concatenate([np.stack([a, b, b + ring], 1), np.stack([a, b + ring, a + ring], 1)])
    parts.append((points, faces))
    labels.append(np.full(len(faces), ID["column"]))
    vertices, all_faces, offset = [], [], 0
    for v, f in parts:
        vertices.append(v)
        all_faces.append(f + offset)
        offset += len(v)
    faces = np.concatenate(all_faces)
    vertices = np.concatenate(vertices)
    faces = _outward(vertices, faces)
    return vertices, faces, np.concatenate(labels)


def _outward(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Faces wound so their normals face the cameras' side (-y) or up, or out of the column."""
    from engine.extract.surface import face_normals

    n = face_normals(vertices, faces)
    c = vertices[faces].mean(1)
    (cx, cy), _, _ = COLUMN
    out = np.where(
        (np.abs(n[:, 2]) > 0.5)[:, None],
        np.array([0, 0, 1.0])[None].repeat(len(n), 0),
        np.array([0, -1.0, 0])[None].repeat(len(n), 0),
    )
    on_column = np.hypot(c[:, 0] - cx, c[:, 1] - cy) < COLUMN[1] + 1e-3
    radial = np.stack([c[:, 0] - cx, c[:, 1] - cy, np.zeros(len(c))], 1)
    out[on_column] = radial[on_column]
    flip = (n * out).sum(1) < 0
    faces = faces.copy()
    faces[flip] = faces[flip][:, ::-1]
    return faces


CAMERAS = np.array([[x, -3.0, 1.6] for x in (-1.5, -0.5, 0.5, 1.5)])
UP = np.array([0.0, 0.0, 1.0])
