"""The compiled CPU renderer behind an autograd.Function: the kernel's hand-written backward gives
the gradients of every splat parameter and of the world-to-camera matrix (hence of τ)."""
from __future__ import annotations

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
                           viewmat.detach(), *camera_args, *_CONSTANTS)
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
            any(need[:5]), need[5])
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
