"""`gslog diff`: evo's numbers from the CLI, exit codes, tolerances, sessions, and the run-record comparisons."""
from __future__ import annotations

import json
import sys

import numpy as np
import pytest

import cli
from gslog.source_types import Calibration, SourceFrame, SourceInfo
from gslog.diff import (IDENTICAL, MapSizes, RunRecord, Settings, Tolerances, chamfer_distance, compare,
                        diff_files, format_report)
from gslog.errors import InputError
from gslog.session import write_session
from gslog.trajectory import Trajectory, read_tum, write_tum
from slam.events import KeyframeDecision, LoopCandidate, LoopEdge, SplatArrays
from slam.types import Intrinsics
from helpers import SHARED_REAL

EVO = SHARED_REAL / "evo_tum_trajectories"
GT, ORB = EVO / "fr2_desk_groundtruth.txt", EVO / "fr2_desk_ORB.txt"
GT1, EST1 = EVO / "freiburg1_xyz-groundtruth.txt", EVO / "freiburg1_xyz-rgbdslam.txt"


def run_cli(monkeypatch, capsys, *args) -> tuple[int, str, str]:
    monkeypatch.setattr(sys, "argv", ["gslog", "diff", *map(str, args)])
    with pytest.raises(SystemExit) as e:
        cli.main()
        sys.exit(0)
    out = capsys.readouterr()
    return e.value.code or 0, out.out, out.err


def test_cli_json_reproduces_evo(monkeypatch, capsys):
    code, out, _ = run_cli(monkeypatch, capsys, GT, ORB, "--json", "--max-ate", "0.01")
    r = json.loads(out)
    assert code == 0 and r["within_tolerance"]
    assert r["ate_b_wrt_a"]["pairs"] == 2174
    assert f"{r['ate_b_wrt_a']['translation_m']['rmse']:.6f}" == "0.008119"
    assert f"{r['rpe_b_wrt_a']['translation_m']['rmse']:.6f}" == "0.003490"
    code, out, _ = run_cli(monkeypatch, capsys, GT, ORB, "--json", "--align", "sim3", "--max-ate", "0.01")
    r = json.loads(out)
    assert f"{r['ate_b_wrt_a']['translation_m']['rmse']:.6f}" == "0.006123"
    assert f"{r['ate_b_wrt_a']['align']['scale']:.6f}" == "0.996970"
    code, out, _ = run_cli(monkeypatch, capsys, EVO / "freiburg1_xyz-groundtruth.txt",
                           EVO / "freiburg1_xyz-rgbdslam.txt", "--json")
    assert f"{json.loads(out)['ate_b_wrt_a']['translation_m']['rmse']:.6f}" == "0.013470"
    code, out, _ = run_cli(monkeypatch, capsys, GT, ORB, "--json", "--assoc", "tum", "--max-ate", "1")
    assert json.loads(out)["ate_b_wrt_a"]["pairs"] == 2223


def test_exit_codes_and_tolerances(monkeypatch, capsys, tmp_path):
    # identical inputs: exit 0 with the default "B reproduces A" tolerances
    code, out, _ = run_cli(monkeypatch, capsys, EST1, EST1)
    assert code == 0 and "within tolerance" in out
    # different trajectories, no tolerance given: they differ, exit 1, named in the report
    code, out, _ = run_cli(monkeypatch, capsys, GT1, EST1)
    assert code == 1 and "BEYOND TOLERANCE: max_trans" in out and "ATE B w.r.t. A" in out
    assert run_cli(monkeypatch, capsys, GT1, EST1, "--max-ate", "0.013")[0] == 1
    assert run_cli(monkeypatch, capsys, GT1, EST1, "--max-ate", "0.0135", "--max-rpe-trans", "0.006")[0] == 0
    tol = tmp_path / "tol.yaml"
    tol.write_text("max_ate: 0.013\nmax-rpe-rot: 1.0\n")
    code, out, _ = run_cli(monkeypatch, capsys, GT1, EST1, "--tolerances", tol, "--json")
    r = json.loads(out)
    assert code == 1 and [v["check"] for v in r["violations"]] == ["max_ate"]
    assert r["tolerances"] == {"max_ate": 0.013, "max_rpe_rot": 1.0}
    assert run_cli(monkeypatch, capsys, GT1, EST1, "--tolerances", tol, "--max-ate", "0.02")[0] == 0  # flag wins
    # bad input: one line, exit 2
    for args, problem in (((GT, tmp_path / "none.txt"), "no such file"),
                          ((GT, EVO / "EXPECTED_RESULTS.txt"), "expected 8 values"),
                          ((GT1, EST1, "--max-ate", "-1"), "must be >= 0")):
        code, out, err = run_cli(monkeypatch, capsys, *args)
        assert code == 2 and problem in err and len(err.strip().splitlines()) == 1
    tol.write_text("max_tea: 1\n")
    code, _, err = run_cli(monkeypatch, capsys, GT1, EST1, "--tolerances", tol)
    assert code == 2 and "unknown tolerance 'max_tea'" in err
    far = tmp_path / "far.txt"
    est = read_tum(EST1)
    write_tum(far, Trajectory(est.stamps_ns + 10**12, est.poses))
    code, _, err = run_cli(monkeypatch, capsys, GT, far)
    assert code == 2 and "no pose matches" in err


def test_exported_tum_round_trip_is_identical(tmp_path):
    est = read_tum(EVO / "freiburg1_xyz-rgbdslam.txt")
    write_tum(tmp_path / "copy.txt", est)
    r = diff_files(EVO / "freiburg1_xyz-rgbdslam.txt", tmp_path / "copy.txt")
    assert r.within_tolerance and r.sections["poses"]["translation_m"]["max"] == 0.0


def test_ground_truth_option_gives_each_ate():
    r = diff_files(ORB, ORB, Tolerances(max_ate_gt=0.0082, max_ate_gt_increase=0.0), ground_truth=GT)
    g = r.sections["ground_truth"]
    assert f"{g['ate_a']['translation_m']['rmse']:.6f}" == f"{g['ate_b']['translation_m']['rmse']:.6f}" == "0.008119"
    assert r.within_tolerance
    r = diff_files(ORB, ORB, Tolerances(max_ate_gt=0.008), ground_truth=GT)
    assert [v.check for v in r.violations] == ["max_ate_gt"]


# --- sessions -------------------------------------------------------------------------------
class _TinySource:
    """Six 8x6 RGB-D frames with ground truth, and optional perturbations."""

    def __init__(self, pose_kick_frame=None, depth_change_frame=None):
        k = Intrinsics(10.0, 10.0, 3.5, 2.5, 8, 6)
        self.info = SourceInfo("test", "tiny", Calibration(k), 0.001, "hash0", 6)
        self.kick, self.depth_change = pose_kick_frame, depth_change_frame

    def frames(self):
        for i in range(6):
            pose = np.eye(4)
            pose[:3, 3] = [0.1 * i, 0.02 * i * i, 0.0]
            c, s = np.cos(0.1 * i), np.sin(0.1 * i)
            pose[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
            if self.kick is not None and i >= self.kick:
                pose[2, 3] += 0.01
            depth = np.full((6, 8), 1000 + i, np.uint16)
            if i == self.depth_change:
                depth[2, 3] += 1
            color = np.full((6, 8, 3), 10 * i, np.uint8)
            yield SourceFrame(1_000_000_000 + i * 33_333_333, color, depth, gt_pose=pose)


def test_session_inputs(tmp_path, monkeypatch, capsys):
    base = tmp_path / "a.mcap"
    write_session(_TinySource(), base)
    write_session(_TinySource(), tmp_path / "same.mcap")
    write_session(_TinySource(pose_kick_frame=3), tmp_path / "kick.mcap")
    write_session(_TinySource(depth_change_frame=2), tmp_path / "depth.mcap")
    r = diff_files(base, tmp_path / "same.mcap")
    assert r.within_tolerance and r.divergence is None
    assert all(d["first_difference"] is None for d in r.sections["streams"].values())
    # a session against a TUM file of its ground truth
    gt = r.a.trajectory
    write_tum(tmp_path / "gt.txt", gt)
    assert diff_files(base, tmp_path / "gt.txt").within_tolerance
    assert diff_files(tmp_path / "gt.txt", base).within_tolerance
    # ground truth moved from frame 3 on: first divergence at frame 3's stamp
    r = diff_files(base, tmp_path / "kick.mcap")
    assert not r.within_tolerance
    fo = r.sections["poses"]["first_over_tolerance"]
    assert fo["frame"] == 3 and np.isclose(fo["translation_m"], 0.01)
    assert r.divergence.stamp_ns == int(gt.stamps_ns[3])
    assert r.divergence.topic in ("pose", "/ground_truth/pose", "/tf")
    # same poses, one depth pixel changed at frame 2: the depth topic diverges there, poses do not
    r = diff_files(base, tmp_path / "depth.mcap")
    assert r.sections["poses"]["first_over_tolerance"] is None
    assert r.to_dict()["divergence"] == {"stamp_ns": int(gt.stamps_ns[2]), "time": "1.066666666",
                                      "topic": "/camera/aligned_depth_to_color/image_raw"}
    assert [v.check for v in r.violations] == ["identical_streams"]
    assert "first divergence: t=1.066666666 s on /camera/aligned_depth_to_color/image_raw" in format_report(r)
    # the pose tolerance alone accepts it
    assert diff_files(base, tmp_path / "depth.mcap", Tolerances(max_trans=0.0, max_rot=1e-9)).within_tolerance
    # from the command line
    code, out, _ = run_cli(monkeypatch, capsys, base, tmp_path / "kick.mcap", "--json")
    assert code == 1 and json.loads(out)["divergence"]["stamp_ns"] == int(gt.stamps_ns[3])
    assert run_cli(monkeypatch, capsys, base, tmp_path / "kick.mcap", "--max-trans", "0.011")[0] == 0
    # an MCAP that is not a gslog file (rosbag2's nav2 example)
    code, _, err = run_cli(monkeypatch, capsys, base, EVO.parent / "evo_mcap_example" / "nav2_turtlebot.mcap")
    assert code == 2 and "without gslog session metadata" in err


# --- run-record comparisons (keyframes, loops, map, config) ---------------------------------
def _record(path, traj, **kw) -> RunRecord:
    return RunRecord(path, "run", traj, **kw)


def _splats(means):
    n = len(means)
    return SplatArrays(ids=np.arange(n), means=means, quats=np.tile([1, 0, 0, 0], (n, 1)), scales=np.ones((n, 2)),
                       colors=np.zeros((n, 3)), opacities=np.full(n, 0.5), active=np.ones(n, bool),
                       t_c=np.zeros(n), d_c=np.zeros(n), t_l=np.zeros(n))


def _kf(t, i, is_kf):
    return KeyframeDecision(t, i, is_kf, i if is_kf else -1, 0.5, 0.1, "distance" if is_kf else "")


def _cand(t, kf, cand, accepted, reason):
    return LoopCandidate(t, 0, kf, cand, "retrieval", 0.9, 50, 0.5, 0.01, accepted, reason, np.eye(4))


def test_run_record_comparisons():
    n = 8
    stamps = np.arange(n, dtype=np.int64) * 100
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n) * 0.1
    poses[:, 1, 3] = (np.arange(n) * 0.1) ** 2
    traj = Trajectory(stamps, poses)
    a = _record("a.mcap", traj,
                keyframes=[_kf(int(t), i, i % 3 == 0) for i, t in enumerate(stamps)],
                loop_candidates=[_cand(600, 2, 0, True, "accepted")],
                loop_edges=[LoopEdge(600, 2, 0, np.eye(4), np.eye(6))],
                map_sizes=MapSizes(stamps[::3], np.array([10, 20, 30]), np.array([10, 15, 20])),
                final_map=_splats(np.zeros((4, 3))),
                config={"tracking": {"iterations": 120, "lr": 0.01}, "seed": 0})
    same = compare(a, _record("b.mcap", traj, keyframes=a.keyframes, loop_candidates=a.loop_candidates,
                                loop_edges=a.loop_edges, map_sizes=a.map_sizes, final_map=a.final_map,
                                config={"tracking": {"iterations": 120, "lr": 0.01}, "seed": 0}))
    assert same.within_tolerance and same.divergence is None
    assert same.sections["map"]["final"]["identical"] and same.sections["map"]["final"]["chamfer_m"] == 0.0

    kfs = [_kf(int(t), i, i % 3 == 0 or i == 4) for i, t in enumerate(stamps)]
    b = _record("b.mcap", traj, keyframes=kfs,
                loop_candidates=[_cand(600, 2, 0, False, "overlap below threshold")], loop_edges=[],
                map_sizes=MapSizes(stamps[::3], np.array([10, 22, 30]), np.array([10, 15, 20])),
                final_map=_splats(np.full((4, 3), 0.1)),
                config={"tracking": {"iterations": 60, "lr": 0.01}, "seed": 0, "new": True})
    r = compare(a, b)
    rep = r.sections
    assert rep["keyframes"]["only_b"] == [400] and rep["keyframes"]["first_difference_ns"] == 400
    assert rep["loops"]["edges_removed"] == [[2, 0]] and rep["loops"]["first_difference_ns"] == 600
    assert rep["config"]["changed"] == {"tracking.iterations": [120, 60]} and rep["config"]["only_b"] == {"new": True}
    assert np.isclose(rep["map"]["final"]["chamfer_m"], np.sqrt(3) * 0.1)
    assert rep["map"]["sizes"]["max_count_diff"] == 2
    assert {v.check for v in r.violations} == {"same_keyframes", "same_loops", "same_config"}
    assert r.divergence.topic == "keyframes" and r.divergence.stamp_ns == 400
    text = format_report(r)
    assert "tracking.iterations: 120 -> 60" in text and "only in B 1" in text
    # tolerances as numbers instead of identity
    r = compare(a, b, Tolerances(max_map_chamfer=0.1, max_splat_count_diff=1))
    assert [v.check for v in r.violations] == ["max_map_chamfer", "max_splat_count_diff"]
    assert r.to_dict()["divergence"] == {"stamp_ns": 300, "time": "0.0000003", "topic": "map"}
    assert compare(a, b, Tolerances(max_map_chamfer=0.2, max_splat_count_diff=2)).within_tolerance


def test_unavailable_metric_is_reported_or_bad_input():
    stamps = np.arange(2, dtype=np.int64)
    traj = Trajectory(stamps, np.tile(np.eye(4), (2, 1, 1)))  # a static camera: nothing to align
    r = compare(_record("a", traj), _record("b", traj))
    assert r.within_tolerance and "unavailable" in r.sections["ate_b_wrt_a"]
    with pytest.raises(InputError, match="max_ate needs"):
        compare(_record("a", traj), _record("b", traj), Tolerances(max_ate=1.0))


def test_tolerance_mapping_and_chamfer():
    t = Tolerances.from_mapping({"max-ate": "0.5", "same_config": True}, "x")
    assert t.given() == {"max_ate": 0.5, "same_config": True}
    with pytest.raises(InputError, match="true or false"):
        Tolerances.from_mapping({"same_config": 1}, "x")
    with pytest.raises(InputError, match="must be a number"):
        Tolerances.from_mapping({"max_ate": True}, "x")
    assert IDENTICAL.merged(Tolerances(max_trans=1.0)).max_trans == 1.0
    assert chamfer_distance(np.zeros((1, 3)), np.zeros((0, 3))) == float("inf")
    p = np.random.default_rng(0).normal(size=(700, 3))
    assert np.isclose(chamfer_distance(p, p + [0.0, 0.0, 1e-3]), 1e-3, rtol=1e-6)
    assert Settings(assoc="tum").to_dict()["max_diff_s"] == 0.02


def _rerecorded(run_path, path, version: str, change=None):
    """The events of a run recorded again as format ``version`` (its map deltas coded that way),
    ``change`` applied to each map delta first."""
    from gslog import run_events as E
    from gslog import run_format as R
    from gslog.map_codec import grids_of_config
    from gslog.mcap_io import McapWriter
    from gslog.recorder import event_messages
    from gslog.run_reader import open_run
    from slam.events import MapDelta

    with open_run(run_path) as run:
        meta = {k: v for k, v in run.metadata.items() if k != R.SUMMARY_METADATA}
        events = [e for _, _, e in run.iter_events(written_order=True)]
    text = {"5": E.map_delta_v5_schema(), "6": E.SCHEMAS[E.Delta.schema]}[version]
    schemas = {**E.SCHEMAS, E.Delta.schema: text}
    with McapWriter(path, {**meta, R.RUN_METADATA: {**meta[R.RUN_METADATA], "format_version": version}},
                    schemas=schemas) as w:
        ctx = E.Context(grids_of_config(meta.get(R.CONFIG_METADATA)), version)
        for e in events:
            if isinstance(e, MapDelta) and change is not None:
                change(e)
            for topic, msg in event_messages(e, ctx):
                schema = E.TOPIC_SCHEMAS[topic]
                w.write_encoded(topic, schema, e.stamp_ns, E.encode(schema, msg, schemas[schema]))
    return path


def test_map_deltas_compare_by_what_they_decode_to_whatever_format_coded_them(tiny_run, tmp_path):
    """A run written in format 5 and the same run in format 6 have different map-delta bytes but the same
    deltas: their streams compare equal. One centre moved by a quantum in one delta is a difference."""
    from gslog import run_format as R
    from gslog.diff import load_record
    from gslog.run_reader import open_run

    path, _ = tiny_run
    v5 = _rerecorded(path, tmp_path / "v5.mcap", "5")
    with open_run(path) as a, open_run(v5) as b:
        assert [m.data for m in a.raw_messages([R.MAP_DELTA_TOPIC])] != [m.data for m in b.raw_messages([R.MAP_DELTA_TOPIC])]
    streams = [load_record(p, with_streams=True).streams for p in (path, v5)]
    assert streams[0][R.MAP_DELTA_TOPIC] == streams[1][R.MAP_DELTA_TOPIC] and len(streams[0][R.MAP_DELTA_TOPIC]) > 2

    def nudge(d):
        if d.sequence == 2 and len(d.updated):
            d.updated.means[0, 0] += np.float32(2.0 ** -10)
    changed = load_record(_rerecorded(path, tmp_path / "changed.mcap", "6", nudge), with_streams=True).streams
    differing = [i for i, (x, y) in enumerate(zip(streams[0][R.MAP_DELTA_TOPIC], changed[R.MAP_DELTA_TOPIC])) if x != y]
    assert differing and differing[0] == 2  # the changed delta is the first that differs
