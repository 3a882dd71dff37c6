"""Point-to-plane ICP refinement of loop poses (slam.loop.icp) on synthetic RGB-D pairs against ground truth."""
from __future__ import annotations

import math

import numpy as np
import pytest

from converters.synthetic import SyntheticSource
from slam.loop import OrbParams, RelocalizationParams, relocalize
from slam.loop.features import LoopFeatureParams, loop_features
from slam.loop.icp import IcpParams, combine, refine_icp
from slam.render.se3 import se3_exp_np

PAIR = (125, 6)  # a 1.25-lap tour of 150 frames: frame 125 revisits frame 6's place


def _pair(noise: str):
    src = SyntheticSource(frames=150, width=160, height=120, trajectory_kind="tour", laps=1.25, noise=noise)
    frames = {i: f for i, f in zip(range(PAIR[0] + 1), src.frames()) if i in PAIR}
    a, b = PAIR
    truth = np.linalg.inv(src.poses[b]) @ src.poses[a]
    return frames[a].depth.astype(np.float32), frames[b].depth.astype(np.float32), src.intrinsics, truth


def _error(T: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    E = np.linalg.inv(truth) @ T
    return float(np.linalg.norm(E[:3, 3])), math.degrees(math.acos(min(1.0, (np.trace(E[:3, :3]) - 1) / 2)))


@pytest.mark.parametrize("noise, tolerance_m, tolerance_deg", [("none", 5e-4, 0.02), ("kinect", 3e-3, 0.05)])
def test_icp_brings_a_relocalized_pose_closer_to_the_truth(noise, tolerance_m, tolerance_deg):
    current, candidate, K, truth = _pair(noise)
    start = se3_exp_np(np.array([0.003, -0.003, 0.002, 0.001, -0.0008, 0.0005])) @ truth  # as far as relocalization errs
    assert _error(start, truth)[0] > 0.0045 and _error(start, truth)[1] > 0.07
    res = refine_icp(current, candidate, K, start)
    t, r = _error(res.T, truth)
    assert res.converged and res.pairs > 2000, res
    assert t < tolerance_m and r < tolerance_deg, (t, r)
    again = refine_icp(current, candidate, K, start)
    assert np.array_equal(again.T, res.T)  # deterministic


def test_icp_without_enough_pairs_says_so():
    current, candidate, K, truth = _pair("none")
    res = refine_icp(current, np.zeros_like(candidate), K, truth, IcpParams())
    assert not res.converged and res.pairs == 0


def test_combine_takes_each_direction_from_the_estimate_that_is_certain_of_it():
    truth = se3_exp_np(np.array([0.4, -0.1, 1.2, 0.05, 0.3, -0.02]))
    off_x = se3_exp_np(np.array([0.02, 0.0, 0.0, 0.0, 0.0, 0.0])) @ truth  # 2 cm off along x, exact elsewhere
    off_y = se3_exp_np(np.array([0.0, 0.02, 0.0, 0.0, 0.0, 0.0])) @ truth
    sure_but_x = np.diag([1e-2, 1e-8, 1e-8, 1e-8, 1e-8, 1e-8])  # certain of every direction but x
    sure_but_y = np.diag([1e-8, 1e-2, 1e-8, 1e-8, 1e-8, 1e-8])
    T, cov = combine(off_x, sure_but_x, off_y, sure_but_y)
    assert _error(T, truth)[0] < 1e-5
    assert np.all(np.diag(cov) <= 1e-8 + 1e-12)
    same, _ = combine(off_x, np.eye(6) * 1e-4, off_y, np.eye(6) * 1e-4)  # equal trust: halfway
    halfway = se3_exp_np(np.array([0.01, 0.01, 0.0, 0.0, 0.0, 0.0])) @ truth
    assert _error(same, halfway)[0] < 1e-6


def test_the_keypoints_decide_the_direction_a_kinect_revisit_leaves_open_to_icp():
    """Revisits of the accuracy benchmark's Kinect tour1.25 at 160x120 where ICP alone slides 0.6-1.6 cm
    along one direction of the room's planes: combined with the relocalized pose by their covariances,
    the edge is better than either estimate alone."""
    src = SyntheticSource(frames=200, width=160, height=120, trajectory_kind="tour", laps=1.25, noise="kinect")
    pairs = [(155, 0), (161, 0)]
    wanted = {i for p in pairs for i in p}
    frames = {i: f for i, f in zip(range(max(wanted) + 1), src.frames()) if i in wanted}
    K, reloc, features = src.intrinsics, RelocalizationParams(), LoopFeatureParams(OrbParams())
    for current, candidate in pairs:
        a, b = frames[current], frames[candidate]
        da, db = a.depth.astype(np.float32), b.depth.astype(np.float32)
        r = relocalize(a.color, da, K, b.color, db, K, reloc,
                       current_features=loop_features(a.color, (K.width, K.height), features, da, reloc.depth_edge),
                       candidate_features=loop_features(b.color, (K.width, K.height), features, db, reloc.depth_edge))
        assert r.accepted, r.reason
        truth = np.linalg.inv(src.poses[candidate]) @ src.poses[current]
        keypoints = _error(r.T_candidate_current, truth)[0]
        alone = refine_icp(da, db, K, r.T_candidate_current)
        both = refine_icp(da, db, K, r.T_candidate_current, IcpParams(), r.covariance)
        assert both.converged and both.covariance is not None
        assert _error(alone.T, truth)[0] > 0.006, (current, candidate)  # the case this is about
        assert _error(both.T, truth)[0] < min(0.5 * keypoints, 0.5 * _error(alone.T, truth)[0], 0.0025), (
            current, candidate, keypoints, _error(alone.T, truth)[0], _error(both.T, truth)[0])
