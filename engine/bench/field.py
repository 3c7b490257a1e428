"""``python -m engine.bench field --scene DIR --budget SECONDS``: the fast field against the
paper's vanilla NeRF, on the same photos, cameras and time budget.

The scene's photos go through Yingzao's own ingest and sfm stages (draft preset, the
photos reduced to ``--max-side``), so every method trains on the SfM cameras a user
gets. One photo in ``--eval-every`` is held out. Methods:

  grid+S3IM   the grid field (multiresolution grid, occupancy skipping) with S3IM, eta = 1
  grid        the same without S3IM (eta = 0, the default since this benchmark measured it)
  vanilla     the paper's NeRF: Eq. 1 frequency MLP 8x256, 64 coarse + 128 fine samples,
              separate coarse and fine networks, Adam 5e-4, 1024 rays a step

Each trains for the same wall-clock budget (training time only: evaluation pauses
the clock). Every budget/8 s the PSNR of a fixed set of held-out pixels is recorded;
at the end all held-out photos are rendered at ``--eval-scale`` for PSNR and SSIM.
Sample scenes (with ``gt/labels``) feed their ground-truth masks to the semantic
head of the grid fields. Prints a table and writes JSON.
"""

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[2]

METHODS: dict[str, dict[str, Any]] = {
    "grid+S3IM": {"s3im_weight": 1.0},
    "grid": {"s3im_weight": 0.0},
    "vanilla": {"kind": "frequency", "n_coarse": 64, "n_fine": 128, "lr": 5e-4, "lr_final_ratio": 0.1,
                "batch_rays": 1024, "occupancy_resolution": 0, "s3im_weight": 0.0, "distortion_weight": 0.0,
                "semantic_weight": 0.0},
}


def prepare(scene: Path, work: Path, max_side: int) -> Path:
    """Ingest + sfm of the scene's photos; returns the sfm folder of its one set (cached in ``work``)."""
    job = work / "job"
    done = subprocess.run([sys.executable, "-m", "engine", "run", "--job", str(job), "--photos",
                           f"{scene.name}={scene / 'images'}", "--preset", "draft", "--until", "sfm",
                           "--ingest.max-side", str(max_side), "--json"], cwd=REPO, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"the engine failed on {scene}:\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}")
    (set_dir,) = [p.parent for p in (job / "sfm").glob("*/cameras.json")]
    return set_dir


def probe(data: Any, count: int, seed: int = 0) -> tuple[Any, np.ndarray]:
    """Fixed held-out pixels: (rays, true colours [N, 3] in 0-1)."""
    import torch

    from ..field.data import camera_rays
    from ..field.render import Rays

    rng = np.random.default_rng(seed)
    parts, colours = [], []
    per_view = max(1, count // len(data.eval_views))
    for index in data.eval_views:
        view = data.views[index]
        width, height = view.size
        flat = rng.choice(width * height, per_view, replace=False)
        u, v = flat % width, flat // width
        parts.append(camera_rays(view.camera, u.astype(float), v.astype(float)))
        colours.append(view.image[v, u] / 255.0)
    rays = Rays(*(torch.cat([getattr(p, k) for p in parts]) for k in ("origins", "directions", "near", "far")))
    return rays, np.concatenate(colours)


def train_method(name: str, data: Any, overrides: dict[str, Any], budget: float, probe_set: tuple,
                 eval_scale: float, device: str) -> dict[str, Any]:
    import torch

    from ..config import FieldConfig
    from ..field.losses import psnr
    from ..field.train import Trainer

    cfg = FieldConfig(**{"steps": 10**9, **overrides})
    trainer = Trainer(data, cfg, device)
    rays, colours = probe_set
    curve = []
    next_probe = 0.0
    peak_memory = 0
    while trainer.elapsed < budget:
        if trainer.elapsed >= next_probe:
            rendered = trainer.render(rays)["rgb"].numpy()
            curve.append([round(trainer.elapsed, 2), trainer.step, psnr(float(((rendered - colours) ** 2).mean()))])
            next_probe += budget / 8
        trainer.train_step(progress=trainer.elapsed / budget)
        peak_memory = max(peak_memory, _rss())
    rendered = trainer.render(rays)["rgb"].numpy()
    curve.append([round(trainer.elapsed, 2), trainer.step, psnr(float(((rendered - colours) ** 2).mean()))])
    started = time.monotonic()
    result = trainer.evaluate(scale=eval_scale)
    print(f"  {name}: {trainer.step} steps in {trainer.elapsed:.0f} s, held-out PSNR {result['psnr']:.2f} dB "
          f"(render {time.monotonic() - started:.0f} s)", flush=True)
    del trainer
    torch.cuda.empty_cache() if torch.cuda.is_available() else None
    return {"steps": curve[-1][1], "seconds": curve[-1][0], "psnr": result["psnr"], "ssim": result["ssim"],
            "per_view": [{k: v[k] for k in ("view", "psnr", "ssim")} for v in result["views"]],
            "curve": curve, "peak_rss_gib": round(peak_memory / 2**30, 2), "config": overrides}


def _rss() -> int:
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def time_to_reach(curve: list[list[float]], target: float) -> float | None:
    """Training seconds at which the probe PSNR first reaches ``target`` (linear between probes)."""
    previous = None
    for seconds, _, value in curve:
        if value >= target:
            if previous is None or previous[2] >= target:
                return seconds
            s0, _, v0 = previous
            return s0 + (seconds - s0) * (target - v0) / (value - v0)
        previous = (seconds, 0, value)
    return None


def main(args: Any) -> int:
    import torch

    from ..field.data import load_sfm_set

    scene = Path(args.scene).resolve()
    device = "cuda" if args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available()) else "cpu"
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="yingzao-bench-field-"))
    started = time.monotonic()
    set_dir = prepare(scene, work, args.max_side)
    labels = scene / "gt" / "labels"
    data = load_sfm_set(set_dir, eval_every=args.eval_every, labels=labels if labels.is_dir() else None)
    print(f"{scene.name}: {len(data.views)} photos {data.views[0].size[0]}x{data.views[0].size[1]}, "
          f"{len(data.train_views)} train / {len(data.eval_views)} held out, SfM {time.monotonic() - started:.0f} s, "
          f"budget {args.budget:.0f} s each on {device}", flush=True)
    probe_set = probe(data, args.probe_pixels)
    results = {}
    for name in args.methods.split(","):
        results[name] = train_method(name, data, METHODS[name], args.budget, probe_set, args.eval_scale, device)
    vanilla = results.get("vanilla")
    if vanilla:
        target = vanilla["curve"][-1][2]
        base = time_to_reach(vanilla["curve"], target)
        for result in results.values():
            reached = time_to_reach(result["curve"], target)
            result["seconds_to_vanilla_final"] = reached
            # reached == 0: the field is at vanilla's final PSNR before its first step
            result["speedup_to_vanilla_final"] = (base / reached if reached else float("inf")) \
                if reached is not None and base else None
    report = {"scene": str(scene), "device": device, "budget_s": args.budget, "eval_scale": args.eval_scale,
              "photos": len(data.views), "held_out": [data.views[i].name for i in data.eval_views],
              "size": list(data.views[0].size), "methods": results}
    print_table(report)
    out = Path(args.out) if args.out else REPO / "bench" / "out" / f"field-{scene.name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    print(f"wrote {out}")
    return 0


def print_table(report: dict[str, Any]) -> None:
    methods = report["methods"]
    vanilla = methods.get("vanilla")
    print(f"\nfield benchmark: {Path(report['scene']).name}, {report['photos']} photos {report['size'][0]}x"
          f"{report['size'][1]}, budget {report['budget_s']:.0f} s each, {report['device']}, held-out renders at "
          f"{report['eval_scale']}x")
    print(f"{'method':<11} {'steps':>6} {'PSNR dB':>8} {'SSIM':>6} {'vs vanilla':>10} {'t to vanilla final':>19} "
          f"{'speed-up':>9} {'peak RSS':>9}")
    for name, r in methods.items():
        delta = f"{r['psnr'] - vanilla['psnr']:+.2f}" if vanilla else "-"
        reach = r.get("seconds_to_vanilla_final")
        speed = r.get("speedup_to_vanilla_final")
        reach_text = "never" if reach is None else ("at step 0" if reach == 0 else f"{reach:.1f} s")
        speed_text = "-" if speed is None else ("inf" if speed == float("inf") else f"{speed:.1f}x")
        print(f"{name:<11} {r['steps']:>6} {r['psnr']:>8.2f} {r['ssim']:>6.3f} {delta:>10} {reach_text:>19} "
              f"{speed_text:>9} {r['peak_rss_gib']:>7.2f} G")
    if vanilla:
        print("probe PSNR (fixed held-out pixels) at the end: "
              + ", ".join(f"{n} {r['curve'][-1][2]:.2f} dB" for n, r in methods.items()))
