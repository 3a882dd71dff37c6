"""New splats from a keyframe: sampled valid pixels lifted with depth, oriented by depth-gradient normals.

Only pixels with a finite depth in [depth_min, depth_max] whose four neighbours also have valid depth
(so the normal is defined) can become splats; the sample is drawn with the caller's seeded generator.
The depth of a noisy frame is bilateral-filtered before it is lifted (``lift_depth``, KinectFusion's
first step): a structured-light sensor's per-pixel noise and disparity steps would otherwise tilt every
normal, and the tilted disks' nearest crossings, which alpha blending weighs most, render each surface
nearer than it is; tracking then places every keyframe short of where it is (docs/accuracy.md). Exact
depth (rendered, or a noise-free sensor's millimetres) is lifted as it is: smoothing it only rounds the
room's creases.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
from scipy.spatial import cKDTree

from slam.config import SplatInitConfig
from slam.geometry import rotmat_to_quat
from slam.types import Intrinsics


@dataclass
class SplatCandidates:
    """Splat parameters in world space, one row per sampled pixel."""

    means: np.ndarray  # (N,3) float32
    quats: np.ndarray  # (N,4) wxyz
    scales: np.ndarray  # (N,2)
    colors: np.ndarray  # (N,3) in [0,1]
    opacities: np.ndarray  # (N,)
    distances: np.ndarray  # (N,) distance to the keyframe's camera centre

    def finite(self) -> np.ndarray:
        """(N,) bool: every parameter of the row is finite."""
        ok = np.ones(len(self.means), dtype=bool)
        for f in self.__dataclass_fields__:
            a = getattr(self, f)
            ok &= np.isfinite(a.reshape(len(a), -1)).all(axis=1)
        return ok

    def take(self, mask: np.ndarray) -> "SplatCandidates":
        return SplatCandidates(*(getattr(self, f)[mask] for f in self.__dataclass_fields__))


def valid_depth(depth: np.ndarray, cfg: SplatInitConfig) -> np.ndarray:
    d = np.asarray(depth)
    return np.isfinite(d) & (d >= cfg.depth_min) & (d <= cfg.depth_max)


FILTER_SIZE = 5  # pixels on a side of the bilateral filter's window


def bilateral_filter(image: np.ndarray, valid: np.ndarray, sigma: float) -> np.ndarray:
    """``image`` (depth or inverse depth) after a 5×5 bilateral filter of range σ ``sigma`` (spatial σ
    2 px), where ``valid``; invalid pixels are left as they are and take no part (0: no filter)."""
    if sigma <= 0:
        return image
    d = np.where(valid, image, 0.0).astype(np.float32)
    return np.where(valid, cv2.bilateralFilter(d, FILTER_SIZE, sigma, 2.0), image).astype(np.float32)


def inverse_depth_noise(depth: np.ndarray, valid: np.ndarray) -> float:
    """The frame's depth noise as a standard deviation of inverse depth (1/m), from the median of its
    second differences along rows and columns: a plane's inverse depth is linear in the pixel, so they
    vanish on noise-free surfaces, and a disparity sensor's noise (σ(z) ∝ z²: Kinect, RealSense, the
    Structure sensor) is the same at every depth there. Edges are few, and the median ignores them.
    The differences span two pixels: a real Kinect's neighbouring pixels share their noise (TUM fr2's
    full-resolution frames measure 0.9 mm at their median depth over one pixel, 3.4–3.7 mm over two,
    as they do at half resolution)."""
    x = np.where(valid, 1.0 / np.where(valid, depth, 1.0), np.nan)
    d2 = np.concatenate([(x[:, :-4] - 2 * x[:, 2:-2] + x[:, 4:]).ravel(), (x[:-4] - 2 * x[2:-2] + x[4:]).ravel()])
    d2 = d2[np.isfinite(d2)]
    if len(d2) < 100:
        return 0.0
    return float(1.4826 * np.median(np.abs(d2)) / np.sqrt(6.0))  # iid noise: Var(d2) = 6 σ²


def lift_depth(depth: np.ndarray, valid: np.ndarray, cfg: SplatInitConfig) -> np.ndarray:
    """The depth a keyframe's splats are lifted with: where the frame's noise at its median depth is
    ``cfg.smooth_min_noise`` metres or more, its inverse depth after a 5×5 bilateral filter (spatial σ
    2 px) whose range σ is ``cfg.smooth_scale`` times that noise; else ``depth`` itself."""
    if cfg.smooth_scale <= 0 or not valid.any():
        return depth
    noise = inverse_depth_noise(depth, valid)
    if noise * float(np.median(depth[valid])) ** 2 < cfg.smooth_min_noise:
        return depth
    inverse = np.where(valid, 1.0 / np.where(valid, depth, 1.0), 0.0)
    smoothed = bilateral_filter(inverse, valid, cfg.smooth_scale * noise)
    return np.where(valid, 1.0 / np.maximum(smoothed, 1e-6), depth).astype(np.float32)


def backproject(depth: np.ndarray, K: Intrinsics) -> np.ndarray:
    """(H,W) depth → (H,W,3) camera-space points (pixel centres at integer coordinates)."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    z = np.where(np.isfinite(depth), depth, 0.0).astype(np.float64)
    return np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], axis=-1)


def depth_normals(points: np.ndarray, valid: np.ndarray, max_jump: float) -> tuple[np.ndarray, np.ndarray]:
    """N_D = ∇x P × ∇y P (central differences), oriented toward the camera; (normals, defined mask).

    Undefined across depth discontinuities (a neighbour's depth differs by more than ``max_jump``
    relative): there the difference spans two surfaces, not one.
    """
    n = np.zeros_like(points)
    ok = np.zeros(valid.shape, dtype=bool)
    dx = points[1:-1, 2:] - points[1:-1, :-2]
    dy = points[2:, 1:-1] - points[:-2, 1:-1]
    c = np.cross(dx, dy)
    norm = np.linalg.norm(c, axis=-1)
    z = points[..., 2]
    zc = z[1:-1, 1:-1]
    smooth = np.ones(zc.shape, dtype=bool)
    for zn in (z[1:-1, 2:], z[1:-1, :-2], z[2:, 1:-1], z[:-2, 1:-1]):
        smooth &= np.abs(zn - zc) <= max_jump * zc
    inner = valid[1:-1, 1:-1] & valid[1:-1, 2:] & valid[1:-1, :-2] & valid[2:, 1:-1] & valid[:-2, 1:-1] & (norm > 0) & smooth
    c = c / np.maximum(norm, 1e-30)[..., None]
    flip = (c * points[1:-1, 1:-1]).sum(-1) > 0
    c[flip] *= -1
    n[1:-1, 1:-1] = c
    ok[1:-1, 1:-1] = inner
    return n, ok


def nearest_neighbour_distance(points: np.ndarray) -> np.ndarray:
    """Distance of each point to its nearest other finite point (exact; a KD-tree, O(N log N)); NaN for a
    non-finite point, inf for a point with no other."""
    p = np.asarray(points, dtype=np.float64)
    ok = np.isfinite(p).all(axis=1)
    out = np.where(ok, np.inf, np.nan)
    if ok.sum() >= 2:
        d, _ = cKDTree(p[ok]).query(p[ok], k=2)
        out[ok] = d[:, 1]
    return out


def init_splats(
    color: np.ndarray,
    depth: np.ndarray,
    K: Intrinsics,
    T_wc: np.ndarray,
    cfg: SplatInitConfig,
    rng: np.random.Generator,
    sample_fraction: float,
) -> SplatCandidates:
    """Splats for a random ``sample_fraction`` of the keyframe's valid pixels (world coordinates)."""
    valid = valid_depth(depth, cfg)
    P = backproject(lift_depth(depth, valid, cfg), K)
    normals, ok = depth_normals(P, valid, cfg.max_depth_jump)
    pix = np.flatnonzero(ok.reshape(-1))
    k = int(round(sample_fraction * len(pix)))
    if k == 0:
        return SplatCandidates(
            np.zeros((0, 3), np.float32), np.zeros((0, 4), np.float32), np.zeros((0, 2), np.float32),
            np.zeros((0, 3), np.float32), np.zeros(0, np.float32), np.zeros(0, np.float32),
        )
    pix = np.sort(rng.choice(pix, size=k, replace=False))
    pc = P.reshape(-1, 3)[pix]
    nc = normals.reshape(-1, 3)[pix]
    R_wc, t_wc = T_wc[:3, :3].astype(np.float64), T_wc[:3, 3].astype(np.float64)
    pw = pc @ R_wc.T + t_wc
    nw = nc @ R_wc.T
    # random tangent directions perpendicular to the normal
    r = rng.standard_normal((k, 3))
    tu = r - (r * nw).sum(-1, keepdims=True) * nw
    bad = np.linalg.norm(tu, axis=-1) < 1e-6
    axis = np.where(np.abs(nw[bad, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    tu[bad] = np.cross(nw[bad], axis)
    tu /= np.linalg.norm(tu, axis=-1, keepdims=True)
    tv = np.cross(nw, tu)
    R = np.stack([tu, tv, nw], axis=-1)  # columns t_u, t_v, t_n
    quats = rotmat_to_quat(torch.as_tensor(R)).numpy()
    s = np.maximum(cfg.scale_factor * nearest_neighbour_distance(pw), cfg.min_scale)
    z = pc[:, 2]  # isolated samples must not become huge disks: at most max_scale_ratio times the median angular size
    s = np.minimum(s, cfg.max_scale_ratio * np.median(s / z) * z)
    cols = color.reshape(-1, 3)[pix].astype(np.float32) / 255.0
    return SplatCandidates(
        means=pw.astype(np.float32),
        quats=quats.astype(np.float32),
        scales=np.repeat(s[:, None], 2, axis=1).astype(np.float32),
        colors=cols,
        opacities=np.full(k, cfg.opacity, dtype=np.float32),
        distances=np.linalg.norm(pc, axis=-1).astype(np.float32),
    )
