"""The mapping back-end's work on the map: keyframe integration, optimisation, pruning, state update.

Per keyframe message a fixed amount of work (deterministic): state update of the active map seen
from the keyframe, deactivation of splats unseen for ``inactive_after`` keyframes, voxel-gated
splat creation, ``iterations`` optimisation steps (``first_iterations`` on the first keyframe)
over N_a keyframes sampled from S_a for M_A and N_i other keyframes for M_I (each view's loss over
a seeded random window of ``pixel_fraction`` of its pixels), then pruning.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from slam.config import Config
from slam.gaussian_map import GaussianMap
from slam.losses import mapping_loss
from slam.render import Camera, render
from slam.splat_init import init_splats
from slam.types import Intrinsics
from slam.voxel_hash import VoxelHash


@dataclass
class Keyframe:
    """A keyframe as the back-end stores it (images on the compute device)."""

    keyframe_id: int
    frame_index: int
    stamp_ns: int
    color: torch.Tensor  # (H,W,3) float in [0,1]
    depth: torch.Tensor  # (H,W) metres, 0 invalid
    color_u8: np.ndarray  # original image (splat initialisation, loop features)
    depth_np: np.ndarray
    T_wc: np.ndarray  # (4,4) float64, corrected by pose-graph optimisation


def frame_tensors(color: np.ndarray, depth: np.ndarray, device) -> tuple[torch.Tensor, torch.Tensor]:
    c = torch.as_tensor(np.ascontiguousarray(color), device=device).to(torch.float32) / 255.0
    d = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    return c, torch.as_tensor(d, device=device)


def world_to_camera(T_wc: np.ndarray, device) -> torch.Tensor:
    return torch.as_tensor(np.linalg.inv(T_wc), dtype=torch.float32, device=device)


class Mapper:
    """Owns the back-end map and the keyframe store."""

    def __init__(self, cfg: Config, K: Intrinsics, device: torch.device):
        self.cfg, self.K, self.device = cfg, K, device
        self.map = GaussianMap(device)
        self.keyframes: dict[int, Keyframe] = {}
        self.voxels = VoxelHash(cfg.mapping.voxel_size)
        self.iterations = cfg.mapping.iterations_for(K.width, K.height)  # per keyframe (0 in a config not yet filled in)
        self._init_rng = np.random.default_rng([cfg.seed, 1])
        self._sample_rng = np.random.default_rng([cfg.seed, 2])
        self._window_rng = np.random.default_rng([cfg.seed, 3])
        self.reactivate_until = -1  # keyframe id up to which observed inactive splats are reactivated
        self.reactivate_after = -1  # ... if their t_c is newer than this loop keyframe h
        m = cfg.mapping
        self.lrs = {"means": m.lr_means, "quats": m.lr_quats, "log_scales": m.lr_scales,
                    "colors": m.lr_colors, "opacity_logits": m.lr_opacities}

    # --- rendering helpers -----------------------------------------------------------------

    def _camera(self, kf: Keyframe) -> Camera:
        return Camera.from_intrinsics(self.K, world_to_camera(kf.T_wc, self.device))

    def contribution(self, kf: Keyframe, rows: np.ndarray) -> np.ndarray:
        """Per-splat contribution of the selected rows rendered alone at the keyframe's pose."""
        if not rows.any():
            return np.zeros(0)
        with torch.no_grad():
            out = render(self.map.splats(rows), self._camera(kf), backend=self.cfg.render_backend)
        return out.contribution.detach().cpu().numpy()

    # --- keyframe integration --------------------------------------------------------------

    def integrate(self, kf: Keyframe, on_iteration: Callable[[int, float], None] | None = None) -> tuple[int, float]:
        """All work of one keyframe message; returns (iterations, mean loss)."""
        first = not self.keyframes
        self.keyframes[kf.keyframe_id] = kf
        if not first:
            self.update_state(kf)
        self.add_splats(kf, self.cfg.splat_init.first_sample_fraction if first else self.cfg.splat_init.sample_fraction)
        n_iter = self.cfg.mapping.first_iterations if first else self.iterations
        loss = self.optimise(n_iter, on_iteration)
        self.prune(kf.keyframe_id)
        return n_iter, loss

    def update_state(self, kf: Keyframe) -> None:
        """t_l / t_c / d_c of the active splats seen from ``kf``, reactivation after a loop, deactivation."""
        m = self.map
        n = kf.keyframe_id
        centre = kf.T_wc[:3, 3]
        act = m.active.copy()
        if act.any():
            seen = np.zeros(len(m), dtype=bool)
            seen[act] = self.contribution(kf, act) > self.cfg.keyframes.visibility
            self._observe(seen, n, centre)
        self.reactivate(kf)
        stale = m.active & (n - m.t_l > self.cfg.mapping.inactive_after)
        m.active[stale] = False

    def reactivate(self, kf: Keyframe) -> int:
        """Within T keyframes after a loop with keyframe h: inactive splats seen from ``kf`` with t_c > h
        become active again (t_l = current keyframe)."""
        m = self.map
        if kf.keyframe_id > self.reactivate_until or m.active.all():
            return 0
        inact = ~m.active
        seen = np.zeros(len(m), dtype=bool)
        seen[inact] = self.contribution(kf, inact) > self.cfg.keyframes.visibility
        seen &= m.t_c > self.reactivate_after
        m.active[seen] = True
        self._observe(seen, kf.keyframe_id, kf.T_wc[:3, 3])
        return int(seen.sum())

    def _observe(self, seen: np.ndarray, n: int, centre: np.ndarray) -> None:
        m = self.map
        m.t_l[seen] = n
        dist = np.linalg.norm(m.world_means().astype(np.float64) - centre, axis=1).astype(np.float32)
        closer = seen & (dist < m.d_c)
        m.t_c[closer] = n
        m.d_c[closer] = dist[closer]

    def add_splats(self, kf: Keyframe, fraction: float) -> int:
        """Splats from ``kf`` in the voxels the active map leaves empty (candidates with a non-finite
        parameter or a mean outside the voxel hash range are dropped)."""
        cand = init_splats(kf.color_u8, kf.depth_np, self.K, kf.T_wc, self.cfg.splat_init, self._init_rng, fraction)
        cand = cand.take(self.voxels.in_range(cand.means) & cand.finite())  # a NaN/inf splat never enters the map
        self.voxels.rebuild(self.map.world_means()[self.map.active])
        cand = cand.take(~self.voxels.occupied(cand.means))
        if len(cand.means):
            self.map.add(cand.means, cand.quats, cand.scales, cand.colors, cand.opacities, kf.keyframe_id, cand.distances)
            self.voxels.insert(cand.means)
        return len(cand.means)

    # --- optimisation ----------------------------------------------------------------------

    def _sample(self, pool: list[int], k: int) -> list[int]:
        if k <= 0 or not pool:
            return []
        if len(pool) <= k:
            return list(pool)
        return sorted(self._sample_rng.choice(pool, size=k, replace=False).tolist())

    def _window(self, fraction: float) -> tuple[Intrinsics, slice, slice]:
        """The pixels one view of a mapping iteration optimises: a window of ``fraction`` of the image at
        a seeded random place (the whole image at 1), and the intrinsics that render exactly it."""
        K = self.K
        if fraction >= 1:
            return K, slice(None), slice(None)
        w = max(1, min(K.width, round(K.width * fraction ** 0.5)))
        h = max(1, min(K.height, round(K.height * fraction ** 0.5)))
        x0 = int(self._window_rng.integers(0, K.width - w + 1))
        y0 = int(self._window_rng.integers(0, K.height - h + 1))
        return (dataclasses.replace(K, cx=K.cx - x0, cy=K.cy - y0, width=w, height=h),
                slice(y0, y0 + h), slice(x0, x0 + w))

    def optimise(self, iterations: int, on_iteration: Callable[[int, float], None] | None = None) -> float:
        """``iterations`` steps of L_m; returns the mean loss (NaN when nothing was optimised)."""
        mc = self.cfg.mapping
        total, done = 0.0, 0
        for i in range(iterations):
            m = self.map
            if len(m) == 0:
                break
            active_frames = sorted(set(np.unique(m.t_c[m.active]).tolist()) & set(self.keyframes))
            other_frames = sorted(set(self.keyframes) - set(active_frames))
            active_sample = self._sample(active_frames, mc.n_active)
            views = [(k, "active") for k in active_sample]
            if (~m.active).any():
                views += [(k, "inactive") for k in self._sample(other_frames, mc.n_inactive)]
            if not views:
                break
            groups = {"active": m.splats(m.active)}
            if len(views) > len(active_sample):
                groups["inactive"] = m.splats(~m.active)
            loss = 0.0
            for k, group in views:
                kf = self.keyframes[k]
                K, rows, cols = self._window(mc.pixel_fraction)
                out = render(groups[group], Camera.from_intrinsics(K, world_to_camera(kf.T_wc, self.device)),
                             backend=self.cfg.render_backend)
                loss = loss + mapping_loss(
                    out.color, out.depth, out.normal, out.opacity, kf.color[rows, cols], kf.depth[rows, cols], K,
                    mc.ssim_weight, mc.depth_weight, mc.normal_weight,
                )
            loss = loss / len(views)
            m.zero_grad()
            loss.backward()
            m.adam_step(self.lrs)
            m.zero_grad()
            total += float(loss.detach())
            done += 1
            if on_iteration is not None:
                on_iteration(i, float(loss.detach()))
        return total / done if done else float("nan")

    def prune(self, current_keyframe: int) -> int:
        """Remove transparent or oversized splats, and occluded splats of sampled historical keyframes."""
        m, mc = self.map, self.cfg.mapping
        if len(m) == 0:
            return 0
        with torch.no_grad():
            opac = torch.sigmoid(m.params["opacity_logits"]).cpu().numpy()
            big = torch.exp(m.params["log_scales"]).max(dim=1).values.cpu().numpy()
        drop = (opac < mc.prune_min_opacity) | (big > mc.prune_max_scale)
        history = sorted(k for k in self.keyframes if k != current_keyframe)
        everything = np.ones(len(m), dtype=bool)
        for r in self._sample(history, mc.prune_keyframes):
            owned = m.t_c == r
            if owned.any():
                contrib = self.contribution(self.keyframes[r], everything)
                drop |= owned & (contrib < mc.prune_contribution)
        if drop.any():
            m.remove(drop)
        return int(drop.sum())
