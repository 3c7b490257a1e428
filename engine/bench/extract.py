"""``python -m engine.bench extract --scene DIR [--preset draft]``: the whole pipeline on a
sample scene, its result package measured against the scene's exact ground truth.

The scene's photos go through every stage (``python -m engine run``; the job is kept
in ``--work`` and reused). The package's frame is aligned to the ground truth by the
similarity between the manifest's camera centres and the true ones (Umeyama), so
lengths are metres. Then:

- surface: accuracy (mean distance from the result to the true surface), completeness
  (share of the true surface the photos see, inside the field's box, within 5 mm of
  the result), Chamfer distance and F-score at 5 mm: for the shipped package and, side by
  side, for the other two ``mesh.method`` surfaces of the same job (multi-view stereo,
  field-depth fusion, density iso-surface; ``engine.extract.build``, same clean-up and
  face budget);
- labels: per-face element accuracy and mIoU against the nearest true face, by area; with
  ``--label-sources photos,field,both`` first for each of those ``mesh.label_source`` values
  (the same job, the mesh stage and the ones after it rerun);
- damage: each true damage region (connected true faces of one damage class) against
  the nearest result region of its class: centroid distance (cm) and area error (%);
- texture: the textured objects rendered from the held-out cameras (the photos the
  field and the texture never saw) against those photos: PSNR and SSIM over the pixels
  both the photo's true surface and the result cover;
- time: the mesh, texture and export stages' seconds.

Prints one table and writes JSON (``bench/out/extract-<scene>-<preset>.json``).
"""

import argparse
import json
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..core import metrics
from . import engine_run
from .engine_run import REPO

THRESHOLD_M = 0.005


HELP = "the result package against a sample scene's ground truth"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """This benchmark's command-line options (``python -m engine.bench extract --help``)."""
    parser.add_argument("--scene", required=True, help="a sample scene (tools/samples.py): images/ and gt/")
    parser.add_argument("--preset", default="draft", help="the engine preset to run")
    parser.add_argument("--work", help="folder for the job (default: a new temporary folder); reused")
    parser.add_argument("--pictures", help="write held-out photo | textured render PNGs here")
    parser.add_argument(
        "--label-sources",
        help="comma-separated mesh.label_source values to measure the labels of first (photos, field, both)",
    )
    parser.add_argument("--out", help="the JSON file to write (default bench/out/extract-<scene>-<preset>.json)")
    parser.add_argument("engine_args", nargs="*", help="more engine options after --, e.g. -- --mesh.resolution 256")


def run_engine(scene: Path, job: Path, preset: str, extra: list[str]) -> None:
    """The engine on the scene's photos with ``preset`` and ``extra`` options."""
    engine_run.run_engine(
        job, "--photos", f"{scene.name}={scene / 'images'}", "--preset", preset, *extra, what=str(scene)
    )


def damage_regions(vertices: np.ndarray, faces: np.ndarray, damage: np.ndarray) -> list[dict[str, Any]]:
    """Connected faces of one damage class: class id, area, area-weighted centroid."""
    from ..extract.labels import face_adjacency
    from ..extract.split import label_components
    from ..extract.surface import face_areas

    areas = face_areas(vertices, faces)
    comp = label_components(damage != 0, damage, face_adjacency(faces))
    regions = []
    for c in np.unique(comp[damage != 0]):
        which = comp == c
        centroid = np.average(vertices[faces[which]].mean(1), axis=0, weights=areas[which])
        regions.append({"class": int(damage[which][0]), "area": float(areas[which].sum()), "centroid": centroid})
    return regions


def combined(items: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Objects (dicts with vertices, faces, label_id) as one mesh: (vertices, faces, each
    face's label id)."""
    offsets = np.cumsum([0] + [len(o["vertices"]) for o in items])
    v = np.concatenate([o["vertices"] for o in items])
    f = np.concatenate([o["faces"] + offsets[i] for i, o in enumerate(items)])
    labels = np.concatenate([np.full(len(o["faces"]), o["label_id"]) for o in items])
    return v, f, labels


def element_faces(package: Path, manifest: dict[str, Any], sim: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The package's element objects as one mesh in the truth's frame (``combined``)."""
    from ..core.gltf import read_glb

    items = []
    for entry in manifest["objects"]:
        if entry["kind"] == "element":
            glb = read_glb(package / entry["glb"])
            items.append({"vertices": sim.apply(glb["vertices"]), "faces": glb["faces"], "label_id": entry["label_id"]})
    return combined(items)


def label_scores(
    vertices: np.ndarray, faces: np.ndarray, face_label: np.ndarray, to_truth: Any, true_element: np.ndarray
) -> dict[str, Any]:
    """Per-face element accuracy and mIoU by area, each face against the nearest true face."""
    from ..core import taxonomy
    from ..extract import surface as extraction

    areas = extraction.face_areas(vertices, faces)
    _, nearest = to_truth(vertices[faces].mean(1))
    true_label = true_element[nearest]
    n = len(taxonomy.ELEMENTS)
    confusion = np.zeros((n, n))
    np.add.at(confusion, (true_label, face_label), areas)
    present = confusion.sum(1) > 0
    iou = np.diag(confusion) / np.maximum(confusion.sum(0) + confusion.sum(1) - np.diag(confusion), 1e-12)
    return {
        "accuracy": float(np.trace(confusion) / confusion.sum()),
        "miou": float(iou[present].mean()),
        "iou": {taxonomy.ELEMENTS[i].key: round(float(iou[i]), 4) for i in np.flatnonzero(present)},
    }


def main(args: Any) -> int:
    from ..stages import outputs
    from .ground_truth import read_sample_truth
    from .surface_metrics import MeshDistance

    scene = Path(args.scene).resolve()
    truth = read_sample_truth(scene)
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="yingzao-bench-extract-"))
    job = work / f"{scene.name}-{args.preset}"
    to_truth = MeshDistance(truth.vertices, truth.faces)
    by_source = labels_by_source(args, scene, job, truth, to_truth)
    started = time.monotonic()
    run_engine(scene, job, args.preset, args.engine_args or [])
    pipeline_s = time.monotonic() - started
    package = read_package(job, truth)
    vertices, faces, face_label = combined(package.elements)
    surface, surfaces = surface_scores_of(job, package, truth, to_truth, vertices, faces)
    labels = {**label_scores(vertices, faces, face_label, to_truth, truth.element), "sources": by_source}
    seconds = {name: outputs.stage_record(job, name).seconds for name in ("mesh", "texture", "export")}
    report = {
        "scene": str(scene),
        "preset": args.preset,
        "job": str(job),
        "alignment_m": package.alignment_m,
        "pipeline_s": round(pipeline_s, 1),
        "seconds": seconds,
        "faces": int(len(faces)),
        "objects": {"element": len(package.elements), "damage": len(package.damages)},
        "surface": surface,
        "surfaces": surfaces,
        "by_source": surface_by_source(job, package, to_truth),
        "labels": labels,
        "damage": damage_scores(truth, package.damages),
        "texture": texture_scores(args, scene, job, package, truth),
    }
    print_table(report)
    out = Path(args.out) if args.out else REPO / "bench" / "out" / f"extract-{scene.name}-{args.preset}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2, default=float))
    print(f"wrote {out}")
    return 0


SOURCE_NAMES = ("measured", "field", "patched")  # engine.records.SOURCE_MEASURED, _FIELD, _PATCHED


def surface_by_source(job: Path, package: "Package", to_truth: Any) -> dict[str, dict[str, float]]:
    """The mesh stage's faces (background aside) by where they come from (``MeshArrays.source``): each
    source's share of the area and its faces' distance to the truth (area-weighted mean, median, share
    within ``THRESHOLD_M``), the face centroids through the package's camera alignment (issue 37: how
    much of a set comes from where, and how good each part is)."""
    from ..stages import outputs

    arrays = outputs.MeshSet.load(job, package.set_entry["id"]).arrays
    gt_from_unit = package.truth_from(arrays.scene_from_unit)
    corners = arrays.vertices[arrays.faces] @ gt_from_unit[:3, :3].T + gt_from_unit[:3, 3]
    area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    distance, _ = to_truth(corners.mean(1))
    kept = arrays.element != 0
    total = max(float(area[kept].sum()), 1e-12)
    report = {}
    for source, name in enumerate(SOURCE_NAMES):
        which = kept & (arrays.source == source)
        if not which.any():
            continue
        weight = area[which] / max(float(area[which].sum()), 1e-12)
        report[name] = {
            "area_share": round(float(area[which].sum()) / total, 4),
            "accuracy": float((weight * distance[which]).sum()),
            "accuracy_median": float(np.median(distance[which])),
            "within": float((weight * (distance[which] < THRESHOLD_M)).sum()),
        }
    return report


def labels_by_source(args: Any, scene: Path, job: Path, truth: Any, to_truth: Any) -> dict[str, Any]:
    """The same job with the labels from each of ``--label-sources`` (the mesh stage and those after
    it rerun), scored against the truth."""
    from ..core.package import read_manifest
    from .ground_truth import align_to_truth

    by_source = {}
    for source in [s for s in (args.label_sources or "").split(",") if s]:
        run_engine(scene, job, args.preset, [*(args.engine_args or []), "--mesh.label-source", source])
        manifest = read_manifest(job / "export")
        sim, _ = align_to_truth(manifest, manifest["sets"][0]["id"], truth.cameras)
        v, f, lab = element_faces(job / "export", manifest, sim)
        by_source[source] = label_scores(v, f, lab, to_truth, truth.element)
        print(
            f"labels from {source}: accuracy {100 * by_source[source]['accuracy']:.1f} %, mIoU "
            f"{100 * by_source[source]['miou']:.1f} %",
            flush=True,
        )
    return by_source


@dataclass
class Package:
    """A finished job's result package in the ground truth's frame."""

    manifest: dict[str, Any]
    set_entry: dict[str, Any]
    sim: Any  # the similarity from the package's frame onto the truth's (metres)
    alignment_m: float  # the cameras' mean distance after it
    elements: list[dict[str, Any]]  # each object's manifest entry with its vertices (truth frame), faces, uvs, texture
    damages: list[dict[str, Any]]

    def truth_from(self, scene_from_unit: np.ndarray) -> np.ndarray:
        """The 4x4 from a stage's unit frame (``scene_from_unit``: its scene frame) into the truth's."""
        return self.sim.matrix() @ np.asarray(self.set_entry["export_from_sfm"]) @ scene_from_unit


def read_package(job: Path, truth: Any) -> Package:
    import cv2

    from ..core.gltf import read_glb
    from ..core.package import read_manifest
    from .ground_truth import align_to_truth

    folder = job / "export"
    manifest = read_manifest(folder)
    (set_entry,) = manifest["sets"]
    sim, alignment_m = align_to_truth(manifest, set_entry["id"], truth.cameras)
    objects = []
    for entry in manifest["objects"]:
        glb = read_glb(folder / entry["glb"])
        texture = cv2.cvtColor(cv2.imread(str(folder / entry["textures"]["color"])), cv2.COLOR_BGR2RGB)
        objects.append(
            {
                **entry,
                "vertices": sim.apply(glb["vertices"]),
                "faces": glb["faces"],
                "uvs": glb["uvs"],
                "texture": texture,
            }
        )
    return Package(
        manifest,
        set_entry,
        sim,
        alignment_m,
        [o for o in objects if o["kind"] == "element"],
        [o for o in objects if o["kind"] == "damage"],
    )


def surface_scores_of(
    job: Path, package: Package, truth: Any, to_truth: Any, vertices: np.ndarray, faces: np.ndarray
) -> tuple[dict[str, float], list[dict[str, Any]]]:
    """The shipped surface's accuracy and completeness, and every other surface method's on the same job
    (through the mesh stage's own builder). Completeness counts the truth inside the field's box, what
    could be meshed."""
    import torch

    from ..config import MeshConfig
    from ..extract.build import METHODS, build_surface
    from ..stages import outputs
    from ..stages.mesh import surface_settings
    from .surface_metrics import MeshDistance, sample_surface, surface_scores

    set_id = package.set_entry["id"]
    rng = np.random.default_rng(0)
    mesh_set = outputs.MeshSet.load(job, set_id)
    gt_from_unit = package.truth_from(mesh_set.arrays.scene_from_unit)
    unit_from_gt = np.linalg.inv(gt_from_unit)
    truth_points = truth.visible_points(stride=2)
    truth_points = truth_points[(np.abs(truth_points @ unit_from_gt[:3, :3].T + unit_from_gt[:3, 3]) <= 1.0).all(1)]
    truth_points = truth_points[rng.choice(len(truth_points), min(len(truth_points), 100_000), replace=False)]

    def scores_of(v: np.ndarray, f: np.ndarray) -> dict[str, float]:
        points, _ = sample_surface(v, f, 100_000, rng)
        return surface_scores(points, to_truth, truth_points, MeshDistance(v, f, samples=300_000), THRESHOLD_M)

    surface = scores_of(vertices, faces)
    config = package.manifest["config"]["mesh"]
    cfg = MeshConfig(**{k: v for k, v in config.items() if k in MeshConfig.__dataclass_fields__})
    field = outputs.FieldSet.load(job, set_id)
    saved = field.field()
    data = outputs.SfmSet.load(job, set_id).photo_set(field.held_out)
    views = [data.views[i] for i in data.train_views]
    shipped = mesh_set.summary.method or cfg.method
    stage_seconds = sum(
        mesh_set.summary.seconds.get(k, 0.0) for k in ("region", "depths", "density", "fusion", "contour", "clean")
    )
    surfaces = [
        {"method": shipped, "shipped": True, "seconds": round(stage_seconds, 1), "faces": int(len(faces)), **surface}
    ]
    for method in (m for m in METHODS if m != shipped):
        with torch.inference_mode():
            built = build_surface(method, saved, views, [], surface_settings(cfg))
        v = built.surface.vertices @ gt_from_unit[:3, :3].T + gt_from_unit[:3, 3]
        surfaces.append(
            {
                "method": method,
                "shipped": False,
                "seconds": round(sum(built.seconds.values()), 1),
                "faces": int(len(built.surface.faces)),
                **scores_of(v, built.surface.faces),
            }
        )
    return surface, surfaces


def damage_scores(truth: Any, damages: list[dict[str, Any]]) -> dict[str, Any]:
    """The true damage regions each matched with the nearest found region of its class."""
    from ..core import taxonomy
    from ..extract import surface as extraction

    true_regions = damage_regions(truth.vertices, truth.faces, truth.damage)
    found = []
    for o in damages:
        a = extraction.face_areas(o["vertices"], o["faces"])
        found.append(
            {
                "class": o["label_id"],
                "area": float(a.sum()),
                "centroid": np.average(o["vertices"][o["faces"]].mean(1), axis=0, weights=a),
            }
        )
    matches = []
    for region_ in true_regions:
        same = [f for f in found if f["class"] == region_["class"]]
        row = {
            "class": taxonomy.DAMAGES[region_["class"]].key,
            "true_area_m2": region_["area"],
            "true_centroid_m": region_["centroid"].round(4).tolist(),
        }
        if same:
            best = min(same, key=lambda f: np.linalg.norm(f["centroid"] - region_["centroid"]))
            row["error_cm"] = float(100 * np.linalg.norm(best["centroid"] - region_["centroid"]))
            row["area_error_pct"] = float(100 * abs(best["area"] - region_["area"]) / region_["area"])
            row["found_area_m2"] = best["area"]
        matches.append(row)
    located = [m for m in matches if "error_cm" in m]
    return {
        "true_regions": len(true_regions),
        "found_regions": len(found),
        "matched": len(located),
        "localisation_cm": float(np.mean([m["error_cm"] for m in located])) if located else None,
        "area_error_pct": float(np.mean([m["area_error_pct"] for m in located])) if located else None,
        "regions": matches,
    }


def texture_scores(args: Any, scene: Path, job: Path, package: Package, truth: Any) -> dict[str, Any]:
    """The package rendered into the field's held-out photos (true cameras), where the truth has surface."""
    import cv2

    from ..extract.bake import render_textured
    from ..stages import outputs

    set_id = package.set_entry["id"]
    source = outputs.IngestOutputs.load(job).source_names(set_id)
    views = []
    for row in outputs.FieldSet.load(job, set_id).summary.scores:
        name = source.get(row.view, row.view)
        photo = cv2.cvtColor(cv2.imread(str(scene / "images" / name)), cv2.COLOR_BGR2RGB).astype(np.float32) / 255
        image, covered = render_textured(package.elements + package.damages, truth.cameras[name])
        mask = covered & (truth.depth(name) > 0)
        filled = np.where(mask[..., None], image, photo)
        views.append(
            {
                "view": name,
                "psnr": metrics.psnr_of(filled, photo, mask),
                "ssim": metrics.ssim_of(filled, photo, mask),
                "covered": float(mask.mean()),
            }
        )
        if args.pictures:
            out_png = Path(args.pictures) / f"{scene.name}-{args.preset}-{Path(name).stem}.png"
            out_png.parent.mkdir(parents=True, exist_ok=True)
            tile = np.concatenate([photo, np.where(covered[..., None], image, 1.0)], 1)
            cv2.imwrite(str(out_png), cv2.cvtColor((tile * 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
    return {
        "psnr": float(np.mean([v["psnr"] for v in views])) if views else None,
        "ssim": float(np.mean([v["ssim"] for v in views])) if views else None,
        "views": views,
    }


def print_table(r: dict[str, Any]) -> None:
    lab, d, t = r["labels"], r["damage"], r["texture"]
    print(
        f"\nextract benchmark: {Path(r['scene']).name}, preset {r['preset']}, {r['faces']} faces, "
        f"{r['objects']['element']} element + {r['objects']['damage']} damage objects, camera alignment "
        f"{1000 * r['alignment_m']:.1f} mm"
    )
    print(
        f"{'surface':<22} {'faces':>6} {'acc mm':>7} {'med mm':>7} {'comp@5mm':>9} {'chamfer mm':>11} "
        f"{'F@5mm':>6} {'s':>6}"
    )
    names = {"mvs": "multi-view stereo", "fusion": "field-depth fusion", "density": "density iso-surface"}
    for x in r["surfaces"]:
        name = names.get(x["method"], x["method"]) + (" *" if x["shipped"] else "")
        print(
            f"{name:<22} {x['faces']:>6} {1000 * x['accuracy']:>7.1f} {1000 * x['accuracy_median']:>7.1f} "
            f"{100 * x['completeness']:>8.1f}% {1000 * x['chamfer']:>11.1f} {x['fscore']:>6.3f} {x['seconds']:>6.1f}"
        )
    print("* shipped (the package's element objects); seconds: building the surface, labels not included")
    print(
        "  its faces by source (area share, mean / median mm to the truth, within 5 mm): "
        + "; ".join(
            f"{name} {100 * x['area_share']:.1f} %, {1000 * x['accuracy']:.1f} / {1000 * x['accuracy_median']:.1f} mm, "
            f"{100 * x['within']:.0f} %"
            for name, x in r["by_source"].items()
        )
    )
    loc = "-" if d["localisation_cm"] is None else f"{d['localisation_cm']:.1f}"
    area = "-" if d["area_error_pct"] is None else f"{d['area_error_pct']:.0f}"
    print(
        f"{'labels acc':>10} {'mIoU':>6} | {'damage found/true':>17} {'loc cm':>7} {'area err %':>10} | "
        f"{'tex PSNR':>8} {'SSIM':>6} | {'mesh s':>6} {'texture s':>9} {'export s':>8}"
    )
    psnr = "-" if t["psnr"] is None else f"{t['psnr']:.2f}"
    ssim = "-" if t["ssim"] is None else f"{t['ssim']:.3f}"
    print(
        f"{100 * lab['accuracy']:>9.1f}% {100 * lab['miou']:>5.1f}% | {d['found_regions']:>8}/{d['true_regions']:<8} "
        f"{loc:>7} {area:>10} | {psnr:>8} {ssim:>6} | {r['seconds']['mesh']:>6.1f} {r['seconds']['texture']:>9.1f} "
        f"{r['seconds']['export']:>8.1f}"
    )
    for source, scores in (lab.get("sources") or {}).items():
        print(
            f"labels from {source:<7} accuracy {100 * scores['accuracy']:5.1f} %, "
            f"mIoU {100 * scores['miou']:5.1f} %: "
            + ", ".join(f"{key} {100 * value:.0f}" for key, value in scores["iou"].items())
        )
