"""render(): one entry point in front of the reference and the compiled CPU kernel."""
from __future__ import annotations

import math

import numpy as np
import torch

from .reference import render_reference
from .se3 import perturb_pose
from .types import Camera, RenderOutput, Splats

BACKENDS = ("auto", "reference", "cpu")


def render(splats: Splats, camera: Camera, tau: torch.Tensor | None = None, backend: str = "auto") -> RenderOutput:
    """Render colour, depth, normal, opacity and per-splat contribution of ``splats`` seen by ``camera``.

    tau (6,) perturbs the pose, T_cw ← Exp(τ)·T_cw (ρ translation first, then φ rotation), so that
    tracking can optimise τ directly. backend "auto" uses the compiled kernel for float32 CPU tensors
    when it could be built, and the PyTorch reference otherwise (CUDA tensors, float64).
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown render backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    splats.validate()
    camera.validate()
    dtype, device = splats.means.dtype, splats.means.device
    T_cw = camera.world_to_camera.to(dtype=dtype, device=device)
    if tau is not None:
        T_cw = perturb_pose(tau, T_cw)
    if backend == "reference":
        return render_reference(splats, camera, T_cw)
    from . import cpu

    if backend == "cpu":
        return cpu.render_cpu(splats, camera, T_cw)
    if device.type == "cpu" and dtype == torch.float32 and cpu.available():
        return cpu.render_cpu(splats, camera, T_cw)
    return render_reference(splats, camera, T_cw)


class AutogradPoseRaster:
    """``PoseRaster``'s interface over render() and autograd, for the backends and tensors the compiled
    kernel does not take (the reference, CUDA, float64): no culling (its subset is every splat)."""

    def __init__(self, splats: Splats, backend: str):
        self._splats, self._backend = splats, backend
        self._last = None

    def render(self, camera: Camera, world_to_camera: np.ndarray, alpha_min: float | None = None,
               sparse: int = -1) -> RenderOutput:
        """render() at ``world_to_camera``; ``alpha_min`` is the compiled kernel's alone and ignored here;
        ``sparse`` empties the other colour of the block checkerboard as the kernel does (the images and
        gradients the tracker sees; every pixel is still rendered, and counted in the contributions)."""
        s = self._splats
        view = torch.as_tensor(world_to_camera, dtype=s.means.dtype, device=s.means.device).requires_grad_(True)
        cam = Camera(camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height, view)
        out = render(s, cam, backend=self._backend)
        if sparse >= 0:
            keep = checkerboard(camera.height, camera.width, sparse, out.depth.device).to(out.depth.dtype)
            out = RenderOutput(color=out.color * keep[..., None], depth=out.depth * keep, normal=out.normal * keep[..., None],
                               opacity=out.opacity * keep, contribution=out.contribution, visible=out.visible)
        self._last = (view, out)
        return out

    def pose_gradient(self, g_color: torch.Tensor, g_depth: torch.Tensor) -> np.ndarray:
        view, out = self._last
        torch.autograd.backward([out.color, out.depth], [g_color, g_depth])
        return view.grad.double().cpu().numpy()

    def cull(self, camera: Camera, world_to_camera: np.ndarray, margin: float):
        return None, math.inf


def checkerboard(height: int, width: int, colour: int, device=None) -> torch.Tensor:
    """(H, W) bool: the pixels of the 8×2-pixel blocks (x // 8 + y // 2) % 2 == ``colour`` (the
    compiled kernel's ``sparse`` render)."""
    y = torch.arange(height, device=device)[:, None] // 2
    x = torch.arange(width, device=device)[None, :] // 8
    return (x + y) % 2 == colour


def pose_raster(splats: Splats, backend: str = "auto"):
    """What the tracker renders with: the compiled kernel called directly (``cpu.PoseRaster``) where
    render() would use it, else ``AutogradPoseRaster``."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown render backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    splats.validate()
    from . import cpu

    kernel_takes = splats.means.device.type == "cpu" and splats.means.dtype == torch.float32
    if backend == "cpu" or (backend == "auto" and kernel_takes and cpu.available()):
        if not kernel_takes:
            raise ValueError(f"the cpu render backend takes float32 CPU tensors, got {splats.means.dtype} "
                             f"on {splats.means.device}")
        return cpu.PoseRaster(splats)
    return AutogradPoseRaster(splats, backend)
