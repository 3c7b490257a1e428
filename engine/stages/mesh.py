"""Stage ``mesh``: the surface of every photo set, labelled per face and split into objects.

Per photo set, ``engine.extract.build.build_surface`` makes the surface from
``mesh.method``: ``mvs`` (default) fuses the depth stage's multi-view stereo maps into a
truncated signed distance field over where the maps measured surface (out of the unit
box where they reach beyond it, up to twice its size), ``fusion`` the field's rendered
depths, ``density`` contours the field's density; faces too few maps end on, or that more maps see through,
go; floaters, small holes, quadric decimation to ``max_faces``. Every face takes its
element and damage probabilities from the IPSA maps of the photos that see it, times the
semantic field's (``label_source``), smoothed over neighbouring faces; then one object
per element label and connected instance (each column its own) and one per damage
region; each face records whether a depth map measured it. With a depth-supervised field
(``field.sampler proposal``) and ``fill_from_field``, the maps' holes first take the field's
depth where it is opaque and agrees with the view's measured pixels; each face records its
``source``: 0 measured, 1 field (inferred from the field's depth), 2 neither.

Outputs in ``mesh/<set id>/`` (unit-box frame; ``scene_from_unit`` maps it to the
scene): ``mesh.npz`` (vertices, faces, per-face element / damage / confidences /
field colour / measured / source, the objects' faces), ``mesh.json`` (objects with their measured
share, counts, times), ``preview.png`` (a training photo | element labels | damage).
"""

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..config import MeshConfig
from ..errors import EngineError
from ..records import (
    SOURCE_FIELD,
    SOURCE_MEASURED,
    SOURCE_PATCHED,
    DamageCheckSummary,
    MeshArrays,
    MeshObject,
    MeshSummary,
    SetRef,
    StageOutcome,
    StageSets,
    Teaching,
)
from ..reporting import StageProgress
from . import outputs
from .per_set import SetRun, from_data, run_sets

if TYPE_CHECKING:
    from ..extract.build import SurfaceSettings
    from ..extract.field_io import FieldSample
    from ..extract.surface import FieldFill
    from ..job import Job

NAME = "mesh"
VERSION = 9  # 7: labels by graph cut with the surface's shape; 8: the network taught by them labels again;
# 9: the fusion's truncation band across the surface (paving seen at a grazing angle)
DEPENDS: tuple[str, ...] = ("sfm", "ipsa", "depth", "field")


def inputs(job: "Job", cfg: MeshConfig) -> dict[str, Any]:
    from .. import corrections

    # the split comes with the field's record (an upstream fingerprint); the modeler's label
    # corrections (engine/corrections.py) are the job's own
    return {"corrections": corrections.fingerprint(job.root)}


def run(job: "Job", cfg: MeshConfig, progress: StageProgress) -> StageOutcome:
    refs = outputs.stage_sets(job, "field").refs
    summaries = run_sets(
        job, progress, refs, lambda run: mesh_set(run, cfg), from_data(MeshSummary.from_json), keep_partial=False
    )
    return StageOutcome(
        StageSets.file_name(NAME),
        {"faces": {s.id: s.faces for s in summaries}, "objects": {s.id: len(s.objects) for s in summaries}},
    )


def field_inputs(run: SetRun) -> tuple[Any, outputs.SfmSet, Any]:
    """The set's trained field, its cameras and its photo set with the field's held-out photos."""
    try:
        field = outputs.FieldSet.load(run.job, run.id)
        saved = field.field(run.device)
        sfm = outputs.SfmSet.load(run.job, run.id)
        return saved, sfm, sfm.photo_set(field.held_out)
    except ValueError as exc:
        raise EngineError(
            "MESH_BAD_INPUT", str(exc), f"rerun the field stage (python -m engine field --job {run.job.root} --force)"
        ) from None


def mesh_set(run: SetRun, cfg: MeshConfig) -> MeshSummary:
    import torch

    from ..extract import surface as extraction
    from ..extract.build import build_surface

    name = run.name
    saved, sfm, data = field_inputs(run)
    views = [data.views[i] for i in data.train_views]
    maps = mvs_depths(run) if cfg.method == "mvs" or cfg.label_source != "field" else {}
    measured = list(maps.values())
    started = time.monotonic()
    with torch.inference_mode():
        field_only: list[Any] = []
        fill: list[FieldFill] = []
        fused = measured
        if cfg.method == "mvs" and cfg.fill_from_field and saved.sampling.mode == "proposal" and measured:
            fused, field_only, fill = extraction.field_filled_depths(
                saved,
                views,
                maps,
                cfg.depth_scale,
                cfg.field_min_opacity,
                progress=run.reporter(
                    f"{name}: filling the depth maps' holes from the field ({{done}} of {{total}} photos)"
                ),
            )
        try:
            built = build_surface(cfg.method, saved, views, fused, surface_settings(cfg), run.reporter, name)
        except ValueError as exc:
            raise EngineError("MESH_EMPTY", f"{name}: {exc}", empty_fix(run, cfg.method)) from None
        surface = built.surface
    query, element_p, damage_p = face_probabilities(run, cfg, saved, sfm, views, surface)
    face_measured, face_source = face_sources(surface, measured, field_only, built.region.spacing)
    run.progress.check()
    result, objects, cues, corrected, teaching = label_and_teach(
        run, cfg, data, surface, query, element_p, damage_p, built.region.spacing, face_source == SOURCE_FIELD
    )
    built.seconds["labels"] = round(time.monotonic() - started - sum(built.seconds.values()), 2)
    meshed = Meshed(built, query, result, face_measured, objects, face_source, fill)
    write_set(run.work, saved, data, meshed)
    summary = dataclasses.replace(
        set_summary(run.set, cfg, saved, meshed),
        corrected_faces=corrected,
        geometry=cues.summary(surface.areas) if cues is not None else None,
        teaching=teaching,
        damage_checks=DamageCheckSummary(tuple(result.damage_checks)) if cfg.damage_checks else None,
    )
    run.progress.metric("faces", int(len(surface.faces)))
    run.progress.metric("objects", len(objects))
    return summary


def face_probabilities(
    run: SetRun, cfg: MeshConfig, saved: Any, sfm: outputs.SfmSet, views: list, surface: Any
) -> tuple["FieldSample", np.ndarray, np.ndarray]:
    """(the semantic field's per-face query, element and damage probabilities from ``mesh.label-source``)."""
    import torch

    from ..extract.labels import query_faces

    cell = 2.0 / saved.field.spec.finest_resolution
    with torch.inference_mode():
        query = query_faces(
            saved,
            surface.vertices,
            surface.faces,
            0.5 * cell,
            progress=run.reporter(f"{run.name}: the semantic field's labels of {{done}} of {{total}} faces"),
        )
    element_p, damage_p = query.element, query.damage
    if cfg.label_source != "field":
        element_p, damage_p = photo_probabilities(
            run, sfm, views, surface, element_p, damage_p, use_field=cfg.label_source == "both"
        )
    return query, element_p, damage_p


def label_and_teach(
    run: SetRun,
    cfg: MeshConfig,
    data: Any,
    surface: Any,
    query: "FieldSample",
    element_p: np.ndarray,
    damage_p: np.ndarray,
    spacing: float,
    inferred: np.ndarray | None = None,
) -> tuple[Any, list, Any, int, Teaching | None]:
    """The faces' labels and objects (:func:`label_and_split`); ``inferred``: the faces filled from
    the field's depth, which the ground plane's fit does not hold against it. Then, with ``teach_steps``, the
    IPSA network taught by those labels (engine/extract/teach.py) labels the photos again
    and the faces are labelled again from it: (labels, objects, cues or None, faces
    corrected, what the teaching did or None)."""
    from ..extract.labels import face_adjacency

    adjacency = face_adjacency(surface.faces)
    cues = geometry_cues(cfg, [data.views[i] for i in data.train_views], surface, adjacency, inferred)
    rgb = query.rgb
    result, objects, corrected = label_and_split(run, cfg, surface, element_p, damage_p, cues, adjacency, spacing, rgb)
    if cfg.teach_steps <= 0 or cfg.label_source == "field" or not len(surface.faces):
        return result, objects, cues, corrected, None
    taught, teaching = taught_probabilities(run, cfg, data, surface, result, query)
    second, objects, corrected = label_and_split(run, cfg, surface, taught, damage_p, cues, adjacency, spacing, rgb)
    changed = second.element != result.element
    teaching = dataclasses.replace(
        teaching,
        faces_changed=int(changed.sum()),
        area_changed_share=round(float(surface.areas[changed].sum() / max(float(surface.areas.sum()), 1e-12)), 4),
    )
    run.progress.metric("taught_faces_changed", teaching.faces_changed)
    return second, objects, cues, corrected, teaching


def label_and_split(
    run: SetRun,
    cfg: MeshConfig,
    surface: Any,
    element_p: np.ndarray,
    damage_p: np.ndarray,
    cues: Any,
    adjacency: np.ndarray,
    spacing: float,
    rgb: np.ndarray,
) -> tuple[Any, list, int]:
    """The faces' labels (the photos' probabilities, the shape's cues, the graph cut, the
    modeler's corrections) and the objects: (labels, objects, faces corrected)."""

    def correct(labels: Any) -> int:
        changed = follow_corrections(run, surface, labels, 1.5 * spacing)
        run.progress.check()  # a cancellation point before the split
        return changed

    return label_faces_and_split(
        cfg,
        surface,
        element_p,
        damage_p,
        cues,
        adjacency,
        rgb=rgb,
        correct=correct,
        progress=run.reporter(f"{run.name}: labelling {len(surface.faces)} faces (graph cut move {{done}})"),
    )


def taught_probabilities(
    run: SetRun, cfg: MeshConfig, data: Any, surface: Any, result: Any, query: "FieldSample"
) -> tuple[np.ndarray, Teaching]:
    """Per-face element probabilities from the photos as a copy of the IPSA network sees them
    once the mesh's ``result`` has taught it, combined with the field's like the first time;
    and what the teaching did (mesh.json's ``teaching``)."""
    from ..extract.photo_labels import combine, fuse_photo_probabilities
    from ..extract.teach import TeachSettings, predicted_photos, teach, teach_view
    from ..ipsa.weights import load_weights
    from .ipsa import weights_path

    ipsa = run.job.config.ipsa
    net, _ = load_weights(weights_path(ipsa), run.device)
    train = [
        teach_view(data.views[i].name, data.views[i].image, data.views[i].camera, ipsa.input_side)
        for i in data.train_views
    ]
    held = [
        teach_view(data.views[i].name, data.views[i].image, data.views[i].camera, ipsa.input_side)
        for i in data.eval_views
    ]
    settings = TeachSettings(
        cfg.teach_steps,
        ipsa.adapt_lr,
        ipsa.adapt_batch,
        ipsa.adapt_crop,
        ipsa.seed,
        ipsa.input_side,
        cfg.teach_min_confidence,
    )
    step = run.reporter(f"{run.name}: the network learns this scene's labels (step {{done}} of {{total}})")
    teaching = teach(
        net,
        train,
        held,
        surface.vertices,
        surface.faces,
        result.element,
        result.element_confidence >= cfg.teach_min_confidence,
        settings,
        run.device,
        report=lambda done, terms: step(done, settings.steps),
    )
    photos = predicted_photos(
        net,
        train,
        ipsa.output_side,
        run.device,
        progress=run.reporter(f"{run.name}: the taught network labels photo {{done}} of {{total}}"),
    )
    fused = fuse_photo_probabilities(
        surface.vertices,
        surface.faces,
        photos,
        progress=run.reporter(
            f"{run.name}: the taught labels of {len(surface.faces)} faces ({{done}} of {{total}} photos)"
        ),
    )
    field = query.element if cfg.label_source == "both" else None
    return combine(fused.element, field, fused.views > 0), teaching


def label_faces_and_split(
    cfg: MeshConfig,
    surface: Any,
    element_p: np.ndarray,
    damage_p: np.ndarray,
    cues: Any,
    adjacency: np.ndarray,
    *,
    rgb: np.ndarray | None = None,
    correct=None,
    progress=None,
) -> tuple[Any, list, int]:
    """Labels and objects of a surface from its probabilities and cues (None: none), the
    damage checked against the faces' colour ``rgb`` [F, 3] (sRGB 0-1) where given:
    (engine.extract.labels.FaceLabels, objects, faces ``correct(labels)`` changed in place)."""
    from ..extract import labels as face_labels
    from ..extract.split import split_objects

    if cues is not None:
        from ..extract.cues import apply_cues

        element_p = apply_cues(element_p, cues, cfg.geometry_weight)
    result = face_labels.label_faces(
        element_p,
        damage_p,
        surface.vertices,
        surface.faces,
        smoothing=cfg.smoothing,
        min_island_share=cfg.min_island_share,
        damage_threshold=cfg.damage_threshold,
        min_damage_share=cfg.min_damage_share,
        adjacency=adjacency,
        method=cfg.labelling,
        smoothness=cfg.smoothness,
        progress=progress,
    )
    if cfg.damage_checks and rgb is not None:
        from ..extract.damage import DamageChecks, check_damage

        result.damage, result.damage_checks = check_damage(
            surface.vertices,
            surface.faces,
            adjacency,
            surface.areas,
            result.damage,
            result.damage_probability,
            rgb,
            result.element,
            DamageChecks(min_contrast=cfg.damage_min_contrast),
        )
    corrected = correct(result) if correct is not None else 0
    objects = split_objects(
        result.element,
        result.damage,
        adjacency,
        surface.areas,
        keep_background=cfg.keep_background,
        groups=cues.groups() if cues is not None else None,
    )
    return result, objects, corrected


def follow_corrections(run: SetRun, surface: Any, result: Any, radius: float) -> int:
    """The modeler's corrections of this set laid over the labels (in place); faces changed."""
    from .. import corrections

    entries = corrections.load(run.job.root)
    element, changed = corrections.apply(entries, run.id, surface.vertices, surface.faces, result.element, radius)
    if changed:
        result.element_confidence[element != result.element] = 1.0
        result.element = element.astype(result.element.dtype)
    return changed


def geometry_cues(
    cfg: MeshConfig,
    views: list,
    surface: Any,
    adjacency: np.ndarray | None = None,
    inferred: np.ndarray | None = None,
) -> Any:
    """What the surface's shape says about its labels (engine/extract/cues.py), or None when
    ``geometry_weight`` is 0 or the surface is empty; ``adjacency``: the faces', when known;
    ``inferred``: the faces filled from the field's depth."""
    from ..extract.cues import CueConfig, surface_cues
    from ..extract.report import up_direction

    if cfg.geometry_weight <= 0 or not len(surface.faces):
        return None
    up = up_direction([view.camera.R for view in views])
    centres = np.array([view.camera.center for view in views])
    config = CueConfig(ground_band=cfg.ground_band)
    return surface_cues(surface.vertices, surface.faces, up, centres, config, adjacency=adjacency, inferred=inferred)


def face_sources(surface: Any, measured: list, field_only: list, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """(measured: a depth map ends on the face, bool [F]; source uint8 [F]: SOURCE_MEASURED, SOURCE_FIELD
    (the field's depth filled a hole there: inferred), SOURCE_PATCHED (neither: the mesh's own hole filling))."""
    from ..extract import surface as extraction

    face_measured = (
        extraction.face_support(surface, measured, spacing) >= 1 if measured else np.zeros(len(surface.faces), bool)
    )
    face_source = np.where(face_measured, SOURCE_MEASURED, SOURCE_PATCHED).astype(np.uint8)
    if field_only:
        from_field = extraction.face_support(surface, field_only, spacing) >= 1
        face_source[~face_measured & from_field] = SOURCE_FIELD
    return face_measured, face_source


def empty_fix(run: SetRun, method: str) -> str:
    if method == "mvs":
        return (
            f"check the depth stage's previews ({run.job.stage_dir('depth') / run.id / 'previews'}); "
            "take more overlapping photos"
        )
    return (
        "the field learned no surface: check the field stage's renders "
        f"({run.job.stage_dir('field') / run.id / 'renders'}) and train longer"
    )


@dataclass
class Meshed:
    """One set's labelled surface as the mesh stage made it, before it is written."""

    built: Any  # engine.extract.build.BuiltSurface
    query: "FieldSample"  # the field's per-face colour and probabilities
    result: Any  # engine.extract.labels: per-face element / damage and confidences
    face_measured: np.ndarray  # bool [F]: a depth map ends on the face
    objects: list  # engine.extract.split objects
    face_source: np.ndarray  # uint8 [F]: 0 measured, 1 field (a hole filled from the field's depth), 2 neither
    fill: list["FieldFill"]  # per view: the share of its map the field filled


def write_set(work: Path, saved: Any, data: Any, meshed: Meshed) -> None:
    """``mesh.npz`` and ``preview.png`` of one set."""
    built, query, result, face_measured, objects = (
        meshed.built,
        meshed.query,
        meshed.result,
        meshed.face_measured,
        meshed.objects,
    )
    surface = built.surface
    MeshArrays(
        vertices=surface.vertices,
        faces=surface.faces,
        element=result.element,
        damage=result.damage,
        element_confidence=result.element_confidence,
        damage_probability=result.damage_probability,
        face_rgb=query.rgb,
        measured=face_measured,
        source=meshed.face_source,
        scene_from_unit=saved.scene_from_unit,
        object_faces=tuple(o.faces for o in objects),
    ).write(work)
    write_preview(work / "preview.png", data, surface.vertices, surface.faces, result.element, result.damage)


def set_summary(photo_set: SetRef, cfg: MeshConfig, saved: Any, meshed: Meshed) -> MeshSummary:
    """``mesh.json`` of one set: counts, objects with their measured share, times."""
    built, result, face_measured, objects = meshed.built, meshed.result, meshed.face_measured, meshed.objects
    surface, areas = built.surface, built.surface.areas
    unit_area = saved.unit_length**2

    def measured_share(faces: np.ndarray) -> float:
        return round(float(areas[faces][face_measured[faces]].sum() / max(areas[faces].sum(), 1e-12)), 4)

    def field_share(faces: np.ndarray) -> float:
        inferred = meshed.face_source[faces] == SOURCE_FIELD
        return round(float(areas[faces][inferred].sum() / max(areas[faces].sum(), 1e-12)), 4)

    fill = meshed.fill
    every_face = np.arange(len(surface.faces))
    return MeshSummary(
        id=photo_set.id,
        name=photo_set.name,
        method=cfg.method,
        resolution=cfg.resolution,
        lattice=built.region.counts,
        raw_faces=built.raw_faces,
        faces=int(len(surface.faces)),
        vertices=int(len(surface.vertices)),
        floaters_removed=built.floaters_removed,
        holes_filled=built.holes_filled,
        area_scene_units=round(float(areas.sum()) * unit_area, 6),
        background_share=round(float(areas[result.element == 0].sum() / max(areas.sum(), 1e-12)), 4),
        objects=tuple(
            MeshObject(
                o.name,
                o.kind,
                o.label,
                o.label_id,
                o.instance,
                int(len(o.faces)),
                o.parent,
                round(o.area * unit_area, 6),
                measured_share(o.faces),
                field_share(o.faces),
            )
            for o in objects
        ),
        measured_share=measured_share(every_face),
        field_share=field_share(every_face),
        seconds=built.seconds,
        field_fill={
            "views": len(fill),
            "mean_filled_share": round(float(np.mean([r.filled_share for r in fill])), 4) if fill else 0.0,
            "per_view": [dataclasses.asdict(r) for r in fill],
        },
        scene_from_unit=saved.scene_from_unit,
    )


def mvs_depths(run: SetRun) -> dict:
    """The depth stage's filtered maps of a set as fusion inputs, by photo name (NaN: unknown, carves nothing)."""
    from ..extract.surface import DepthView

    return {m.name: DepthView(m.camera, m.depth) for m in outputs.depth_maps(run.job, run.id)}


def photo_probabilities(
    run: SetRun,
    sfm: outputs.SfmSet,
    views: list,
    surface: Any,
    field_element: np.ndarray,
    field_damage: np.ndarray,
    *,
    use_field: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-face element and damage probabilities from the ipsa stage's maps of the photos
    that see each face, combined with the semantic field's (``use_field``)."""
    from ..extract.photo_labels import PhotoProbabilities, combine, fuse_photo_probabilities
    from ..field.data import read_probability_maps

    entries = sfm.by_name
    ipsa = outputs.IpsaSet.load(run.job, run.id)
    photos = []
    for view in views:
        path = ipsa.probabilities(view.name)
        if path is None or view.name not in entries:
            continue
        maps = read_probability_maps(path, entries[view.name], run.job.config.ipsa.output_side)
        h, w = maps["element"].shape[1:]
        photos.append(PhotoProbabilities(view.camera.scaled(w, h), maps["element"], maps["damage"]))
    if not photos:
        return field_element, field_damage
    fused = fuse_photo_probabilities(
        surface.vertices,
        surface.faces,
        photos,
        progress=run.reporter(
            f"{run.name}: the photos' labels of {len(surface.faces)} faces ({{done}} of {{total}} photos)"
        ),
    )
    seen = fused.views > 0
    return (
        combine(fused.element, field_element if use_field else None, seen),
        combine(fused.damage, field_damage if use_field else None, seen),
    )


def write_preview(
    path, data: Any, vertices: np.ndarray, faces: np.ndarray, element: np.ndarray, damage: np.ndarray
) -> None:
    """A training photo | the mesh's element labels | its damage labels, seen from that photo."""
    import cv2

    from ..core import taxonomy
    from ..extract.raster import rasterize
    from ..extract.surface import face_normals
    from ..image_files import write_image

    view = data.views[data.train_views[0]]
    uv, z = view.camera.project(vertices)
    front = (z[faces] > 0).all(1)
    h, w = view.image.shape[:2]
    raster = rasterize(uv[faces[front]], w, h, depth=z[faces[front]])
    index = np.flatnonzero(front)
    hit = raster.face >= 0
    face = index[raster.face[hit]]
    normals = face_normals(vertices, faces)[face]
    to_camera = view.camera.center - vertices[faces[face]].mean(1)
    shade = 0.35 + 0.65 * np.abs((normals * to_camera).sum(1)) / np.linalg.norm(to_camera, axis=1)
    tiles = [view.image]
    for ids, classes in ((element, taxonomy.ELEMENTS), (damage, taxonomy.DAMAGES)):
        palette = np.array([c.colour for c in classes], np.float32)
        tile = np.full((h, w, 3), 255, np.uint8)
        tile[hit] = np.clip(
            palette[ids[face]] * shade[:, None] + (ids[face] == 0)[:, None] * 60 * shade[:, None], 0, 255
        ).astype(np.uint8)
        tiles.append(tile)
    write_image(path, cv2.cvtColor(np.concatenate(tiles, 1), cv2.COLOR_RGB2BGR))


def surface_settings(cfg: MeshConfig) -> "SurfaceSettings":
    """The surface builder's settings from the stage's options."""
    from ..extract.build import SurfaceSettings

    return SurfaceSettings(
        resolution=cfg.resolution,
        min_views=cfg.min_views,
        density_level=cfg.density_level,
        depth_scale=cfg.depth_scale,
        truncation=cfg.truncation,
        band_stretch=cfg.band_stretch,
        min_support=cfg.min_support,
        min_component_share=cfg.min_component_share,
        max_hole_edges=cfg.max_hole_edges,
        max_faces=cfg.max_faces,
    )
