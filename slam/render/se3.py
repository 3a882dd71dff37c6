"""SE(3) exponential for the pose perturbation T_cw ← Exp(τ)·T_cw, τ = (ρ, φ): translation first."""
from __future__ import annotations

import torch


def _hat(v: torch.Tensor) -> torch.Tensor:
    z = torch.zeros((), dtype=v.dtype, device=v.device)
    return torch.stack([torch.stack([z, -v[2], v[1]]), torch.stack([v[2], z, -v[0]]), torch.stack([-v[1], v[0], z])])


def se3_exp(tau: torch.Tensor) -> torch.Tensor:
    """Exp of a twist (6,) → (4,4), differentiable everywhere (Taylor series near φ = 0).

    R = I + a·φ^ + b·φ^², V = I + b·φ^ + c·φ^², t = V·ρ, with a = sin θ/θ, b = (1 − cos θ)/θ²,
    c = (θ − sin θ)/θ³, θ = |φ|.
    """
    if tuple(tau.shape) != (6,):
        raise ValueError(f"tau must have shape (6,), got {tuple(tau.shape)}")
    rho, phi = tau[:3], tau[3:]
    t2 = (phi * phi).sum()
    small = t2 < 1e-6
    t2s = torch.where(small, torch.ones_like(t2), t2)
    th = torch.sqrt(t2s)
    a = torch.where(small, 1 - t2 / 6 + t2 * t2 / 120, torch.sin(th) / th)
    b = torch.where(small, 0.5 - t2 / 24 + t2 * t2 / 720, (1 - torch.cos(th)) / t2s)
    c = torch.where(small, 1.0 / 6 - t2 / 120 + t2 * t2 / 5040, (th - torch.sin(th)) / (t2s * th))
    K = _hat(phi)
    K2 = K @ K
    eye = torch.eye(3, dtype=tau.dtype, device=tau.device)
    R = eye + a * K + b * K2
    t = (eye + b * K + c * K2) @ rho
    bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=tau.dtype, device=tau.device)
    return torch.cat([torch.cat([R, t[:, None]], 1), bottom], 0)
