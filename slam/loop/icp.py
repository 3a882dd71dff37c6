"""Dense refinement of a relocalized loop pose: projective point-to-plane ICP between the two depth images.

Relocalization (``slam.loop.relocalize``) fixes the pose from a few hundred ORB keypoints, each
localised to about a pixel, so its pose is off by a few millimetres to a centimetre. That is more
than a short sequence drifts: a loop edge that far off bends a good trajectory. The two depth
images overlap over most of their pixels (the overlap check requires half), and aligning their
surfaces pins the pose down much further. Point-to-plane (Chen and Medioni) with projective data
association, as in KinectFusion: the current frame's points, moved by the pose, are projected into
the candidate image and paired with the candidate's point and normal at that pixel; pairs further
apart than ``max_distance`` (shrinking round by round) or with normals that disagree are dropped;
Gauss-Newton on a left perturbation with Huber weights over the depth noise's variance (σ ∝ z²).
Both depth images are bilateral-filtered first (normals of a noisy sensor's raw depth point
anywhere). Measured on a synthetic revisit at 160×120: noise-free, poses 3–9 mm off come to under
0.2 mm; with the Kinect model most come to the ICP optimum 2.2 mm / 0.03° from the truth (without
the z weighting: 0.1° off). numpy only, in a fixed order: the same
bits on every run.

With a Kinect's noise the surfaces pin the pose down along most directions but not along all: a
room seen from a revisit often leaves one direction (a translation across the view's dominant
planes) that the surfaces barely constrain, and there the noise moves ICP's optimum by 1–2 cm
while its other directions stay within a millimetre. The keypoints constrain that direction
independently. So when the relocalized pose's covariance is given, the result is the two
estimates combined by their information (the linear-Gaussian MAP estimate): the surfaces decide
where they are certain, the keypoints where the surfaces are not. ICP's covariance is its
Gauss-Newton estimate, s²·H⁻¹, times the number of pairs that share one bilateral-filter window
(25 at 160×120, where every pixel is a pair; 6.25 at 320×240), times ``variance_scale``: the
filter averages 5×5 pixels, so those pairs carry one noise sample, and their own estimate is far
too confident (on the accuracy benchmark's Kinect tour at 160×120 its errors along the weak
direction measured 6–30 of its σ). Noise-free, ICP's residuals are tiny and its estimate wins
everywhere.
"""
from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from slam.render.se3 import se3_exp_np
from slam.splat_init import FILTER_SIZE, bilateral_filter
from slam.types import Intrinsics


@dataclass(frozen=True)
class IcpParams:
    iterations: int = 40
    source_width: int = 160  # the current image's pixels are taken every width/source_width on each axis
    max_distance: float = 0.05  # metres: pairs further apart than this are dropped, first round ...
    final_distance: float = 0.01  # ... shrinking geometrically to this by the last round
    max_normal_angle_deg: float = 30.0
    huber: float = 0.005  # metres of point-to-plane distance
    depth_edge: float = 0.05  # a pixel whose 4-neighbours' depths differ by more than this share has no normal
    smooth_sigma: float = 0.02  # metres: the bilateral filter's depth scale (a sensor's noise; 0: no smoothing)
    min_pairs: int = 500
    variance_scale: float = 1.0  # ICP's covariance over its Gauss-Newton estimate per pair of a filter window (docstring)


@dataclass
class IcpResult:
    T: np.ndarray  # (4,4) refined T_candidate_current
    pairs: int  # pairs of the last round
    rms: float  # metres, point-to-plane RMS of the last round's pairs
    converged: bool  # enough pairs in every round
    covariance: np.ndarray | None = None  # 6x6 of T, left perturbation (ρ, φ); None unless converged


def _points(depth: np.ndarray, K: Intrinsics) -> np.ndarray:
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    z = depth.astype(np.float64)
    return np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], axis=-1)


def _normals(P: np.ndarray, depth: np.ndarray, edge: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (H,W,3) from the cross product of the central differences, facing the camera, and
    where they are valid (all four neighbours with depth, none across a depth edge)."""
    z = depth.astype(np.float64)
    n = np.zeros_like(P)
    valid = np.zeros(z.shape, bool)
    dx = P[1:-1, 2:] - P[1:-1, :-2]
    dy = P[2:, 1:-1] - P[:-2, 1:-1]
    c = np.cross(dx, dy)
    norm = np.linalg.norm(c, axis=-1)
    zc = z[1:-1, 1:-1]
    neigh = np.stack([z[1:-1, 2:], z[1:-1, :-2], z[2:, 1:-1], z[:-2, 1:-1]])
    ok = (zc > 0) & (neigh > 0).all(axis=0) & (np.abs(neigh - zc).max(axis=0) <= edge * zc) & (norm > 0)
    c = c / np.where(norm > 0, norm, 1.0)[..., None]
    facing = np.where((c * P[1:-1, 1:-1]).sum(-1) > 0, -1.0, 1.0)  # toward the camera at the origin
    n[1:-1, 1:-1] = c * facing[..., None]
    valid[1:-1, 1:-1] = ok
    return n, valid


def refine_icp(current_depth: np.ndarray, candidate_depth: np.ndarray, K: Intrinsics, T_candidate_current: np.ndarray,
               params: IcpParams = IcpParams(), covariance: np.ndarray | None = None) -> IcpResult:
    """``T_candidate_current`` (current camera -> candidate camera) refined by aligning the current depth
    image's surface to the candidate's (both float32 metres, 0 invalid, intrinsics ``K``).

    ``covariance``: that pose's 6x6 covariance (left perturbation, (ρ, φ)); when given, a converged
    result is ICP's pose and the given one combined by their information (module docstring).
    """
    s = max(1, round(current_depth.shape[1] / params.source_width))
    current_depth = bilateral_filter(current_depth, current_depth > 0, params.smooth_sigma)
    candidate_depth = bilateral_filter(candidate_depth, candidate_depth > 0, params.smooth_sigma)
    Pc = _points(current_depth, K)
    Nc, valid_c = _normals(Pc, current_depth, params.depth_edge)
    keep_src = valid_c[::s, ::s].reshape(-1)
    src = Pc[::s, ::s].reshape(-1, 3)[keep_src]
    src_n = Nc[::s, ::s].reshape(-1, 3)[keep_src]
    P = _points(candidate_depth, K)
    N, valid = _normals(P, candidate_depth, params.depth_edge)
    h, w = candidate_depth.shape
    cos_max = np.cos(np.radians(params.max_normal_angle_deg))
    T = np.asarray(T_candidate_current, np.float64).copy()
    pairs, rms, converged, H = 0, float("nan"), True, None
    rounds = max(params.iterations, 1)
    for i in range(rounds):
        dist = params.max_distance * (params.final_distance / params.max_distance) ** (i / max(rounds - 1, 1))
        Y = src @ T[:3, :3].T + T[:3, 3]
        z = Y[:, 2]
        front = z > 1e-6
        u = np.rint(K.fx * Y[:, 0] / np.where(front, z, 1.0) + K.cx).astype(np.int64)
        v = np.rint(K.fy * Y[:, 1] / np.where(front, z, 1.0) + K.cy).astype(np.int64)
        inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        idx = np.flatnonzero(inside)
        uu, vv = u[idx], v[idx]
        keep = valid[vv, uu]
        idx, uu, vv = idx[keep], uu[keep], vv[keep]
        y, p, n = Y[idx], P[vv, uu], N[vv, uu]
        r = ((y - p) * n).sum(-1)
        agree = ((src_n[idx] @ T[:3, :3].T) * n).sum(-1) > cos_max
        close = (np.linalg.norm(y - p, axis=1) < dist) & agree
        y, n, r = y[close], n[close], r[close]
        pairs = len(r)
        if pairs < params.min_pairs:
            converged = False
            break
        # Huber, over the depth noise's variance: a Kinect-class sensor's sigma grows with z^2
        wgt = params.huber / np.maximum(np.abs(r), params.huber) / (y[:, 2] * y[:, 2]) ** 2
        J = np.concatenate([n, np.cross(y, n)], axis=1)
        H = J.T @ (J * wgt[:, None])
        g = J.T @ (wgt * r)
        xi = -np.linalg.solve(H + 1e-9 * np.eye(6), g)
        T = se3_exp_np(xi) @ T
        rms = float(np.sqrt(np.mean(r * r)))
        if np.linalg.norm(xi) < 1e-7:
            break
    if not converged:
        return IcpResult(T, pairs, rms, False)
    s2 = float(np.sum(wgt * r * r)) / max(pairs - 6, 1)
    shared = max(1.0, (FILTER_SIZE / s) ** 2)  # pairs that one filter window's noise moves together
    icp_cov = params.variance_scale * shared * s2 * np.linalg.inv(H + 1e-9 * np.eye(6))
    if covariance is None:
        return IcpResult(T, pairs, rms, True, icp_cov)
    T, cov = combine(np.asarray(T_candidate_current, np.float64), covariance, T, icp_cov)
    return IcpResult(T, pairs, rms, True, cov)


def combine(T_a: np.ndarray, cov_a: np.ndarray, T_b: np.ndarray, cov_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two estimates of one pose (4x4, each with its 6x6 covariance, left perturbation (ρ, φ)) combined
    by their information: the pose and covariance of the linear-Gaussian MAP estimate."""
    info_a, info_b = np.linalg.inv(cov_a), np.linalg.inv(cov_b)
    cov = np.linalg.inv(info_a + info_b)
    log = gtsam.Pose3.Logmap(gtsam.Pose3(T_b @ np.linalg.inv(T_a)))  # gtsam's order: (φ, ρ)
    xi_b = np.concatenate([log[3:], log[:3]])
    return se3_exp_np(cov @ info_b @ xi_b) @ T_a, cov
