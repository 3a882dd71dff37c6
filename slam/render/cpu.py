"""The compiled CPU renderer behind an autograd.Function: the kernel's hand-written backward gives
the gradients of every splat parameter and of the world-to-camera matrix (hence of τ); and the
same forward and pose-only backward called directly (``PoseRaster``) for the tracker's loop."""
from __future__ import annotations

import numpy as np
import torch

from . import build
from .reference import ALPHA_MAX, ALPHA_MIN, FILTER_INV_SQUARE, NEAR, T_MIN
from .types import Camera, RenderOutput, Splats

_CONSTANTS = (NEAR, ALPHA_MAX, ALPHA_MIN, T_MIN, FILTER_INV_SQUARE)


def available() -> bool:
    """Whether the compiled kernel could be built (builds it on first call)."""
    return build.get() is not None


class _Rasterize(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, scales, colors, opacities, viewmat, camera_args):
        ext = build.get()
        outs = ext.forward(means.detach(), quats.detach(), scales.detach(), colors.detach(), opacities.detach(),
                           viewmat.detach(), *camera_args, *_CONSTANTS, means.new_empty(0, dtype=torch.float64), -1)
        color, depth, normal, opacity, contribution, visible, *state = outs
        ctx.camera_args = camera_args
        ctx.save_for_backward(means.detach(), quats.detach(), scales.detach(), viewmat.detach(), opacity, depth, *state)
        ctx.mark_non_differentiable(contribution, visible)
        ctx.set_materialize_grads(False)
        return color, depth, normal, opacity, contribution, visible

    @staticmethod
    def backward(ctx, g_color, g_depth, g_normal, g_opacity, _g_contribution, _g_visible):
        means, quats, scales, viewmat, opacity, depth, *state = ctx.saved_tensors
        need = ctx.needs_input_grad
        empty = means.new_empty(0)
        grads = [empty if g is None else g for g in (g_color, g_depth, g_normal, g_opacity)]
        gm, gq, gs, gc, go, gv = build.get().backward(
            means, quats, scales, viewmat, *ctx.camera_args, *_CONSTANTS, *state, opacity, depth, *grads,
            any(need[:5]), need[5], empty.double(), -1)
        return (gm if need[0] else None, gq if need[1] else None, gs if need[2] else None,
                gc if need[3] else None, go if need[4] else None, gv if need[5] else None, None)


def render_cpu(splats: Splats, camera: Camera, world_to_camera: torch.Tensor) -> RenderOutput:
    """Render float32 CPU splats with the compiled kernel."""
    if splats.means.device.type != "cpu" or splats.means.dtype != torch.float32:
        raise ValueError(f"the cpu render backend takes float32 CPU tensors, got {splats.means.dtype} "
                         f"on {splats.means.device}")
    if build.get() is None:
        raise RuntimeError("the compiled CPU renderer could not be built; use backend='reference'")
    args = (float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy), int(camera.width), int(camera.height))
    color, depth, normal, opacity, contribution, visible = _Rasterize.apply(
        splats.means, splats.quats, splats.scales, splats.colors, splats.opacities,
        world_to_camera.to(torch.float32), args)
    return RenderOutput(color=color, depth=depth, normal=normal, opacity=opacity, contribution=contribution,
                        visible=visible)


class PoseRaster:
    """Renders fixed float32 CPU splats at changing poses and gives ∂L/∂T_cw of the last render from the
    loss's colour and depth gradients: the kernel's forward and pose-only backward without autograd's
    Function, graph and leaf tensors (a tracking step's overhead). The same calls as ``render_cpu`` and
    ``backward()`` with only the pose asking for a gradient, so the same bits. What does not depend on the
    pose (each splat's rotation and support log, the kernel's ``prepare``) is derived once per α threshold."""

    def __init__(self, splats: Splats):
        if build.get() is None:
            raise RuntimeError("the compiled CPU renderer could not be built; use backend='reference'")
        self._tensors = [t.detach().contiguous() for t in (splats.means, splats.quats, splats.scales, splats.colors,
                                                         splats.opacities)]
        self._saved = None
        self._prepared: dict[float, torch.Tensor] = {}

    def _prepare(self, alpha_min: float) -> torch.Tensor:
        if alpha_min not in self._prepared:
            self._prepared[alpha_min] = build.get().prepare(self._tensors[1], self._tensors[4], alpha_min)
        return self._prepared[alpha_min]

    def render(self, camera: Camera, world_to_camera: np.ndarray, alpha_min: float = ALPHA_MIN,
               sparse: int = -1) -> RenderOutput:
        """Render at ``world_to_camera`` ((4,4) float64 array, taken to float32 as render_cpu does);
        ``alpha_min`` above the renderer's 1/255 drops the fainter splat-pixel pairs (smaller boxes: cheaper,
        coarser); ``sparse`` 0 or 1 renders one colour of a checkerboard of 8×2-pixel blocks (half the raster
        work), the other pixels coming out empty (opacity 0, no contribution, no gradient); -1 every pixel."""
        means, quats, scales, colors, opacities = self._tensors
        args = (float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy), int(camera.width),
                int(camera.height))
        view = torch.from_numpy(np.ascontiguousarray(world_to_camera, dtype=np.float32))
        constants = (NEAR, ALPHA_MAX, float(alpha_min), T_MIN, FILTER_INV_SQUARE)
        prepared = self._prepare(float(alpha_min))
        color, depth, normal, opacity, contribution, visible, *state = build.get().forward(
            means, quats, scales, colors, opacities, view, *args, *constants, prepared, int(sparse))
        self._saved = (view, args + constants, opacity, depth, state, prepared, int(sparse))
        return RenderOutput(color=color, depth=depth, normal=normal, opacity=opacity, contribution=contribution,
                            visible=visible)

    def pose_gradient(self, g_color: torch.Tensor, g_depth: torch.Tensor) -> np.ndarray:
        """∂L/∂T_cw (4,4 float64) of the last render, given ∂L/∂colour and ∂L/∂depth."""
        view, args, opacity, depth, state, prepared, sparse = self._saved
        means, quats, scales = self._tensors[:3]
        empty = means.new_empty(0)
        *_, g_view = build.get().backward(means, quats, scales, view, *args, *state, opacity, depth,
                                          g_color, g_depth, empty, empty, False, True, prepared, sparse)
        return g_view.double().numpy()

    def subset(self, index: torch.Tensor) -> "PoseRaster":
        """The raster of the splats at ``index`` (int64, ascending)."""
        return PoseRaster(Splats(*(t.index_select(0, index) for t in self._tensors)))

    def cull(self, camera: Camera, world_to_camera: np.ndarray, margin: float) -> tuple[torch.Tensor, float]:
        """Indices (ascending) of the splats whose α-support meets the image grown by ``margin`` pixels on
        every side, and the smallest camera depth among them: a subset that renders the same bits at every
        pose where no splat outside it becomes visible."""
        means, quats, scales, _, opacities = self._tensors
        view = torch.from_numpy(np.ascontiguousarray(world_to_camera, dtype=np.float32))
        idx, zmin = build.get().cull(means, quats, scales, opacities, view, float(camera.fx), float(camera.fy),
                                     float(camera.cx), float(camera.cy), int(camera.width), int(camera.height),
                                     NEAR, ALPHA_MIN, float(margin))
        return idx, float(zmin)
