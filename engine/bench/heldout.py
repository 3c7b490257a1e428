"""``python -m engine.bench heldout --job JOB``: what a user sees of a finished job on real
photos, where no true mesh exists: the result package's textured objects rendered into
the photos that every stage held out (the field's evaluation photos: depth, field, mesh
and texture never used them), against those photos.

Per held-out photo: coverage (share of the photo the objects cover), PSNR and SSIM over
the covered pixels; and the package's object count. Prints a table and writes JSON
(``bench/out/heldout-<job name>.json``); ``--pictures DIR`` writes photo | render pairs.
"""

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from ..core import metrics
from .engine_run import REPO

HELP = "a finished job's package rendered into its held-out photos"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """This benchmark's command-line options (``python -m engine.bench heldout --help``)."""
    parser.add_argument("--job", required=True, help="a finished job folder (python -m engine run)")
    parser.add_argument("--pictures", help="write held-out photo | textured render PNGs here")
    parser.add_argument("--out", help="the JSON file to write (default bench/out/heldout-<job>.json)")


def main(args: Any) -> int:
    import cv2

    from ..core.camera import PinholeCamera
    from ..core.gltf import read_glb
    from ..core.package import read_manifest
    from ..extract.bake import render_textured
    from ..stages import outputs

    job = Path(args.job).resolve()
    manifest = read_manifest(job / "export")
    rows = []
    for photo_set in manifest["sets"]:
        set_id = photo_set["id"]
        objects = []
        for entry in manifest["objects"]:
            if entry["set"] != set_id or entry["kind"] != "element":
                continue
            glb = read_glb(job / "export" / entry["glb"])
            texture = cv2.cvtColor(cv2.imread(str(job / "export" / entry["textures"]["color"])), cv2.COLOR_BGR2RGB)
            objects.append({"vertices": glb["vertices"], "faces": glb["faces"], "uvs": glb["uvs"], "texture": texture})
        registered = outputs.SfmSet.load(job, set_id).registered
        in_package = [c for c in manifest["cameras"] if c["set"] == set_id]
        by_name = dict(zip([e.name for e in registered], in_package))
        for view in outputs.FieldSet.load(job, set_id).summary.scores:
            entry = next(e for e in registered if e.name == view.view)
            camera = by_name[entry.name]
            photo = cv2.cvtColor(cv2.imread(str(job / "sfm" / set_id / entry.file)), cv2.COLOR_BGR2RGB)
            photo = photo.astype(np.float32) / 255.0
            image, covered = render_textured(objects, PinholeCamera.from_record(camera))
            filled = np.where(covered[..., None], image, photo)
            rows.append(
                {
                    "set": set_id,
                    "view": camera["name"],
                    "coverage": float(covered.mean()),
                    "psnr": metrics.psnr_of(filled, photo, covered),
                    "ssim": metrics.ssim_of(filled, photo, covered),
                    "objects": len(objects),
                }
            )
            if args.pictures:
                out_png = Path(args.pictures) / f"{job.name}-{set_id}-{Path(camera['name']).stem}.png"
                out_png.parent.mkdir(parents=True, exist_ok=True)
                tile = np.concatenate([photo, np.where(covered[..., None], image, 1.0)], 1)
                cv2.imwrite(str(out_png), cv2.cvtColor((tile * 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
    print(f"{'set':<14}{'held-out photo':<22}{'objects':>8}{'coverage':>10}{'PSNR dB':>9}{'SSIM':>7}")
    for r in rows:
        print(f"{r['set']:<14}{r['view']:<22}{r['objects']:>8}{r['coverage']:>10.3f}{r['psnr']:>9.2f}{r['ssim']:>7.3f}")
    out = Path(args.out) if args.out else REPO / "bench" / "out" / f"heldout-{job.name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"job": str(job), "views": rows}, indent=2), encoding="utf-8")
    print(f"wrote {out}")
    return 0
