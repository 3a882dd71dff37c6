"""SE(3) exponential for the pose perturbation T_cw ← Exp(τ)·T_cw, τ = (ρ, φ): translation first."""
from __future__ import annotations

import torch


def se3_exp(tau: torch.Tensor) -> torch.Tensor:
    """Exp of a twist (6,) → (4,4), differentiable everywhere (matrix exponential of the twist matrix)."""
    if tuple(tau.shape) != (6,):
        raise ValueError(f"tau must have shape (6,), got {tuple(tau.shape)}")
    rho, phi = tau[:3], tau[3:]
    z = torch.zeros((), dtype=tau.dtype, device=tau.device)
    hat = torch.stack([
        torch.stack([z, -phi[2], phi[1], rho[0]]),
        torch.stack([phi[2], z, -phi[0], rho[1]]),
        torch.stack([-phi[1], phi[0], z, rho[2]]),
        torch.stack([z, z, z, z]),
    ])
    return torch.linalg.matrix_exp(hat)
