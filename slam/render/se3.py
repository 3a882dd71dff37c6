"""SE(3) exponential for the pose perturbation T_cw ← Exp(τ)·T_cw, τ = (ρ, φ): translation first."""
from __future__ import annotations

import math

import numpy as np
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


# θ² below this: Taylor series of a, b, c to double precision (6 terms: the next is < 3e-18), so a
# tracker's small steps need no sin/cos; above it the closed forms
_SERIES_MAX_T2 = 1e-2


def _series(t2: float, first: int) -> float:
    """Σ_k (−t2)^k / (2k + first)! for k < 6, summed from the smallest term (Horner form)."""
    acc = 0.0
    for k in range(5, -1, -1):
        acc = acc * -t2 + 1.0 / math.factorial(2 * k + first)
    return acc


def se3_exp_np(tau: np.ndarray) -> np.ndarray:
    """``se3_exp`` of a float64 twist (6,) in Python float arithmetic, for the tracker's loop: (4,4)
    float64; only +, −, ×, / (and sqrt, sin, cos for θ ≥ 0.1), so the same bits on every CPU."""
    r0, r1, r2, p0, p1, p2 = (float(x) for x in tau)
    t2 = p0 * p0 + p1 * p1 + p2 * p2
    if t2 < _SERIES_MAX_T2:
        a, b, c = _series(t2, 1), _series(t2, 2), _series(t2, 3)
    else:
        th = math.sqrt(t2)
        a, b, c = math.sin(th) / th, (1 - math.cos(th)) / t2, (th - math.sin(th)) / (t2 * th)
    K = ((0.0, -p2, p1), (p2, 0.0, -p0), (-p1, p0, 0.0))
    K2 = tuple(tuple(K[i][0] * K[0][j] + K[i][1] * K[1][j] + K[i][2] * K[2][j] for j in range(3)) for i in range(3))
    rho = (r0, r1, r2)
    out = np.eye(4)
    for i in range(3):
        for j in range(3):
            eye = 1.0 if i == j else 0.0
            out[i, j] = eye + a * K[i][j] + b * K2[i][j]
        V = [(1.0 if i == j else 0.0) + b * K[i][j] + c * K2[i][j] for j in range(3)]
        out[i, 3] = V[0] * rho[0] + V[1] * rho[1] + V[2] * rho[2]
    return out


def matmul4(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """A·B of (4,4) float64 matrices summed left to right in Python floats (no BLAS kernel choice)."""
    a, b = A.tolist(), B.tolist()
    return np.array([[a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j] + a[i][3] * b[3][j]
                      for j in range(4)] for i in range(4)])
