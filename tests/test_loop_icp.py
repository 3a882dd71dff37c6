"""Point-to-plane ICP refinement of loop poses (slam.loop.icp) on synthetic RGB-D pairs against ground truth."""
from __future__ import annotations

import math

import numpy as np
import pytest

from converters.synthetic import SyntheticSource
from slam.loop.icp import IcpParams, refine_icp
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
