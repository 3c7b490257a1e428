"""Per-face element and damage labels over the mesh.

The semantic head is queried at each face's centroid and half a field cell either
side along the face normal (the centroid lies where the fused depth put the surface,
which is within a cell or so of where the field has its mass). The element labels
are then chosen for the whole mesh at once (``method="graphcut"``, the default): each
face's cost of a class is minus the log of its probability (the photos', the field's and
the geometry's, engine/extract/cues.py) times its area, and a border between two faces
costs ``smoothness`` times the length of the edge they share, less across a crease
(:func:`border_prices`), so that an element comes out whole and its borders follow the
surface's edges; alpha-expansion minimises the sum (engine/extract/graphcut.py). The
``diffuse`` method (the releases before) averages the probabilities with the neighbours'
instead. Either way, label islands smaller than a minimum area then go to the neighbour
they share the most edges with. Damage is diffused and thresholded.
"""

from dataclasses import dataclass, field

import numpy as np
import trimesh
from scipy.sparse import coo_matrix

from ..records import RegionCheck
from .field_io import FieldSample, SavedField
from .graphcut import alpha_expansion
from .surface import connected_labels, face_areas, face_normals


@dataclass
class FaceLabels:
    element: np.ndarray  # [F] taxonomy element ids
    damage: np.ndarray  # [F] taxonomy damage ids
    element_confidence: np.ndarray  # [F] smoothed probability of the chosen element
    damage_probability: np.ndarray  # [F] smoothed probability of any damage
    damage_checks: list[RegionCheck] = field(default_factory=list)  # engine/extract/damage.py: one per region


def face_adjacency(faces: np.ndarray) -> np.ndarray:
    """Pairs [E, 2] of faces that share an edge."""
    return np.asarray(trimesh.graph.face_adjacency(faces), np.int64).reshape(-1, 2)


def border_prices(
    vertices: np.ndarray, faces: np.ndarray, adjacency: np.ndarray, crease_deg: float = 30.0, floor: float = 0.2
) -> np.ndarray:
    """The price [E] of a label border between each pair of adjacent faces: the length of the
    edge they share over the mean such length, times ``floor + (1 - floor) exp(-(angle /
    crease_deg)^2)`` of the angle between their normals (a border along a crease, where a
    column meets the wall or a step its riser, costs a fifth of one across a flat face)."""
    if not len(adjacency):
        return np.zeros(0)
    a, b = faces[adjacency[:, 0]], faces[adjacency[:, 1]]
    shared = (a[:, :, None] == b[:, None, :]).any(2)  # [E, 3]: which corners of face a face b has too
    corners = np.where(shared.sum(1, keepdims=True) >= 2, shared, np.zeros_like(shared))
    ends = np.argsort(~corners, axis=1, kind="stable")[:, :2]  # the two shared corners first
    p = vertices[np.take_along_axis(a, ends, 1)]
    length = np.linalg.norm(p[:, 0] - p[:, 1], axis=1)
    length /= max(float(length.mean()), 1e-12)
    normals = face_normals(vertices, faces)
    cos = np.clip((normals[adjacency[:, 0]] * normals[adjacency[:, 1]]).sum(1), -1.0, 1.0)
    angle = np.degrees(np.arccos(cos))
    return length * (floor + (1.0 - floor) * np.exp(-((angle / crease_deg) ** 2)))


def graph_cut_labels(
    probabilities: np.ndarray,
    areas: np.ndarray,
    adjacency: np.ndarray,
    prices: np.ndarray,
    smoothness: float,
    progress=None,
) -> np.ndarray:
    """The labelling [F] minimising sum_i area_i (-log p_i(l_i)) + smoothness sum_ij price_ij [l_i != l_j]
    (areas over their mean; engine/extract/graphcut.py)."""
    cost = -np.log(np.clip(probabilities, 1e-4, None)) * (areas / max(float(areas.mean()), 1e-12))[:, None]
    return alpha_expansion(cost, adjacency, smoothness * prices, progress=progress)


def query_faces(
    saved: SavedField, vertices_unit: np.ndarray, faces: np.ndarray, offset: float, progress=None, chunk: int = 16384
) -> FieldSample:
    """The field's semantic probabilities [F, C] per head and colour [F, 3] at the faces (unit box),
    averaged over the centroid and +-``offset`` along the normal; ``chunk`` faces at a time,
    with ``progress(done, total)`` (a cancellation point) before each."""
    centroids = vertices_unit[faces].mean(1)
    normals = face_normals(vertices_unit, faces)
    pieces = []
    for start in range(0, max(1, len(faces)), chunk):  # one (empty) chunk for no faces
        if progress is not None:
            progress(start, len(faces))
        c, n = centroids[start : start + chunk], normals[start : start + chunk]
        pieces.append(FieldSample.mean([saved.query(c + s * offset * n, -n) for s in (-1.0, 0.0, 1.0)]))
    return FieldSample.concatenate(pieces)


def diffuse(probabilities: np.ndarray, adjacency: np.ndarray, weights: np.ndarray, iterations: int) -> np.ndarray:
    """Each face's probabilities averaged with its neighbours', by area, ``iterations`` times."""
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


def remove_islands(
    labels: np.ndarray, adjacency: np.ndarray, areas: np.ndarray, min_area: float, max_rounds: int = 20
) -> np.ndarray:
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


def label_faces(
    element_p: np.ndarray,
    damage_p: np.ndarray,
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    smoothing: int,
    min_island_share: float,
    damage_threshold: float,
    min_damage_share: float,
    adjacency: np.ndarray | None = None,
    method: str = "graphcut",
    smoothness: float = 1.0,
    progress=None,
) -> FaceLabels:
    """Labels from per-face probabilities ([F, 12] and [F, 5]); areas in the mesh's own
    units (shares are of the whole mesh's area). ``adjacency``: the faces'
    ``face_adjacency``, when the caller has it already. ``method``: ``graphcut`` (with
    ``smoothness``) or ``diffuse`` (``smoothing`` rounds); ``progress(done, total)`` is a
    cancellation point of the graph cut."""
    areas = face_areas(vertices, faces)
    adjacency = face_adjacency(faces) if adjacency is None else adjacency
    if method == "graphcut":
        element_s = element_p
        element = graph_cut_labels(
            element_p, areas, adjacency, border_prices(vertices, faces, adjacency), smoothness, progress
        )
    else:
        element_s = diffuse(element_p, adjacency, areas, smoothing)
        element = element_s.argmax(1)
    element = remove_islands(element, adjacency, areas, min_island_share * areas.sum())
    damage_s = diffuse(damage_p, adjacency, areas, max(1, smoothing // 2))
    damaged = 1.0 - damage_s[:, 0]
    damage = np.where(damaged >= damage_threshold, damage_s[:, 1:].argmax(1) + 1, 0)
    # small damage specks go (to "none" or a neighbouring damage class), regions that
    # pass the size stay as they are: undamaged surface never swallows a real region
    damage = remove_islands(damage, adjacency, areas, min_damage_share * areas.sum())
    return FaceLabels(
        element.astype(np.uint8),
        damage.astype(np.uint8),
        element_s[np.arange(len(element)), element].astype(np.float32),
        damaged.astype(np.float32),
    )
