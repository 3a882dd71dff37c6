"""Frame-to-map tracking: AdamW on the pose tangent τ (and exposure), splats frozen (paper Sec. Tracking).

Each step renders the active map at Exp(τ)·T_cw, takes the masked loss
mean_p M_n·M_o·(|a·I_r + b − I| + λ_d |D_r − D|), steps AdamW, folds τ into the pose
(T_cw ← Exp(τ)·T_cw) and resets τ to zero; it stops when the mean τ of the last few steps is below a
threshold or after n_iter steps.
A step that makes the loss, the pose or the exposure non-finite ends tracking unconverged at the
pose with the lowest loss seen (the start pose at worst): no NaN/inf ever leaves this function.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from slam.config import TrackingConfig
from slam.losses import pixel_rays, tracking_mask, tracking_residual
from slam.render import Camera, Splats, render
from slam.render.se3 import se3_exp
from slam.types import Intrinsics


@dataclass
class TrackingResult:
    T_cw: torch.Tensor  # (4,4) float64 world-to-camera
    iterations: int
    loss: float  # loss of the last iteration
    converged: bool
    exposure: np.ndarray  # (2,) log-gain a, offset b
    contribution: torch.Tensor  # (N,) per-splat contribution at the last rendered pose


# pixels: the smallest side of a coarse tracking level (160x120 for a 320x240 input; a 160x120 input
# has none: tracking from 80x60 cost 1.2-1.5x the ATE on the sample session)
MIN_LEVEL_SIDE = 120


def pyramid(K: Intrinsics, color: torch.Tensor, depth: torch.Tensor, levels: int) -> list[tuple[Intrinsics, torch.Tensor, torch.Tensor]]:
    """Up to ``levels`` 2×2-averaged copies of the frame below full resolution, coarsest first, then the frame.

    Colour is the block mean; depth the mean of the block's valid (> 0) depths, 0 where none is.
    Halving stops at an odd side (so every level's pixels tile the full image) or before a side would
    drop below ``MIN_LEVEL_SIDE`` (a coarser image no longer pins the pose down).
    """
    out = [(K, color, depth)]
    for _ in range(levels):
        k, c, d = out[0]
        if k.width % 2 or k.height % 2 or min(k.width, k.height) < 2 * MIN_LEVEL_SIDE:
            break
        c2 = torch.nn.functional.avg_pool2d(c.permute(2, 0, 1)[None], 2)[0].permute(1, 2, 0).contiguous()
        valid = (d > 0).to(d.dtype)[None, None]
        n = torch.nn.functional.avg_pool2d(valid, 2)[0, 0]
        s = torch.nn.functional.avg_pool2d(d[None, None], 2)[0, 0]
        d2 = torch.where(n > 0, s / n.clamp_min(1e-12), torch.zeros_like(s))
        out.insert(0, (k.scaled(0.5), c2, d2))
    return out


def track(
    splats: Splats,
    K: Intrinsics,
    T_cw: torch.Tensor,
    color: torch.Tensor,
    depth: torch.Tensor,
    rays: torch.Tensor,
    cfg: TrackingConfig,
    backend: str = "auto",
    max_iterations: int | None = None,
) -> TrackingResult:
    """Refine ``T_cw`` (float64, 4×4) so the rendering of ``splats`` matches ``color`` (H,W,3 in [0,1]) and ``depth``.

    Coarse to fine: up to ``cfg.coarse_iterations`` steps at each of ``cfg.coarse_levels`` halved
    resolutions, then up to ``cfg.fine_iterations`` at full resolution (all of them there when the
    image has no coarse level), ``max_iterations`` (default ``cfg.max_iterations``) steps at most in all;
    each level stops early once the mean of its last ``cfg.converge_window`` steps moves the pose less
    than ``cfg.converge_threshold`` (Adam's steps jitter around the optimum; their mean does not). The
    optimiser (its moments) carries over from level to level. Splats get no gradient (pose-only backward).
    """
    dtype, device = splats.means.dtype, splats.means.device
    T = T_cw.to(torch.float64).clone()
    rho = torch.zeros(3, dtype=dtype, device=device, requires_grad=True)
    phi = torch.zeros(3, dtype=dtype, device=device, requires_grad=True)
    expo = torch.zeros(2, dtype=dtype, device=device, requires_grad=True)
    groups = [
        {"params": [rho], "lr": cfg.lr_translation},
        {"params": [phi], "lr": cfg.lr_rotation},
    ]
    if cfg.exposure:
        groups.append({"params": [expo], "lr": cfg.lr_exposure})
    opt = torch.optim.AdamW(groups, weight_decay=cfg.weight_decay)
    n_max = cfg.max_iterations if max_iterations is None else max_iterations
    levels = pyramid(K, color, depth, cfg.coarse_levels)
    loss_value, converged, it = float("nan"), False, 0
    contribution = torch.zeros(len(splats), dtype=dtype, device=device)
    best_T, best_loss, best_expo = T.clone(), math.inf, np.zeros(2)
    for level, (K_l, color_l, depth_l) in enumerate(levels):
        full = level == len(levels) - 1
        rays_l = rays if full else pixel_rays(K_l, device)
        n_pix = K_l.width * K_l.height
        converged, recent = False, []
        n_level = cfg.coarse_iterations if not full else cfg.fine_iterations if len(levels) > 1 else n_max
        for _ in range(max(0, min(n_level, n_max - it))):
            it += 1
            tau = torch.cat([rho, phi])
            cam = Camera.from_intrinsics(K_l, T.to(dtype))
            out = render(splats, cam, tau=tau, backend=backend)
            col = torch.exp(expo[0]) * out.color + expo[1]
            mask = tracking_mask(out.opacity, out.normal, rays_l, cfg.opacity_mask)
            residual = tracking_residual(col, out.depth, color_l, depth_l, cfg.depth_weight)
            loss = torch.where(mask, residual, torch.zeros_like(residual)).sum() / n_pix
            value = float(loss.detach())
            if not math.isfinite(value):  # the pose T (or the exposure) this loss was rendered with diverged
                return _diverged(best_T, it, best_loss, best_expo, contribution)
            loss_value = value
            if full:  # contributions of coarser levels are in other pixel units
                contribution = out.contribution
            if value < best_loss:  # a per-pixel mean: comparable across levels
                best_T, best_loss, best_expo = T.clone(), value, expo.detach().cpu().numpy().astype(np.float64)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            with torch.no_grad():
                step = torch.cat([rho, phi]).to(torch.float64)
                T = se3_exp(step) @ T
                rho.zero_()
                phi.zero_()
            exposure = expo.detach().cpu().numpy().astype(np.float64)
            if not (bool(torch.isfinite(T).all()) and np.isfinite(exposure).all()):
                return _diverged(best_T, it, best_loss, best_expo, contribution)
            recent = (recent + [step])[-cfg.converge_window:]
            if len(recent) == cfg.converge_window and float(torch.stack(recent).mean(0).norm()) < cfg.converge_threshold:
                converged = True
                break
    return TrackingResult(
        T_cw=T,
        iterations=it,
        loss=loss_value,
        converged=converged,
        exposure=expo.detach().cpu().numpy().astype(np.float64),
        contribution=contribution,
    )


def _diverged(T_cw: torch.Tensor, iterations: int, loss: float, exposure: np.ndarray,
              contribution: torch.Tensor) -> TrackingResult:
    """Tracking stopped by a non-finite loss, pose or exposure: the best finite state, unconverged."""
    return TrackingResult(T_cw=T_cw, iterations=iterations, loss=loss if math.isfinite(loss) else math.nan,
                          converged=False, exposure=exposure, contribution=torch.nan_to_num(contribution))
