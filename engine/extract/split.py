"""One object per element label and connected instance, one per damage region."""

from dataclasses import dataclass

import numpy as np

from ..core import taxonomy
from .surface import connected_labels


@dataclass
class MeshObject:
    name: str  # unique within a photo set, e.g. "column_02", "crack_01"
    kind: str  # "element" or "damage"
    label: str  # taxonomy key
    label_id: int
    instance: int  # 1, 2, ... within (kind, label), largest first
    faces: np.ndarray  # indices into the set's mesh faces
    area: float  # in the mesh's units squared
    parent: str = ""  # damage: the element object holding most of the region


def label_components(mask: np.ndarray, labels: np.ndarray, adjacency: np.ndarray) -> np.ndarray:
    """Component id per face among faces in ``mask`` joined when they share an edge and a label."""
    a, b = adjacency[:, 0], adjacency[:, 1]
    joined = mask[a] & mask[b] & (labels[a] == labels[b])
    return connected_labels(len(labels), adjacency[joined])


def merge_by_group(comp: np.ndarray, mask: np.ndarray, groups: np.ndarray | None, areas: np.ndarray) -> np.ndarray:
    """Components (ids [F]) of one label joined when most of each one's area lies on the same
    primitive (``groups`` [F], -1: none; engine/extract/cues.Cues.groups)."""
    if groups is None:
        return comp
    on = mask & (groups >= 0)
    if not on.any():
        return comp
    n_comp, n_groups = int(comp.max()) + 1, int(groups.max()) + 1
    mass = np.zeros((n_comp, n_groups))
    np.add.at(mass, (comp[on], groups[on]), areas[on])
    total = np.bincount(comp[mask], weights=areas[mask], minlength=n_comp)
    best = mass.argmax(1)
    joined = mass[np.arange(n_comp), best] >= 0.5 * np.maximum(total, 1e-300)
    joined &= total > 0
    # each joined component goes to the first (lowest id) joined component of its primitive
    first = np.full(n_groups, n_comp)
    np.minimum.at(first, best[joined], np.flatnonzero(joined))
    target = np.arange(n_comp)
    target[joined] = first[best[joined]]
    return np.where(mask, target[comp], comp)


def split_objects(
    element: np.ndarray,
    damage: np.ndarray,
    adjacency: np.ndarray,
    areas: np.ndarray,
    *,
    keep_background: bool = False,
    groups: dict[str, np.ndarray] | None = None,
) -> list[MeshObject]:
    """Element objects (background faces left out unless ``keep_background``) and damage
    regions; each a connected set of faces of one label, or several such sets that lie on
    one primitive of that label's ``groups`` (engine/extract/cues.Cues.groups: the paving
    around a fountain's basin, a facade between its doors)."""
    objects: list[MeshObject] = []
    owner = np.full(len(element), -1)
    element_mask = np.ones(len(element), bool) if keep_background else element != 0
    comp = label_components(element_mask, element, adjacency)
    for label in taxonomy.ELEMENTS:
        of_label = element_mask & (element == label.id)
        by_primitive = (groups or {}).get(label.key)
        comp = np.where(of_label, merge_by_group(comp, of_label, by_primitive, areas), comp)
    for label in taxonomy.ELEMENTS:
        pieces = np.unique(comp[element_mask & (element == label.id)])
        faces_of = [np.flatnonzero((comp == p) & element_mask) for p in pieces]
        faces_of.sort(key=lambda f: -areas[f].sum())
        for n, faces in enumerate(faces_of, 1):
            owner[faces] = len(objects)
            objects.append(
                MeshObject(f"{label.key}_{n:02d}", "element", label.key, label.id, n, faces, float(areas[faces].sum()))
            )
    damage_mask = damage != 0
    comp = label_components(damage_mask, damage, adjacency)
    for label in taxonomy.DAMAGES[1:]:
        pieces = np.unique(comp[damage_mask & (damage == label.id)])
        faces_of = [np.flatnonzero(comp == p) for p in pieces]
        faces_of.sort(key=lambda f: -areas[f].sum())
        for n, faces in enumerate(faces_of, 1):
            held = owner[faces]
            parent = ""
            if (held >= 0).any():
                by_owner = np.bincount(held[held >= 0], weights=areas[faces][held >= 0])
                parent = objects[int(by_owner.argmax())].name
            objects.append(
                MeshObject(
                    f"{label.key}_{n:02d}", "damage", label.key, label.id, n, faces, float(areas[faces].sum()), parent
                )
            )
    return objects


def submesh(vertices: np.ndarray, faces: np.ndarray, which: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of the faces ``which``, vertices renumbered."""
    chosen = faces[which]
    used, inverse = np.unique(chosen, return_inverse=True)
    return vertices[used], inverse.reshape(-1, 3).astype(np.int64)
