"""Pose graph: a drifted square loop is corrected; wrong loop edges are rejected, not followed."""
from __future__ import annotations

import numpy as np
import pytest

from slam.pose_graph import LoopConstraint, PoseGraph, PoseGraphParams


def _rz(deg):
    a = np.radians(deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return T


def _exp(xi):
    """SE(3) from a small (rotation vector, translation) pair, for noise."""
    import cv2

    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(xi[:3], dtype=np.float64))[0]
    T[:3, 3] = xi[3:]
    return T


def _square(seed=0):
    """A 4 m x 4 m square walked in 40 keyframes (0.4 m steps, 90 deg turns at the corners), and its
    odometry: every step's relative pose with a yaw bias of 0.4 deg plus seeded noise (0.2 deg,
    1 cm per axis) — the drift of a real tracker, accumulated by chaining."""
    step = np.eye(4)
    step[0, 3] = 0.4
    truth = [np.eye(4)]
    for k in range(39):
        turn = _rz(90) if k % 10 == 9 else np.eye(4)
        truth.append(truth[-1] @ step @ turn)
    rng = np.random.default_rng(seed)
    odometry = []
    for a, b in zip(truth, truth[1:]):
        noise = np.concatenate([np.radians(rng.normal(0, 0.2, 3)), rng.normal(0, 0.01, 3)])
        odometry.append(np.linalg.inv(a) @ b @ _rz(0.4) @ _exp(noise))
    chained = [np.eye(4)]
    for T in odometry:
        chained.append(chained[-1] @ T)
    return truth, odometry, chained


def _graph(odometry, chained, loops, params=PoseGraphParams()):  # noqa: B008  (frozen dataclass, never mutated)
    g = PoseGraph(params)
    for k, T in enumerate(chained):
        g.add_keyframe(k, T)
    for k, T in enumerate(odometry):
        g.add_odometry(k, k + 1, T)
    for e in loops:
        g.add_loop(e)
    return g


def _ate(poses, truth):
    return float(np.sqrt(np.mean([np.sum((poses[k][:3, 3] - t[:3, 3]) ** 2) for k, t in enumerate(truth)])))


def _true_loops(truth):
    """The revisit: the last two keyframes see the first two again (measured exactly)."""
    n = len(truth) - 1
    rel = lambda i, j: np.linalg.inv(truth[i]) @ truth[j]  # noqa: E731
    return [LoopConstraint(0, n, rel(0, n)), LoopConstraint(1, n, rel(1, n)), LoopConstraint(0, n - 1, rel(0, n - 1))]


def test_square_loop_with_drift_is_corrected_to_the_truth():
    truth, odometry, chained = _square()
    before = _ate(dict(enumerate(chained)), truth)
    g = _graph(odometry, chained, _true_loops(truth))
    r = g.optimize()
    after = _ate(r.poses, truth)
    end_error = np.linalg.norm(r.poses[39][:3, 3] - truth[39][:3, 3])
    print(f"ATE {before:.3f} m -> {after:.3f} m, end {end_error:.3f} m, error {r.error_before:.1f} -> "
          f"{r.error_after:.1f} in {r.iterations} iterations")
    assert before > 0.3  # the drift is real
    assert after < 0.2 * before and after < 0.06
    assert end_error < 0.02
    assert r.error_after < r.error_before and 0 < r.iterations <= 50
    assert np.allclose(r.poses[0], np.eye(4), atol=1e-6)  # the prior holds the first keyframe
    assert all(v.kept and v.weight == 1.0 and v.reason == "" for v in r.loops)
    assert g.pose(39) is not r.poses[39] and np.allclose(g.pose(39), r.poses[39])
    info = g.information(_true_loops(truth)[0])
    assert np.allclose(np.diag(info), [1 / np.radians(0.03) ** 2] * 3 + [1 / 0.01**2] * 3)


def test_far_wrong_loop_is_rejected_as_implausible():
    truth, odometry, chained = _square()
    good = _graph(odometry, chained, _true_loops(truth)).optimize()
    wrong = LoopConstraint(0, 20, np.eye(4))  # "keyframe 20 is where keyframe 0 was": 5.7 m off
    r = _graph(odometry, chained, _true_loops(truth) + [wrong]).optimize()
    verdict = r.loops[-1]
    assert not verdict.kept and verdict.weight == 0.0 and verdict.reason.startswith("implausible")
    assert verdict.residual_translation > 4.0
    for k in good.poses:
        assert np.allclose(r.poses[k], good.poses[k], atol=1e-9)


def test_plausible_but_inconsistent_loop_is_rejected_and_the_graph_is_not_wrecked():
    truth, odometry, chained = _square()
    good = _graph(odometry, chained, _true_loops(truth)).optimize()
    off = np.eye(4)
    off[:3, 3] = (0.4, 0.3, 0.0)
    bad = LoopConstraint(2, 39, np.linalg.inv(truth[2]) @ truth[39] @ off @ _rz(8))  # 0.5 m, 8 deg wrong
    r = _graph(odometry, chained, _true_loops(truth) + [bad]).optimize()
    verdict = r.loops[-1]
    assert not verdict.kept and verdict.reason.startswith("inconsistent"), verdict
    assert all(v.kept for v in r.loops[:-1])
    assert abs(_ate(r.poses, truth) - _ate(good.poses, truth)) < 1e-6
    # the same edge, kept without the guard, would drag the graph away
    loose = PoseGraphParams(consistency_ratio=1e9, consistency_floor_chi2=1e18)
    wrecked = _graph(odometry, chained, _true_loops(truth) + [bad], loose).optimize()
    assert wrecked.loops[-1].kept
    assert _ate(wrecked.poses, truth) > 2 * _ate(good.poses, truth)


def test_rejected_loop_stays_rejected_and_later_optimisations_keep_the_correction():
    truth, odometry, chained = _square()
    g = _graph(odometry, chained, [LoopConstraint(0, 20, np.eye(4))])
    first = g.optimize()
    assert not first.loops[0].kept
    for e in _true_loops(truth):
        g.add_loop(e)
    second = g.optimize()
    assert not second.loops[0].kept and all(v.kept for v in second.loops[1:])
    assert _ate(second.poses, truth) < 0.06


def test_optimisation_is_deterministic():
    truth, odometry, chained = _square()
    a = _graph(odometry, chained, _true_loops(truth)).optimize()
    b = _graph(odometry, chained, _true_loops(truth)).optimize()
    assert a.error_after == b.error_after and a.iterations == b.iterations
    assert all(np.array_equal(a.poses[k], b.poses[k]) for k in a.poses)


def test_bad_input_is_refused():
    g = PoseGraph()
    g.add_keyframe(0, np.eye(4))
    g.add_keyframe(1, np.eye(4))
    with pytest.raises(ValueError, match="already exists"):
        g.add_keyframe(0, np.eye(4))
    with pytest.raises(ValueError, match="no keyframe 5"):
        g.add_loop(LoopConstraint(0, 5, np.eye(4)))
    with pytest.raises(ValueError, match="no rotation"):
        g.add_odometry(0, 1, np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="forward"):
        g.add_odometry(1, 0, np.eye(4))


def test_optimised_poses_that_are_absurd_reject_the_newest_loop(monkeypatch):
    """A solver result with a keyframe thrown 1000 km away (as a diverged solve would give) is not adopted:
    the loop that caused it is rejected with the reason, and the graph keeps the loop-free solution."""
    import gtsam

    import slam.pose_graph as pg

    truth, odometry, chained = _square()
    loop = _true_loops(truth)[0]
    plain = _graph(odometry, chained, []).optimize()
    real = gtsam.LevenbergMarquardtOptimizer

    class Diverging:
        def __init__(self, graph, values, params):
            self._opt, self._loop = real(graph, values, params), graph.size() > len(odometry) + 1

        def optimize(self):
            result = self._opt.optimize()
            if self._loop:
                T = result.atPose3(39).matrix()
                T[:3, 3] += 1e6
                result.update(39, gtsam.Pose3(T))
            return result

        def iterations(self):
            return self._opt.iterations()

    monkeypatch.setattr(pg.gtsam, "LevenbergMarquardtOptimizer", Diverging)
    r = _graph(odometry, chained, [loop]).optimize()
    assert not r.loops[0].kept and r.loops[0].reason.startswith("implausible: the optimisation moves keyframe 39")
    for k in plain.poses:
        assert np.isfinite(r.poses[k]).all() and np.allclose(r.poses[k], plain.poses[k], atol=1e-9)
