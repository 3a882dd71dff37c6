"""Loop closure in the SLAM back-end: map correction by anchor keyframe, reactivation, trajectory correction."""
from __future__ import annotations

import numpy as np
import torch

from slam.config import Config
from slam.events import KeyframeDecision, PoseEstimate, PoseGraphResult, corrected_trajectory
from slam.render.reference import quat_to_rotmat
from slam.loop_closing import LoopCloser
from slam.mapping import Keyframe, Mapper
from slam.render.se3 import se3_exp
from slam.types import Intrinsics

K = Intrinsics(50.0, 50.0, 31.5, 23.5, 64, 48)


def _pose(*tau):
    return se3_exp(torch.tensor(tau, dtype=torch.float64)).numpy()


def _mapper_with_two_keyframes():
    cfg = Config()
    mapper = Mapper(cfg, K, torch.device("cpu"))
    img, dep = np.zeros((48, 64, 3), np.uint8), np.ones((48, 64), np.float32)
    for k, T in enumerate([np.eye(4), _pose(0.5, 0, 0, 0, 0.1, 0)]):
        mapper.keyframes[k] = Keyframe(k, k, k, torch.zeros(48, 64, 3), torch.ones(48, 64), img, dep, T)
    rng = np.random.default_rng(0)
    for k in (0, 1):  # four splats in front of each keyframe, facing it
        T = mapper.keyframes[k].T_wc
        cam = np.c_[rng.uniform(-0.3, 0.3, 4), rng.uniform(-0.2, 0.2, 4), rng.uniform(1.0, 2.0, 4)]
        q = rng.normal(size=(4, 4))
        mapper.map.add(cam @ T[:3, :3].T + T[:3, 3], q / np.linalg.norm(q, axis=1, keepdims=True),
                       np.full((4, 2), 0.05), rng.random((4, 3)), np.full(4, 0.9), k, np.ones(4))
    return cfg, mapper


def test_every_splat_moves_with_its_anchor_keyframe():
    cfg, mapper = _mapper_with_two_keyframes()
    closer = LoopCloser(cfg, mapper)
    before = mapper.map.export()
    R_before = quat_to_rotmat(torch.as_tensor(before.quats, dtype=torch.float64)).numpy()
    new = {0: np.eye(4), 1: _pose(0.02, -0.03, 0.01, 0.0, 0.05, 0.02) @ mapper.keyframes[1].T_wc}
    dT1 = new[1] @ np.linalg.inv(mapper.keyframes[1].T_wc)
    closer._correct_map(new)
    after = mapper.map.export()
    R_after = quat_to_rotmat(torch.as_tensor(after.quats, dtype=torch.float64)).numpy()
    k0, k1 = before.t_c == 0, before.t_c == 1
    np.testing.assert_allclose(after.means[k0], before.means[k0], atol=1e-6)  # anchor did not move
    np.testing.assert_allclose(after.means[k1], before.means[k1] @ dT1[:3, :3].T + dT1[:3, 3], atol=1e-5)
    np.testing.assert_allclose(R_after[k1], dT1[:3, :3] @ R_before[k1], atol=1e-5)
    np.testing.assert_allclose(mapper.keyframes[1].T_wc, new[1])
    assert np.array_equal(after.ids, before.ids) and np.array_equal(after.scales, before.scales)


def test_corrected_trajectory_moves_frames_with_their_keyframe():
    T1 = _pose(0.1, 0, 0, 0, 0, 0)
    T2 = _pose(0.15, 0, 0, 0, 0, 0)
    correction = _pose(0.0, 0.05, 0, 0, 0, 0)
    events = [
        PoseEstimate(0, 0, np.eye(4), 0, np.nan, False, np.zeros(2)),
        KeyframeDecision(0, 0, True, 0, np.nan, np.nan, "first"),
        PoseEstimate(1, 1, T1, 5, 0.1, True, np.zeros(2)),
        KeyframeDecision(1, 1, True, 1, 0.5, 0.1, "covisibility"),
        PoseEstimate(2, 2, T2, 5, 0.1, True, np.zeros(2)),
        KeyframeDecision(2, 2, False, -1, 0.95, 0.05, ""),
        PoseGraphResult(2, 1.0, 0.1, 3, np.array([0, 1]), np.stack([np.eye(4), T1]),
                        np.stack([np.eye(4), correction @ T1]), True),
        PoseEstimate(3, 3, correction @ T2, 5, 0.1, True, np.zeros(2)),  # tracked after the correction
        PoseGraphResult(3, 1.0, 1.0, 3, np.array([0, 1]), np.stack([np.eye(4), T1]),
                        np.stack([np.eye(4), T2]), False),  # a rejected loop changes nothing
    ]
    idx, stamps, poses = corrected_trajectory(events)
    assert idx.tolist() == [0, 1, 2, 3] and stamps.tolist() == [0, 1, 2, 3]
    np.testing.assert_allclose(poses[0], np.eye(4))
    np.testing.assert_allclose(poses[1], correction @ T1)
    np.testing.assert_allclose(poses[2], correction @ T2)
    np.testing.assert_allclose(poses[3], correction @ T2)


def test_reactivation_after_a_loop_needs_a_newer_anchor():
    cfg, mapper = _mapper_with_two_keyframes()
    m = mapper.map
    m.active[:] = False
    kf = mapper.keyframes[1]
    mapper.reactivate_after, mapper.reactivate_until = 0, 5
    seen = mapper.contribution(kf, ~m.active) > cfg.keyframes.visibility
    n = mapper.reactivate(kf)
    assert seen[m.t_c == 1].all() and n == 4
    assert (m.t_l[m.t_c == 1] == 1).all()
    assert not m.active[m.t_c == 0].any()  # anchored at the loop keyframe h or older: stays inactive
    mapper.reactivate_until = 0  # outside the window: nothing happens
    m.active[:] = False
    assert mapper.reactivate(kf) == 0


def _open_run(backend_process: bool):
    from converters.synthetic import SyntheticSource
    from slam.config import load_config
    from slam.pipeline import SlamPipeline
    from slam.types import Frame

    src = SyntheticSource(frames=30, width=96, height=72, trajectory_kind="open")
    cfg = load_config("synthetic", overrides=[
        "threads=1", f"backend_process={str(backend_process).lower()}", "tracking.max_iterations=20",
        "mapping.first_iterations=20", "mapping.iterations=3", "splat_init.sample_fraction=0.2",
        "keyframes.covisibility=0.95",
        "loop.min_loop_path=0"])  # 16 frames of the open path are about a metre: let every older keyframe be a candidate
    events = []
    with SlamPipeline(cfg, src.intrinsics) as slam:
        for i, sf in zip(range(16), src.frames()):
            events += slam.process(Frame(i, sf.stamp_ns, sf.color, sf.depth, src.intrinsics))
        events += slam.finish()
    return cfg, events


def test_no_loop_is_accepted_on_a_sequence_that_never_revisits_and_candidates_are_deterministic():
    from slam.events import LoopCandidate, MapDelta

    cfg, events = _open_run(backend_process=True)
    cands = [e for e in events if isinstance(e, LoopCandidate)]
    assert cands, "retrieval proposes the best older keyframe for every keyframe past the recent window"
    assert not any(c.accepted for c in cands)
    assert all(c.reason and c.reason != "accepted" for c in cands)
    assert all(c.keyframe_id - c.candidate_keyframe_id >= cfg.loop.min_keyframe_gap for c in cands)
    assert not any(isinstance(e, PoseGraphResult) and e.applied for e in events)
    assert not any(isinstance(e, MapDelta) and e.reason == "loop" for e in events)
    # the same candidates, verdicts and poses again, in the caller's process
    _, again = _open_run(backend_process=False)
    cands2 = [e for e in again if isinstance(e, LoopCandidate)]
    key = lambda c: (c.keyframe_id, c.candidate_keyframe_id, c.trigger, c.similarity, c.inliers, c.reason)  # noqa: E731
    assert [key(c) for c in cands] == [key(c) for c in cands2]
    poses = [e.T_wc for e in events if isinstance(e, PoseEstimate)]
    poses2 = [e.T_wc for e in again if isinstance(e, PoseEstimate)]
    assert len(poses) == len(poses2) and all(np.array_equal(a, b) for a, b in zip(poses, poses2))


def test_revisit_trigger_names_the_keyframe_most_inactive_splats_point_to():
    cfg = Config()
    mapper = Mapper(cfg, K, torch.device("cpu"))
    img, dep = np.zeros((48, 64, 3), np.uint8), np.ones((48, 64), np.float32)
    for k in range(8):
        mapper.keyframes[k] = Keyframe(k, k, k, torch.zeros(48, 64, 3), torch.ones(48, 64), img, dep, np.eye(4))
    # a wall 1.5 m in front of the camera: 3/4 of it anchored at keyframe 1, the rest at keyframe 2
    u, v = np.meshgrid(np.linspace(-1.2, 1.2, 40), np.linspace(-0.9, 0.9, 30))
    means = np.c_[u.ravel(), v.ravel(), np.full(u.size, 1.5)]
    n = len(means)
    owner = np.where(np.arange(n) % 4 == 0, 2, 1)
    for k in (1, 2):
        sel = owner == k
        mapper.map.add(means[sel], np.tile([1.0, 0, 0, 0], (sel.sum(), 1)), np.full((sel.sum(), 2), 0.05),
                       np.full((sel.sum(), 3), 0.5), np.full(sel.sum(), 0.99), k, np.ones(sel.sum()))
    cfg.loop.min_loop_path = 0.0  # every keyframe at the same pose: no path between them
    closer = LoopCloser(cfg, mapper)
    for k in range(8):
        closer.graph.add_keyframe(k, mapper.keyframes[k].T_wc)
    assert closer._revisit_candidate(mapper.keyframes[7]) is None  # all active: nothing to revisit
    mapper.map.active[:] = False
    assert closer._revisit_candidate(mapper.keyframes[7]) == 1
    cfg.loop.min_loop_path = 1.0
    assert closer._revisit_candidate(mapper.keyframes[7]) is None  # no path walked: not a loop
    cfg.loop.min_loop_path = 0.0
    assert closer._revisit_candidate(mapper.keyframes[5]) is None  # keyframes 1 and 2 are too recent for 5
