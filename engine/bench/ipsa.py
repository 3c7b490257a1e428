"""``python -m engine.bench ipsa --renders TRAIN --test-renders TEST --steps N``: the ablation
of IPSA's feature-enhancement module, every variant trained from scratch on the same
batches (same seed, same data, same number of steps) and evaluated on the test splits:

  ipsa-parallel     ASPP branches fused, PSA in parallel form (Eq. 10), residual path
  ipsa-sequential   the same with PSA in sequential form (Eq. 11)
  aspp              ASPP only (a DeepLabv3-style head)
  psa               PSA only (parallel), no multi-scale branches
  none              the plain encoder-decoder (a 3x3 conv in the module's place)

Prints a table and writes JSON (default bench/out/ipsa-ablation.json).
"""

import json
import os
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
COLUMNS = (("cmp_miou", "CMP mIoU %"), ("cmp_pixel_acc", "CMP acc %"), ("taxonomy_miou", "taxonomy mIoU %"),
           ("crack_f1", "crack F1"), ("crack_iou", "crack IoU %"), ("render_pixel_acc", "render acc %"),
           ("render_miou", "render mIoU %"), ("seconds_per_photo", "s/photo"))


def table(rows: list[dict[str, Any]]) -> str:
    header = ["variant", "params", "train s", *(label for _, label in COLUMNS)]
    lines = [header]
    for row in rows:
        h = row["headline"]
        cells = [row["variant"], f"{row['params'] / 1e6:.2f}M", f"{row['train_seconds']:.0f}"]
        for key, _ in COLUMNS:
            value = h.get(key)
            cells.append("-" if value is None else (f"{value:.3f}" if key in ("crack_f1", "seconds_per_photo")
                                                     else f"{value:.1f}"))
        lines.append(cells)
    widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
    out = [" | ".join(c.ljust(w) for c, w in zip(line, widths)) for line in lines]
    out.insert(1, "-|-".join("-" * w for w in widths))
    return "\n".join(out)


def main(args: Any) -> int:
    import torch

    from ..device import detect_device
    from ..ipsa.data import Augment, Mix
    from ..ipsa.evaluate import evaluate, headline
    from ..ipsa.model import IPSANet, NetSpec, parameter_count
    from ..ipsa.train import SHARES, TrainSettings, train, training_sources

    device = "cuda" if detect_device(args.device).startswith("cuda") else "cpu"
    torch.set_num_threads(os.cpu_count() or 1)
    data = Path(args.data)
    sources = training_sources(data, Path(args.renders))
    settings = TrainSettings(steps=args.steps, batch=args.batch, crop=args.crop, seed=args.seed)
    rows = []
    for variant in args.variants.split(","):
        torch.manual_seed(args.seed)
        net = IPSANet(NetSpec(width=args.width, enhancement=variant))
        mix = Mix(sources, SHARES, Augment(crop=args.crop), seed=args.seed)  # the same batches for every variant
        started = time.monotonic()

        def report(step: int, terms: dict[str, float], variant: str = variant, started: float = started) -> None:
            if step % 100 == 0:
                print(f"{variant}: step {step}/{settings.steps} {time.monotonic() - started:.0f} s "
                      + " ".join(f"{k} {v:.3f}" for k, v in terms.items()), file=sys.stderr, flush=True)

        run = train(net, mix, settings, device, report)
        metrics = evaluate(net, data, Path(args.test_renders) if args.test_renders else None, device)
        rows.append({"variant": variant, "params": parameter_count(net), "train_seconds": run["seconds"],
                     "steps": run["steps"], "headline": headline(metrics), "metrics": metrics})
        print(table(rows[-1:]), file=sys.stderr, flush=True)
    print(table(rows))
    out = Path(args.out) if args.out else REPO / "bench" / "out" / "ipsa-ablation.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"device": detect_device(args.device), "settings": vars(settings),
                               "shares": SHARES, "images": {k: len(v) for k, v in sources.items()},
                               "rows": rows}, indent=2), encoding="utf-8")
    print(f"wrote {out}")
    return 0
