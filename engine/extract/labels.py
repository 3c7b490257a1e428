"""Per-face element and damage labels from the semantic field, smoothed over the mesh.

The semantic head is queried at each face's centroid and half a field cell either
side along the face normal (the centroid lies where the fused depth put the surface,
which is within a cell or so of where the field has its mass); the class
probabilities are then diffused over face adjacency, and label islands smaller than
a minimum area are given to the neighbour they share the most edges with, so that no
speckles remain.
"""

from dataclasses import dataclass

import numpy as np

from .field_io import SavedField
from .surface import connected_labels, face_areas, face_normals


@dataclass
class FaceLabels:
    element: np.ndarray  # [F] taxonomy element ids
    damage: np.ndarray  # [F] taxonomy damage ids
    element_confidence: np.ndarray  # [F] smoothed probability of the chosen element
    damage_probability: np.ndarray  # [F] smoothed probability of any damage


def face_adjacency(faces: np.ndarray) -> np.ndarray:
    """Pairs [E, 2] of faces that share an edge."""
    import trimesh

    return np.asarray(trimesh.graph.face_adjacency(faces), np.int64).reshape(-1, 2)


def query_faces(saved: SavedField, vertices_unit: np.ndarray, faces: np.ndarray, offset: float,
                progress=None, chunk: int = 16384) -> dict[str, np.ndarray]:
    """Semantic probabilities [F, C] per head and colour [F, 3] at the faces (unit box),
    averaged over the centroid and +-``offset`` along the normal; ``chunk`` faces at a time,
    with ``progress(done, total)`` (a cancellation point) before each."""
    centroids = vertices_unit[faces].mean(1)
    normals = face_normals(vertices_unit, faces)
    pieces = []
    for start in range(0, max(1, len(faces)), chunk):  # one (empty) chunk for no faces
        if progress is not None:
            progress(start, len(faces))
        c, n = centroids[start:start + chunk], normals[start:start + chunk]
        parts = [saved.query(c + s * offset * n, -n) for s in (-1.0, 0.0, 1.0)]
        pieces.append({key: np.mean([p[key] for p in parts], 0) for key in parts[0]})
    return {key: np.concatenate([p[key] for p in pieces]) for key in pieces[0]}


def diffuse(probabilities: np.ndarray, adjacency: np.ndarray, weights: np.ndarray, iterations: int) -> np.ndarray:
    """Each face's probabilities averaged with its neighbours', by area, ``iterations`` times."""
    from scipy.sparse import coo_matrix

    n = len(probabilities)
    if iterations <= 0 or not len(adjacency):
        return probabilities
    rows = np.concatenate([adjacency[:, 0], adjacency[:, 1], np.arange(n)])
    cols = np.concatenate([adjacency[:, 1], adjacency[:, 0], np.arange(n)])
    matrix = coo_matrix((weights[cols], (rows, cols)), shape=(n, n)).tocsr()
    norm = np.asarray(matrix.sum(1)).ravel()
    p = probabilities
    for _ in range(iterations):
        p = (matrix @ p) / norm[:, None]
    return p


def remove_islands(labels: np.ndarray, adjacency: np.ndarray, areas: np.ndarray, min_area: float,
                   max_rounds: int = 20) -> np.ndarray:
    """Label islands (connected faces of one label) smaller than ``min_area`` take the
    label of the neighbour they share the most edges with; repeated until none is left."""
    labels = labels.copy()
    for _ in range(max_rounds):
        same = labels[adjacency[:, 0]] == labels[adjacency[:, 1]]
        islands = connected_labels(len(labels), adjacency[same])
        island_area = np.bincount(islands, weights=areas)
        small = island_area[islands] < min_area
        if not small.any():
            break
        # votes from edges that leave a small island into another label
        border = labels[adjacency[:, 0]] != labels[adjacency[:, 1]]
        a, b = adjacency[border, 0], adjacency[border, 1]
        votes_from = np.concatenate([islands[a], islands[b]])
        votes_for = np.concatenate([labels[b], labels[a]])
        keep = small[np.concatenate([a, b])]
        if not keep.any():
            break  # small islands with no neighbour (a piece on its own): nothing to merge into
        votes_from, votes_for = votes_from[keep], votes_for[keep]
        n_labels = int(labels.max()) + 1
        counts = np.zeros((islands.max() + 1, n_labels))
        np.add.at(counts, (votes_from, votes_for), 1.0)
        winner = counts.argmax(1)
        has_vote = counts.sum(1) > 0
        change = small & has_vote[islands]
        if not change.any():
            break
        labels[change] = winner[islands[change]]
    return labels


def label_faces(element_p: np.ndarray, damage_p: np.ndarray, vertices: np.ndarray, faces: np.ndarray, *,
                smoothing: int, min_island_share: float, damage_threshold: float,
                min_damage_share: float, adjacency: np.ndarray | None = None) -> FaceLabels:
    """Smoothed labels from per-face probabilities ([F, 12] and [F, 5]); areas in the
    mesh's own units (shares are of the whole mesh's area). ``adjacency``: the faces'
    ``face_adjacency``, when the caller has it already."""
    areas = face_areas(vertices, faces)
    adjacency = face_adjacency(faces) if adjacency is None else adjacency
    element_s = diffuse(element_p, adjacency, areas, smoothing)
    element = element_s.argmax(1)
    element = remove_islands(element, adjacency, areas, min_island_share * areas.sum())
    damage_s = diffuse(damage_p, adjacency, areas, max(1, smoothing // 2))
    damaged = 1.0 - damage_s[:, 0]
    damage = np.where(damaged >= damage_threshold, damage_s[:, 1:].argmax(1) + 1, 0)
    # small damage specks go (to "none" or a neighbouring damage class), regions that
    # pass the size stay as they are: undamaged surface never swallows a real region
    damage = remove_islands(damage, adjacency, areas, min_damage_share * areas.sum())
    return FaceLabels(element.astype(np.uint8), damage.astype(np.uint8),
                      element_s[np.arange(len(element)), element].astype(np.float32), damaged.astype(np.float32))
