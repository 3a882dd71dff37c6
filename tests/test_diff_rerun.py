"""gslog diff A B --rerun out.rrd: both trajectories (and keyframes, loops) overlaid in one recording."""
from __future__ import annotations

import json

import numpy as np
import rerun.chunk as rc

from gslog.diff import RunRecord, compare
from gslog.trajectory import Trajectory, read_tum
from gslog.view_diff import write_overlay
from slam.events import KeyframeDecision, LoopEdge


def _rows_and_values(rrd) -> tuple[dict, dict]:
    """(entity -> component -> rows, entity -> component -> values in frame order)."""
    rows: dict = {}
    values: dict = {}
    for chunk in rc.RrdReader(rrd).store().stream():
        rb = chunk.to_record_batch()
        frames = rb.column("frame").to_pylist() if "frame" in rb.schema.names else [None] * len(rb)
        for name in rb.schema.names:
            if ":" not in name or name.startswith("rerun.") or name in chunk.timeline_names:
                continue
            col = [(f, v) for f, v in zip(frames, rb.column(name).to_pylist()) if v is not None]
            key = ("static:" if chunk.is_static else "") + name
            rows.setdefault(chunk.entity_path, {}).setdefault(key, 0)
            rows[chunk.entity_path][key] += len(col)
            values.setdefault(chunk.entity_path, {}).setdefault(key, []).extend(col)
    for comps in values.values():
        for key in comps:
            comps[key] = [v for _, v in sorted(comps[key], key=lambda fv: -1 if fv[0] is None else fv[0])]
    return rows, values


def test_diff_rerun_overlays_two_tum_trajectories(real_data, tmp_path, gslog_cli):
    evo = real_data / "evo_tum_trajectories"
    a, b = evo / "freiburg1_xyz-groundtruth.txt", evo / "freiburg1_xyz-rgbdslam.txt"
    rrd = tmp_path / "diff.rrd"
    r = gslog_cli("diff", a, b, "--max-ate", "0.1", "--json", "--rerun", rrd)
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    pairs = report["poses"]["pairs"]
    rows, values = _rows_and_values(rrd)
    ta, tb = read_tum(a), read_tum(b)
    strip_a = np.array(values["/world/a/trajectory"]["static:LineStrips3D:strips"][0][0])
    strip_b = np.array(values["/world/b/trajectory"]["static:LineStrips3D:strips"][0][0])
    np.testing.assert_allclose(strip_a, ta.positions, atol=1e-6)
    np.testing.assert_allclose(strip_b, tb.positions, atol=1e-6)
    assert rows["/world/a/camera"]["Transform3D:translation"] == pairs
    assert rows["/world/b/camera"]["Transform3D:translation"] == pairs
    # the per-frame difference plot carries the report's numbers
    trans = np.array(values["/plots/diff/translation_m"]["Scalars:scalars"]).ravel()
    assert len(trans) == pairs
    assert np.isclose(trans.max(), report["poses"]["translation_m"]["max"])
    assert np.isclose(np.sqrt(np.mean(trans ** 2)), report["poses"]["translation_m"]["rmse"])
    # B after the report's SE(3) alignment onto A is drawn too
    m = np.array(report["ate_b_wrt_a"]["align"]["matrix"])
    aligned = np.array(values["/world/b_aligned/trajectory"]["static:LineStrips3D:strips"][0][0])
    np.testing.assert_allclose(aligned, tb.positions @ m[:3, :3].T + m[:3, 3], atol=1e-5)
    assert np.linalg.norm(aligned - strip_b, axis=1).mean() > 0.005
    assert "/log/diff" not in rows  # within tolerance, no divergence: nothing to report
    # its own layout in the viewer, beside the session's and the run's (gslog.view)
    reader = rc.RrdReader(rrd)
    assert [e.application_id for e in reader.recordings() + reader.blueprints()] == ["gslog_diff"] * 2


def test_diff_rerun_beyond_tolerance_logs_divergence_keyframes_and_loops(tmp_path):
    n = 10
    stamps = np.arange(n, dtype=np.int64) * 100_000_000
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n) * 0.1
    poses[:, 1, 3] = (np.arange(n) * 0.1) ** 2
    pb = poses.copy()
    pb[6:, 2, 3] += 0.05  # B departs from A at frame 6

    def kfs(extra):
        return [KeyframeDecision(int(t), i, i % 3 == 0 or i == extra, -1, 0.5, 0.1, "") for i, t in enumerate(stamps)]

    def numbered(decisions):
        k = 0
        for d in decisions:
            if d.is_keyframe:
                d.keyframe_id, k = k, k + 1
        return decisions

    a = RunRecord("a.mcap", "run", Trajectory(stamps, poses), keyframes=numbered(kfs(-1)),
                  loop_edges=[LoopEdge(int(stamps[9]), 3, 0, np.eye(4), np.eye(6))])
    b = RunRecord("b.mcap", "run", Trajectory(stamps, pb), keyframes=numbered(kfs(4)), loop_edges=[])
    result = compare(a, b)
    assert not result.within_tolerance
    out = write_overlay(result, tmp_path / "d.rrd")
    assert out["matched"] == n and out["violations"] == len(result.violations)
    rows, values = _rows_and_values(tmp_path / "d.rrd")
    assert rows["/world/a/keyframes"]["static:Points3D:positions"] == 1
    assert len(values["/world/a/keyframes"]["static:Points3D:positions"][0]) == 4  # frames 0, 3, 6, 9
    assert len(values["/world/b/keyframes"]["static:Points3D:positions"][0]) == 5  # and frame 4
    loop = np.array(values["/world/a/loops"]["static:LineStrips3D:strips"][0][0])
    np.testing.assert_allclose(loop, [poses[9, :3, 3], poses[0, :3, 3]])  # KF3 (frame 9) to KF0
    assert "/world/b/loops" not in rows
    assert rows["/world/b_aligned/trajectory"]["static:LineStrips3D:strips"] == 1  # B moved by the SE(3) fit
    texts = [t for row in values["/log/diff"]["TextLog:text"] for t in row]
    assert texts[0].startswith("first divergence at t=0.4") and "keyframes" in texts[0]
    assert any("same_keyframes" in t for t in texts) and any("same_loops" in t for t in texts)
    assert any("max_trans" in t for t in texts)
    trans = np.array(values["/plots/diff/translation_m"]["Scalars:scalars"]).ravel()
    np.testing.assert_allclose(trans, np.where(np.arange(n) >= 6, 0.05, 0.0), atol=1e-12)


def _write_run(path, poses, stamps, gt, keyframe_at, loop):
    """A run file (gslog's recorder) of tracked poses, keyframe decisions, a loop edge and ground truth."""
    from gslog.recorder import RunRecorder
    from gslog.run_format import RUN_METADATA
    from slam.events import PoseEstimate

    events, kf = [], 0
    for i, (t, T) in enumerate(zip(stamps.tolist(), poses)):
        events.append(PoseEstimate(t, i, T, 5, 0.1, True, np.zeros(2)))
        is_kf = i in keyframe_at
        events.append(KeyframeDecision(t, i, is_kf, kf if is_kf else -1, 0.5, 0.1, "distance" if is_kf else ""))
        kf += is_kf
    if loop:
        events.append(LoopEdge(int(stamps[-1]), kf - 1, 0, np.eye(4), np.eye(6)))
    with RunRecorder(path, {RUN_METADATA: {"format_version": "1", "session": "s.mcap"}}) as rec:
        for t, T in zip(stamps.tolist(), gt):
            rec.ground_truth(t, T)
        rec.record(events)


def test_diff_rerun_of_two_run_files_draws_ground_truth_in_their_world(tmp_path, gslog_cli):
    n = 9
    stamps = 1_000_000_000 + np.arange(n, dtype=np.int64) * 33_333_333
    gt = np.tile(np.eye(4), (n, 1, 1))
    gt[:, :3, 3] = np.stack([np.cos(np.arange(n) / 3), np.sin(np.arange(n) / 3), np.full(n, 1.5)], 1)
    est = np.linalg.inv(gt[0]) @ gt  # runs start at the identity
    est_b = est.copy()
    est_b[5:, 0, 3] += 0.02
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    _write_run(a, est, stamps, gt, (0, 4, 8), loop=True)
    _write_run(b, est_b, stamps, gt, (0, 4, 8), loop=False)
    rrd = tmp_path / "runs.rrd"
    r = gslog_cli("diff", a, b, "--max-trans", "0.01", "--rerun", rrd)
    assert r.returncode == 1, r.stderr
    rows, values = _rows_and_values(rrd)
    ground_truth = np.array(values["/world/ground_truth/trajectory"]["static:LineStrips3D:strips"][0][0])
    np.testing.assert_allclose(ground_truth, est[:, :3, 3], atol=1e-6)  # in the runs' world, not the session's
    assert len(values["/world/a/keyframes"]["static:Points3D:positions"][0]) == 3
    np.testing.assert_allclose(np.array(values["/world/a/loops"]["static:LineStrips3D:strips"][0][0]),
                               [est[8, :3, 3], est[0, :3, 3]], atol=1e-6)
    assert "/world/b/loops" not in rows
    texts = [t for row in values["/log/diff"]["TextLog:text"] for t in row]
    assert any("first divergence" in t and "pose" in t for t in texts) and any("max_trans" in t for t in texts)
    trans = np.array(values["/plots/diff/translation_m"]["Scalars:scalars"]).ravel()
    np.testing.assert_allclose(trans, np.where(np.arange(n) >= 5, 0.02, 0.0), atol=1e-9)
