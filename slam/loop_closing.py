"""Loop closure in the back-end: detection, verification, pose-graph optimisation, map correction.

Run once per keyframe message, after the keyframe was integrated (so it is deterministic):
1. Candidates: (a) the best appearance match (slam.loop retrieval, on features of the session's own
   colour image at a fixed working width, slam.loop.features.loop_features) among the keyframes
   that are near enough (below) — rejected when its similarity is below s_r; (b) the revisit
   trigger — the inactive map M_I rendered at the keyframe's pose covers more than a_v of the image
   (opacity > revisit_opacity), and the candidate is the keyframe that most visible inactive splats
   name as t_c.
   Near enough: the two camera centres, as estimated now, are at most ``candidate_distance`` plus
   the drift the pose graph allows over the keyframe path between them apart (its plausibility
   bound, slam.pose_graph); a place farther away cannot be a revisit, whatever it looks like.
   And far enough back: at least ``min_loop_path`` metres of keyframe path lie between them (over
   a shorter path odometry has not drifted enough for a loop to correct, and a loop's own error
   would be the larger one).
2. Verification (paper Sec. Loop detection): metric RGB-D relocalization of the keyframe against
   the candidate (slam.loop.relocalize: RANSAC + overlap test); the active map is then rendered at
   the candidate's pose as the relocalization places it beside the keyframe, and the candidate is
   accepted when the masked depth error e_t of that render against its measured depth is below ε_t.
   The paper first refines that pose by tracking the candidate in the active map; here tracking
   moved relocalized poses that were 0-2 cm right by 6-10 cm (the active map covers the candidate's
   view only in part and carries the drift the loop is to remove), and then rejected them, so the
   check is on the pose the loop will use.
3. The loop edge is the relocalized pose (RANSAC + Gauss–Newton on measured depth of both images),
   refined (``loop.icp``, on by default) by point-to-plane ICP between the two depth images
   (slam.loop.icp): the keypoints fix the pose to a few millimetres, the surfaces to a fraction of one
   along the directions they constrain; the two estimates are combined by their covariances
   (``loop.icp_variance_scale``), so the keypoints decide along a direction the surfaces leave open. A refinement that
   lost its pairs or moved the pose further than ``loop.icp_max_move`` keeps the keypoints' pose.
   The edge goes into the GTSAM pose graph (slam.pose_graph,
   whose consistency guard may still reject it); every splat then moves with its anchor keyframe
   t_c, ΔT = T_new·T_old⁻¹, and inactive splats seen in the next T keyframes with t_c newer than
   the candidate are reactivated.
Every candidate becomes a LoopCandidate event with its scores and the reason of its verdict.
"""
from __future__ import annotations

import math
from collections import Counter

import numpy as np
import torch

from slam.config import Config
from slam.events import LoopCandidate, LoopEdge, PoseGraphResult
from slam.loop import (
    OrbBowDetector,
    OrbParams,
    RelocalizationParams,
    RetrievalParams,
    relocalize,
)
from slam.loop.features import LoopFeatureParams, loop_features
from slam.loop.icp import IcpParams, refine_icp
from slam.losses import masked_depth_error, pixel_rays
from slam.mapping import Keyframe, Mapper
from slam.pose_graph import LoopConstraint, PoseGraph, PoseGraphParams
from slam.render import Camera, render

_NO_POSE = np.full((4, 4), np.nan)


class LoopCloser:
    def __init__(self, cfg: Config, mapper: Mapper):
        lc = cfg.loop
        self.cfg, self.mapper = cfg, mapper
        orb = OrbParams(fast_threshold=lc.orb_fast_threshold)
        self.features = LoopFeatureParams(orb, working_width=lc.orb_working_width, min_keypoints=lc.orb_min_keypoints)
        self.detector = OrbBowDetector(RetrievalParams(orb=orb, exclude_recent=lc.min_keyframe_gap, seed=cfg.seed))
        self.graph = PoseGraph(PoseGraphParams.from_config(lc))
        self.reloc = RelocalizationParams(orb=orb, overlap_depth=lc.overlap_depth, overlap_ratio=lc.overlap_ratio,
                                          min_inliers=lc.min_inliers, min_inlier_ratio=lc.min_inlier_ratio, seed=cfg.seed,
                                          guided_rounds=lc.guided_rounds,
                                          max_sigma_translation=lc.max_sigma_translation,
                                          max_sigma_rotation_deg=lc.max_sigma_rotation_deg)
        self.icp = IcpParams(variance_scale=lc.icp_variance_scale)
        self._previous: Keyframe | None = None
        self._rays = pixel_rays(mapper.K, mapper.device)

    # --- per keyframe ----------------------------------------------------------------------

    def process(self, kf: Keyframe, loop_color: np.ndarray | None = None, loop_depth: np.ndarray | None = None
                ) -> tuple[list, bool]:
        """Loop closure for the just integrated keyframe ``kf``; returns (events, map corrected).

        ``loop_color``, ``loop_depth``: the keyframe's colour and depth at the session's resolution
        (default: ``kf.color_u8``, ``kf.depth_np``); the features are computed on the one, lifted on the other.
        """
        color = kf.color_u8 if loop_color is None else loop_color
        depth = kf.depth_np if loop_depth is None else loop_depth
        feats = loop_features(color, (self.mapper.K.width, self.mapper.K.height), self.features, depth,
                              self.reloc.depth_edge)
        self._add_to_graph(kf)
        candidates = self._candidates(kf, feats)
        self.detector.add_features(kf.keyframe_id, feats)
        events: list = []
        corrected = False
        for cand_id, trigger, similarity in candidates:
            if similarity < self.cfg.loop.similarity_threshold and trigger == "retrieval":
                events.append(self._verdict(kf, cand_id, trigger, similarity, reason=(
                    f"similarity {similarity:.4f} below s_r {self.cfg.loop.similarity_threshold}")))
                continue
            ev, correction = self._verify(kf, cand_id, trigger, similarity, feats)
            events += ev
            if correction:
                corrected = True
                break  # one loop closure per keyframe
        return events, corrected

    def _add_to_graph(self, kf: Keyframe) -> None:
        self.graph.add_keyframe(kf.keyframe_id, kf.T_wc)
        if self._previous is not None:
            prev = self.graph.pose(self._previous.keyframe_id)
            self.graph.add_odometry(self._previous.keyframe_id, kf.keyframe_id, np.linalg.inv(prev) @ kf.T_wc)
        self._previous = kf

    def _candidates(self, kf: Keyframe, feats) -> list[tuple[int, str, float]]:
        """[(keyframe id, trigger, similarity)], retrieval first, duplicates merged."""
        out: list[list] = []
        if self.cfg.loop.retrieval and len(self.detector):
            best = next((c for c in self.detector.query_features(feats) if self._near(kf, c.kf_id)), None)
            if best is not None:
                out.append([best.kf_id, "retrieval", float(best.similarity)])
        revisit = self._revisit_candidate(kf)
        if revisit is not None:
            for c in out:
                if c[0] == revisit and c[2] >= self.cfg.loop.similarity_threshold:
                    c[1] = "retrieval+revisit"
                    break
            else:
                out.append([revisit, "revisit", math.nan])
        return [tuple(c) for c in out]

    def _near(self, kf: Keyframe, cand_id: int) -> bool:
        """Whether the candidate's camera centre is close enough to the keyframe's to be a revisit, and
        its keyframe path long enough to be a loop (module docstring, step 1)."""
        path = self.graph.path_length(cand_id, kf.keyframe_id)
        if path < self.cfg.loop.min_loop_path:
            return False
        max_t, _ = self.graph.drift_bound(cand_id, kf.keyframe_id)
        gap = np.linalg.norm(self.graph.pose(kf.keyframe_id)[:3, 3] - self.graph.pose(cand_id)[:3, 3])
        return bool(gap <= self.cfg.loop.candidate_distance + max_t)

    def _revisit_candidate(self, kf: Keyframe) -> int | None:
        m = self.mapper.map
        inactive = ~m.active
        if not inactive.any():
            return None
        with torch.no_grad():
            out = render(m.splats(inactive), self.mapper._camera(kf), backend=self.cfg.render_backend)
        area = float((out.opacity > self.cfg.loop.revisit_opacity).float().mean())
        if area <= self.cfg.loop.revisit_area:
            return None
        seen = out.contribution.cpu().numpy() > self.cfg.keyframes.visibility
        owners = m.t_c[inactive][seen]
        owners = owners[owners <= kf.keyframe_id - self.cfg.loop.min_keyframe_gap]
        counts = Counter(owners.tolist())
        counts = {k: n for k, n in counts.items() if self._near(kf, k)}
        if not counts:
            return None
        return int(min(counts, key=lambda k: (-counts[k], k)))

    # --- verification ----------------------------------------------------------------------

    def _verdict(self, kf, cand_id, trigger, similarity, reason="", inliers=-1, overlap=math.nan,
                 e_t=math.nan, pose=_NO_POSE, accepted=False) -> LoopCandidate:
        return LoopCandidate(kf.stamp_ns, kf.frame_index, kf.keyframe_id, int(cand_id), trigger, float(similarity),
                             int(inliers), float(overlap), float(e_t), accepted, reason or "accepted", pose)

    def _verify(self, kf: Keyframe, cand_id: int, trigger: str, similarity: float, feats) -> tuple[list, bool]:
        cand = self.mapper.keyframes[cand_id]
        K = self.mapper.K
        r = relocalize(kf.color_u8, kf.depth_np, K, cand.color_u8, cand.depth_np, K, self.reloc,
                       current_features=feats, candidate_features=self.detector.features(cand_id))
        if not r.accepted:
            pose = _NO_POSE if r.T_candidate_current is None else r.T_candidate_current
            return [self._verdict(kf, cand_id, trigger, similarity, "relocalization: " + r.reason,
                                  r.n_inliers, r.overlap, pose=pose)], False
        # the candidate's image placed at the relocalized pose must fit the active map there
        T_cand_cur = self._refined(kf, cand, r.T_candidate_current, r.covariance)  # the loop edge (docstring, step 3)
        m = self.mapper.map
        if not m.active.any():
            return [self._verdict(kf, cand_id, trigger, similarity, "no active map to check in", r.n_inliers,
                                  r.overlap, pose=T_cand_cur)], False
        T_cw_cand = torch.as_tensor(np.linalg.inv(kf.T_wc @ np.linalg.inv(T_cand_cur)), dtype=torch.float32,
                                    device=self.mapper.device)
        with torch.no_grad():
            out = render(m.splats(m.active), Camera.from_intrinsics(K, T_cw_cand), backend=self.cfg.render_backend)
        e_t = masked_depth_error(out.depth, cand.depth, out.opacity, out.normal, self._rays, self.cfg.tracking.opacity_mask)
        eps = self.cfg.loop.tracking_error
        if not e_t < eps:
            return [self._verdict(kf, cand_id, trigger, similarity, f"depth error e_t {e_t:.4f} m at the relocalized "
                                  f"pose not below epsilon_t {eps} m", r.n_inliers, r.overlap, e_t, T_cand_cur)], False
        edge = LoopConstraint(cand_id, kf.keyframe_id, T_cand_cur)
        before = {k: self.graph.pose(k) for k in sorted(self.mapper.keyframes)}
        self.graph.add_loop(edge)
        sol = self.graph.optimize()
        verdict = sol.loops[-1]
        ids = np.array(sorted(before), dtype=np.int64)
        pgo = PoseGraphResult(kf.stamp_ns, sol.error_before, sol.error_after, sol.iterations, ids,
                              np.stack([before[k] for k in ids]), np.stack([sol.poses[k] for k in ids]),
                              verdict.kept)
        if not verdict.kept:
            cand_ev = self._verdict(kf, cand_id, trigger, similarity, "pose graph: " + verdict.reason, r.n_inliers,
                                    r.overlap, e_t, T_cand_cur)
            return [cand_ev, pgo], False
        cand_ev = self._verdict(kf, cand_id, trigger, similarity, "", r.n_inliers, r.overlap, e_t, T_cand_cur, True)
        loop_edge = LoopEdge(kf.stamp_ns, cand_id, kf.keyframe_id, T_cand_cur, self.graph.information(edge))
        self._correct_map(sol.poses)
        self.mapper.reactivate_after = cand_id
        self.mapper.reactivate_until = kf.keyframe_id + self.cfg.loop.reactivation_keyframes
        self.mapper.reactivate(kf)
        return [cand_ev, loop_edge, pgo], True

    def _refined(self, kf, cand, T: np.ndarray, covariance: np.ndarray) -> np.ndarray:
        """The relocalized pose ``T`` (its covariance ``covariance``) refined by ICP of the two depth images
        (module docstring, step 3)."""
        if not self.cfg.loop.icp:
            return T
        res = refine_icp(kf.depth_np, cand.depth_np, self.mapper.K, T, self.icp, covariance)
        D = res.T @ np.linalg.inv(T)
        angle_deg = math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(D[:3, :3])) - 1.0) / 2.0))))
        limit = self.cfg.loop.icp_max_move
        near = float(np.linalg.norm(D[:3, 3])) <= limit and angle_deg <= 100.0 * limit
        return res.T if res.converged and near else T

    def _correct_map(self, poses: dict[int, np.ndarray]) -> None:
        """Every splat follows its anchor keyframe t_c; keyframe poses take the optimised values."""
        keyframes = self.mapper.keyframes
        ids = sorted(keyframes)
        delta = {k: poses[k] @ np.linalg.inv(keyframes[k].T_wc) for k in ids}
        m = self.mapper.map
        if len(m):
            table = np.stack([delta[k] for k in ids])
            rows = np.searchsorted(np.array(ids), m.t_c)
            m.transform_rows(np.arange(len(m)), torch.as_tensor(table[rows]))
        for k in ids:
            keyframes[k].T_wc = poses[k].copy()
