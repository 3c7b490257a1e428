"""engine/core/metrics.py: PSNR and SSIM as the literature and scikit-image compute them."""

import math

import numpy as np
import pytest
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from engine.core import metrics


def pair(shape, seed=0):
    rng = np.random.default_rng(seed)
    truth = rng.random(shape)
    # a blurred copy with noise: SSIM well inside (0, 1)
    noisy = np.clip(metrics.gaussian_blur(truth, 1.0, 3) + rng.normal(0, 0.05, shape), 0, 1)
    return noisy, truth


@pytest.mark.parametrize("shape", [(40, 57), (33, 48, 3)])
def test_ssim_is_scikit_images_gaussian_ssim(shape):
    a, b = pair(shape)
    ours = metrics.ssim(a, b)
    theirs = structural_similarity(
        a,
        b,
        gaussian_weights=True,
        sigma=1.5,
        use_sample_covariance=False,
        data_range=1.0,
        channel_axis=-1 if len(shape) == 3 else None,
    )
    assert 0.05 < theirs < 0.95 and abs(ours - theirs) < 1e-9


def test_ssim_map_is_scikit_images_full_map():
    a, b = pair((30, 31))
    _, full = structural_similarity(
        a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1.0, full=True
    )
    assert np.abs(metrics.ssim_map(a, b) - full).max() < 1e-9


def test_ssim_of_an_image_with_itself_is_one_and_falls_with_noise():
    a, b = pair((24, 24, 3), seed=3)
    assert metrics.ssim(b, b) == pytest.approx(1.0)
    assert metrics.ssim(a, b) < metrics.ssim(0.5 * (a + b), b) < 1.0


def test_psnr_matches_scikit_image_and_takes_a_mask():
    a, b = pair((20, 22, 3), seed=1)
    assert metrics.psnr_of(a, b) == pytest.approx(peak_signal_noise_ratio(b, a, data_range=1.0), abs=1e-9)
    assert metrics.psnr(0.01) == pytest.approx(20.0) and metrics.psnr(0.0) == math.inf
    mask = np.zeros((20, 22), bool)
    mask[:5] = True
    assert metrics.psnr_of(a, b, mask) == pytest.approx(metrics.psnr(float(((a - b) ** 2)[:5].mean())))
    assert math.isnan(metrics.psnr_of(a, b, np.zeros((20, 22), bool)))


def test_ssim_refuses_mismatched_or_tiny_images():
    with pytest.raises(ValueError, match="different shapes"):
        metrics.ssim(np.zeros((20, 20)), np.zeros((20, 21)))
    with pytest.raises(ValueError, match="larger than 11 pixels"):
        metrics.ssim(np.zeros((10, 30)), np.zeros((10, 30)))
