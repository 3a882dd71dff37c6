"""The front-end: tracks every frame against the synced active map and decides keyframes."""
from __future__ import annotations

import math
import time

import numpy as np
import torch

from slam.config import Config
from slam.events import KeyframeDecision, MapDelta, PoseEstimate, PoseGraphResult, SplatArrays, Timing, apply_map_delta
from slam.keyframes import KeyframeSelector, visible_ids
from slam.losses import pixel_rays
from slam.mapping import frame_tensors
from slam.render import Camera, Splats, render
from slam.tracking import track
from slam.types import Frame, Intrinsics


class FrontEnd:
    def __init__(self, cfg: Config, K: Intrinsics):
        self.cfg, self.K = cfg, K
        self.device = torch.device(cfg.torch_device())
        self.rays = pixel_rays(K, self.device)
        self.map = SplatArrays.empty()  # exactly the map the back-end last synced
        self._active_ids = np.zeros(0, dtype=np.int64)  # ids of the splats the tracker renders
        self._active_splats: Splats | None = None
        self.selector = KeyframeSelector(cfg.keyframes)
        self.T_cw: torch.Tensor | None = None  # last tracked pose (float64 world-to-camera)
        self._motion = torch.eye(4, dtype=torch.float64)  # T_cw(t) · T_cw(t-1)⁻¹ of the last two frames
        self.next_keyframe_id = 0
        self._pending_reference: np.ndarray | None = None  # pose of a keyframe whose sync has not arrived

    # --- map ---------------------------------------------------------------------------------

    def apply(self, delta: MapDelta) -> None:
        self.map = apply_map_delta(self.map, delta)
        if delta.synced:
            a = self.map.take(self.map.active)
            self._active_ids = a.ids
            t = lambda x: torch.as_tensor(x, device=self.device)  # noqa: E731
            self._active_splats = Splats(t(a.means), t(a.quats), t(a.scales), t(a.colors), t(a.opacities))
            if self._pending_reference is not None:
                self.selector.set_reference(self._pending_reference, self._visible_at(self._pending_reference))
                self._pending_reference = None

    def _visible_at(self, T_wc: np.ndarray) -> np.ndarray:
        if self._active_splats is None or len(self._active_splats) == 0:
            return np.zeros(0, dtype=np.int64)
        cam = Camera.from_intrinsics(self.K, torch.as_tensor(np.linalg.inv(T_wc), dtype=torch.float32, device=self.device))
        with torch.no_grad():
            out = render(self._active_splats, cam, backend=self.cfg.render_backend)
        return visible_ids(out.contribution.cpu().numpy(), self._active_ids, self.cfg.keyframes.visibility)

    def correct(self, result: PoseGraphResult) -> None:
        """Adopt a pose-graph correction: the current pose and the last keyframe's move with the newest
        keyframe of the graph (with ``sync_lag`` > 0 the front-end may have decided newer ones since)."""
        if not result.applied or len(result.keyframe_ids) == 0 or self.T_cw is None:
            return
        i = int(np.argmax(result.keyframe_ids))
        dT = result.poses_after[i] @ np.linalg.inv(result.poses_before[i])
        T_wc = dT @ torch.linalg.inv(self.T_cw).numpy()
        self.T_cw = torch.as_tensor(np.linalg.inv(T_wc), dtype=torch.float64)
        if self._pending_reference is not None:
            self._pending_reference = dT @ self._pending_reference
        else:
            self.selector.move_reference(dT)

    @property
    def has_map(self) -> bool:
        return self._active_splats is not None

    # --- frames ------------------------------------------------------------------------------

    def track(self, frame: Frame) -> tuple[list, KeyframeDecision]:
        """Track ``frame`` (identity pose for the first one) and decide whether it is a keyframe."""
        t0 = time.perf_counter()
        if self.T_cw is None:
            T_cw = torch.eye(4, dtype=torch.float64)
            pose = PoseEstimate(frame.stamp_ns, frame.index, np.eye(4), 0, math.nan, False, np.zeros(2))
            visible = np.zeros(0, dtype=np.int64)
        else:
            color, depth = frame_tensors(frame.color, frame.depth, self.device)
            start = self._motion @ self.T_cw if self.cfg.tracking.motion_prior else self.T_cw
            res = track(self._active_splats, self.K, start.to(self.device), color, depth, self.rays,
                        self.cfg.tracking, backend=self.cfg.render_backend)
            T_cw = res.T_cw.cpu()
            T_wc = torch.linalg.inv(T_cw).numpy()
            pose = PoseEstimate(frame.stamp_ns, frame.index, T_wc, res.iterations, res.loss, res.converged, res.exposure)
            visible = visible_ids(res.contribution.detach().cpu().numpy(), self._active_ids,
                                  self.cfg.keyframes.visibility)
        if self.T_cw is not None:  # relative, so a pose-graph correction of both poses leaves it unchanged
            self._motion = T_cw @ torch.linalg.inv(self.T_cw)
        self.T_cw = T_cw
        d = self.selector.decide(pose.T_wc, visible)
        kf_id = -1
        if d.is_keyframe:
            kf_id = self.next_keyframe_id
            self.next_keyframe_id += 1
            self._pending_reference = pose.T_wc
        decision = KeyframeDecision(frame.stamp_ns, frame.index, d.is_keyframe, kf_id, d.covisibility, d.distance, d.reason)
        timing = Timing(frame.stamp_ns, frame.index, "tracking", (time.perf_counter() - t0) * 1e3)
        return [pose, decision, timing], decision
