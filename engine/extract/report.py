"""The rows of the result package: cameras, objects, damage per class, quality per set.

The export stage (``engine/stages/export.py``) reads the stages' outputs, calls these
and writes the files; every figure a user reads in the manifest or the condition
report (docs/guide.md, "The result package") is computed here. Lengths are in the package's
frame: metres when the SfM stage found a scale, else model units.
"""

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

from ..core import taxonomy
from ..core.camera import PinholeCamera
from ..records import (
    SOURCE_FIELD,
    CameraRecord,
    FieldSummary,
    MeshArrays,
    MeshObject,
    MeshSummary,
    SfmSummary,
    TextureSummary,
)


def transform(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points [N, 3] through the 4x4 transform ``m``."""
    return points @ m[:3, :3].T + m[:3, 3]


def up_direction(rotations: list[np.ndarray], ground_normal: Optional[np.ndarray] = None) -> np.ndarray:
    """The scene's up from its cameras (cam_from_scene ``rotations``). Photos are taken level
    (no roll), so every camera's x axis is horizontal: when those axes point in directions
    spread enough (an orbit, photos from several sides), up is the direction across all of
    them, whatever each photo's pitch. When they are all nearly parallel (a sweep along a
    wall), that leaves one direction free: up is then the ground's mean normal when the
    scene has one (``ground_normal``), else the cameras' mean up (-y), each taken across the
    x axes. The cameras' mean -y chooses the sign."""
    xs = np.array([r[0] for r in rotations], float)
    mean_up = -np.mean([r[1] for r in rotations], axis=0)
    values, vectors = np.linalg.eigh(xs.T @ xs / len(xs))  # ascending
    if values[1] > 0.05:  # the x axes spread over the horizontal plane (an arc of about 45 degrees or more)
        up = vectors[:, 0]
    else:
        along = vectors[:, 2]  # the direction the x axes share
        up = ground_normal if ground_normal is not None else mean_up
        up = up - (up @ along) * along
    up = up / max(np.linalg.norm(up), 1e-12)
    return up if up @ mean_up >= 0 else -up


def upright_transform(
    rotations: list[np.ndarray], points: np.ndarray, ground_normal: Optional[np.ndarray] = None
) -> np.ndarray:
    """A rigid 4x4 transform turning the scene's up (:func:`up_direction`) to +Z, then moving
    ``points`` [N, 3] so that their lowest point has z = 0 and their x / y extent is centred
    on the origin."""
    up = up_direction(rotations, ground_normal)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(up, z)
    s, c = np.linalg.norm(axis), float(up @ z)
    if s < 1e-9:
        rotation = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        k = axis / s
        skew = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        rotation = np.eye(3) + s * skew + (1 - c) * skew @ skew  # Rodrigues
    turned = points @ rotation.T
    lo, hi = turned.min(0), turned.max(0)
    shift = np.array([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    m = np.eye(4)
    m[:3, :3] = rotation
    m[:3, 3] = shift
    return m


def units_of(sfm_set: SfmSummary) -> str:
    """The package's name for a set's units."""
    return "metres" if sfm_set.metres else "unscaled"


def camera_rows(
    set_id: str,
    images: Sequence[CameraRecord],
    export_from_scene: np.ndarray,
    source_names: dict[str, str],
    photos: dict[str, str] | None = None,
) -> list[dict[str, Any]]:
    """The registered photos of a set as the manifest's cameras (cam_from_world in the
    package's frame, named by the user's file names; ``photos``: per working name the
    package's copy of the undistorted photo the camera describes)."""
    to_scene = np.linalg.inv(export_from_scene)
    rows = []
    for e in images:
        if not e.registered:
            continue
        pose = e.cam_from_world @ to_scene
        pose[:3] /= np.cbrt(np.linalg.det(pose[:3, :3]))  # a scaled frame: the camera's axes stay unit vectors
        camera = PinholeCamera(e.K, pose, e.width, e.height)
        row = {"set": set_id, "name": source_names.get(e.name, e.name), **camera.to_record()}
        if photos and e.name in photos:
            row["photo"] = photos[e.name]
        rows.append(row)
    return rows


@dataclass
class SetMesh:
    """One set's labelled mesh in the package's frame (engine/stages/mesh.py's outputs)."""

    vertices: np.ndarray  # [V, 3]
    faces: np.ndarray  # [F, 3]
    areas: np.ndarray  # [F]
    arrays: MeshArrays  # per face: element_confidence, damage, damage_probability, measured, source

    def centroid(self, which: np.ndarray) -> np.ndarray:
        centres = self.vertices[self.faces[which]].mean(1)
        area = self.areas[which].sum()
        return np.average(centres, axis=0, weights=self.areas[which]) if area > 0 else centres.mean(0)

    def mean(self, values: np.ndarray, which: np.ndarray) -> float:
        """The area-weighted mean of per-face ``values`` over faces ``which``."""
        if self.areas[which].sum() <= 0:
            return 0.0
        return round(float(np.average(values[which], weights=self.areas[which])), 4)


def object_id(set_id: str, name: str) -> str:
    """An object's id in the package: unique across its sets."""
    return f"{set_id}-{name}"


def object_row(
    set_id: str,
    set_name: str,
    entry: MeshObject,
    mesh: SetMesh,
    object_vertices: np.ndarray,
    object_faces: int,
    damage_regions: int,
) -> dict[str, Any]:
    """The report's row of one object of the mesh stage."""
    which = entry.face_index
    area = float(mesh.areas[which].sum())
    lo, hi = object_vertices.min(0), object_vertices.max(0)
    measured = mesh.arrays.measured[which]
    row: dict[str, Any] = {
        "id": object_id(set_id, entry.name),
        "name": entry.name,
        "set": set_id,
        "set_name": set_name,
        "kind": entry.kind,
        "label": entry.label,
        "label_id": entry.label_id,
        "instance": entry.instance,
        "parent": object_id(set_id, entry.parent) if entry.parent else "",
        "area": round(area, 6),
        "centroid": np.round(mesh.centroid(which), 5).tolist(),
        "bbox_min": np.round(lo, 5).tolist(),
        "bbox_max": np.round(hi, 5).tolist(),
        "faces": int(object_faces),
        # the share of the surface that multi-view stereo measured (the rest is inferred)
        "measured_share": round(float(mesh.areas[which][measured].sum() / max(area, 1e-12)), 4),
    }
    # of the inferred rest, the share the field's depth filled (source = field)
    from_field = mesh.arrays.source[which] == SOURCE_FIELD
    row["field_share"] = round(float(mesh.areas[which][from_field].sum() / max(area, 1e-12)), 4)
    if entry.kind == "element":
        row["confidence"] = mesh.mean(mesh.arrays.element_confidence, which)
        row["damage"] = {}
        for d in taxonomy.DAMAGES[1:]:
            damaged = float(mesh.areas[which][mesh.arrays.damage[which] == d.id].sum())
            row["damage"][d.key] = {"area": round(damaged, 6), "share": round(damaged / max(area, 1e-12), 6)}
        row["damage_regions"] = damage_regions
    else:
        row["confidence"] = mesh.mean(mesh.arrays.damage_probability, which)
    return row


def glb_extras(row: dict[str, Any], units: str) -> dict[str, Any]:
    """What an object's glTF node carries of its row."""
    extras = {
        k: row[k]
        for k in ("id", "set", "kind", "label", "label_id", "instance", "parent", "area", "confidence")
        if k in row
    }
    extras["units"] = units
    if "damage" in row:
        extras["damage_share"] = {k: v["share"] for k, v in row["damage"].items()}
    return extras


def damage_regions_of(objects: Sequence[MeshObject]) -> dict[str, int]:
    """{element object name: how many damage objects it is the parent of}."""
    counts: dict[str, int] = {}
    for entry in objects:
        if entry.kind == "damage" and entry.parent:
            counts[entry.parent] = counts.get(entry.parent, 0) + 1
    return counts


@dataclass
class DamageTally:
    """Per damage class of one set: the affected area, the regions, their centroids; the
    share is of the set's element area."""

    classes: dict[str, dict[str, Any]] = field(
        default_factory=lambda: {d.key: {"area": 0.0, "regions": 0, "centroids": []} for d in taxonomy.DAMAGES[1:]}
    )
    element_area: float = 0.0

    def add(self, row: dict[str, Any], area: float) -> None:
        """Count an object's row; ``area``: its area unrounded."""
        if row["kind"] == "element":
            self.element_area += area
            return
        bucket = self.classes[row["label"]]
        bucket["area"] += area
        bucket["regions"] += 1
        bucket["centroids"].append(row["centroid"])

    def summary(self) -> dict[str, dict[str, Any]]:
        for bucket in self.classes.values():
            bucket["area"] = round(bucket["area"], 6)
            bucket["share"] = round(bucket["area"] / max(self.element_area, 1e-12), 6)
        return self.classes


def quality_row(
    set_id: str,
    sfm_set: SfmSummary,
    field_set: Optional[FieldSummary],
    texture_set: TextureSummary,
    mesh_summary: MeshSummary,
    mesh: SetMesh,
    element_area: float,
) -> dict[str, Any]:
    """The report's quality figures of one set."""
    teaching, checks = mesh_summary.teaching, mesh_summary.damage_checks
    return {
        "set": set_id,
        "photos": sfm_set.total,
        "registered": sfm_set.registered,
        "reprojection_error_px": sfm_set.mean_reprojection_error_px,
        "held_out_psnr_db": None if field_set is None else field_set.psnr,
        "held_out_ssim": None if field_set is None else field_set.ssim,
        "texture_seen_share": texture_set.seen,
        "faces": mesh_summary.faces,
        "surface_area": round(float(mesh.areas.sum()), 6),
        "element_area": round(element_area, 6),
        "background_share": mesh_summary.background_share,
        # how the labels were checked (mesh.json): the network taught by the mesh, the damage regions that went
        "label_teaching": {
            "faces_changed": teaching.faces_changed,
            "held_out_agreement_before": teaching.held_out_agreement_before,
            "held_out_agreement_after": teaching.held_out_agreement_after,
        }
        if teaching
        else None,
        "damage_checks": checks.counts() if checks else None,
    }


def set_row(set_id: str, name: str, sfm_set: SfmSummary, export_from_scene: np.ndarray) -> dict[str, Any]:
    """The manifest's entry of one set: units, scale and its frame."""
    scale = sfm_set.scale
    return {
        "id": set_id,
        "name": name,
        "units": units_of(sfm_set),
        "scale_source": scale.source,
        "metres_per_unit": scale.metres_per_unit,
        "scale_uncertainty": scale.relative_uncertainty,
        "export_from_sfm": np.round(export_from_scene, 9).tolist(),
        **({"control": sfm_set.control.to_json()} if sfm_set.control is not None else {}),
    }


def frame_entry(sets: list[SfmSummary]) -> dict[str, Any]:
    """The manifest's ``frame`` and, when control points placed sets, ``crs``: the survey's
    coordinate system, the origin the package's coordinates are offset by (add it to get the
    survey's) and the sets in it. ``sets`` as packaged: a set joined to another by shared markers
    has the scale source "joined to <set>"."""
    joined = {s.id: s.scale.source.removeprefix("joined to ") for s in sets if s.scale.source.startswith("joined to ")}

    def root(set_id: str) -> str:
        seen = set()
        while set_id in joined and set_id not in seen:
            seen.add(set_id)
            set_id = joined[set_id]
        return set_id

    by_id = {s.id: s for s in sets}
    groups: dict[str, list[str]] = {}
    for s in sets:
        groups.setdefault(root(s.id), []).append(s.id)
    placed = [i for i in by_id if by_id.get(root(i)) is not None and by_id[root(i)].placed_by_control]
    parts = []
    for anchor, members in groups.items():
        if len(members) > 1 and anchor not in placed:
            parts.append(f"sets {', '.join(members)} in the frame of set {anchor} (joined by shared photos or markers)")
    if not placed:
        if not parts:
            return {"frame": "z-up; one frame per photo set (sets are not aligned)"}
        alone = [members[0] for members in groups.values() if len(members) == 1]
        if alone:
            parts.append(f"sets {', '.join(alone)} in their own frames")
        return {"frame": "z-up; " + "; ".join(parts)}
    control = next(by_id[i].control for i in placed if by_id[i].control is not None)
    assert control is not None
    others = [i for i in by_id if i not in placed]
    where = f"sets {', '.join(others)} are in their own frames" if others else "every set is in it"
    frame = f"the control points' coordinates ({control.crs or 'a local grid'}) less the origin; {where}"
    crs = {"code": control.crs, "origin": list(control.origin), "sets": placed, "file": control.file}
    return {"frame": frame, "crs": crs}


def with_survey_centroid(row: dict[str, Any], origin: Optional[list[float]]) -> dict[str, Any]:
    """A report row with ``centroid_survey``, its centroid in the survey's own coordinates (the
    package's plus the control ``origin``, the manifest's ``crs``), for an object of a set in
    the survey's frame (``origin`` None: any other)."""
    if origin is None:
        return row
    survey = [round(c + o, 4) for c, o in zip(row["centroid"], origin)]
    return {**row, "centroid_survey": survey}


def taxonomy_entry() -> dict[str, list[dict[str, Any]]]:
    return {
        kind: [{"id": c.id, "key": c.key, "name": c.name, "colour": list(c.colour)} for c in classes]
        for kind, classes in (("elements", taxonomy.ELEMENTS), ("damages", taxonomy.DAMAGES))
    }


def draft_rows(objects: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The report's ``drafts`` section: per fitted element its primitive, its main
    dimensions and how far the scan deviates from it."""
    out = []
    for entry in objects:
        draft = entry.get("draft")
        if not draft or "failed" in draft:
            continue
        row: dict[str, Any] = {"object": entry["id"], "label": entry["label"], "primitive": draft["primitive"]}
        if draft["primitive"] == "cylinder":
            row.update(
                radius=draft["radius"], diameter=2 * draft["radius"], height=draft["height"], lean_deg=draft["lean_deg"]
            )
        elif draft["primitive"] == "box":
            row.update(size=draft["size"], faces_seen=draft.get("faces_seen"))
        elif draft["primitive"] == "blocks":
            row.update(blocks=len(draft["blocks"]), sizes=[b["size"] for b in draft["blocks"]])
        else:
            row.update(normal=draft["normal"], outline_area=draft.get("outline_area"), thickness=draft.get("thickness"))
        row.update(
            rms=draft["deviation"]["rms"],
            max=draft["deviation"]["max"],
            within_share=draft["deviation"]["within_share"],
            tolerance=draft["deviation"]["tolerance"],
            outlier_share=draft["outlier_share"],
            measured_share=draft.get("measured_share"),
        )
        out.append(row)
    return out
