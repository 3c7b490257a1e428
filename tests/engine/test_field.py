"""The INeRF field: encodings, the renderer, the losses, training, resume, the stage."""

import dataclasses
import json
import math
import shutil
import signal

import numpy as np
import pytest
import torch
from conftest import read_until, run_engine, start_engine

from engine.config import FieldConfig
from engine.core import protocol
from engine.field.encoding import FrequencyEncoding, GridEncoding, reference_grid_lookup
from engine.field.losses import s3im, ssim
from engine.field.render import Rays, Sampling, composite, integrate, render_rays
from engine.field.train import Trainer
from tests.field_scene import sphere_set


def tiny_config(**overrides) -> FieldConfig:
    """The occupancy sampler's settings (test_field_guided.py tests the proposal sampler)."""
    base = dict(
        sampler="occupancy",
        steps=60,
        batch_rays=512,
        s3im_weight=1.0,
        s3im_patch_height=32,
        levels=3,
        finest_resolution=32,
        n_coarse=24,
        n_fine=16,
        occupancy_resolution=32,
        occupancy_warmup=8,
        occupancy_every=8,
        checkpoint_every=1000,
    )
    base.update(overrides)
    return FieldConfig(**base)


# ------------------------------------------------------------------ encodings


def test_frequency_encoding_is_equation_1():
    encoding = FrequencyEncoding(3, 2, include_input=False)
    p = torch.tensor([[0.25, -0.5, 0.1]])
    out = encoding(p)[0]
    expected = []
    for k in range(2):
        expected += [math.sin(2**k * math.pi * v) for v in (0.25, -0.5, 0.1)]
        expected += [math.cos(2**k * math.pi * v) for v in (0.25, -0.5, 0.1)]
    assert encoding.out_dim == 12
    assert torch.allclose(out, torch.tensor(expected), atol=1e-6)


@pytest.mark.parametrize("count", [7, 5001])  # 5001: split across threads, with padding
def test_grid_encoding_matches_the_reference_in_value_and_gradient(count):
    torch.manual_seed(0)
    encoding = GridEncoding(levels=3, channels=3, base_resolution=5, finest_resolution=11, init_scale=1.0)
    x = torch.rand(count, 3) * 2.4 - 1.2  # some points outside the box: clamped to the border
    weights = torch.randn(count, encoding.out_dim)
    fast = encoding(x)
    slow = torch.cat([reference_grid_lookup(g, x) for g in encoding.grids], 1)
    assert fast.shape == (count, 9)
    assert torch.allclose(fast, slow, atol=1e-5)
    grads_fast = torch.autograd.grad((fast * weights).sum(), list(encoding.grids))
    grads_slow = torch.autograd.grad((slow * weights).sum(), list(encoding.grids))
    for a, b in zip(grads_fast, grads_slow):
        assert torch.allclose(a, b, atol=1e-4), (a - b).abs().max()
    assert encoding.resolutions == [5, 7, 11]


# ------------------------------------------------------------------ rendering


def test_homogeneous_slab_has_the_analytic_transmittance_and_depth():
    """Density s on [a, b] along the ray, 0 elsewhere: opacity 1 - exp(-s (b - a)) and
    the expected termination depth of an exponential distribution cut at b."""
    a, b, s, near, far = 1.0, 1.6, 2.5, 0.5, 3.0
    t = torch.linspace(near, far, 20001)[None, :-1] + (far - near) / 40000
    sigma = torch.where((t >= a) & (t <= b), torch.tensor(s), torch.tensor(0.0))
    weights = composite(t, sigma, torch.tensor([far]))
    out = integrate(weights, t, {"rgb": torch.ones(1, t.shape[1], 3)}, background=0.0)
    length = b - a
    opacity = 1 - math.exp(-s * length)
    depth = (a * opacity + 1 / s - math.exp(-s * length) * (length + 1 / s)) / opacity
    assert float(out["opacity"]) == pytest.approx(opacity, abs=1e-3)
    assert float(out["depth"]) == pytest.approx(depth, abs=1e-3)
    assert torch.allclose(out["rgb"], torch.full((1, 3), opacity), atol=1e-3)  # white slab on black


class _Slab(torch.nn.Module):
    """A field that is a slab |x| < 0.2 of density 30, red, class 5."""

    def forward(self, x, d, semantic=True):
        inside = (x[:, 0].abs() < 0.2).float()
        out = {"sigma": 30.0 * inside, "rgb": torch.tensor([1.0, 0.0, 0.0]).expand(len(x), 3)}
        if semantic:
            logits = torch.zeros(len(x), 17)
            logits[:, 5] = 5.0
            out["semantic"] = logits
        return out


def test_render_rays_hits_the_slab_where_expected():
    rays = Rays(
        torch.tensor([[-3.0, 0.0, 0.0], [-3.0, 0.5, 1.5]]),
        torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]),
        torch.tensor([0.1, 0.1]),
        torch.tensor([6.0, 6.0]),
    )
    out = render_rays(_Slab(), _Slab(), rays, Sampling(64, 64, background=1.0), jitter=False)
    fine = out["fine"]
    assert float(fine["opacity"][0]) > 0.99  # crosses 0.4 of density 30: transmittance e^-12
    assert float(fine["depth"][0]) == pytest.approx(2.8 + 1 / 30, abs=0.02)  # enters at x = -0.2, mean free path 1/30
    assert torch.allclose(fine["rgb"][0], torch.tensor([1.0, 0.0, 0.0]), atol=0.01)
    assert fine["semantic"][0, :12].argmax() == 5
    # The second ray passes outside the box (z = 1.5): nothing but the white background.
    assert float(fine["opacity"][1]) == 0.0 and torch.allclose(fine["rgb"][1], torch.ones(3))
    assert fine["semantic"][1, :12].argmax() == 0  # background past the box


# ------------------------------------------------------------------ losses


def test_s3im_is_zero_for_identical_inputs():
    x = torch.rand(4096, 3)
    assert float(s3im(x, x.clone())) == pytest.approx(0.0, abs=1e-6)


def test_s3im_is_one_minus_ssim_of_a_hand_built_patch():
    """Batch of 32 rays, patch 4 rows x 8 columns, 4-tap window moved by 4: two windows.
    Ray k sits at row k // 8, column k % 8; SSIM is computed here from its definition."""
    rng = np.random.default_rng(3)
    pred = rng.random((32, 3))
    target = np.clip(pred + rng.normal(0, 0.1, (32, 3)), 0, 1)
    g = np.exp(-((np.arange(4) - 1.5) ** 2) / (2 * 1.5**2))
    w = np.outer(g, g) / np.outer(g, g).sum()
    values = []
    for channel in range(3):
        a = pred[:, channel].reshape(4, 8)
        b = target[:, channel].reshape(4, 8)
        for col in (0, 4):
            x, y = a[:, col : col + 4], b[:, col : col + 4]
            mx, my = (w * x).sum(), (w * y).sum()
            vx, vy = (w * x * x).sum() - mx**2, (w * y * y).sum() - my**2
            cov = (w * x * y).sum() - mx * my
            c1, c2 = 0.01**2, 0.03**2
            values.append((2 * mx * my + c1) * (2 * cov + c2) / ((mx**2 + my**2 + c1) * (vx + vy + c2)))
    expected = 1 - np.mean(values)
    got = s3im(
        torch.tensor(pred, dtype=torch.float32),
        torch.tensor(target, dtype=torch.float32),
        kernel=4,
        stride=4,
        repeats=1,
        patch_height=4,
    )
    assert float(got) == pytest.approx(expected, abs=1e-5)
    assert float(got) > 0.01


def test_s3im_refuses_a_batch_too_small_for_its_patch():
    with pytest.raises(ValueError, match="S3IM needs at least 256 rays"):
        s3im(torch.rand(100, 3), torch.rand(100, 3))


def test_ssim_of_an_image_with_itself_is_one():
    image = torch.rand(1, 3, 40, 50)
    assert float(ssim(image, image)) == pytest.approx(1.0, abs=1e-6)
    assert float(ssim(image, image.flip(-1))) < 0.5


# ------------------------------------------------------------------ training


def test_thirty_steps_lower_the_loss():
    trainer = Trainer(sphere_set(), tiny_config(steps=30))
    losses = [trainer.train_step()["mse_fine"] for _ in range(30)]
    assert np.mean(losses[-5:]) < 0.75 * np.mean(losses[:5]), losses


def test_training_learns_held_out_views_and_labels():
    """150 steps on 7 views of the sphere: the held-out view is rendered well above the
    PSNR of a flat grey guess, and a training view's labels beat calling everything background."""
    data = sphere_set()
    trainer = Trainer(data, tiny_config(steps=150))
    for _ in range(150):
        trainer.train_step()
    result = trainer.evaluate()
    target = data.views[3].image / 255.0
    grey = -10 * np.log10(((target - target.mean()) ** 2).mean())
    assert result.psnr > grey + 6, (result.psnr, grey)
    seen = trainer.render_view(0)  # a training view: its labels are learned
    predicted = seen.semantic[..., :12].argmax(-1)
    truth = data.views[0].element
    on_sphere = truth > 0
    trivial = 1 - on_sphere.mean()  # calling every pixel background
    assert (predicted == truth).mean() > trivial + 0.02
    assert (predicted[on_sphere] > 0).mean() > 0.3  # the sphere is told from the background
    # at half size the area PSNR compares the full render area-averaged with the photo averaged alike
    import cv2

    half = trainer.evaluate(scale=0.5, area=True)
    full = trainer.render_view(3).rgb.astype(np.float32)
    small = (
        cv2.resize(data.views[3].image, half.views[0].render.target.shape[1::-1], interpolation=cv2.INTER_AREA) / 255.0
    )
    averaged = cv2.resize(full, small.shape[1::-1], interpolation=cv2.INTER_AREA)
    assert small.shape[:2] == (data.views[3].image.shape[0] // 2, data.views[3].image.shape[1] // 2)
    assert half.psnr_area == pytest.approx(-10 * np.log10(((averaged - small) ** 2).mean()), abs=1e-3)
    assert abs(half.psnr_area - half.psnr) > 0.01  # not the point-sampled figure
    photo = data.views[3].image / 255.0
    assert half.psnr_full == pytest.approx(-10 * np.log10(((full - photo) ** 2).mean()), abs=1e-3)
    assert trainer.evaluate(scale=1.0, area=True).psnr_area is None  # at full size there is nothing to average


def test_resume_continues_from_the_saved_step(tmp_path):
    data = sphere_set()
    straight = Trainer(data, tiny_config())
    for _ in range(12):
        straight.train_step()
    first = Trainer(data, tiny_config())
    for _ in range(7):
        first.train_step()
    first.save_checkpoint(tmp_path / "checkpoint.pt")
    resumed = Trainer(data, tiny_config())
    resumed.load_checkpoint(tmp_path / "checkpoint.pt")
    assert resumed.step == 7
    for _ in range(5):
        resumed.train_step()
    for a, b in zip(straight.coarse.parameters(), resumed.coarse.parameters()):
        assert torch.allclose(a, b, atol=1e-5)


def test_vanilla_nerf_trains_with_separate_coarse_and_fine_networks():
    trainer = Trainer(
        sphere_set(count=6, size=(24, 18)),
        tiny_config(
            kind="frequency", lr=5e-4, batch_rays=256, n_coarse=16, n_fine=16, occupancy_resolution=0, s3im_weight=0.0
        ),
    )
    assert trainer.fine is not trainer.coarse
    assert len(trainer.coarse.trunk) == 8 and trainer.coarse.trunk[1].out_features == 256
    losses = [trainer.train_step()["loss"] for _ in range(8)]
    assert all(np.isfinite(losses))


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU; none is visible to torch")
def test_training_on_cuda_lowers_the_loss():
    trainer = Trainer(sphere_set(), tiny_config(), "cuda")
    losses = [trainer.train_step()["mse_fine"] for _ in range(30)]
    assert next(trainer.coarse.parameters()).is_cuda
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:5])


# ------------------------------------------------------------------ the stage


FIELD_ARGS = (
    "--field.steps",
    "40",
    "--field.batch-rays",
    "512",
    "--field.s3im-patch-height",
    "32",
    "--field.levels",
    "3",
    "--field.finest-resolution",
    "48",
    "--field.checkpoint-every",
    "10",
    "--field.eval-every",
    "6",
    "--field.eval-scale",
    "0.25",
    "--depth.max-side",
    "200",
    "--depth.iterations",
    "2",
    "--depth.fine-iterations",
    "1",
)


def _copy(job, tmp_path):
    target = tmp_path / "job"
    shutil.copytree(job, target)
    return target


def test_field_stage_trains_evaluates_and_saves(tmp_path, sfm_job):
    job = _copy(sfm_job, tmp_path)
    run = run_engine("run", "--job", str(job), "--until", "field", *FIELD_ARGS, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    assert [(s.name, s.state) for s in run.of_type(protocol.Stage)] == [
        ("ingest", "skipped"),
        ("sfm", "skipped"),
        ("ipsa", "skipped"),
        ("depth", "started"),
        ("depth", "finished"),
        ("field", "started"),
        ("field", "finished"),
    ]
    set_dir = job / "field" / "floor"
    summary = json.loads((set_dir / "field.json").read_text())
    assert summary["steps"] == 40 and summary["train_photos"] == 10
    assert summary["labels"] is True  # the ipsa stage's labels, without --field.labels
    assert [v["view"] for v in summary["eval"]["views"]] == ["view03.png", "view09.png"]
    assert summary["eval"]["psnr"] > 10
    assert sorted(p.name for p in (set_dir / "renders").iterdir()) == ["view03.png", "view09.png"]
    state = torch.load(set_dir / "field.pt", weights_only=True)
    assert state["spec"]["kind"] == "grid" and "coarse" in state["fields"]
    assert not (set_dir / "checkpoint.pt").exists()
    metrics = {m.name: m for m in run.of_type(protocol.Metric) if m.stage == "field"}
    assert metrics["psnr"].unit == "dB" and metrics["psnr"].value == pytest.approx(summary["eval"]["psnr"], abs=0.01)
    assert json.loads((job / "field" / "field.json").read_text())["sets"][0]["id"] == "floor"


def test_cancel_during_training_and_resume(tmp_path, sfm_job):
    job = _copy(sfm_job, tmp_path)
    args = [a if a != "40" else "150" for a in FIELD_ARGS]
    process = start_engine("run", "--job", str(job), "--until", "field", *args)
    read_until(process, lambda m: isinstance(m, protocol.Progress) and m.stage == "field" and m.done >= 3, timeout=240)
    process.send_signal(signal.SIGTERM)
    rest = [protocol.decode(line) for line in process.stdout]
    process.wait(timeout=30)
    assert process.returncode == protocol.EXIT_CANCELLED and rest[-1] == protocol.Cancelled("field")
    checkpoint = job / ".field.partial" / "floor" / "checkpoint.pt"
    saved = torch.load(checkpoint, weights_only=True)["step"]
    assert 3 <= saved < 150
    resumed = run_engine("run", "--job", str(job), "--until", "field", *args, timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    warnings = [w.message for w in resumed.of_type(protocol.WarningMessage)]
    assert f"floor: resuming training at step {saved} of 150" in warnings
    assert json.loads((job / "field" / "floor" / "field.json").read_text())["steps"] == 150


def test_bad_label_folder_is_a_clear_error(tmp_path, sfm_job):
    job = _copy(sfm_job, tmp_path)
    missing = tmp_path / "no-such-labels"
    run = run_engine(
        "run", "--job", str(job), "--until", "field", *FIELD_ARGS, "--field.labels", str(missing), timeout=300
    )
    assert run.returncode == protocol.EXIT_FAILED
    assert run.error.code == "FIELD_BAD_LABELS"
    assert run.error.message == f"the label folder {missing} does not exist"


def test_field_config_defaults_are_the_s3im_papers():
    cfg = FieldConfig()
    assert (cfg.s3im_kernel, cfg.s3im_stride, cfg.s3im_repeats, cfg.s3im_patch_height) == (4, 4, 10, 64)
    assert dataclasses.asdict(cfg)["semantic_weight"] == 0.04


def test_density_cannot_overflow_into_nan():
    from engine.field.model import trunc_exp

    x = torch.tensor([0.0, 50.0, 100.0, 1000.0], requires_grad=True)
    y = trunc_exp(x)
    value = y.detach()
    assert torch.isfinite(value).all() and float(value[-1]) == pytest.approx(math.exp(15), rel=1e-5)
    assert float(value[0]) == pytest.approx(1.0)
    (y * 0.0 + y).sum().backward()
    assert torch.isfinite(x.grad).all() and (x.grad > 0).all()  # the loss can still pull it down
