"""Image metrics for evaluation, the one definition every benchmark and report uses.

- PSNR in dB for images in [0, 1]: -10 log10(MSE).
- SSIM as Wang et al. (IEEE TIP 13(4), 2004) define it and scikit-image computes it with
  ``gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1``: local
  means, variances and covariance under a Gaussian window (sigma 1.5, cut at 3.5 sigma: 11
  taps), the image edges mirrored (scipy's ``reflect``), C1 = (0.01 L)^2, C2 = (0.03 L)^2;
  the mean leaves out the 5-pixel border the window overhangs; a colour image's SSIM is
  the mean over its channels. ``tests/engine/test_metrics.py`` checks both against
  scikit-image.

The training objective S3IM (Eq. 6-7) keeps its own SSIM in torch (``engine.field.losses``):
it compares virtual patches of random rays with a 4-tap window moved by 4, not images.

Numpy only (the light core).
"""

import math
from typing import Optional

import numpy as np

SIGMA = 1.5
TRUNCATE = 3.5
RADIUS = int(TRUNCATE * SIGMA + 0.5)  # 5: an 11-tap window, as scikit-image's for sigma 1.5


def psnr(mse: float) -> float:
    """PSNR in dB of a mean squared error of [0, 1] images (inf for a perfect match). Takes anything
    ``float()`` takes (a 0-d tensor too)."""
    value = float(mse)
    return math.inf if value <= 0 else -10.0 * math.log10(value)


def psnr_of(a: np.ndarray, b: np.ndarray, mask: Optional[np.ndarray] = None) -> float:
    """PSNR of image ``a`` against ``b`` (same shape, [0, 1]) over the pixels of ``mask`` [H, W] (all by default)."""
    squared = (np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2
    if mask is not None:
        squared = squared[np.asarray(mask, bool)]
    return psnr(float(squared.mean())) if squared.size else math.nan


def gaussian_taps(sigma: float = SIGMA, radius: int = RADIUS) -> np.ndarray:
    """The normalised 1-D Gaussian window [2 radius + 1] (scipy.ndimage's)."""
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    taps = np.exp(-0.5 * (x / sigma) ** 2)
    return taps / taps.sum()


def gaussian_blur(image: np.ndarray, sigma: float = SIGMA, radius: int = RADIUS) -> np.ndarray:
    """``image`` [H, W] or [H, W, C] blurred along its first two axes, edges mirrored (d c b a | a b c d)."""
    taps = gaussian_taps(sigma, radius)
    out = np.asarray(image, np.float64)
    for axis in (0, 1):
        pad = [(0, 0)] * out.ndim
        pad[axis] = (radius, radius)
        padded = np.pad(out, pad, mode="symmetric")
        length = out.shape[axis]
        blurred = np.zeros_like(out)
        for k, w in enumerate(taps):
            blurred += w * np.take(padded, np.arange(k, k + length), axis=axis)
        out = blurred
    return out


def ssim_map(a: np.ndarray, b: np.ndarray, data_range: float = 1.0) -> np.ndarray:
    """SSIM per pixel [H, W] of images ``a`` and ``b`` ([H, W] or [H, W, C], in [0, data_range]); a colour
    image's map is the mean of its channels' maps. A masked mean of it is the SSIM of a region."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"SSIM of images of different shapes: {a.shape} and {b.shape}")
    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    mu_a, mu_b = gaussian_blur(a), gaussian_blur(b)
    var_a = gaussian_blur(a * a) - mu_a**2
    var_b = gaussian_blur(b * b) - mu_b**2
    cov = gaussian_blur(a * b) - mu_a * mu_b
    value = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a**2 + mu_b**2 + c1) * (var_a + var_b + c2))
    return value.mean(-1) if value.ndim == 3 else value


def ssim(a: np.ndarray, b: np.ndarray, data_range: float = 1.0) -> float:
    """Mean SSIM of two images, the window's overhang (``RADIUS`` pixels at each edge) left out."""
    values = ssim_map(a, b, data_range)
    if min(values.shape) <= 2 * RADIUS:
        raise ValueError(f"SSIM needs images larger than {2 * RADIUS + 1} pixels a side, got {values.shape}")
    return float(values[RADIUS:-RADIUS, RADIUS:-RADIUS].mean())


def ssim_of(a: np.ndarray, b: np.ndarray, mask: Optional[np.ndarray] = None, data_range: float = 1.0) -> float:
    """SSIM of ``a`` against ``b`` over the pixels of ``mask`` [H, W] (the mean of the map there; nan
    for an empty mask); without a mask, :func:`ssim`."""
    if mask is None:
        return ssim(a, b, data_range)
    mask = np.asarray(mask, bool)
    return float(ssim_map(a, b, data_range)[mask].mean()) if mask.any() else math.nan
