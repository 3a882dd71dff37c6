"""Replica in the NICE-SLAM layout: frames, poses, intrinsics (cam_params.json or defaults), errors."""
from __future__ import annotations

import json

import numpy as np
import pytest

from helpers import color_image, depth_image, read_back_color, write_color, write_depth
from converters.replica import DEFAULT_CAMERA, ReplicaOptions, ReplicaSource
from gslog.errors import InputError
from converters.record import record
from gslog.session import open_session

W, H, N = 24, 16, 5


def _poses(n):
    poses = []
    for i in range(n):
        a = 0.1 * i
        T = np.eye(4)
        T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
        T[:3, 3] = [0.1 * i, -0.05 * i, 1.5 + 0.01 * i]
        poses.append(T)
    return np.array(poses)


def _replica(tmp_path, cam_params=True, n=N):
    root = tmp_path / "Replica"
    seq = root / "room0"
    for i in range(n):
        write_color(seq / "results" / f"frame{i:06d}.jpg", color_image(i, W, H))
        write_depth(seq / "results" / f"depth{i:06d}.png", depth_image(i, W, H, high=60000))
    np.savetxt(seq / "traj.txt", _poses(n).reshape(n, 16), fmt="%.17g")
    if cam_params:
        (root / "cam_params.json").write_text(json.dumps(
            {"camera": {"w": W, "h": H, "fx": 20.0, "fy": 21.0, "cx": 11.5, "cy": 7.5, "scale": 6553.5}}))
    return seq


def test_replica_round_trip(tmp_path):
    seq = _replica(tmp_path)
    out = tmp_path / "room0.mcap"
    assert record(str(seq), out, options=ReplicaOptions(fps=10.0), progress=False)["frames"] == N
    with open_session(out) as s:
        k = s.calibration.intrinsics
        assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (20.0, 21.0, 11.5, 7.5, W, H)
        assert s.metadata["source_format"] == "replica" and s.frame_count == N
        frames = list(s.frames())
        stamps, poses = s.ground_truth()
    assert [f.stamp_ns for f in frames] == [i * 100_000_000 for i in range(N)]
    np.testing.assert_array_equal(stamps, [f.stamp_ns for f in frames])
    np.testing.assert_allclose(poses, _poses(N), atol=1e-12)
    for i, f in enumerate(frames):
        np.testing.assert_array_equal(f.color, read_back_color(seq / "results" / f"frame{i:06d}.jpg"))
        raw = depth_image(i, W, H, high=60000)
        np.testing.assert_array_equal(f.depth, (raw / 6553.5).astype(np.float32))
        np.testing.assert_allclose(f.gt_pose, _poses(N)[i], atol=1e-12)


def test_defaults_without_cam_params(tmp_path):
    seq = _replica(tmp_path, cam_params=False)
    with pytest.raises(InputError, match=f"image is {W}x{H}, camera is 1200x680"):
        ReplicaSource(seq)
    assert DEFAULT_CAMERA["fx"] == 600.0 and DEFAULT_CAMERA["scale"] == 6553.5


def test_bad_inputs(tmp_path):
    seq = _replica(tmp_path)
    with pytest.raises(InputError, match="no such folder"):
        ReplicaSource(tmp_path / "missing")
    lines = (seq / "traj.txt").read_text().splitlines()
    (seq / "traj.txt").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(InputError, match="4 poses for 5 frames"):
        ReplicaSource(seq)
    (seq / "traj.txt").write_text("\n".join(lines[:-1] + ["1 2 3"]) + "\n")
    with pytest.raises(InputError, match="line 5: 3 values"):
        ReplicaSource(seq)
    (seq / "traj.txt").write_text("\n".join(lines) + "\n")
    (seq / "results" / "depth000002.png").unlink()
    with pytest.raises(InputError, match="depth000002.png: missing depth image"):
        ReplicaSource(seq)
    write_depth(seq / "results" / "depth000002.png", depth_image(2, W, H + 2))
    with pytest.raises(InputError, match=f"depth is {W}x{H + 2}, colour {W}x{H}"):
        list(ReplicaSource(seq).frames())
    (seq.parent / "cam_params.json").write_text("{}")
    with pytest.raises(InputError, match="cam_params.json"):
        ReplicaSource(seq)


def test_non_finite_pose_is_left_out_of_ground_truth(tmp_path):
    seq = _replica(tmp_path)
    lines = (seq / "traj.txt").read_text().splitlines()
    lines[1] = " ".join(["-inf"] * 16)
    (seq / "traj.txt").write_text("\n".join(lines) + "\n")
    out = tmp_path / "inf.mcap"
    assert record(str(seq), out, progress=False)["ground_truth"] == N - 1
    with open_session(out) as s:
        stamps, poses = s.ground_truth()
        assert len(stamps) == N - 1 and np.all(np.isfinite(poses))
        assert [f.gt_pose is None for f in s.frames()] == [False, True, False, False, False]
        assert s.source_metadata["invalid_poses"] == "1"
