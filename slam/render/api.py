"""render(): one entry point in front of the reference and the compiled CPU kernel."""
from __future__ import annotations

import torch

from .reference import render_reference
from .se3 import se3_exp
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
        T_cw = se3_exp(tau.to(dtype=dtype, device=device)) @ T_cw
    if backend == "reference":
        return render_reference(splats, camera, T_cw)
    from . import cpu

    if backend == "cpu":
        return cpu.render_cpu(splats, camera, T_cw)
    if device.type == "cpu" and dtype == torch.float32 and cpu.available():
        return cpu.render_cpu(splats, camera, T_cw)
    return render_reference(splats, camera, T_cw)
