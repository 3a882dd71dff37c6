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


def _coefficients(t2: float) -> tuple[float, float, float]:
    """a = sin θ/θ, b = (1 − cos θ)/θ², c = (θ − sin θ)/θ³ of θ² = t2 (series below _SERIES_MAX_T2)."""
    if t2 < _SERIES_MAX_T2:
        return _series(t2, 1), _series(t2, 2), _series(t2, 3)
    th = math.sqrt(t2)
    return math.sin(th) / th, (1 - math.cos(th)) / t2, (th - math.sin(th)) / (t2 * th)


def _mat3(A, B) -> list[list[float]]:
    """A·B of 3×3 nested sequences, each entry summed left to right."""
    return [[A[i][0] * B[0][j] + A[i][1] * B[1][j] + A[i][2] * B[2][j] for j in range(3)] for i in range(3)]


def _hat3(v) -> list[list[float]]:
    return [[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]]


def se3_exp_np(tau: np.ndarray) -> np.ndarray:
    """``se3_exp`` of a float64 twist (6,) in Python float arithmetic, for the tracker's loop: (4,4)
    float64; only +, −, ×, / (and sqrt, sin, cos for θ ≥ 0.1), so the same bits on every CPU."""
    r0, r1, r2, p0, p1, p2 = (float(x) for x in tau)
    t2 = p0 * p0 + p1 * p1 + p2 * p2
    a, b, c = _coefficients(t2)
    K = _hat3((p0, p1, p2))
    K2 = _mat3(K, K)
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


def _series_slope(t2: float, first: int) -> float:
    """d/dt2 of ``_series(t2, first)``: Σ_k k·(−1)^k·t2^(k−1) / (2k + first)! for 1 ≤ k < 6."""
    acc = 0.0
    for k in range(5, 0, -1):
        acc = acc * t2 + (-1) ** k * k / math.factorial(2 * k + first)
    return acc


def _slopes(t2: float) -> tuple[float, float, float]:
    """d/dθ² of ``_coefficients``' a, b, c (series below _SERIES_MAX_T2)."""
    if t2 < _SERIES_MAX_T2:
        return _series_slope(t2, 1), _series_slope(t2, 2), _series_slope(t2, 3)
    th = math.sqrt(t2)
    s, c = math.sin(th), math.cos(th)
    return ((th * c - s) / (2 * t2 * th), (th * s - 2 * (1 - c)) / (2 * t2 * t2),
            (3 * s - 2 * th - th * c) / (2 * t2 * t2 * th))


def se3_exp_grad_np(tau: np.ndarray, g_exp: np.ndarray) -> np.ndarray:
    """∂L/∂τ (6,) float64 given ∂L/∂Exp(τ) (4,4), in Python float arithmetic like ``se3_exp_np``:
    R = I + aK + bK², t = (I + bK + cK²)ρ differentiated through K = φ^ and a, b, c(θ²)."""
    r = [float(x) for x in tau[:3]]
    phi = [float(x) for x in tau[3:]]
    G = g_exp.tolist()
    t2 = phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2]
    (a, b, c), (a1, b1, c1) = _coefficients(t2), _slopes(t2)
    K = _hat3(phi)
    K2 = _mat3(K, K)
    eye = [[1.0 if i == j else 0.0 for j in range(3)] for i in range(3)]
    V = [[eye[i][j] + b * K[i][j] + c * K2[i][j] for j in range(3)] for i in range(3)]
    out = [sum(G[i][3] * V[i][j] for i in range(3)) for j in range(3)]  # ∂t/∂ρ = V
    for k in range(3):
        E = _hat3([1.0 if m == k else 0.0 for m in range(3)])
        EK, KE = _mat3(E, K), _mat3(K, E)
        d = 2.0 * phi[k]
        dR = [[d * a1 * K[i][j] + a * E[i][j] + d * b1 * K2[i][j] + b * (EK[i][j] + KE[i][j]) for j in range(3)]
              for i in range(3)]
        dV = [[d * b1 * K[i][j] + b * E[i][j] + d * c1 * K2[i][j] + c * (EK[i][j] + KE[i][j]) for j in range(3)]
              for i in range(3)]
        dt = [dV[i][0] * r[0] + dV[i][1] * r[1] + dV[i][2] * r[2] for i in range(3)]
        out.append(sum(G[i][j] * dR[i][j] for i in range(3) for j in range(3)) + sum(G[i][3] * dt[i] for i in range(3)))
    return np.array(out)


class _PerturbedPose(torch.autograd.Function):
    """Exp(τ)·T in float64 Python arithmetic with its closed-form gradients: one autograd node where
    ``se3_exp(τ) @ T`` builds ~40 (0.12 against 0.51 ms a forward and backward)."""

    @staticmethod
    def forward(ctx, tau, T):
        t, M = tau.detach().double().cpu().numpy(), T.detach().double().cpu().numpy()
        E = se3_exp_np(t)
        ctx.numpy = (t, M, E)
        ctx.places = ((tau.dtype, tau.device), (T.dtype, T.device))
        return torch.from_numpy(matmul4(E, M)).to(dtype=T.dtype, device=T.device)

    @staticmethod
    def backward(ctx, g):
        t, M, E = ctx.numpy
        (tau_dtype, tau_device), (T_dtype, T_device) = ctx.places
        G = g.detach().double().cpu().numpy()
        g_tau = g_T = None
        if ctx.needs_input_grad[0]:  # L = <G, E·M>: ∂L/∂E = G·Mᵀ
            g_tau = torch.from_numpy(se3_exp_grad_np(t, matmul4(G, M.T))).to(dtype=tau_dtype, device=tau_device)
        if ctx.needs_input_grad[1]:
            g_T = torch.from_numpy(matmul4(E.T, G)).to(dtype=T_dtype, device=T_device)
        return g_tau, g_T


def perturb_pose(tau: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """Exp(τ)·T (4,4) in T's dtype and device, differentiable in τ (6,) and T: ``se3_exp(tau) @ T``
    evaluated in float64 and rounded once."""
    if tuple(tau.shape) != (6,):
        raise ValueError(f"tau must have shape (6,), got {tuple(tau.shape)}")
    return _PerturbedPose.apply(tau, T)
