"""Image metrics of a render against the input frame: PSNR, SSIM and depth L1, one documented way.

- PSNR (dB) over colour values in [0, 1] (peak 1): ``10 log10(1 / MSE)``. Channel values where the
  input colour is 0 are left out, as in MonoGS's ``eval_rendering`` (which 2DGS-SLAM's evaluation
  inherits): they are the black borders that undistortion leaves, not scene.
- SSIM (Wang et al. 2004): 11×11 Gaussian window, σ = 1.5, C1 = 0.01², C2 = 0.03², population
  (co)variances, per channel, averaged over the pixels whose window lies inside the image and then
  over channels — scikit-image's ``structural_similarity(gaussian_weights=True, sigma=1.5,
  use_sample_covariance=False, data_range=1)``. (The SLAM's training loss zero-pads the border
  instead, ``slam.losses.ssim``; at evaluation the border is left out.)
- Depth L1 (m): mean |rendered - input| over the pixels with valid input depth (> 0). A pixel the
  map leaves empty counts with its whole input depth, so holes cost; ``coverage`` says how many
  valid pixels the render covers at all.
"""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

SSIM_WINDOW = 11
SSIM_SIGMA = 1.5


def as_unit_float(image: np.ndarray) -> np.ndarray:
    """uint8 (0..255) or float images as float64 in [0, 1]."""
    a = np.asarray(image)
    return a.astype(np.float64) / 255.0 if a.dtype == np.uint8 else a.astype(np.float64)


def psnr(render: np.ndarray, target: np.ndarray) -> float:
    """PSNR (dB, peak 1) of ``render`` against ``target`` (HxWx3, uint8 or float in [0, 1]) over the
    values where ``target`` is not 0; inf for identical images, NaN when nothing is left."""
    r, t = np.clip(as_unit_float(render), 0.0, 1.0), as_unit_float(target)
    keep = t > 0
    if not keep.any():
        return math.nan
    mse = float(np.mean((r[keep] - t[keep]) ** 2))
    return math.inf if mse == 0 else 10.0 * math.log10(1.0 / mse)


def _gaussian_window() -> torch.Tensor:
    x = torch.arange(SSIM_WINDOW, dtype=torch.float64) - (SSIM_WINDOW - 1) / 2
    g = torch.exp(-(x * x) / (2 * SSIM_SIGMA**2))
    return g / g.sum()


def ssim(render: np.ndarray, target: np.ndarray) -> float:
    """Mean SSIM of ``render`` against ``target`` (HxWx3 or HxW, uint8 or float in [0, 1]); see the
    module docstring. Images smaller than the window have no SSIM (NaN)."""
    r, t = np.clip(as_unit_float(render), 0.0, 1.0), as_unit_float(target)
    if r.ndim == 2:
        r, t = r[..., None], t[..., None]
    if min(r.shape[:2]) < SSIM_WINDOW:
        return math.nan
    x = torch.from_numpy(np.ascontiguousarray(r.transpose(2, 0, 1)))[None]
    y = torch.from_numpy(np.ascontiguousarray(t.transpose(2, 0, 1)))[None]
    stack = torch.cat([x, y, x * x, y * y, x * y], dim=1)
    c = stack.shape[1]
    g = _gaussian_window()
    f = F.conv2d(stack, g.view(1, 1, -1, 1).expand(c, 1, -1, 1), groups=c)  # no padding: inside windows only
    f = F.conv2d(f, g.view(1, 1, 1, -1).expand(c, 1, 1, -1), groups=c)
    mu_x, mu_y, exx, eyy, exy = f.split(x.shape[1], dim=1)
    sxx, syy, sxy = exx - mu_x**2, eyy - mu_y**2, exy - mu_x * mu_y
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x**2 + mu_y**2 + c1) * (sxx + syy + c2))
    return float(s.mean(dim=(0, 2, 3)).mean())


def depth_l1(render_depth: np.ndarray, depth: np.ndarray) -> tuple[float, float]:
    """(mean |render - input| in metres over valid input depth, fraction of those pixels the render
    covers); (NaN, NaN) when the input has no valid depth."""
    d = np.asarray(depth, np.float64)
    valid = np.isfinite(d) & (d > 0)
    if not valid.any():
        return math.nan, math.nan
    r = np.nan_to_num(np.asarray(render_depth, np.float64), nan=0.0)
    return float(np.mean(np.abs(r[valid] - d[valid]))), float(np.mean(r[valid] > 0))
