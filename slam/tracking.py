"""Frame-to-map tracking: AdamW on the pose tangent τ (and exposure), splats frozen (paper Sec. Tracking).

Each step renders the active map at T_cw, takes the masked loss
mean_p M_n·(M_c·|a·I_r + b − I| + λ_d·M_o·|D_r − D|), steps AdamW, folds τ into the pose
(T_cw ← Exp(τ)·T_cw) and resets τ to zero; it stops when the mean τ of the last few steps is below a
threshold or after n_iter steps. The loss and its image gradients come from one compiled pass, the
renderer's backward gives only ∂L/∂T_cw (no splat gradients), and ∂L/∂τ at τ = 0 follows in closed
form: no autograd graph beyond the renderer, no torch optimiser.
With ``tracking.optimizer`` "newton" the steps are damped Newton steps on the same loss and gradient
instead (:func:`_track_newton`, its curvature from the compiled kernel); "auto", the default, takes them
on frames without a coarser level (160x120 and below), where they are faster and no less exact.
A step that makes the loss, the pose or the exposure non-finite ends tracking unconverged at the
pose with the lowest loss seen (the start pose at worst): no NaN/inf ever leaves this function.
The pose and the optimiser live in float64 numpy/Python floats summed in a fixed order; only the
renderer and the loss touch tensors.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from slam.config import TrackingConfig, coarse_levels_of
from slam.losses import depth_noise_weights, pixel_rays, tracking_loss_and_grads
from slam.render import Camera, Splats, build
from slam.render.api import pose_raster
from slam.render.reference import ALPHA_MIN
from slam.render.se3 import matmul4, se3_exp_np
from slam.types import Intrinsics


@dataclass
class TrackingResult:
    T_cw: torch.Tensor  # (4,4) float64 world-to-camera
    iterations: int
    loss: float  # loss of the last iteration
    converged: bool
    exposure: np.ndarray  # (2,) log-gain a, offset b
    contribution: torch.Tensor  # (N,) per-splat contribution at the last rendered pose


def pyramid(K: Intrinsics, color: torch.Tensor, depth: torch.Tensor, levels: int) -> list[tuple[Intrinsics, torch.Tensor, torch.Tensor]]:
    """Up to ``levels`` 2×2-averaged copies of the frame below full resolution, coarsest first, then the frame.

    Colour is the block mean; depth the mean of the block's valid (> 0) depths, 0 where none is.
    How many there are: :func:`slam.config.coarse_levels_of`.
    """
    out = [(K, color, depth)]
    for _ in range(coarse_levels_of(K.width, K.height, levels)):
        k, c, d = out[0]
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
    resolutions (or at full resolution on half the pixels where the image has none and
    ``cfg.coarse_sparse`` is on), then up to ``cfg.fine_iterations`` at full resolution on every pixel
    (all ``max_iterations`` there when the image has no coarse stage), ``max_iterations`` (default
    ``cfg.max_iterations``) steps at most in all, of which the coarse stages leave ``cfg.fine_iterations``
    to the last one (its renders give the splats' contributions, which keyframe selection reads).
    A level stops early once the mean of its last ``cfg.converge_window`` steps moves the pose less
    than ``cfg.converge_threshold`` (Adam's steps jitter around the optimum; their mean does not), or
    once ``cfg.lr_decay``, applied after every step that did not lower the level's loss, has taken the
    learning rates below ``cfg.converge_lr_scale`` of their start. The optimiser's moments carry over
    from level to level, and the full-resolution stage after a coarser level takes ``cfg.fine_lr_scale`` times
    the learning rates (at 1× the accuracy benchmark's frames at 320×240 ended its steps short of the
    optimum, a noise-free error that grew with the speed of the camera; see ``_stages``).
    Coarse steps render with the compiled kernel's α threshold
    ``cfg.coarse_alpha_min`` (the renderer's 1/255 by default) and, with ``cfg.coarse_sparse``, on
    alternating halves of the pixels (a checkerboard of 8×2 blocks, the half chosen by the step's
    parity), taken at full resolution where the image has no coarser level (see ``_stages``), and stop
    on ``cfg.coarse_converge_threshold``. Splats get no gradient (pose-only backward). With ``cfg.cull`` the steps
    render only the splats whose support meets the image grown by ``cfg.cull_margin`` pixels at the
    start pose, culled again whenever the pose has moved enough that a splat outside could have come
    in: the same images as rendering every splat, without projecting the others at every step.
    ``cfg.optimizer`` "newton" (and "auto" on a frame without a coarser level: ``TrackingConfig.optimizer_for``)
    takes :func:`_track_newton`'s steps instead of AdamW's. With
    ``cfg.depth_noise_exponent`` k the depth term weighs each pixel (z̃/z)^k, z̃ the frame's median depth.
    """
    dtype, device = splats.means.dtype, splats.means.device
    T = T_cw.detach().to(torch.float64).cpu().numpy().copy()
    lr_expo = cfg.lr_exposure if cfg.exposure else 0.0
    opt = AdamW(np.array([cfg.lr_translation] * 3 + [cfg.lr_rotation] * 3 + [lr_expo] * 2),
                np.array([cfg.weight_decay] * 6 + [cfg.weight_decay if cfg.exposure else 0.0] * 2))
    params = np.zeros(8)  # τ = (ρ, φ), always 0 before a step (folded into T after it), then log-gain a, offset b
    n_max = cfg.max_iterations if max_iterations is None else max_iterations
    levels = pyramid(K, color, depth, cfg.coarse_levels)
    reference = _median_depth(depth) if cfg.depth_noise_exponent else 0.0
    loss_value, converged, it = float("nan"), False, 0
    raster = pose_raster(splats, backend)
    subset = _Subset(raster, K, cfg) if cfg.cull else None
    if cfg.optimizer_for(len(levels) - 1) == "newton":
        return _track_newton(splats, K, T, rays, cfg, levels, n_max, raster, subset, reference)
    contribution = torch.zeros(len(splats), dtype=dtype, device=device)
    best_T, best_loss, best_expo = T.copy(), math.inf, np.zeros(2)
    reserve = min(cfg.fine_iterations, n_max)  # coarse stages leave these to the full one: its renders give the contributions
    for K_l, color_l, depth_l, full, sparse, n_level, threshold, lr_scale in _stages(levels, cfg, n_max):
        rays_l = rays if K_l is K else pixel_rays(K_l, device)
        camera = Camera.from_intrinsics(K_l, torch.eye(4))  # its pose is the T given to each render
        converged, recent = False, []
        start_scale = lr_scale if it > 0 else 1.0  # a stage's own rates once steps came before it
        opt.lr_scale, level_best = start_scale, math.inf
        weights = depth_noise_weights(depth_l, reference, cfg.depth_noise_exponent)
        for _ in range(max(0, min(n_level, n_max - it - (0 if full else reserve)))):
            it += 1
            step_raster = subset.at(T) if subset is not None else raster
            out = step_raster.render(camera, T, ALPHA_MIN if full else cfg.coarse_alpha_min,
                                     (it & 1) if sparse else -1)
            value, g_color, g_depth, g_expo = tracking_loss_and_grads(
                out.color, out.depth, out.normal, out.opacity, color_l, depth_l, rays_l, (params[6], params[7]),
                cfg.depth_weight, cfg.opacity_mask, cfg.color_opacity_mask, weights)
            if not math.isfinite(value):  # the pose T (or the exposure) this loss was rendered with diverged
                return _diverged(best_T, it, best_loss, best_expo, contribution)
            if sparse:  # a mean over every pixel, half of them empty: as a mean over the rendered half
                value *= 2.0
            loss_value = value
            if full:  # contributions of coarser levels are in other pixel units
                contribution = subset.scatter(out.contribution, len(splats)) if subset is not None else out.contribution
            if value < best_loss:  # a per-pixel mean: comparable across levels
                best_T, best_loss, best_expo = T.copy(), value, params[6:].copy()
            if value < level_best:
                level_best = value
            else:  # the last step did not lower this level's loss: smaller steps from here on
                opt.lr_scale *= cfg.lr_decay
                if opt.lr_scale < cfg.converge_lr_scale * start_scale:
                    converged = True
                    break
            grad = np.concatenate([tangent_gradient(step_raster.pose_gradient(g_color, g_depth), T), g_expo])
            params = opt.step(params, grad)
            step = params[:6].copy()
            params[:6] = 0.0
            T = matmul4(se3_exp_np(step), T)
            if not (np.isfinite(T).all() and np.isfinite(params).all()):
                return _diverged(best_T, it, best_loss, best_expo, contribution)
            recent = (recent + [step])[-cfg.converge_window:]
            if len(recent) == cfg.converge_window and _mean_norm(recent) < threshold:
                converged = True
                break
    return TrackingResult(
        T_cw=torch.from_numpy(T).to(device),
        iterations=it,
        loss=loss_value,
        converged=converged,
        exposure=params[6:].copy(),
        contribution=contribution,
    )


def _median_depth(depth: torch.Tensor) -> float:
    """The frame's median measured depth (the lower middle value, as torch.median: an element, not a mean), the
    depth at which the depth term's noise weights are 1; 1 m where the frame has none."""
    valid = depth[depth > 0]
    return float(valid.median()) if valid.numel() else 1.0


class _Stage(NamedTuple):
    K: object  # Intrinsics of the stage's image
    color: torch.Tensor
    depth: torch.Tensor
    full: bool  # the last stage: every pixel at full resolution, its renders give the contributions
    sparse: bool  # renders alternate halves of the block checkerboard
    steps: int  # most steps
    threshold: float  # the convergence test's bound
    lr_scale: float  # the learning rates times this (after steps in an earlier stage)


def _stages(levels: list, cfg: TrackingConfig, n_max: int) -> list[_Stage]:
    """The stages of coarse-to-fine tracking: the coarse levels, then the frame. With ``cfg.coarse_sparse``
    the coarse steps render half the pixels, and an image without a coarser level gets them at its own
    resolution (then ``cfg.fine_iterations`` on every pixel); without, such an image gets all its steps
    on every pixel. Coarse stages stop on ``cfg.coarse_converge_threshold``, the last on ``cfg.converge_threshold``;
    the last takes ``cfg.fine_lr_scale`` times the learning rates after a coarser level (measured at 320×240), its
    rates as they are after sparse steps at its own resolution (at 160×120 the scale helped some sequences and hurt
    others, and frames there converged without it)."""
    *coarse, (K, color, depth) = levels
    sparse, loose = cfg.coarse_sparse, cfg.coarse_converge_threshold
    out = [_Stage(k, c, d, False, sparse, cfg.coarse_iterations, loose, 1.0) for k, c, d in coarse]
    if sparse and not coarse:
        out.append(_Stage(K, color, depth, False, True, cfg.coarse_iterations, loose, 1.0))
    out.append(_Stage(K, color, depth, True, False, cfg.fine_iterations if out else n_max, cfg.converge_threshold,
                      cfg.fine_lr_scale if coarse else 1.0))
    return out


def _mean_norm(steps: list[np.ndarray]) -> float:
    """‖mean of the steps‖, summed in list order."""
    total = np.zeros(6)
    for s in steps:
        total = total + s
    m = total / len(steps)
    return math.sqrt(sum(float(x) * float(x) for x in m))


class _Subset:
    """The splats a frame's tracking renders: culled at the first pose, culled again once the pose has
    moved far enough that a splat's support box could have crossed the margin. That bound, in pixels,
    is 2·f·(‖ΔR − I‖_F + ‖Δt‖ / z_min) with z_min the nearest kept splat's depth: a point at depth
    z ≥ z_min moves by about f·(θ + ‖Δt‖/z) with θ ≤ ‖ΔR − I‖_F, doubled for the off-axis pixels and
    the boxes' growth."""

    def __init__(self, raster, K: Intrinsics, cfg: TrackingConfig):
        self._full, self._margin = raster, cfg.cull_margin
        self._camera = Camera.from_intrinsics(K, torch.eye(4))
        self._focal = max(K.fx, K.fy)
        self._index: torch.Tensor | None = None
        self._raster, self._at, self._zmin = raster, None, 0.0

    def at(self, T: np.ndarray):
        """The raster to render pose ``T`` with (the last subset while it still holds)."""
        if self._at is None or (self._index is not None and self._moved(T) > self._margin):
            index, self._zmin = self._full.cull(self._camera, T, self._margin)
            self._index, self._at = index, T.copy()
            self._raster = self._full if index is None else self._full.subset(index)
        return self._raster

    def _moved(self, T: np.ndarray) -> float:
        if self._zmin <= 0.0:
            return math.inf
        D = matmul4(T, np.linalg.inv(self._at))
        rot = math.sqrt(sum((float(D[i, j]) - (i == j)) ** 2 for i in range(3) for j in range(3)))
        shift = math.sqrt(sum(float(D[i, 3]) ** 2 for i in range(3)))
        return 2.0 * self._focal * (rot + shift / self._zmin)

    def scatter(self, values: torch.Tensor, n: int) -> torch.Tensor:
        """Per-subset-splat ``values`` as (n,) over all splats (zero for the culled ones)."""
        if self._index is None:
            return values
        return torch.zeros(n, dtype=values.dtype, device=values.device).index_copy_(0, self._index, values)


def tangent_gradient(G: np.ndarray, T_cw: np.ndarray) -> np.ndarray:
    """∂L/∂τ at τ = 0 of a loss of Exp(τ)·T_cw, from G = ∂L/∂T_cw (4,4): ∂Exp/∂τ at 0 is the hat map,
    so ∂L/∂ρ = G[:3,3] and ∂L/∂φ is the axial vector of the skew part of G·T_cwᵀ (top-left 3×3),
    summed in Python floats in a fixed order."""
    g, t = G.tolist(), T_cw.tolist()
    N = np.array([[g[i][0] * t[j][0] + g[i][1] * t[j][1] + g[i][2] * t[j][2] + g[i][3] * t[j][3] for j in range(3)]
                  for i in range(3)])
    return np.array([G[0, 3], G[1, 3], G[2, 3], N[2, 1] - N[1, 2], N[0, 2] - N[2, 0], N[1, 0] - N[0, 1]])


class AdamW:
    """torch.optim.AdamW's update (betas 0.9 / 0.999, eps 1e-8) for the tracker's few float64 parameters,
    without torch's per-step overhead; lr and weight_decay per parameter."""

    BETAS, EPS = (0.9, 0.999), 1e-8

    def __init__(self, lr: np.ndarray, weight_decay: np.ndarray):
        self.lr, self.weight_decay = lr, weight_decay
        self.m, self.v, self.t = np.zeros_like(lr), np.zeros_like(lr), 0
        self.lr_scale = 1.0  # the tracker's decay of every learning rate

    def step(self, p: np.ndarray, g: np.ndarray) -> np.ndarray:
        b1, b2 = self.BETAS
        self.t += 1
        lr = self.lr * self.lr_scale
        p = p * (1 - lr * self.weight_decay)
        self.m = b1 * self.m + (1 - b1) * g
        self.v = b2 * self.v + (1 - b2) * g * g
        denom = np.sqrt(self.v) / math.sqrt(1 - b2 ** self.t) + self.EPS
        return p - lr / (1 - b1 ** self.t) * self.m / denom


def _diverged(T_cw: np.ndarray, iterations: int, loss: float, exposure: np.ndarray,
              contribution: torch.Tensor) -> TrackingResult:
    """Tracking stopped by a non-finite loss, pose or exposure: the best finite state, unconverged."""
    return TrackingResult(T_cw=torch.from_numpy(T_cw).to(contribution.device), iterations=iterations, loss=loss if math.isfinite(loss) else math.nan,
                          converged=False, exposure=exposure, contribution=torch.nan_to_num(contribution))


MEDIAN_STRIDE = 5  # the kernel's: the curvature's residual scale from every 5th pixel in raster order


def _track_newton(splats: Splats, K: Intrinsics, T: np.ndarray, rays, cfg: TrackingConfig, levels: list, n_max: int,
                  raster, subset, reference: float) -> TrackingResult:
    """``track`` with damped Newton steps (``cfg.optimizer`` "newton").

    Each step renders at T and takes the loss's exact gradient g in (τ, a, b), as an Adam step does, and
    the loss's Gauss-Newton curvature H there (:func:`curvature`); it moves by −(H + μ·diag H)⁻¹ g. A step
    whose loss is not below the last accepted one's is undone and taken again with μ × 8 (that render
    needs no backward); an accepted one halves μ, down to ``cfg.newton_damping``. The fixed point is the
    loss's optimum, as Adam's, but H gives the steps their length, where Adam's first steps are its learning
    rates whatever the gradient and its last ones jitter around the optimum until their mean is small.
    Coarse levels (``cfg.coarse_levels``) come first, each stopping once a step moves the pose less than
    ``cfg.newton_coarse_converge``, then the frame until a step moves it less than ``cfg.newton_converge``;
    every pixel is rendered (accepting a step compares losses, which halves of the pixels would not allow)."""
    device = splats.means.device
    params = np.zeros(8)  # τ (folded into T after each step), then log-gain a, offset b
    it, loss_value = 0, float("nan")
    best_T, best_loss, best_expo = T.copy(), math.inf, np.zeros(2)
    contribution = torch.zeros(len(splats), dtype=splats.means.dtype, device=device)
    *coarse, (K_f, color_f, depth_f) = levels
    stages = [(k, c, d, False, cfg.coarse_iterations, cfg.newton_coarse_converge) for k, c, d in coarse]
    stages.append((K_f, color_f, depth_f, True, n_max, cfg.newton_converge))
    for K_l, color_l, depth_l, full, n_level, threshold in stages:
        rays_l = rays if K_l is K else pixel_rays(K_l, device)
        camera = Camera.from_intrinsics(K_l, torch.eye(4))
        mu, accepted, converged = cfg.newton_damping, None, False
        weights = depth_noise_weights(depth_l, reference, cfg.depth_noise_exponent)
        for _ in range(max(0, min(n_level, n_max - it))):
            it += 1
            step_raster = subset.at(T) if subset is not None else raster
            out = step_raster.render(camera, T, ALPHA_MIN if full else cfg.coarse_alpha_min)
            value, g_color, g_depth, g_expo = tracking_loss_and_grads(
                out.color, out.depth, out.normal, out.opacity, color_l, depth_l, rays_l, (params[6], params[7]),
                cfg.depth_weight, cfg.opacity_mask, cfg.color_opacity_mask, weights)
            if not math.isfinite(value):
                return _diverged(best_T, it, best_loss, best_expo, contribution)
            if accepted is not None and value >= accepted[2]:  # undo the step, take a shorter one
                T, params, _, grad, H = accepted
                T, params = T.copy(), params.copy()
                mu *= 8.0
            else:
                loss_value = value
                if full:
                    contribution = subset.scatter(out.contribution, len(splats)) if subset is not None else out.contribution
                if value < best_loss:
                    best_T, best_loss, best_expo = T.copy(), value, params[6:].copy()
                grad = np.concatenate([tangent_gradient(step_raster.pose_gradient(g_color, g_depth), T),
                                       g_expo if cfg.exposure else np.zeros(2)])
                H = curvature(out.color, out.depth, color_l, depth_l, g_color, g_depth, K_l, params, cfg.exposure)
                accepted = (T.copy(), params.copy(), value, grad, H)
                mu = max(0.5 * mu, cfg.newton_damping)
            delta = _bounded(solve_damped(H, grad, mu), cfg.newton_max_step)
            step = delta[:6]
            params[6:] = params[6:] + delta[6:]
            T = matmul4(se3_exp_np(step), T)
            if not (np.isfinite(T).all() and np.isfinite(params).all()):
                return _diverged(best_T, it, best_loss, best_expo, contribution)
            if math.sqrt(sum(float(x) * float(x) for x in step)) < threshold:
                converged = True
                break
    return TrackingResult(T_cw=torch.from_numpy(T).to(device), iterations=it, loss=loss_value, converged=converged,
                          exposure=params[6:].copy(), contribution=contribution)


EXPOSURE_MAX_STEP = 0.25  # a Newton step changes the log-gain and the offset by at most this (a frame's exposure
# may jump by tens of per cent; the pose's convergence test does not wait for the exposure)


def _bounded(delta: np.ndarray, bound: float) -> np.ndarray:
    """``delta`` (τ, a, b) scaled down, direction kept, so that its translation (m) and its rotation (rad) move by at
    most ``bound`` and each exposure term by at most ``EXPOSURE_MAX_STEP``: a step stays where the render it came
    from says something (a camera swung away from the map renders nothing, and a loss over no pixels is low)."""
    worst = max(math.sqrt(sum(float(x) * float(x) for x in delta[:3])) / bound,
                math.sqrt(sum(float(x) * float(x) for x in delta[3:6])) / bound,
                *(abs(float(x)) / EXPOSURE_MAX_STEP for x in delta[6:]))
    return delta / worst if worst > 1.0 else delta


def solve_damped(H: np.ndarray, g: np.ndarray, mu: float) -> np.ndarray:
    """−(H + μ·diag H)⁻¹ g for the symmetric positive semi-definite (n,n) H, by Cholesky in Python floats in a
    fixed order (no LAPACK kernel choice: the same bits on every CPU). A direction without curvature (a zero
    diagonal, e.g. the exposure of a frame without colour pixels) gets no step."""
    n = len(g)
    A = [[float(H[i][j]) for j in range(n)] for i in range(n)]
    live = [A[i][i] > 0.0 for i in range(n)]
    for i in range(n):
        A[i][i] = A[i][i] * (1.0 + mu) if live[i] else 1.0
    L = [[0.0] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            s = A[i][j] if live[i] and live[j] or i == j else 0.0
            for k in range(j):
                s -= L[i][k] * L[j][k]
            if i == j:
                L[i][i] = math.sqrt(s) if s > 0.0 else math.inf  # not positive definite: no step along it
            else:
                L[i][j] = s / L[j][j]
    y = [0.0] * n
    for i in range(n):
        s = float(g[i]) if live[i] else 0.0
        for k in range(i):
            s -= L[i][k] * y[k]
        y[i] = s / L[i][i]
    x = [0.0] * n
    for i in reversed(range(n)):
        s = y[i]
        for k in range(i + 1, n):
            s -= L[k][i] * x[k]
        x[i] = s / L[i][i]
    return -np.array(x)


def curvature(color_r: torch.Tensor, depth_r: torch.Tensor, color: torch.Tensor, depth: torch.Tensor,
              g_color: torch.Tensor, g_depth: torch.Tensor, K: Intrinsics, params: np.ndarray, exposure: bool) -> np.ndarray:
    """The Gauss-Newton curvature (8,8) of the tracking loss in (τ, a, b) at a render (``color_r``, ``depth_r``)
    with the loss's per-pixel gradients ``g_color``, ``g_depth``: Σ_p |∂L/∂r_p|·J_pᵀJ_p / s.

    J_p is the residual's derivative when the rendered surface moves rigidly with the camera: the render
    warped by the pixel motion u(τ) (−∇I·∂u/∂τ; for depth also ∂Z/∂τ), from central differences of the
    render at the interior pixels whose depth and four neighbours' are positive and within 5 % of each
    other. The loss is L1, whose curvature is 2·f(0)·JᵀJ for residuals of density f; s = median |r| / ln 2
    (colour and depth each, over every ``MEDIAN_STRIDE``-th pixel) is that of a Laplacian of the residuals'
    median. The compiled kernel sums it per block of rows in block order (the same bits at any thread count);
    elsewhere :func:`curvature_reference`."""
    ext = build.get()
    if ext is not None and color_r.device.type == "cpu" and color_r.dtype == torch.float32:
        gain = float(torch.exp(torch.tensor(params[6], dtype=torch.float32)))
        return ext.tracking_curvature(color_r, depth_r, color, depth, g_color, g_depth, K.fx, K.fy, K.cx, K.cy,
                                      gain, float(params[7]), exposure).numpy()
    return curvature_reference(color_r, depth_r, color, depth, g_color, g_depth, K, params, exposure)


def curvature_reference(color_r, depth_r, color, depth, g_color, g_depth, K: Intrinsics, params: np.ndarray,
                        exposure: bool) -> np.ndarray:
    """:func:`curvature` in float64 numpy, written for reading (and for images the kernel does not take)."""
    C, D, seen, Dm, gc, gd = (t.detach().cpu().numpy().astype(np.float64) for t in (color_r, depth_r, color, depth, g_color, g_depth))
    gain = float(np.float32(math.exp(params[6])))
    every = slice(None, None, MEDIAN_STRIDE)  # the pixels whose residuals give the scale
    rc, mc = np.abs(gain * C + params[7] - seen).reshape(-1, 3)[every], (gc != 0).reshape(-1, 3)[every]
    wc = 1.0 / _laplace_scale(rc[mc])
    wd = 1.0 / _laplace_scale(np.abs(D - Dm).reshape(-1)[every][(gd != 0).reshape(-1)[every]])
    h, w = D.shape
    inner = np.zeros((h, w), bool)
    inner[1:-1, 1:-1] = True
    Dx, Dy = _central(D)
    for dv, du in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        inner &= np.roll(D, (-dv, -du), (0, 1)) > 0
    inner &= (D > 0) & (np.abs(Dx) <= 0.05 * D) & (np.abs(Dy) <= 0.05 * D)
    v, u = np.nonzero(inner)
    Z = D[v, u]
    x, y = (u - K.cx) / K.fx, (v - K.cy) / K.fy
    zero = np.zeros_like(Z)
    du_ = K.fx * np.stack([1 / Z, zero, -x / Z, -x * y, 1 + x * x, -y], 1)
    dv_ = K.fy * np.stack([zero, 1 / Z, -y / Z, -(1 + y * y), x * y, x], 1)
    H = np.zeros((8, 8))
    for k in range(3):
        Cx, Cy = _central(C[..., k])
        J = np.zeros((len(Z), 8))
        J[:, :6] = -gain * (Cx[v, u, None] * du_ + Cy[v, u, None] * dv_)
        if exposure:
            J[:, 6], J[:, 7] = gain * C[v, u, k], 1.0
        H += (J * (np.abs(gc[v, u, k]) * wc)[:, None]).T @ J
    J = np.zeros((len(Z), 8))
    J[:, :6] = np.stack([zero, zero, zero + 1, y * Z, -x * Z, zero], 1) - (Dx[v, u, None] * du_ + Dy[v, u, None] * dv_)
    H += (J * (np.abs(gd[v, u]) * wd)[:, None]).T @ J
    return H


def _central(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    gx, gy = np.zeros_like(img), np.zeros_like(img)
    gx[:, 1:-1] = 0.5 * (img[:, 2:] - img[:, :-2])
    gy[1:-1] = 0.5 * (img[2:] - img[:-2])
    return gx, gy


def _laplace_scale(r: np.ndarray) -> float:
    """median |r| / ln 2 (the upper middle of an even count, as the kernel), 1 without residuals."""
    if len(r) == 0:
        return 1.0
    return max(float(np.partition(r, len(r) // 2)[len(r) // 2]), 1e-9) / math.log(2.0)
