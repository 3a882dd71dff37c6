"""The synthetic room: exact depth, exact ground truth, trajectories, texture richness, determinism."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from converters.synthetic import START_NS, SyntheticSource, look_at
from gslog.errors import InputError
from converters.record import record
from gslog.session import open_session


def _step(P, i, j):
    dt = np.linalg.norm(P[j, :3, 3] - P[i, :3, 3])
    c = (np.trace(P[i, :3, :3].T @ P[j, :3, :3]) - 1) / 2
    return dt, math.degrees(math.acos(np.clip(c, -1, 1)))


def test_depth_is_exact_distance_to_a_wall():
    s = SyntheticSource(1, 40, 30)
    # from the room's centre looking at the -y wall (y = -3): every wall pixel is 3 m deep
    color, depth = s.render(look_at([0.0, 0.0, 1.4], [0.0, -1.0, 0.0]))
    wall = np.abs(depth - 3.0) < 1e-4
    assert wall.mean() > 0.5  # most of the view; a box sits in front of part of it
    np.testing.assert_allclose(depth[wall], 3.0, atol=1e-6)
    # back-projecting the depth lands on the room's surfaces or the boxes, never outside the room
    k = s.intrinsics
    v, u = np.mgrid[0:k.height, 0:k.width]
    pts = np.stack([(u - k.cx) / k.fx * depth, (v - k.cy) / k.fy * depth, depth], -1)
    assert np.all(np.abs(pts[..., 0]) <= 3 + 1e-6) and np.all(pts[..., 2] <= 3 + 1e-6)
    assert color.dtype == np.uint8 and color.shape == (30, 40, 3)


def test_tour_goes_round_the_room_and_back_laps_times():
    from converters.synthetic import trajectory

    P = trajectory("tour", 150, laps=1.25)  # 120 frames a lap
    np.testing.assert_allclose(P[120], P[0], atol=1e-9)  # back at the start after one lap
    np.testing.assert_allclose(P[149], P[29], atol=1e-9)  # the second lap walks the first again
    steps = [_step(P, i, i + 1) for i in range(149)]
    assert max(t for t, _ in steps) <= 0.045 and max(r for _, r in steps) <= 3.5
    forward, centre = P[:120, :3, 2], P[:120, :3, 3]
    assert forward[:, 2].max() < 0  # looking a little down, never up
    # the start's view is left behind: for half of the lap the camera looks away from it (> 90 degrees)
    assert (forward @ forward[0] < 0).mean() >= 0.45
    assert np.linalg.norm(centre[60] - centre[0]) == pytest.approx(1.6, abs=1e-6)  # the far side of the circle
    s = SyntheticSource(10, 32, 24, trajectory_kind="tour", laps=2.0)
    assert s.info.extra["laps"] == "2.0" and "laps" not in SyntheticSource(2, 32, 24).info.extra
    with pytest.raises(InputError, match="laps"):
        SyntheticSource(10, 32, 24, trajectory_kind="tour", laps=0)


def test_loop_trajectory_steps_and_closure():
    s = SyntheticSource(60, 32, 24)
    P = s.poses
    steps = [_step(P, i, (i + 1) % 60) for i in range(60)]  # includes last -> first
    assert max(t for t, _ in steps) <= 0.04 and max(r for _, r in steps) <= 4.0
    assert min(t for t, _ in steps) > 0.005  # it moves
    assert _step(P, 59, 0)[0] <= 0.04  # the end revisits the start
    # halfway round it is far from the start
    assert _step(P, 0, 30)[0] > 0.3


def test_open_trajectory_never_revisits():
    P = SyntheticSource(60, 32, 24, trajectory_kind="open").poses
    steps = [_step(P, i, i + 1) for i in range(59)]
    assert max(t for t, _ in steps) <= 0.04 and max(r for _, r in steps) <= 4.0
    for i in range(60):
        for j in range(i + 15, 60):
            assert _step(P, i, j)[0] > 0.4


def test_frames_carry_exact_ground_truth_and_are_deterministic():
    a = list(SyntheticSource(4, 32, 24, seed=3, depth_noise=0.01).frames())
    b = list(SyntheticSource(4, 32, 24, seed=3, depth_noise=0.01).frames())
    c = list(SyntheticSource(4, 32, 24, seed=4).frames())
    s = SyntheticSource(4, 32, 24, seed=3)
    for fa, fb, fc, T in zip(a, b, c, s.poses):
        assert fa.color.tobytes() == fb.color.tobytes() and fa.depth.tobytes() == fb.depth.tobytes()
        assert fa.color.tobytes() != fc.color.tobytes()
        np.testing.assert_array_equal(fa.gt_pose, T)
        clean = s.render(T)[1]
        noise = fa.depth - clean
        assert 0.005 < noise.std() < 0.015
        assert fa.depth.dtype == np.float32
    # a fixed real date (2026-01-01T00:00:00Z), not 1970, then 30 fps
    assert START_NS == 1_767_225_600 * 10**9
    assert [f.stamp_ns - START_NS for f in a] == [0, 33_333_333, 66_666_667, 100_000_000]


def test_texture_is_rich_enough_for_features():
    f = next(SyntheticSource(1, 160, 120).frames())
    gray = cv2.cvtColor(f.color, cv2.COLOR_RGB2GRAY)
    assert len(cv2.ORB_create(500).detect(gray)) >= 80
    assert len(np.unique(f.color.reshape(-1, 3), axis=0)) > 2000  # many colours, not flat faces
    gx = cv2.Sobel(gray.astype(np.float32), cv2.CV_32F, 1, 0)
    assert (np.abs(gx) > 8).mean() > 0.2  # gradients over much of the image


def test_synthetic_session_round_trip(tmp_path):
    out = tmp_path / "syn.mcap"
    from converters.synthetic import SyntheticOptions

    record("synthetic", out, options=SyntheticOptions(frames=5, width=32, height=24, depth_noise=0.005, seed=1),
           progress=False)
    src = SyntheticSource(5, 32, 24, seed=1, depth_noise=0.005)
    with open_session(out) as s:
        assert s.frame_count == 5 and s.has_ground_truth
        assert s.calibration.intrinsics == src.intrinsics
        for f, sf in zip(s.frames(), src.frames()):
            np.testing.assert_array_equal(f.color, sf.color)
            np.testing.assert_array_equal(f.depth, sf.depth)
            np.testing.assert_allclose(f.gt_pose, sf.gt_pose, atol=1e-12)


def test_bad_arguments():
    with pytest.raises(InputError):
        SyntheticSource(0)
    with pytest.raises(InputError, match="trajectory"):
        SyntheticSource(trajectory_kind="spiral")


def test_millimetre_depth_option():
    exact = next(SyntheticSource(2, 32, 24).frames())
    s = SyntheticSource(2, 32, 24, depth_mm=True)
    mm = next(s.frames())
    assert s.info.depth_scale == 0.001 and mm.depth.dtype == np.uint16
    np.testing.assert_array_equal(mm.depth, np.round(exact.depth * 1000).astype(np.uint16))


def test_embedded_sample_session_opens():
    from pathlib import Path

    sample = Path(__file__).resolve().parents[1] / "gslog" / "data" / "sample.mcap"
    with open_session(sample) as s:
        assert s.frame_count >= 60 and s.has_ground_truth
        assert s.metadata["source_format"] == "synthetic"
        f = next(s.frames())
        assert f.color.shape == (240, 320, 3) and f.depth.dtype == np.float32
        assert f.stamp_ns == START_NS  # made by today's recorder (a stale sample starts in 1970)
