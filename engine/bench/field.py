"""``python -m engine.bench field --scene DIR --budget SECONDS``: the field's variants on the
same photos, cameras, depth maps and time budget, side by side.

The scene's photos go through Yingzao's own ingest, sfm and depth stages (draft preset,
the photos reduced to ``--max-side``), so every method trains on the SfM cameras and the
multi-view stereo maps a user gets. One photo in ``--eval-every`` is held out (the
depth stage makes no map of it either). Methods:

  guided      the default: the scene contracted around the region the depth maps measured,
              the proposal sampler (12 field samples a ray), depth supervision, S3IM at 0.1
  proposal    the same without depth supervision (depth_weight 0)
  occupancy   the field as it was before: the unit box, occupancy grid, 32 + 32 samples, no depth,
              no S3IM
  vanilla     the paper's NeRF: Eq. 1 frequency MLP 8x256, 64 coarse + 128 fine samples,
              separate coarse and fine networks, Adam 5e-4, 1024 rays a step

``--vary KEY=V1,V2,...`` runs every method at each value of one field option (for the S3IM
table: ``--vary s3im_weight=0,0.1,0.3,1``), ``--seeds 0,1,2`` each with those seeds; a row
is then the mean +- standard deviation over the seeds.

Each trains for the same wall-clock budget (training time only: evaluation pauses
the clock), or with ``--steps N`` for the same number of steps (a preset's budget; the
result then does not depend on what else the machine runs). Eight times a run the PSNR
of a fixed set of held-out pixels is recorded; at the end all held-out photos are rendered
at ``--eval-scale`` for PSNR and SSIM (one ray a pixel, against the photo area-averaged
to that size) and at full size for the area PSNR (the render area-averaged the same way,
so a field that reproduces the texture is not marked down for point-sampling it) and the
full PSNR (the render at full size against the photo). The header gives what a perfect
field would score on the first (``point_sampling_bound``: on a brick wall at 0.25x, under
25 dB), and on
sample scenes (``gt/depth``) for the rendered depth's error against the true depth in
millimetres (median over the pixels the render covers, the cameras aligned to the true
ones by a similarity). Sample scenes (with ``gt/labels``) feed their ground-truth masks to the semantic head.
``--pictures DIR`` writes photo | render | depth | labels per held-out photo and method. Prints a table and writes JSON.
"""

import argparse
import json
import math
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..records import SfmCameras
from .engine_run import REPO, run_engine

if TYPE_CHECKING:
    from ..field.train import Evaluation, ViewScore

METHODS: dict[str, dict[str, Any]] = {
    "guided": {},
    "proposal": {"depth_weight": 0.0},
    "occupancy": {"sampler": "occupancy", "s3im_weight": 0.0},
    "grid+S3IM": {"sampler": "occupancy", "s3im_weight": 1.0},  # the table of issue 5
    "vanilla": {
        "kind": "frequency",
        "sampler": "occupancy",
        "n_coarse": 64,
        "n_fine": 128,
        "lr": 5e-4,
        "lr_final_ratio": 0.1,
        "batch_rays": 1024,
        "occupancy_resolution": 0,
        "s3im_weight": 0.0,
        "distortion_weight": 0.0,
        "semantic_weight": 0.0,
    },
}


HELP = "held-out PSNR/SSIM/depth at a time budget: the field's samplers, vanilla NeRF"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """This benchmark's command-line options (``python -m engine.bench field --help``)."""
    parser.add_argument("--scene", required=True, help="a folder with images/ (a sample scene or Strecha)")
    parser.add_argument("--budget", type=float, default=300.0, help="training seconds per method")
    parser.add_argument(
        "--steps", type=int, default=0, help="train each method this many steps instead of for --budget seconds"
    )
    parser.add_argument("--max-side", type=int, default=512, help="photos are reduced to this long side")
    parser.add_argument("--eval-every", type=int, default=7, help="hold out one photo in this many")
    parser.add_argument("--eval-scale", type=float, default=0.25, help="held-out renders at this share of size")
    parser.add_argument("--probe-pixels", type=int, default=2048, help="held-out pixels of the PSNR curve")
    parser.add_argument(
        "--methods",
        default="occupancy,proposal,guided",
        help="comma-separated: guided, proposal, occupancy, grid+S3IM, vanilla",
    )
    parser.add_argument("--vary", help="KEY=V1,V2,...: every method at each value of a field option")
    parser.add_argument("--seeds", default="0", help="comma-separated seeds (3 for mean +- std)")
    parser.add_argument("--pictures", help="write held-out photo | render | depth | labels PNGs here")
    parser.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    parser.add_argument("--work", help="folder for the SfM job (default: a new temporary folder)")
    parser.add_argument("--out", help="the JSON file to write (default bench/out/field-<scene>.json)")


def prepare(scene: Path, work: Path, max_side: int) -> Path:
    """Ingest, sfm and depth of the scene's photos; returns the sfm folder of its one set (cached in ``work``)."""
    job = work / "job"
    photos = f"{scene.name}={scene / 'images'}"
    run_engine(
        job,
        "--photos",
        photos,
        "--preset",
        "draft",
        "--until",
        "depth",
        "--ingest.max-side",
        str(max_side),
        what=str(scene),
    )
    (set_dir,) = [p.parent for p in (job / "sfm").glob(f"*/{SfmCameras.FILE}")]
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


def point_sampling_bound(data: Any, scale: float) -> float:
    """The held-out PSNR at ``scale`` of a perfect field rendered one ray a pixel: each held-out photo
    read at the small picture's pixel centres (bilinear between its own pixels) against the same photo
    area-averaged to that size, as the benchmark compares a render. On a fine texture (a brick wall's
    mortar at 0.25x) the point samples alias, and no field scores above this."""
    import cv2

    from ..core.metrics import psnr
    from ..field.data import scaled_size

    values = []
    for index in data.eval_views:
        view = data.views[index]
        image = view.image.astype(np.float32) / 255.0
        (width, height), (w, h) = view.size, scaled_size(view, scale)
        area = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
        u, v = np.meshgrid((np.arange(w) + 0.5) * width / w - 0.5, (np.arange(h) + 0.5) * height / h - 0.5)
        point = cv2.remap(image, u.astype(np.float32), v.astype(np.float32), cv2.INTER_LINEAR)
        values.append(psnr(float(((point - area) ** 2).mean())))
    return float(np.mean(values)) if values else math.nan


def train_with_probes(
    trainer: Any, probe_set: tuple, budget: float, steps: int
) -> tuple[list[list[float]], dict[str, float], int]:
    """Train until ``budget`` seconds (or ``steps`` steps) pass, the probe pixels' PSNR measured at every
    eighth of it and at the end: (curve of [seconds, step, PSNR], the last step's terms, peak RSS bytes)."""
    from ..core.metrics import psnr

    rays, colours = probe_set
    curve: list[list[float]] = []
    next_probe = 0.0
    peak_memory = 0
    last: dict[str, float] = {}

    def clock(of: Any) -> float:
        return of.step / steps if steps else of.elapsed / budget

    def probe() -> None:
        rendered = trainer.render(rays)["rgb"].numpy()
        curve.append([round(trainer.elapsed, 2), trainer.step, psnr(float(((rendered - colours) ** 2).mean()))])

    while clock(trainer) < 1.0:
        if clock(trainer) >= next_probe:
            probe()
            next_probe += 1 / 8
        last = trainer.train_step(progress=clock(trainer))
        peak_memory = max(peak_memory, _rss())
    probe()
    return curve, last, peak_memory


def method_row(
    curve: list,
    result: "Evaluation",
    render_samples: Any,
    last: dict[str, float],
    depth: Any,
    peak_memory: int,
    overrides: dict[str, Any],
) -> dict[str, Any]:
    """One trained method's figures for the report."""
    return {
        "steps": curve[-1][1],
        "seconds": curve[-1][0],
        "psnr": result.psnr,
        "ssim": result.ssim,
        "psnr_area": result.psnr if result.psnr_area is None else result.psnr_area,
        "psnr_full": result.psnr if result.psnr_full is None else result.psnr_full,
        "s_per_step": curve[-1][0] / max(1, curve[-1][1]),
        "samples_per_ray": render_samples,
        "train_samples_per_ray": last.get("samples_per_ray"),
        "proposal_samples_per_ray": last.get("proposal_samples"),
        "depth": depth,
        "per_view": [v.to_json() for v in result.views],
        "curve": curve,
        "peak_rss_gib": round(peak_memory / 2**30, 2),
        "config": overrides,
    }


def train_method(
    name: str,
    data: Any,
    overrides: dict[str, Any],
    budget: float,
    probe_set: tuple,
    eval_scale: float,
    device: str,
    truth: Any = None,
    pictures: Path | None = None,
    steps: int = 0,
) -> dict[str, Any]:
    """Train one method for ``budget`` seconds of training, or for ``steps`` steps when given
    (the schedule's progress then counts steps, as the stage's does)."""
    import torch

    from ..config import FieldConfig
    from ..field.train import Trainer

    cfg = FieldConfig(**{"steps": 10**9, **overrides})
    cfg.check()
    trainer = Trainer(data, cfg, device)
    curve, last, peak_memory = train_with_probes(trainer, probe_set, budget, steps)
    started = time.monotonic()
    result = trainer.evaluate(scale=eval_scale, area=True)
    depth = depth_errors(data, result.views, truth) if truth is not None else None
    # what a render evaluates per ray (training adds 3 on the measured depth of measured rays)
    render_samples = trainer.sampling.n_fine if trainer.proposal else last.get("samples_per_ray")
    if pictures is not None:
        from ..stages.field import write_preview

        pictures.mkdir(parents=True, exist_ok=True)
        for row in result.views:
            write_preview(pictures / f"{name}-{Path(row.view).stem}.png", row.render)
    print(
        f"  {name}: {trainer.step} steps in {trainer.elapsed:.0f} s, held-out PSNR {result.psnr:.2f} dB"
        + (f", depth median error {depth['median_mm']:.1f} mm" if depth else "")
        + f" (render {time.monotonic() - started:.0f} s)",
        flush=True,
    )
    del trainer
    torch.cuda.empty_cache() if torch.cuda.is_available() else None
    return method_row(curve, result, render_samples, last, depth, peak_memory, overrides)


def depth_errors(data: Any, rows: "Sequence[ViewScore]", truth: Any) -> dict[str, Any] | None:
    """The held-out renders' depth against a sample scene's true depth, in mm: the cameras
    of ``data`` (unit frame) aligned to the true ones by a similarity, each rendered
    pixel's expected depth (where its opacity passes 0.5) against the true z-depth."""
    from ..core.camera import pixel_centres
    from ..core.geometry import align_similarity

    names = [v.name for v in data.views if v.name in truth.cameras]
    if len(names) < 3:
        return None
    by_name = {v.name: v for v in data.views}
    sim = align_similarity(
        np.array([by_name[n].camera.center for n in names]), np.array([truth.cameras[n].center for n in names])
    )
    errors, covered, total = [], 0, 0
    for row in rows:
        render = row.render
        h, w = render.depth.shape
        camera = by_name[row.view].camera.scaled(w, h)
        true = truth.depth(row.view)
        v, u = np.mgrid[0:h, 0:w]
        rows_true = np.minimum(((v + 0.5) * true.shape[0] / h).astype(int), true.shape[0] - 1)
        cols_true = np.minimum(((u + 0.5) * true.shape[1] / w).astype(int), true.shape[1] - 1)
        z_true = true[rows_true, cols_true]
        length = camera.ray_lengths(pixel_centres(u.ravel(), v.ravel()))
        z = render.depth.ravel() / length * sim.scale
        hit = z_true.ravel() > 0
        shown = hit & (render.opacity.ravel() > 0.5)
        total += int(hit.sum())
        covered += int(shown.sum())
        errors.append(np.abs(z[shown] - z_true.ravel()[shown]))
    values = np.concatenate(errors) * 1000.0
    if not len(values):
        return None
    return {
        "median_mm": float(np.median(values)),
        "mean_mm": float(values.mean()),
        "p90_mm": float(np.percentile(values, 90)),
        "within_20mm": float((values <= 20).mean()),
        "coverage": covered / max(1, total),
    }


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


def vary_value(key: str, text: str) -> Any:
    """``text`` as the type of the field option ``key`` (an int option stays an int)."""
    import dataclasses

    from ..config import FieldConfig

    kinds = {f.name: f.type for f in dataclasses.fields(FieldConfig)}
    if key not in kinds:
        raise SystemExit(f"--vary {key}: not a field option (python -m engine run --help lists them)")
    kind = (
        kinds[key]
        if isinstance(kinds[key], type)
        else {"int": int, "float": float, "bool": bool}.get(str(kinds[key]), str)
    )
    try:
        if kind is bool:
            return text.strip().lower() in ("1", "true", "yes", "on")
        return kind(text)
    except ValueError:
        raise SystemExit(f"--vary {key}={text}: the option takes a value of type {kind.__name__}") from None


def method_runs(args: Any) -> list[tuple[str, str, dict[str, Any]]]:
    """(row name, method, overrides) of every run: methods x --vary values x --seeds."""
    methods = [m for m in args.methods.split(",") if m]
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise SystemExit(f"unknown field method {unknown[0]!r}: choose from {', '.join(METHODS)}")
    values: list[tuple[str, Any]] = [("", None)]
    if args.vary:
        key, _, listed = args.vary.partition("=")
        values = [(f" {key}={v}", (key, vary_value(key, v))) for v in listed.split(",")]
    seeds = [int(v) for v in str(args.seeds).split(",")]
    runs = []
    for method in methods:
        for suffix, setting in values:
            for seed in seeds:
                overrides = dict(METHODS[method], seed=seed)
                if setting is not None:
                    overrides[setting[0]] = setting[1]
                runs.append((method + suffix, method, overrides))
    return runs


def add_speedups(results: dict[str, dict[str, Any]]) -> None:
    """Each method's seconds to reach vanilla NeRF's final held-out PSNR, and its speed-up over vanilla."""
    vanilla = results.get("vanilla")
    if not vanilla:
        return
    target = vanilla["curve"][-1][2]
    base = time_to_reach(vanilla["curve"], target)
    for result in results.values():
        reached = time_to_reach(result["curve"], target)
        result["seconds_to_vanilla_final"] = reached
        # reached == 0: the field is at vanilla's final PSNR before its first step
        result["speedup_to_vanilla_final"] = (
            (base / reached if reached else float("inf")) if reached is not None and base else None
        )


def prepared_set(args: Any, scene: Path) -> Any:
    """The scene's photo set through the engine's sfm and depth stages (in ``--work``), held-out photos
    one in ``--eval-every``, the scene's true labels when it has them, the depth maps attached."""
    from ..field.data import load_sfm_set
    from ..mvs.maps import DepthMap
    from ..records import DepthSet

    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="yingzao-bench-field-"))
    set_dir = prepare(scene, work, args.max_side)
    labels = scene / "gt" / "labels"
    data = load_sfm_set(set_dir, eval_every=args.eval_every, labels=labels if labels.is_dir() else None)
    data.attach_depths(
        [DepthMap.load(p) for p in DepthSet.read(set_dir.parent.parent / "depth" / set_dir.name).map_paths()]
    )
    return data


def train_methods(
    args: Any, scene: Path, data: Any, probe_set: tuple, device: str, truth: Any
) -> dict[str, list[dict[str, Any]]]:
    """Every method (and seed, and value of ``--vary``) trained in turn: {table row: its runs}."""
    runs: dict[str, list[dict[str, Any]]] = {}
    for row, _method, overrides in method_runs(args):
        label = row if len(str(args.seeds).split(",")) == 1 else f"{row} seed={overrides['seed']}"
        pictures = Path(args.pictures) / scene.name if args.pictures and overrides["seed"] == 0 else None
        result = train_method(
            label.replace(" ", "_"),
            data,
            overrides,
            args.budget,
            probe_set,
            args.eval_scale,
            device,
            truth,
            pictures,
            steps=args.steps,
        )
        runs.setdefault(row, []).append(result)
    return runs


def main(args: Any) -> int:
    import torch

    from .ground_truth import read_sample_truth

    scene = Path(args.scene).resolve()
    device = "cuda" if args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available()) else "cpu"
    started = time.monotonic()
    data = prepared_set(args, scene)
    truth = read_sample_truth(scene) if (scene / "gt" / "depth").is_dir() else None
    print(
        f"{scene.name}: {len(data.views)} photos {data.views[0].size[0]}x{data.views[0].size[1]}, "
        f"{len(data.train_views)} train / {len(data.eval_views)} held out, {data.depth_views} depth maps, "
        f"prepared in {time.monotonic() - started:.0f} s, "
        + (f"{args.steps} steps" if args.steps else f"budget {args.budget:.0f} s")
        + f" each on {device}",
        flush=True,
    )
    probe_set = probe(data, args.probe_pixels)
    bound = point_sampling_bound(data, args.eval_scale)
    print(
        f"a perfect field rendered one ray a pixel at {args.eval_scale}x would score {bound:.2f} dB "
        "(the held-out photos point-sampled against their area average)",
        flush=True,
    )
    runs = train_methods(args, scene, data, probe_set, device, truth)
    results = {row: summarise(result) for row, result in runs.items()}
    add_speedups(results)
    report = {
        "scene": str(scene),
        "device": device,
        "budget_s": None if args.steps else args.budget,
        "steps": args.steps or None,
        "eval_scale": args.eval_scale,
        "photos": len(data.views),
        "held_out": [data.views[i].name for i in data.eval_views],
        "depth_maps": data.depth_views,
        "size": list(data.views[0].size),
        "methods": results,
        "point_sampling_bound_db": bound,
        "region": {"centre": list(data.region.centre), "half": list(data.region.half)} if data.region else None,
    }
    print_table(report)
    out = Path(args.out) if args.out else REPO / "bench" / "out" / f"field-{scene.name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    print(f"wrote {out}")
    return 0


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """One row from the runs of its seeds: the first run's record, with mean and standard
    deviation of PSNR, SSIM and the depth error across the seeds."""
    row = dict(runs[0])
    row["seeds"] = len(runs)
    row["runs"] = runs if len(runs) > 1 else None
    for key, values in (
        ("psnr", [r["psnr"] for r in runs]),
        ("ssim", [r["ssim"] for r in runs]),
        ("psnr_area", [r["psnr_area"] for r in runs]),
        ("psnr_full", [r["psnr_full"] for r in runs]),
        ("depth_median_mm", [r["depth"]["median_mm"] for r in runs if r.get("depth")]),
    ):
        if values:
            row[key] = float(np.mean(values))
            row[f"{key}_std"] = float(np.std(values)) if len(values) > 1 else 0.0
    return row


def print_table(report: dict[str, Any]) -> None:
    methods = report["methods"]
    vanilla = methods.get("vanilla")
    base = methods.get("occupancy")
    print(
        f"\nfield benchmark: {Path(report['scene']).name}, {report['photos']} photos {report['size'][0]}x"
        f"{report['size'][1]}, {report['depth_maps']} depth maps, "
        + (f"{report['steps']} steps each, " if report.get("steps") else f"budget {report['budget_s']:.0f} s each, ")
        + f"{report['device']}, held-out renders at {report['eval_scale']}x (a perfect field's point samples: "
        f"{report.get('point_sampling_bound_db', math.nan):.2f} dB)"
    )
    header = (
        f"{'method':<26} {'seeds':>5} {'steps':>6} {'s/step':>6} {'PSNR dB':>13} {'vs occ.':>7} "
        f"{'SSIM':>6} {'area PSNR':>9} {'full PSNR':>9} {'depth mm':>13} {'cover':>6} {'samples':>7} "
        f"{'proposal':>8} {'peak RSS':>9}"
    )
    if vanilla:
        header += f" {'t to vanilla':>12} {'speed-up':>8}"
    print(header)
    for name, r in methods.items():
        spread = r.get("psnr_std", 0.0) if r["seeds"] > 1 else None
        psnr_text = f"{r['psnr']:.2f}" + (f" +- {spread:.2f}" if spread is not None else "")
        delta = f"{r['psnr'] - base['psnr']:+.2f}" if base else "-"
        depth = r.get("depth")
        depth_text = "-"
        if depth:
            depth_text = f"{r['depth_median_mm']:.1f}" + (
                f" +- {r['depth_median_mm_std']:.1f}" if r["seeds"] > 1 else ""
            )
        samples = r.get("samples_per_ray")
        proposal = r.get("proposal_samples_per_ray")
        line = (
            f"{name:<26} {r['seeds']:>5} {r['steps']:>6} {r['s_per_step']:>6.3f} {psnr_text:>13} {delta:>7} "
            f"{r['ssim']:>6.3f} {r['psnr_area']:>9.2f} {r['psnr_full']:>9.2f} {depth_text:>13} "
            f"{depth['coverage'] if depth else math.nan:>6.2f} "
            f"{samples if samples is not None else math.nan:>7.1f} "
            f"{proposal if proposal is not None else math.nan:>8.1f} {r['peak_rss_gib']:>7.2f} G"
        )
        if vanilla:
            reach = r.get("seconds_to_vanilla_final")
            speed = r.get("speedup_to_vanilla_final")
            reach_text = "never" if reach is None else ("at step 0" if reach == 0 else f"{reach:.1f} s")
            speed_text = "-" if speed is None else ("inf" if speed == float("inf") else f"{speed:.1f}x")
            line += f" {reach_text:>12} {speed_text:>8}"
        print(line)
