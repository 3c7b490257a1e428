"""``python -m engine.bench <benchmark> ...``: print a table, write JSON."""

import argparse
import sys

from . import drafts, extract, field, heldout, ipsa, labels, sfm
from .field import REPO


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m engine.bench", description=__doc__)
    commands = parser.add_subparsers(dest="benchmark", required=True)
    sfm_parser = commands.add_parser("sfm", help="camera accuracy and time against pycolmap's defaults")
    sfm_parser.add_argument("--scene", required=True, help="a folder with images/ and gt_cameras/ (Strecha format)")
    sfm_parser.add_argument("--preset", default="standard", help="the engine preset to measure")
    sfm_parser.add_argument("--out", help="the JSON file to write (default bench/out/sfm-<scene>.json)")
    sfm_parser.add_argument("--no-baseline", action="store_true", help="skip the pycolmap-defaults baseline")
    field_parser = commands.add_parser(
        "field", help="held-out PSNR/SSIM/depth at a time budget: the field's samplers, vanilla NeRF")
    field_parser.add_argument("--scene", required=True, help="a folder with images/ (a sample scene or Strecha)")
    field_parser.add_argument("--budget", type=float, default=300.0, help="training seconds per method")
    field_parser.add_argument("--steps", type=int, default=0,
                              help="train each method this many steps instead of for --budget seconds")
    field_parser.add_argument("--max-side", type=int, default=512, help="photos are reduced to this long side")
    field_parser.add_argument("--eval-every", type=int, default=7, help="hold out one photo in this many")
    field_parser.add_argument("--eval-scale", type=float, default=0.25, help="held-out renders at this share of size")
    field_parser.add_argument("--probe-pixels", type=int, default=2048, help="held-out pixels of the PSNR curve")
    field_parser.add_argument("--methods", default="occupancy,proposal,guided",
                              help="comma-separated: guided, proposal, occupancy, grid+S3IM, vanilla")
    field_parser.add_argument("--vary", help="KEY=V1,V2,...: every method at each value of a field option")
    field_parser.add_argument("--seeds", default="0", help="comma-separated seeds (3 for mean +- std)")
    field_parser.add_argument("--pictures", help="write held-out photo | render | depth | labels PNGs here")
    field_parser.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    field_parser.add_argument("--work", help="folder for the SfM job (default: a new temporary folder)")
    field_parser.add_argument("--out", help="the JSON file to write (default bench/out/field-<scene>.json)")
    ipsa_parser = commands.add_parser("ipsa", help="ablation of IPSA's feature-enhancement module, same budget")
    ipsa_parser.add_argument("--data", default=str(REPO.parent / "shared" / "data"),
                             help="the shared data folder (cmp-facade/, masonry-cracks/)")
    ipsa_parser.add_argument("--renders", help="sample-scene renders to train on (without: CMP and cracks only)")
    ipsa_parser.add_argument("--test-renders", help="held-out sample-scene renders")
    ipsa_parser.add_argument("--steps", type=int, default=600, help="training steps of every variant")
    ipsa_parser.add_argument("--batch", type=int, default=8)
    ipsa_parser.add_argument("--crop", type=int, default=256)
    ipsa_parser.add_argument("--width", type=int, default=32)
    ipsa_parser.add_argument("--seeds", default="0", help="comma-separated training seeds (3 for mean +- std)")
    ipsa_parser.add_argument("--encoders", default="scratch", help="comma-separated: scratch, efficientnet-lite0")
    ipsa_parser.add_argument("--encoder-lr-scale", type=float, default=0.25,
                             help="a pretrained encoder's learning rate over the rest's")
    ipsa_parser.add_argument("--variants", default="ipsa-parallel,ipsa-sequential,aspp,psa,none")
    ipsa_parser.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    ipsa_parser.add_argument("--out", help="the JSON file to write (default bench/out/ipsa-ablation.json)")
    extract_parser = commands.add_parser("extract", help="the result package against a sample scene's ground truth")
    extract_parser.add_argument("--scene", required=True, help="a sample scene (tools/samples.py): images/ and gt/")
    extract_parser.add_argument("--preset", default="draft", help="the engine preset to run")
    extract_parser.add_argument("--work", help="folder for the job (default: a new temporary folder); reused")
    extract_parser.add_argument("--pictures", help="write held-out photo | textured render PNGs here")
    extract_parser.add_argument("--label-sources",
                                help="comma-separated mesh.label_source values to measure the labels of first "
                                     "(photos, field, both)")
    extract_parser.add_argument("--out",
                                help="the JSON file to write (default bench/out/extract-<scene>-<preset>.json)")
    extract_parser.add_argument("engine_args", nargs="*",
                                help="more engine options after --, e.g. -- --mesh.resolution 256")
    labels_parser = commands.add_parser("labels", help="per-face labels of finished jobs, each cue on and off")
    labels_parser.add_argument("--job", action="append", required=True, help="a job folder (the mesh stage finished)")
    labels_parser.add_argument("--scene", help="the sample scene the jobs' photos are of (images/ and gt/): "
                               "accuracy against its ground truth")
    labels_parser.add_argument("--variants", default=",".join(labels.VARIANTS),
                               help=f"comma-separated, of {', '.join(labels.VARIANTS)}")
    labels_parser.add_argument("--out", help="the JSON file to write (default bench/out/labels.json)")
    labels_parser.add_argument("--pictures", help="write photo | labels PNGs per set and variant here")
    heldout_parser = commands.add_parser("heldout", help="a finished job's package rendered into its held-out photos")
    heldout_parser.add_argument("--job", required=True, help="a finished job folder (python -m engine run)")
    heldout_parser.add_argument("--pictures", help="write held-out photo | textured render PNGs here")
    heldout_parser.add_argument("--out", help="the JSON file to write (default bench/out/heldout-<job>.json)")
    drafts_parser = commands.add_parser("drafts", help="restoration drafts against a sample scene's primitives")
    drafts_parser.add_argument("--scene", required=True, help="a sample scene (tools/samples.py): images/ and gt/")
    drafts_parser.add_argument("--job", help="a finished job of that scene (default: run the engine on it)")
    drafts_parser.add_argument("--preset", default="draft", help="the engine preset to run (without --job)")
    drafts_parser.add_argument("--work", help="folder for the job (default bench/work); reused")
    drafts_parser.add_argument("--out", help="the JSON file to write (default bench/out/drafts-<scene>.json)")
    drafts_parser.add_argument("--typed-distance", action="store_true",
                               help="then scale the unscaled job from a typed distance across its largest wall and "
                                    "compare the report's areas (reruns drafts and export)")
    drafts_parser.add_argument("engine_args", nargs="*", help="more engine options after --")
    args = parser.parse_args(argv)
    return {"sfm": sfm.main, "field": field.main, "ipsa": ipsa.main, "extract": extract.main, "labels": labels.main,
            "heldout": heldout.main, "drafts": drafts.main}[args.benchmark](args)


sys.exit(main())
