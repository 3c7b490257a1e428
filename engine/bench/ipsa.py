"""``python -m engine.bench ipsa --renders TRAIN --test-renders TEST --steps N``: the ablation
of IPSA's feature-enhancement module, every variant trained on the same batches (same
seed, same data, same number of steps) for every encoder (``--encoders``: ``scratch``,
``efficientnet-lite0`` from its ImageNet weights) and every seed (``--seeds``), and
evaluated on the test splits; with several seeds the table gives mean +- std:

  ipsa-parallel     ASPP branches fused, PSA in parallel form (Eq. 10), residual path
  ipsa-sequential   the same with PSA in sequential form (Eq. 11)
  aspp              ASPP only (a DeepLabv3-style head)
  psa               PSA only (parallel), no multi-scale branches
  none              the plain encoder-decoder (a 3x3 conv in the module's place)

Without ``--renders`` the variants train on CMP and the cracks only.
Prints a table and writes JSON (default bench/out/ipsa-ablation.json).
"""

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from .engine_run import REPO

COLUMNS = (
    ("cmp_miou", "CMP mIoU %"),
    ("cmp_pixel_acc", "CMP acc %"),
    ("taxonomy_miou", "taxonomy mIoU %"),
    ("crack_f1", "crack F1"),
    ("crack_iou", "crack IoU %"),
    ("render_pixel_acc", "render acc %"),
    ("render_miou", "render mIoU %"),
    ("seconds_per_photo", "s/photo"),
)


HELP = "ablation of IPSA's feature-enhancement module, same budget"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """This benchmark's command-line options (``python -m engine.bench ipsa --help``)."""
    parser.add_argument(
        "--data",
        default=str(REPO.parent / "shared" / "data"),
        help="the shared data folder (cmp-facade/, masonry-cracks/)",
    )
    parser.add_argument("--renders", help="sample-scene renders to train on (without: CMP and cracks only)")
    parser.add_argument("--test-renders", help="held-out sample-scene renders")
    parser.add_argument("--steps", type=int, default=600, help="training steps of every variant")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--crop", type=int, default=256)
    parser.add_argument("--width", type=int, default=32)
    parser.add_argument("--seeds", default="0", help="comma-separated training seeds (3 for mean +- std)")
    parser.add_argument("--encoders", default="scratch", help="comma-separated: scratch, efficientnet-lite0")
    parser.add_argument(
        "--encoder-lr-scale", type=float, default=0.25, help="a pretrained encoder's learning rate over the rest's"
    )
    parser.add_argument("--variants", default="ipsa-parallel,ipsa-sequential,aspp,psa,none")
    parser.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    parser.add_argument("--out", help="the JSON file to write (default bench/out/ipsa-ablation.json)")


def table(rows: list[dict[str, Any]]) -> str:
    """One line per (encoder, variant): the mean over its seeds, +- the standard deviation with more than one."""
    import numpy as np

    header = ["encoder", "variant", "seeds", "params", "train s", *(label for _, label in COLUMNS)]
    lines = [header]
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault((row["encoder"], row["variant"]), []).append(row)
    for (encoder, variant), group in groups.items():
        cells = [
            encoder,
            variant,
            str(len(group)),
            f"{group[0]['params'] / 1e6:.2f}M",
            f"{np.mean([r['train_seconds'] for r in group]):.0f}",
        ]
        for key, _ in COLUMNS:
            values = [r["headline"].get(key) for r in group if r["headline"].get(key) is not None]
            digits = 3 if key in ("crack_f1", "seconds_per_photo") else 1
            if not values:
                cells.append("-")
            elif len(values) == 1:
                cells.append(f"{values[0]:.{digits}f}")
            else:
                cells.append(f"{np.mean(values):.{digits}f} +- {np.std(values, ddof=1):.{digits}f}")
        lines.append(cells)
    widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
    out = [" | ".join(c.ljust(w) for c, w in zip(line, widths)) for line in lines]
    out.insert(1, "-|-".join("-" * w for w in widths))
    return "\n".join(out)


def main(args: Any) -> int:
    import torch

    from ..device import cpu_threads, detect_device
    from ..ipsa.data import Augment, Mix
    from ..ipsa.train import SHARES, TrainSettings, training_sources

    device = "cuda" if detect_device(args.device).startswith("cuda") else "cpu"
    torch.set_num_threads(cpu_threads())
    data = Path(args.data)
    sources = training_sources(data, Path(args.renders) if args.renders else None)
    rows = []
    for seed in (int(s) for s in str(args.seeds).split(",")):  # seed outermost: a cut-short run has every variant
        for encoder in args.encoders.split(","):
            settings = TrainSettings(
                steps=args.steps,
                batch=args.batch,
                crop=args.crop,
                encoder_lr_scale=1.0 if encoder == "scratch" else args.encoder_lr_scale,
            )
            for variant in args.variants.split(","):
                mix = Mix(sources, SHARES, Augment(crop=args.crop), seed=seed)  # the same batches for every variant
                rows.append(run_variant(args, encoder, variant, seed, mix, settings, device))
                print(table(rows[-1:]), file=sys.stderr, flush=True)
    print(table(rows))
    out = Path(args.out) if args.out else REPO / "bench" / "out" / "ipsa-ablation.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "device": detect_device(args.device),
                "steps": args.steps,
                "batch": args.batch,
                "crop": args.crop,
                "shares": SHARES,
                "images": {k: len(v) for k, v in sources.items()},
                "rows": rows,
            },
            indent=2,
        ),
        encoding="utf-8",
    )
    print(f"wrote {out}")
    return 0


def run_variant(
    args: Any, encoder: str, variant: str, seed: int, mix: Any, settings: Any, device: str
) -> dict[str, Any]:
    """One variant trained (``settings`` with ``seed``) and evaluated: its row."""
    from dataclasses import replace

    import torch

    from ..ipsa.evaluate import evaluate, headline
    from ..ipsa.model import IPSANet, NetSpec, parameter_count
    from ..ipsa.train import train

    torch.manual_seed(seed)
    net = IPSANet(NetSpec(width=args.width, enhancement=variant, encoder=encoder), pretrained=encoder != "scratch")
    started = time.monotonic()
    label = f"{encoder} {variant} seed {seed}"

    def report(step: int, terms: dict[str, float]) -> None:
        if step % 100 == 0:
            print(
                f"{label}: step {step}/{settings.steps} {time.monotonic() - started:.0f} s "
                + " ".join(f"{k} {v:.3f}" for k, v in terms.items()),
                file=sys.stderr,
                flush=True,
            )

    run = train(net, mix, replace(settings, seed=seed), device, report)
    metrics = evaluate(net, Path(args.data), Path(args.test_renders) if args.test_renders else None, device)
    return {
        "encoder": encoder,
        "variant": variant,
        "seed": seed,
        "params": parameter_count(net),
        "train_seconds": run["seconds"],
        "steps": run["steps"],
        "headline": headline(metrics),
        "metrics": metrics,
    }
