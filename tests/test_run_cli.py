"""`gslog run` on small sessions: bad input, provenance, seeds, process layout, realtime mode."""
from __future__ import annotations

import json

import pytest

from converters.synthetic import START_NS
from gslog import run_format as R
from gslog.diff import compare_streams, load_record
from gslog.hashing import file_sha256
from gslog.replay import session_content_hash
from gslog.run_reader import open_run
from gslog.session import open_session
from helpers import IN_PROCESS, TINY, TINY_FRAMES, set_flags

TINY_IN_PROCESS = [*TINY, IN_PROCESS]  # the config of conftest's tiny_run


def sets(*extra: str) -> list[str]:
    return set_flags([*TINY_IN_PROCESS, *extra])


def test_bad_input_is_one_line_and_exit_2(tiny_session, tmp_path, gslog_cli, real_data):
    out = tmp_path / "r.mcap"
    cases = [
        (("run", tmp_path / "missing.mcap", "-o", out), "no such file"),
        (("run", real_data / "evo_mcap_example" / "nav2_turtlebot.mcap", "-o", out), "not a session"),
        (("run", tiny_session, "-o", out, "--set", "tracking.bogus=3"), "unknown config key 'tracking.bogus'"),
        (("run", tiny_session, "-o", out, "--set", "tracking.max_iterations=many"), "expected int"),
        (("run", tiny_session, "-o", out, "--set", "seed"), "is not key=value"),
        (("run", tiny_session, "-o", out, "--config", tmp_path / "none.yaml"), "no such config file"),
        (("run", tiny_session, "-o", tmp_path / "nope" / "r.mcap"), "output folder does not exist"),
        (("run", tiny_session, "-o", tiny_session), "would overwrite the input"),
    ]
    for args, words in cases:
        r = gslog_cli(*args)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        assert words in r.stderr and len(r.stderr.strip().splitlines()) == 1, (args, r.stderr)
        assert "Traceback" not in r.stderr
    assert not out.exists()


def test_a_run_file_is_not_a_session(tiny_run, tmp_path, gslog_cli):
    r = gslog_cli("run", tiny_run[0], "-o", tmp_path / "r.mcap")
    assert r.returncode == 2 and "not a session" in r.stderr


def test_session_content_hash_is_of_the_messages_not_the_file_bytes(tiny_session, tmp_path):
    from gslog.mcap_io import McapReader, McapWriter

    rewritten = tmp_path / "same.mcap"  # the same messages in other chunks, other compression
    with McapReader(tiny_session) as r, McapWriter(rewritten, r.metadata, compression="lz4", chunk_size=4096,
                                                   flush_interval_s=None) as w:
        for m in r.raw_messages():
            w.register_schema(m.schema.name, m.schema.data.decode())
            w.write_encoded(m.topic, m.schema.name, m.log_time_ns, m.data)
    assert rewritten.read_bytes() != tiny_session.read_bytes()
    assert session_content_hash(rewritten) == session_content_hash(tiny_session)
    assert file_sha256(rewritten) != file_sha256(tiny_session)
    other = tmp_path / "other.mcap"
    from converters.record import record

    from converters.synthetic import SyntheticOptions

    record("synthetic", other, options=SyntheticOptions(frames=TINY_FRAMES, width=40, height=30, seed=1), progress=False)
    assert session_content_hash(other) != session_content_hash(tiny_session)


def test_run_records_provenance_config_and_summary(tiny_session, tiny_run):
    path, result = tiny_run
    with open_run(path) as run:
        meta = run.metadata[R.RUN_METADATA]
        assert meta["session_hash"] == file_sha256(tiny_session)
        assert meta["session_content_hash"] == session_content_hash(tiny_session)
        assert meta["source_format"] == "synthetic" and meta["seed"] == "0" and meta["mode"] == "deterministic"
        for key in ("gslog_version", "torch_version", "numpy_version", "platform", "python_version"):
            assert meta[key]
        assert run.config["preset"] == "synthetic" and run.config["tracking"]["max_iterations"] == 10
        assert run.config["tracking"]["depth_weight"] == 10.0  # the synthetic preset
        summary = run.metadata[R.SUMMARY_METADATA]
        assert summary["frames"] == str(TINY_FRAMES) and summary["interrupted"] == "false"
        assert int(summary["splats"]) == len(result.final_map) == len(run.map_at())
        assert run.topic_counts[R.POSE_TOPIC] == run.topic_counts[R.GROUND_TRUTH_TOPIC] == TINY_FRAMES
        # a recording-cost timing message per frame, besides tracking and mapping
        stages = [e.stage for _, e in run.events(R.TIMING_TOPIC)]
        assert stages.count("recording") == TINY_FRAMES and stages.count("tracking") == TINY_FRAMES and "mapping" in stages
    assert result.ate is not None and result.ate.rmse == float(summary["ate_rmse_m"])


def test_cli_summary_table_and_json(tiny_session, tmp_path, gslog_cli):
    r = gslog_cli("run", tiny_session, "-o", tmp_path / "a.mcap", "--no-progress", "--frames", "3", *sets())
    assert r.returncode == 0, r.stderr
    for row in ("frames      3", "keyframes", "splats", "fps", "time split", "ATE RMSE"):
        assert row in r.stdout
    r = gslog_cli("run", tiny_session, "-o", tmp_path / "b.mcap", "--no-progress", "--frames", "3", "--json", *sets())
    d = json.loads(r.stdout)
    assert d["frames"] == 3 and d["ate"]["translation_m"]["count"] == 3 and set(d["stage_s"]) == {
        "tracking", "mapping", "recording"}


def _streams(path):
    return load_record(path, with_streams=True).streams


def test_the_run_records_the_centres_grid_of_its_camera(tiny_session, tiny_run, gslog_cli):
    """publish.means_bits 0 ("from the camera") is filled in before the run starts; the run records the
    value its map is published on, and `gslog config show` prints the same for that session; so with
    tracking.optimizer "auto" (Newton on a frame this small, without a coarser level) and mapping.iterations 0
    (20 on such a frame)."""
    from slam.config import camera_means_bits

    with open_session(tiny_session) as session:
        k = session.calibration.intrinsics
    with open_run(tiny_run[0]) as run:
        assert run.config["publish"]["means_bits"] == camera_means_bits(k.fx, k.fy) == 8
        assert run.config["tracking"]["optimizer"] == "newton"
    shown = json.loads(gslog_cli("config", "show", tiny_session, "--json", "--scale", "2").stdout)["config"]
    assert shown["publish"]["means_bits"] == 9 and shown["tracking"]["optimizer"] == "newton"
    assert shown["mapping"]["iterations"] == 20  # 0, from the frame's size


def test_another_seed_gives_another_run(tiny_session, tiny_run, tmp_path, gslog_cli):
    r = gslog_cli("run", tiny_session, "-o", tmp_path / "s1.mcap", "--no-progress", "--seed", "1", *sets())
    assert r.returncode == 0, r.stderr
    diff = compare_streams(_streams(tiny_run[0]), _streams(tmp_path / "s1.mcap"))
    # splat sampling differs from the first frame on
    assert diff[R.MAP_DELTA_TOPIC]["first_difference"] == {"index": 0, "stamp_ns": START_NS}
    assert diff[R.GROUND_TRUTH_TOPIC]["first_difference"] is None


def test_back_end_in_its_own_process_gives_the_same_messages(tiny_session, tiny_run, tmp_path):
    from gslog.replay import run

    out = tmp_path / "proc.mcap"
    result = run(tiny_session, out, overrides=[*TINY_IN_PROCESS, "backend_process=true"], progress=False)
    diff = compare_streams(_streams(tiny_run[0]), _streams(out))
    assert all(d["first_difference"] is None for d in diff.values()), diff
    assert result.final_map.equals(tiny_run[1].final_map)


def test_realtime_mode_records_every_frame_as_tracked_or_dropped(tiny_session, tmp_path, gslog_cli):
    r = gslog_cli("run", tiny_session, "-o", tmp_path / "rt.mcap", "--no-progress", "--realtime", "--json", *sets())
    assert r.returncode == 0, r.stderr
    with open_run(tmp_path / "rt.mcap") as run:
        assert run.config["mode"] == "realtime"
        tracked = run.topic_counts.get(R.POSE_TOPIC, 0)
        dropped = run.topic_counts.get(R.DROPPED_FRAME_TOPIC, 0)
        assert tracked + dropped == TINY_FRAMES and tracked >= 1
        assert json.loads(r.stdout)["dropped_frames"] == dropped


def test_a_failing_slam_leaves_the_frames_so_far_and_why(tiny_session, tmp_path, monkeypatch):
    from slam.pipeline import SlamPipeline

    from gslog.replay import run

    process = SlamPipeline.process

    def failing(self, frame):
        if frame.index == 3:
            raise RuntimeError("SLAM back-end failed:\nTraceback (most recent call last):\nValueError: the cause")
        return process(self, frame)

    monkeypatch.setattr(SlamPipeline, "process", failing)
    out = tmp_path / "failed.mcap"
    with pytest.raises(RuntimeError):
        run(tiny_session, out, overrides=TINY_IN_PROCESS, progress=False)
    with open_run(out) as r:
        assert not r.truncated
        summary = r.metadata[R.SUMMARY_METADATA]
        assert summary["error"] == "RuntimeError: SLAM back-end failed: ValueError: the cause"
        assert summary["frames"] == "3" and r.topic_counts[R.POSE_TOPIC] == 3
