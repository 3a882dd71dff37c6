"""Runs and exports as the tools SLAM people already use read them: rosbags, evo, Open3D, plyfile."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gslog import messages as M
from gslog import run_format as R
from gslog.run_reader import open_run
from gslog.trajectory import quat_xyzw_to_matrix
from helpers import rerun_exe, rrd_archetype_rows


@pytest.fixture
def tiny(tiny_session, tiny_run):
    """(session, run file, RunResult): the shared tiny session and run (conftest.py)."""
    return tiny_session, *tiny_run


def _rosbags_messages(path: Path) -> dict[str, list]:
    """topic -> decoded messages, read by rosbags from the schemas in the file."""
    from rosbags.highlevel import AnyReader

    out: dict[str, list] = {}
    with AnyReader([path]) as reader:
        for conn, _, raw in reader.messages():
            out.setdefault(conn.topic, []).append(reader.deserialize(raw, conn.msgtype))
    return out


def _matrix(translation, rotation) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = quat_xyzw_to_matrix([rotation.x, rotation.y, rotation.z, rotation.w])
    T[:3, 3] = [translation.x, translation.y, translation.z]
    return T


def test_estimates_are_in_map_with_the_ate_alignment_to_world(tiny):
    _, run_path, result = tiny
    msgs = _rosbags_messages(run_path)
    assert {m.header.frame_id for m in msgs[R.POSE_TOPIC]} == {R.MAP_FRAME}
    assert {m.header.frame_id for m in msgs[R.MAP_DELTA_TOPIC]} == {R.MAP_FRAME}
    assert {m.header.frame_id for m in msgs[R.GROUND_TRUTH_TOPIC]} == {M.WORLD_FRAME}
    (tf,) = msgs[R.TF_STATIC_TOPIC]
    (t,) = tf.transforms
    assert (t.header.frame_id, t.child_frame_id) == (M.WORLD_FRAME, R.MAP_FRAME)
    map_in_world = _matrix(t.transform.translation, t.transform.rotation)
    np.testing.assert_allclose(map_in_world, result.ate.alignment.matrix(), atol=1e-9)
    # the corrected trajectory moved by the transform lies on the ground truth as far as the ATE says
    corrected = np.array([_matrix(m.pose.position, m.pose.orientation) for m in msgs[R.CORRECTED_TRAJECTORY_TOPIC]])
    gt = np.array([_matrix(m.pose.position, m.pose.orientation) for m in msgs[R.GROUND_TRUTH_TOPIC]])
    err = np.linalg.norm((map_in_world @ corrected)[:, :3, 3] - gt[:, :3, 3], axis=1)
    assert np.sqrt(np.mean(err ** 2)) == pytest.approx(result.ate.rmse, rel=1e-9)
    with open_run(run_path) as run:
        assert "alignment" in run.metadata[R.SUMMARY_METADATA]["map_to_world"]


def test_without_ground_truth_the_transform_is_identity_and_says_so():
    from gslog.replay import RunResult

    assert RunResult("x", ate_unavailable="the session has no ground truth").summary_metadata()["map_to_world"] \
        == "identity (the session has no ground truth)"


def test_evo_reads_the_corrected_trajectory_and_gives_the_runs_ate(tiny):
    _, run_path, result = tiny
    r = _evo("evo_ape", "mcap", run_path.name, R.GROUND_TRUTH_TOPIC, R.CORRECTED_TRAJECTORY_TOPIC, "-a",
             cwd=run_path.parent)
    assert r.returncode == 0, r.stderr
    assert _rmse(r.stdout) == pytest.approx(result.ate.rmse, abs=1e-6)
    with open_run(run_path) as run:
        traj = run.trajectory()
    msgs = _rosbags_messages(run_path)[R.CORRECTED_TRAJECTORY_TOPIC]
    assert [M.stamp_ns(m.header.stamp) for m in msgs] == traj.stamps_ns.tolist()


def _evo(*args, cwd: Path) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).parent / args[0]
    if not exe.exists():
        pytest.skip("evo is not installed (pip install evo)")
    return subprocess.run([exe, *args[1:]], cwd=cwd, capture_output=True, text=True, timeout=120)


def _rmse(stdout: str) -> float:
    return float(next(line.split()[1] for line in stdout.splitlines() if line.strip().startswith("rmse")))


def test_export_of_a_session_writes_its_ground_truth_for_evo(tiny, tmp_path, gslog_cli):
    session, run_path, result = tiny
    r = gslog_cli("export", str(session), "--tum", str(tmp_path / "gt.tum"))
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"{tmp_path / 'gt.tum'}: 8 poses"
    r = gslog_cli("export", str(run_path), "--ply", str(tmp_path / "m.ply"), "--tum", str(tmp_path / "est.tum"))
    assert r.returncode == 0, r.stderr
    ape = _evo("evo_ape", "tum", "gt.tum", "est.tum", "-a", cwd=tmp_path)
    assert ape.returncode == 0, ape.stderr
    assert _rmse(ape.stdout) == pytest.approx(result.ate.rmse, abs=1e-6)


def test_export_json_says_what_was_written(tiny, tmp_path, gslog_cli):
    import json

    session, run_path, result = tiny
    r = gslog_cli("export", str(run_path), "--ply", str(tmp_path / "m.ply"), "--tum", str(tmp_path / "t.tum"),
                  "--points", str(tmp_path / "p.ply"), "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == {"ply": str(tmp_path / "m.ply"), "splats": len(result.final_map),
                                    "tum": str(tmp_path / "t.tum"), "poses": result.frames,
                                    "points": str(tmp_path / "p.ply")}
    r = gslog_cli("export", str(session), "--tum", str(tmp_path / "gt.tum"), "--json")
    assert json.loads(r.stdout) == {"tum": str(tmp_path / "gt.tum"), "poses": 8}


def test_export_of_a_session_refuses_a_map(tiny, tmp_path, gslog_cli):
    session, _, _ = tiny
    r = gslog_cli("export", str(session), "--ply", str(tmp_path / "m.ply"))
    assert r.returncode == 2 and "no map" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "m.ply").exists()


def test_sh_degree_3_ply_passes_the_inria_loader_check(tiny, tmp_path, gslog_cli):
    from plyfile import PlyData

    _, run_path, result = tiny
    r = gslog_cli("export", str(run_path), "--ply", str(tmp_path / "m.ply"), "--tum", str(tmp_path / "t.tum"),
                  "--sh-degree", "3")
    assert r.returncode == 0, r.stderr
    v = PlyData.read(str(tmp_path / "m.ply"))["vertex"]
    # what INRIA's GaussianModel.load_ply does with max_sh_degree = 3
    rest = sorted((p.name for p in v.properties if p.name.startswith("f_rest_")), key=lambda n: int(n.split("_")[-1]))
    assert len(rest) == 3 * (3 + 1) ** 2 - 3
    assert all(np.all(v[n] == 0) for n in rest)
    names = [p.name for p in v.properties]
    assert names.index("f_rest_0") == names.index("f_dc_2") + 1 and names[-1] == "rot_3"
    np.testing.assert_array_equal(np.stack([v["x"], v["y"], v["z"]], 1), result.final_map.means)


def test_points_ply_has_colours_open3d_reads(tiny, tmp_path, gslog_cli):
    o3d = pytest.importorskip("open3d")
    from plyfile import PlyData

    _, run_path, result = tiny
    pts = tmp_path / "cloud.ply"
    r = gslog_cli("export", str(run_path), "--ply", str(tmp_path / "m.ply"), "--tum", str(tmp_path / "t.tum"),
                  "--points", str(pts))
    assert r.returncode == 0, r.stderr
    assert f"{pts}: {len(result.final_map)} points" in r.stdout
    cloud = o3d.io.read_point_cloud(str(pts))
    assert cloud.has_colors()
    np.testing.assert_allclose(np.asarray(cloud.points), result.final_map.means, atol=1e-6)
    np.testing.assert_allclose(np.asarray(cloud.colors), result.final_map.colors, atol=0.5 / 255 + 1e-6)
    v = PlyData.read(str(pts))["vertex"]
    assert [(p.name, p.val_dtype) for p in v.properties][3:] == [("red", "u1"), ("green", "u1"), ("blue", "u1")]


def test_channels_carry_rosbag2_qos_and_type_hashes(tiny):
    """rosbags reads the offered QoS of every channel; the RIHS01 hash of each standard type is the
    one ROS 2 Jazzy publishes, and gslog_msgs types get theirs from their definition."""
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import QosDurability, QosReliability
    from rosbags.typesys import Stores, get_typestore

    session, run_path, _ = tiny
    jazzy = get_typestore(Stores.ROS2_JAZZY)
    for path in (session, run_path):
        with AnyReader([path]) as reader:
            for conn in reader.connections:
                (qos,) = conn.ext.offered_qos_profiles
                assert qos.reliability == QosReliability.RELIABLE
                assert qos.durability == (QosDurability.TRANSIENT_LOCAL if conn.topic == R.TF_STATIC_TOPIC
                                          else QosDurability.VOLATILE)
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        for ch in summary.channels.values():
            name = summary.schemas[ch.schema_id].name
            h = ch.metadata["topic_type_hash"]
            assert h.startswith("RIHS01_") and len(h) == 7 + 64
            if name in jazzy.fielddefs:
                assert h == jazzy.hash_rihs01(name), name
    assert R.TF_STATIC_TOPIC in {ch.topic for ch in summary.channels.values()}


def test_viewers_without_gslog_msgs_get_the_map_as_points_and_the_camera_in_tf(tiny, tmp_path):
    _, run_path, _ = tiny
    msgs = _rosbags_messages(run_path)
    with open_run(run_path) as run:
        maps = [snap.splats for _, snap in run.events(R.MAP_SNAPSHOT_TOPIC)] + [run.map_at()]  # + the final map
        traj = run.trajectory(corrected=False)
    clouds = msgs[R.MAP_POINTS_TOPIC]
    assert len(clouds) == len(maps) > 1
    for cloud, splats in zip(clouds, maps):
        assert cloud.header.frame_id == R.MAP_FRAME and cloud.width == len(splats)
        v = np.frombuffer(cloud.data, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4")])
        np.testing.assert_array_equal(np.stack([v["x"], v["y"], v["z"]], 1), splats.means)
        rgb = np.stack([(v["rgb"] >> 16) & 255, (v["rgb"] >> 8) & 255, v["rgb"] & 255], 1) / 255
        np.testing.assert_allclose(rgb, splats.colors, atol=0.5 / 255 + 1e-6)
    tfs = [m.transforms[0] for m in msgs[R.TF_TOPIC]]
    assert {(t.header.frame_id, t.child_frame_id) for t in tfs} == {(R.MAP_FRAME, R.CAMERA_FRAME)}
    np.testing.assert_allclose([_matrix(t.transform.translation, t.transform.rotation) for t in tfs], traj.poses,
                               atol=1e-9)
    # Rerun's own MCAP loader turns the cloud into points (the packed colour stays a field, rgb) and
    # the transforms into frames
    rrd = tmp_path / "run.rrd"
    r = subprocess.run([rerun_exe(), "mcap", "convert", run_path, "-o", rrd], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    rows = rrd_archetype_rows(rrd)
    positions = rows[(R.MAP_POINTS_TOPIC, "Points3D:positions")]
    assert len(positions) == len(clouds)
    np.testing.assert_allclose(positions[-1], maps[-1].means, atol=1e-6)
    assert (R.MAP_POINTS_TOPIC, "Points3D:rgb") in rows
    assert rows[(R.TF_TOPIC, "Transform3D:child_frame")][0] == [R.CAMERA_FRAME]


def test_info_reports_like_ros2_bag_info(tiny, gslog_cli):
    import json

    from mcap.reader import make_reader

    session, _, _ = tiny
    r = gslog_cli("info", str(session), "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    with open(session, "rb") as f:
        stats = make_reader(f).get_summary().statistics
    assert d["storage"] == "mcap" and d["compression"] == ["zstd"] and d["message_encodings"] == ["cdr"]
    assert d["messages"] == stats.message_count == sum(t["count"] for t in d["topics"].values())
    assert d["start"] == "2026-01-01T00:00:00.000000000Z"  # synthetic sessions start at a real date
    assert d["end"] == "2026-01-01T00:00:00.233333333Z"  # frame 7 at 30 fps
    text = gslog_cli("info", str(session)).stdout
    assert "compression zstd, encoding cdr" in text and f"messages:     {stats.message_count}" in text
