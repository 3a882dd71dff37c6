"""Losses of tracking and mapping (paper Eqs. tracking loss, L_c, L_D, L_n, L_m) and their masks."""
from __future__ import annotations

import functools

import numpy as np
import torch
import torch.nn.functional as F

from slam.types import Intrinsics


def pixel_rays(K: Intrinsics, device=None) -> torch.Tensor:
    """(H,W,3) unit camera-space ray directions through the pixel centres."""
    v, u = torch.meshgrid(
        torch.arange(K.height, dtype=torch.float32, device=device),
        torch.arange(K.width, dtype=torch.float32, device=device),
        indexing="ij",
    )
    d = torch.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, torch.ones_like(u)], dim=-1)
    return d / d.norm(dim=-1, keepdim=True)


def normal_mask(normal: torch.Tensor, rays: torch.Tensor) -> torch.Tensor:
    """M_n: pixels whose rendered normal faces the camera.

    Splat normals point toward the camera that created them (splat_init), so front-facing means
    N_r·r < 0; the paper writes the same test with the opposite normal sign. Pixels without any
    splat (zero normal) are excluded.
    """
    return (normal * rays).sum(-1) < 0


def tracking_residual(
    color_r: torch.Tensor,
    depth_r: torch.Tensor,
    color: torch.Tensor,
    depth: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per pixel (L_I, L_D), the depth term only where the measured depth is valid."""
    l_i = (color_r - color).abs().mean(-1)
    l_d = torch.where(depth > 0, (depth_r - depth).abs(), torch.zeros_like(depth))
    return l_i, l_d


def tracking_mask(opacity: torch.Tensor, normal: torch.Tensor, rays: torch.Tensor, opacity_threshold: float) -> torch.Tensor:
    """M_n · [O > opacity_threshold] (no gradient)."""
    with torch.no_grad():
        return normal_mask(normal, rays) & (opacity > opacity_threshold)


def tracking_loss_and_grads(color_r, depth_r, normal_r, opacity_r, color, depth, rays, exposure: tuple[float, float],
                            depth_weight: float, opacity_threshold: float, color_opacity_threshold: float,
                            depth_weights: torch.Tensor | None = None):
    """The tracking loss mean_p M_n·(M_c·|e^a·I_r + b − I| + λ_d·w_p·M_o·L_D) with, computed by hand, its gradients:
    (loss, ∂/∂I_r, ∂/∂D_r, ∂/∂(a, b) as a float64 (2,) array). M_o = [O > opacity_threshold] and
    M_c = [O > color_opacity_threshold]: the rendered depth is normalised by opacity, the colour is not (a
    partly covered pixel renders darker), so the colour term takes only pixels the map covers. w_p: the pixel's
    ``depth_weights`` (:func:`depth_noise_weights`), 1 without.
    The compiled kernel does it in one pass for float32 CPU images (no autograd graph); other images go
    through torch's autograd."""
    a, b = exposure
    if color_r.device.type == "cpu" and color_r.dtype == torch.float32:
        ext = _kernel()
        if ext is not None:
            gain = float(torch.exp(torch.tensor(a, dtype=torch.float32)))
            loss, g_color, g_depth, g_expo = ext.tracking_loss(
                color_r.detach(), depth_r.detach(), normal_r.detach(), opacity_r.detach(), color, depth, rays,
                gain, b, depth_weight, opacity_threshold, color_opacity_threshold,
                depth_weights if depth_weights is not None else _NO_WEIGHTS)
            return float(loss), g_color, g_depth, g_expo.numpy()
    c = color_r.detach().requires_grad_(True)
    d = depth_r.detach().requires_grad_(True)
    expo = torch.tensor([a, b], dtype=color_r.dtype, device=color_r.device, requires_grad=True)
    l_i, l_d = tracking_residual(torch.exp(expo[0]) * c + expo[1], d, color, depth)
    with torch.no_grad():
        front = normal_mask(normal_r, rays)
        m_c, m_o = front & (opacity_r > color_opacity_threshold), front & (opacity_r > opacity_threshold)
    if depth_weights is not None:
        l_d = l_d * depth_weights
    loss = (torch.where(m_c, l_i, torch.zeros_like(l_i)) + depth_weight * torch.where(m_o, l_d, torch.zeros_like(l_d))).mean()
    g_color, g_depth, g_expo = torch.autograd.grad(loss, [c, d, expo])
    return float(loss.detach()), g_color, g_depth, g_expo.detach().cpu().numpy().astype(np.float64)


_NO_WEIGHTS = torch.empty(0)  # the kernel's "every depth weight 1"

DEPTH_WEIGHT_MAX = 4.0  # a near pixel's depth weight at most (exponent 2: a pixel at half the frame's median depth)


def depth_noise_weights(depth: torch.Tensor, reference: float, exponent: int) -> torch.Tensor | None:
    """Per-pixel weights (reference / D)^exponent of the tracking loss's depth term, at most ``DEPTH_WEIGHT_MAX``, 0
    where D has no depth: an L1 residual over its noise's scale, for a sensor whose depth noise grows as D^exponent
    (a Kinect's σ(z) ∝ z², converters/kinect_noise.py). ``reference`` is the frame's median depth, so a pixel there
    weighs 1. Divisions and products only (no pow, whose bits differ between CPUs). None for exponent 0 (off)."""
    if exponent == 0:
        return None
    ratio = torch.where(depth > 0, reference / depth.clamp_min(1e-6), torch.zeros_like(depth))
    w = ratio
    for _ in range(exponent - 1):
        w = w * ratio
    return w.clamp_max(DEPTH_WEIGHT_MAX)


def masked_depth_error(depth_r, depth, opacity, normal, rays, opacity_threshold: float) -> float:
    """e_t: mean over all pixels of M_n·M_o·|D_r − D| (valid measured depth only)."""
    m = tracking_mask(opacity, normal, rays, opacity_threshold) & (depth > 0)
    return float(torch.where(m, (depth_r - depth).abs(), torch.zeros_like(depth)).mean())


@functools.lru_cache(maxsize=8)  # the same window for every call: nobody writes to it
def _gaussian_1d(size: int = 11, sigma: float = 1.5, device=None, dtype=torch.float32) -> torch.Tensor:
    x = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2
    g = torch.exp(-(x * x) / (2 * sigma * sigma))
    return g / g.sum()


SSIM_C1, SSIM_C2 = 0.01**2, 0.03**2


def _kernel():
    from slam.render import build

    return build.get()


def ssim(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Mean SSIM of two (H,W,3) images in [0,1] (11×11 Gaussian window, σ = 1.5, zero padding).

    The window is separable: one batched pair of 1-D convolutions filters all five moments. The reference
    of the compiled kernel's ``ssim`` (which ``mapping_loss`` calls there).
    """
    x = a.permute(2, 0, 1).unsqueeze(0)
    y = b.permute(2, 0, 1).unsqueeze(0)
    g = _gaussian_1d(device=a.device, dtype=a.dtype)
    pad = len(g) // 2
    stack = torch.cat([x, y, x * x, y * y, x * y], dim=1)  # (1,15,H,W)
    c = stack.shape[1]
    f = F.conv2d(stack, g.view(1, 1, -1, 1).expand(c, 1, -1, 1), padding=(pad, 0), groups=c)
    f = F.conv2d(f, g.view(1, 1, 1, -1).expand(c, 1, 1, -1), padding=(0, pad), groups=c)
    mu_x, mu_y, exx, eyy, exy = f.split(3, dim=1)
    sxx, syy, sxy = exx - mu_x * mu_x, eyy - mu_y * mu_y, exy - mu_x * mu_y
    c1, c2 = SSIM_C1, SSIM_C2
    s = ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x * mu_x + mu_y * mu_y + c1) * (sxx + syy + c2))
    return s.mean()


def depth_to_normals(depth: torch.Tensor, K: Intrinsics) -> tuple[torch.Tensor, torch.Tensor]:
    """N_D from a depth image: cross product of central differences of the back-projected points,
    oriented toward the camera; returns (normals (H,W,3), defined mask (H,W))."""
    h, w = depth.shape
    v, u = torch.meshgrid(
        torch.arange(h, dtype=depth.dtype, device=depth.device),
        torch.arange(w, dtype=depth.dtype, device=depth.device),
        indexing="ij",
    )
    P = torch.stack([(u - K.cx) / K.fx * depth, (v - K.cy) / K.fy * depth, depth], dim=-1)
    dx = P[1:-1, 2:] - P[1:-1, :-2]
    dy = P[2:, 1:-1] - P[:-2, 1:-1]
    n = torch.cross(dx, dy, dim=-1)
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    n = torch.where((n * P[1:-1, 1:-1]).sum(-1, keepdim=True) > 0, -n, n)
    valid = depth > 0
    ok = valid[1:-1, 1:-1] & valid[1:-1, 2:] & valid[1:-1, :-2] & valid[2:, 1:-1] & valid[:-2, 1:-1]
    normals = F.pad(n.permute(2, 0, 1), (1, 1, 1, 1)).permute(1, 2, 0)
    mask = F.pad(ok, (1, 1, 1, 1))
    return normals, mask


def mapping_loss(
    color_r: torch.Tensor,
    depth_r: torch.Tensor,
    normal_r: torch.Tensor,
    opacity_r: torch.Tensor,
    color: torch.Tensor,
    depth: torch.Tensor,
    K: Intrinsics,
    ssim_weight: float,
    depth_weight: float,
    normal_weight: float,
) -> torch.Tensor:
    """L_m = (1−w)·L1 + w·(1−SSIM) + w_d·L_D + w_n·L_n, each a mean over the image. Float32 CPU images
    whose targets need no gradient go through the compiled kernel (value and gradients in one call); the
    torch code below is its reference."""
    if (depth_r.device.type == "cpu" and color_r.dtype == depth_r.dtype == normal_r.dtype == torch.float32
            and not (color.requires_grad or depth.requires_grad) and _kernel() is not None):
        return _CompiledMappingLoss.apply(color_r, depth_r, normal_r, opacity_r.detach(), color, depth, K,
                                          (ssim_weight, depth_weight, normal_weight))
    l_c = (1 - ssim_weight) * (color_r - color).abs().mean() + ssim_weight * (1 - ssim(color_r, color))
    has_depth = (depth > 0) & (opacity_r.detach() > 1e-3)
    l_d = torch.where(has_depth, (depth_r - depth).abs(), torch.zeros_like(depth)).mean()
    return l_c + depth_weight * l_d + normal_weight * normal_loss(depth_r, normal_r, has_depth, K)


class _CompiledMappingLoss(torch.autograd.Function):
    """L_m and its gradients in the rendered colour, depth and normal from the compiled kernel, in one call."""

    @staticmethod
    def forward(ctx, color_r, depth_r, normal_r, opacity_r, color, depth, K, weights):
        want = any(ctx.needs_input_grad[:3])
        value, g_color, g_depth, g_normal = _kernel().mapping_loss(
            color_r.detach(), depth_r.detach(), normal_r.detach(), opacity_r, color, depth,
            _gaussian_1d(dtype=color_r.dtype), SSIM_C1, SSIM_C2, K.fx, K.fy, K.cx, K.cy, *weights, want)
        ctx.save_for_backward(g_color, g_depth, g_normal)
        return value

    @staticmethod
    def backward(ctx, g):
        g_color, g_depth, g_normal = ctx.saved_tensors
        return g * g_color, g * g_depth, g * g_normal, None, None, None, None, None


def normal_loss(depth_r: torch.Tensor, normal_r: torch.Tensor, has_depth: torch.Tensor, K: Intrinsics) -> torch.Tensor:
    """L_n = mean_p ok·(1 − N_D·N̂_r): the rendered normal against the normal of the rendered depth
    (``ok``: N_D is defined and ``has_depth``). The reference of the compiled kernel's ``normal_loss``
    (which ``mapping_loss`` calls there)."""
    n_d, ok = depth_to_normals(depth_r, K)
    ok = ok & has_depth
    n_r = normal_r / normal_r.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return torch.where(ok, 1 - (n_d * n_r).sum(-1), torch.zeros_like(depth_r)).mean()
