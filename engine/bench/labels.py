"""``python -m engine.bench labels --job DIR [--job DIR ...] [--scene DIR]``: the per-face
labelling of finished jobs, redone with each cue on and off (issue 34's ablation).

For every photo set of every job (the mesh stage finished), the per-face probabilities
are rebuilt as the mesh stage builds them (the ipsa stage's maps fused by visibility,
times the semantic field), then labelled again on the same mesh by each variant:

    photos      the photos' probabilities alone, graph cut       (mesh.geometry-weight 0)
    geometry    the cues alone (uniform probabilities), graph cut
    both        the shipped default: photos and cues, graph cut
    diffuse     photos and cues, the releases' diffusion instead of the graph cut
    unchecked   both, the damage regions not checked against the surface (mesh.damage-checks false)
    taught      both, then the network taught by both's labels labels the photos again and
                the faces are labelled again (mesh.teach-steps; the variant's seconds include it)

Measured per variant: each label's share of the area; the objects per label (pieces of
at least 0.2 % of the area, joined on their primitive as the mesh stage joins them); the
share of the *paving* labelled ground (faces within 20 degrees of facing up, no higher
than 10 % of the model's height above its lowest 2 %: the check issue 34 sets on
fountain-P11); the column objects that get a cylinder draft (engine/drafts); the share
of the area labelled damage (of any kind) and the damage regions by kind; with
``--scene`` (a sample scene, its jobs' photos), per-face accuracy and mIoU by area against
the nearest true face, and every true element (a connected piece of one true label) as
matched (one object of its label holds at least half of it, and is at least half it),
split (its label holds half of it, in pieces), merged (the object holding it holds half of
another true element too) or missed. Prints a table per set and writes JSON
(``bench/out/labels.json``); ``--pictures DIR``: the first training photo | its labels,
per set and variant.
"""

import argparse
import json
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from .engine_run import REPO

VARIANTS = ("photos", "geometry", "both", "diffuse", "taught", "unchecked")
MIN_OBJECT_SHARE = 0.002


HELP = "per-face labels of finished jobs, each cue on and off"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """This benchmark's command-line options (``python -m engine.bench labels --help``)."""
    parser.add_argument("--job", action="append", required=True, help="a job folder (the mesh stage finished)")
    parser.add_argument(
        "--scene", help="the sample scene the jobs' photos are of (images/ and gt/): accuracy against its ground truth"
    )
    parser.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated, of {', '.join(VARIANTS)}")
    parser.add_argument("--out", help="the JSON file to write (default bench/out/labels.json)")
    parser.add_argument("--pictures", help="write photo | labels PNGs per set and variant here")


class _Quiet:
    """A stage progress that reports nothing and never cancels."""

    def check(self) -> None:
        pass

    def update(self, *_: Any) -> None:
        pass

    def metric(self, *_: Any) -> None:
        pass


def probabilities(job: Any, photo_set: Any) -> dict[str, Any]:
    """The mesh of one set, its faces' adjacency and their element and damage probabilities
    before any cue, as the mesh stage makes them (``stages.mesh.face_probabilities``)."""
    from ..extract.labels import face_adjacency
    from ..extract.surface import Surface
    from ..stages import outputs
    from ..stages.mesh import face_probabilities
    from ..stages.per_set import SetRun

    mesh = outputs.MeshSet.load(job, photo_set.id)
    field = outputs.FieldSet.load(job, photo_set.id)
    sfm = outputs.SfmSet.load(job, photo_set.id)
    data = sfm.photo_set(field.held_out)
    views = [data.views[i] for i in data.train_views]
    surface = Surface(mesh.arrays.vertices, mesh.arrays.faces)
    run = SetRun(job, photo_set, _Quiet(), Path(mesh.folder))
    query, element, damage = face_probabilities(run, job.config.mesh, field.field("cpu"), sfm, views, surface)
    return {
        "run": run,
        "query": query,
        "surface": surface,
        "views": views,
        "data": data,
        "element": element,
        "damage": damage,
        "adjacency": face_adjacency(surface.faces),
    }


def paving(vertices: np.ndarray, faces: np.ndarray, up: np.ndarray) -> np.ndarray:
    """[F] bool: the lowest near-horizontal faces (the check on fountain-P11's paving)."""
    from ..extract.surface import face_normals

    normals = face_normals(vertices, faces)
    heights = vertices[faces].mean(1) @ up
    facing = normals @ up >= np.cos(np.radians(20.0))
    if not facing.any():
        return facing
    base = np.quantile(heights[facing], 0.02)
    return facing & (heights <= base + 0.10 * np.ptp(heights))


def label_variant(variant: str, inputs: dict[str, Any], cues: Any, cfg: Any) -> tuple[Any, list, float]:
    """(engine.extract.labels.FaceLabels, objects, seconds) of one variant on one set's mesh,
    by the mesh stage's own labelling (``stages.mesh.label_faces_and_split``)."""
    from dataclasses import replace

    from ..stages.mesh import label_faces_and_split, taught_probabilities

    started = time.monotonic()
    p = inputs["element"]
    if variant == "taught":
        first, _, _ = label_faces_and_split(
            cfg, inputs["surface"], p, inputs["damage"], cues, inputs["adjacency"], rgb=inputs["query"].rgb
        )
        p, teaching = taught_probabilities(
            inputs["run"], cfg, inputs["data"], inputs["surface"], first, inputs["query"]
        )
        inputs["teaching"] = teaching
    elif variant == "photos":
        cfg = replace(cfg, labelling="graphcut", geometry_weight=0.0)  # the cues still join pieces into objects
    elif variant == "geometry":
        p = np.full_like(p, 1.0 / p.shape[1])
        cfg = replace(cfg, labelling="graphcut", geometry_weight=1.0)
    elif variant == "unchecked":
        cfg = replace(cfg, labelling="graphcut", damage_checks=False)
    else:
        cfg = replace(cfg, labelling="diffuse" if variant == "diffuse" else "graphcut")
    result, objects, _ = label_faces_and_split(
        cfg, inputs["surface"], p, inputs["damage"], cues, inputs["adjacency"], rgb=inputs["query"].rgb
    )
    return result, objects, time.monotonic() - started


def column_drafts(objects: list, surface: Any, tolerance: float) -> tuple[int, int]:
    """(column objects, those a cylinder draft fits; ``tolerance`` in the mesh's units)."""
    from ..drafts.elements import draft_of
    from ..extract.split import submesh

    columns = [o for o in objects if o.kind == "element" and o.label == "column"]
    fitted = 0
    for o in columns:
        v, f = submesh(surface.vertices, surface.faces, o.faces)
        record = draft_of("column", v, f, tolerance)
        fitted += record is not None and "failed" not in record
    return len(columns), fitted


def true_elements(truth: Any) -> tuple[np.ndarray, np.ndarray]:
    """Each true face's element piece (connected faces of one true label) and the pieces' labels."""
    from ..extract.labels import face_adjacency
    from ..extract.split import label_components

    comp = label_components(truth.element != 0, truth.element, face_adjacency(truth.faces))
    ids, piece = np.unique(comp, return_inverse=True)
    labels = np.zeros(len(ids), np.int64)
    labels[piece] = truth.element
    return piece, labels


def element_table(
    objects: list,
    nearest: np.ndarray,
    areas: np.ndarray,
    truth: Any,
    pieces: tuple[np.ndarray, np.ndarray],
    min_true_area: float,
) -> dict[str, Any]:
    """True elements matched / split / merged / missed by the result's objects."""
    piece_of_face, piece_label = pieces
    true_piece = piece_of_face[nearest]  # the true piece under each result face
    elements = [o for o in objects if o.kind == "element"]
    n_pieces = len(piece_label)
    held = np.zeros((len(elements), n_pieces))
    for k, o in enumerate(elements):
        np.add.at(held[k], true_piece[o.faces], areas[o.faces])
    piece_area = np.bincount(true_piece, weights=areas, minlength=n_pieces)
    counts = Counter()
    rows = []
    for p in np.flatnonzero((piece_area >= min_true_area) & (piece_label != 0)):
        same = [k for k, o in enumerate(elements) if o.label_id == piece_label[p]]
        share = {k: held[k, p] / piece_area[p] for k in same}
        best = max(share, key=share.get) if share else None
        label_share = sum(share.values())
        if best is not None and share[best] >= 0.5:
            other = [
                q
                for q in range(n_pieces)
                if q != p and piece_area[q] >= min_true_area and held[best, q] >= 0.5 * piece_area[q]
            ]
            own = float(areas[elements[best].faces].sum())
            verdict = "merged" if other or held[best, p] < 0.5 * own else "matched"
        elif label_share >= 0.5:
            verdict = "split"
        else:
            verdict = "missed"
        counts[verdict] += 1
        rows.append(
            {
                "label": _key(piece_label[p]),
                "area": round(float(piece_area[p]), 6),
                "verdict": verdict,
                "best_share": round(float(share[best]) if best is not None else 0.0, 3),
            }
        )
    return {"counts": dict(counts), "elements": rows}


def _key(label_id: int) -> str:
    from ..core import taxonomy

    return taxonomy.ELEMENTS[int(label_id)].key


def picture(
    path: Path, view: Any, vertices: np.ndarray, faces: np.ndarray, element: np.ndarray, width: int = 1400
) -> None:
    """The photo | the same photo with the faces' element colours laid over it (60 %)."""
    import cv2

    from ..core import taxonomy
    from ..extract.raster import rasterize
    from ..image_files import write_image

    uv, z = view.camera.project(vertices)
    front = (z[faces] > 0).all(1)
    h, w = view.image.shape[:2]
    raster = rasterize(uv[faces[front]], w, h, depth=z[faces[front]])
    hit = raster.face >= 0
    palette = np.array([c.colour for c in taxonomy.ELEMENTS], np.float32)
    tinted = view.image.astype(np.float32)
    tinted[hit] = 0.4 * tinted[hit] + 0.6 * palette[element[np.flatnonzero(front)[raster.face[hit]]]]
    both = np.concatenate([view.image, tinted.astype(np.uint8)], 1)
    both = cv2.resize(both, (width, round(both.shape[0] * width / both.shape[1])), interpolation=cv2.INTER_AREA)
    write_image(path, cv2.cvtColor(both, cv2.COLOR_RGB2BGR))


def measure_set(
    job: Any, photo_set: Any, truth: Any, variants: list[str], pictures: Path | None = None
) -> dict[str, Any]:
    from ..extract.cues import CueConfig, surface_cues
    from ..extract.report import up_direction

    started = time.monotonic()
    inputs = probabilities(job, photo_set)
    inputs_s = time.monotonic() - started
    surface, views, cfg = inputs["surface"], inputs["views"], job.config.mesh
    up = up_direction([v.camera.R for v in views])
    started = time.monotonic()
    centres = np.array([v.camera.center for v in views])
    cues = surface_cues(
        surface.vertices,
        surface.faces,
        up,
        centres,
        CueConfig(ground_band=cfg.ground_band),
        adjacency=inputs["adjacency"],
    )
    cues_s = time.monotonic() - started
    matched = truth_match(inputs["data"], surface, truth) if truth is not None else None
    # the drafts stage's tolerance for an unscaled set: a share of the bounding box's diagonal
    tolerance = job.config.drafts.tolerance_unscaled * float(np.linalg.norm(np.ptp(surface.vertices, axis=0)))
    out = {
        "id": photo_set.id,
        "faces": int(len(surface.faces)),
        "cues": cues.summary(surface.areas),
        "seconds": {"inputs": round(inputs_s, 2), "cues": round(cues_s, 2)},
        "variants": {},
    }
    low = paving(surface.vertices, surface.faces, up)
    for variant in variants:
        result, objects, seconds = label_variant(variant, inputs, cues, cfg)
        if pictures is not None:
            picture(
                pictures / f"{photo_set.id}-{variant}.png", views[0], surface.vertices, surface.faces, result.element
            )
        row = variant_row(result, objects, surface, low, tolerance)
        teaching = inputs.pop("teaching", None)
        row.update(seconds=round(seconds, 2), teaching=None if teaching is None else teaching.to_json())
        if matched is not None:
            nearest, scale, pieces = matched
            row.update(_truth_scores(result.element, objects, nearest, surface.areas * scale**2, truth, pieces))
        out["variants"][variant] = row
    return out


def truth_match(data: Any, surface: Any, truth: Any) -> tuple[np.ndarray, float, tuple[np.ndarray, np.ndarray]]:
    """(the nearest true face of each face, the scale onto the truth's frame, the true elements),
    the result aligned to the truth by its camera centres."""
    from ..core.geometry import align_similarity
    from .surface_metrics import MeshDistance

    names = [v.name for v in data.views if v.name in truth.cameras]
    sim = align_similarity(
        np.array([v.camera.center for v in data.views if v.name in truth.cameras]),
        np.array([truth.cameras[n].center for n in names]),
    )
    _, nearest = MeshDistance(truth.vertices, truth.faces)(sim.apply(surface.vertices[surface.faces].mean(1)))
    return nearest, sim.scale, true_elements(truth)


def variant_row(result: Any, objects: list, surface: Any, low: np.ndarray, tolerance: float) -> dict[str, Any]:
    """One variant's figures without truth: label shares, objects, drafts, damage, paving."""
    from ..core import taxonomy

    element, areas = result.element, surface.areas
    big = [o for o in objects if o.kind == "element" and o.area >= MIN_OBJECT_SHARE * areas.sum()]
    _, fitted = column_drafts(big, surface, tolerance)
    ornament = element == taxonomy.ELEMENT_BY_KEY["ornament"].id
    return {
        "area_share": {
            taxonomy.ELEMENTS[k].key: round(float(areas[element == k].sum() / areas.sum()), 4)
            for k in np.unique(element)
        },
        "objects": dict(Counter(o.label for o in big)),
        "columns_with_cylinder": fitted,
        "damage_share": round(float(areas[result.damage != 0].sum() / areas.sum()), 4),
        "damage_checks": [
            {k: v for k, v in r.to_json().items() if k in ("class", "faces", "contrast", "thinness", "relief", "kept")}
            for r in result.damage_checks
        ],
        "damage_on_ornament": round(
            float(areas[ornament & (result.damage != 0)].sum() / max(areas[ornament].sum(), 1e-12)), 4
        ),
        "damage_objects": dict(Counter(o.label for o in objects if o.kind == "damage")),
        "paving_ground": round(float(areas[low & (element == 1)].sum() / max(areas[low].sum(), 1e-12)), 4)
        if low.any()
        else None,
    }


def _truth_scores(
    element: np.ndarray,
    objects: list,
    nearest: np.ndarray,
    areas: np.ndarray,
    truth: Any,
    pieces: tuple[np.ndarray, np.ndarray],
) -> dict[str, Any]:
    from ..core import taxonomy

    n = len(taxonomy.ELEMENTS)
    confusion = np.zeros((n, n))
    np.add.at(confusion, (truth.element[nearest], element), areas)
    present = confusion.sum(1) > 0
    iou = np.diag(confusion) / np.maximum(confusion.sum(0) + confusion.sum(1) - np.diag(confusion), 1e-12)
    return {
        "accuracy": round(float(np.trace(confusion) / confusion.sum()), 4),
        "miou": round(float(iou[present].mean()), 4),
        "iou": {taxonomy.ELEMENTS[i].key: round(float(iou[i]), 3) for i in np.flatnonzero(present)},
        "true_elements": element_table(objects, nearest, areas, truth, pieces, 0.002 * areas.sum()),
    }


def print_set(name: str, result: dict[str, Any]) -> None:
    cues = result["cues"]
    print(
        f"\n{name} / {result['id']}: {result['faces']} faces; cues {result['seconds']['cues']} s: ground plane "
        f"{'yes' if cues['ground_plane'] else 'no'}, {cues['vertical_planes']} wall planes, "
        f"{cues['cylinders']} cylinders; cue area shares {cues['area_share']}"
    )
    print(
        f"{'variant':<9} {'acc %':>6} {'mIoU %':>6} {'paving':>7} {'cols':>4} {'cyl':>3} "
        f"{'true m/s/g/x':>12} {'damage':>6}  {'s':>5}  objects"
    )
    for variant, row in result["variants"].items():
        acc = f"{100 * row['accuracy']:6.1f}" if "accuracy" in row else f"{'-':>6}"
        miou = f"{100 * row['miou']:6.1f}" if "miou" in row else f"{'-':>6}"
        pave = f"{100 * row['paving_ground']:6.1f}%" if row["paving_ground"] is not None else f"{'-':>7}"
        table = row.get("true_elements", {}).get("counts", {})
        msgx = "/".join(str(table.get(k, 0)) for k in ("matched", "split", "merged", "missed")) if table else "-"
        objects = ", ".join(f"{k} {v}" for k, v in sorted(row["objects"].items()))
        print(
            f"{variant:<9} {acc} {miou} {pave} {row['objects'].get('column', 0):>4} "
            f"{row['columns_with_cylinder']:>3} {msgx:>12} {100 * row['damage_share']:5.2f}%  {row['seconds']:5.1f}  "
            f"{objects}"
        )


def main(args: Any) -> int:
    from ..job import Job
    from ..stages import outputs
    from .ground_truth import read_sample_truth

    truth = read_sample_truth(Path(args.scene).resolve()) if args.scene else None
    variants = [v for v in args.variants.split(",") if v]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise SystemExit(f"--variants: unknown {unknown[0]!r}; one or more of {', '.join(VARIANTS)}")
    if args.pictures:
        Path(args.pictures).mkdir(parents=True, exist_ok=True)
    results = []
    for folder in args.job:
        job = Job.open(Path(folder).resolve())
        for photo_set in outputs.stage_sets(job, "field").refs:
            result = measure_set(job, photo_set, truth, variants, Path(args.pictures) if args.pictures else None)
            result["job"] = str(folder)
            print_set(Path(folder).name, result)
            results.append(result)
    out = Path(args.out) if args.out else REPO / "bench" / "out" / "labels.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"variants": variants, "sets": results}, indent=1), encoding="utf-8")
    print(f"\nJSON: {out}")
    return 0
