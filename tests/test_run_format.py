"""The run format: the CDR codec (gslog.cdr, rosbags' typestore) writes mcap_ros2's bytes, and every event
survives recording."""
from __future__ import annotations

import math

import numpy as np
import pytest
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic

from gslog import messages as M
from gslog import run_events as E
from gslog import run_format as R
from gslog.mcap_io import McapReader, recover
from gslog.recorder import RunRecorder, event_messages
from gslog.run_events import splat_array
from gslog.run_reader import EVENT_TOPICS, open_run
from helpers import has_nan, rigid, splats
from slam.events import (
    DroppedFrame, KeyframeDecision, LoopCandidate, LoopEdge, MapDelta, MapSnapshot, PoseEstimate,
    PoseGraphResult, SplatArrays, Timing, corrected_trajectory,
)

RNG = np.random.default_rng(7)


def all_events() -> list:
    """One event of every kind, with the values that are absent (NaN) somewhere."""
    t = 1_305_031_102_175_304_000
    return [
        PoseEstimate(t, 0, np.eye(4), 0, math.nan, False, np.zeros(2)),
        KeyframeDecision(t, 0, True, 0, math.nan, math.nan, "first"),
        MapDelta(t, 0, 0, 0, True, "init", splats(5), np.zeros(0, np.int64), SplatArrays.empty(),
                 np.zeros(0, np.int64), np.zeros(0, np.int64), 5, 4, 300, 0.25),
        MapSnapshot(t, 0, splats(5)),
        Timing(t, 0, "tracking", 12.5),
        PoseEstimate(t + 33_000_000, 1, rigid(RNG), 17, 0.0125, True, np.array([0.01, -0.02])),
        KeyframeDecision(t + 33_000_000, 1, False, -1, 0.95, 0.01, ""),
        MapDelta(t + 33_000_000, 1, 1, 1, False, "iteration", splats(3, 5), np.array([1, 2]), splats(2, 3),
                 np.array([0]), np.array([4]), 6, 3, 0, math.nan),
        LoopCandidate(t + 66_000_000, 2, 7, 1, "retrieval", 0.031, 57, 0.62, 0.004, True, "accepted", rigid(RNG)),
        LoopCandidate(t + 66_000_000, 2, 7, 3, "revisit", math.nan, -1, math.nan, math.nan, False,
                      "too few inliers", np.full((4, 4), np.nan)),
        LoopEdge(t + 66_000_000, 1, 7, rigid(RNG), np.diag(np.arange(1.0, 7.0))),
        PoseGraphResult(t + 66_000_000, 3.5, 0.25, 12, np.array([0, 1, 7]), np.stack([rigid(RNG) for _ in range(3)]),
                        np.stack([rigid(RNG) for _ in range(3)]), True),
        DroppedFrame(t + 99_000_000, 3),
    ]


def test_every_run_topic_has_a_schema_that_mcap_ros2_parses():
    for topic, schema in E.TOPIC_SCHEMAS.items():
        assert schema in E.SCHEMAS, topic
        assert schema in serialize_dynamic(schema, E.SCHEMAS[schema])
        assert schema in generate_dynamic(schema, E.SCHEMAS[schema])


@pytest.mark.parametrize("event", all_events(), ids=lambda e: type(e).__name__)
def test_codec_writes_the_bytes_mcap_ros2_writes_and_reads_them_back(event):
    ctx = E.Context()  # a map holding the rows a delta updates, with other values than the update's
    if isinstance(event, MapDelta) and len(event.updated):
        ctx.coder.state = splats(len(event.updated), int(event.updated.ids[0]))
    for topic, msg in event_messages(event, ctx):
        schema = E.TOPIC_SCHEMAS[topic]
        data = E.encode(schema, msg)
        assert data == serialize_dynamic(schema, E.SCHEMAS[schema])[schema](_flat(msg))
        ref = generate_dynamic(schema, E.SCHEMAS[schema])[schema](data)  # mcap_ros2 reads it too
        mine = E.decode(schema, data)
        assert E.encode(schema, vars_deep(mine)) == data
        header = ref.header if hasattr(ref, "header") else ref.transforms[0].header  # /tf: a TFMessage
        assert (vars_deep(mine).get("header") or vars_deep(mine)["transforms"][0]["header"])["stamp"]["sec"] \
            == header.stamp.sec


def _flat(value):
    """mcap_ros2's input form: nested dicts, flat lists (uint8 arrays as bytes), Python scalars."""
    if isinstance(value, dict):
        return {k: _flat(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return value.tobytes() if value.dtype == np.uint8 else value.reshape(-1).tolist()
    if isinstance(value, (list, tuple)):
        return [_flat(v) for v in value]
    return value.item() if isinstance(value, np.generic) else value


def vars_deep(ns):
    if isinstance(ns, list):
        return [vars_deep(v) for v in ns]
    if hasattr(ns, "__dict__"):
        return {k: vars_deep(v) for k, v in vars(ns).items()}
    return ns


def test_absent_values_are_empty_sequences_not_nan():
    first = PoseEstimate(0, 0, np.eye(4), 0, math.nan, False, np.zeros(2))
    (_, pose), (_, stats), (_, tf) = event_messages(first)
    assert stats["loss"] == []
    rejected = all_events()[9]
    (_, cand), = event_messages(rejected)
    assert cand["similarity"] == [] and cand["overlap"] == [] and cand["relative_pose"] == []
    assert R.optional_value(np.zeros(0)) != R.optional_value(np.zeros(0))  # NaN back in the event


def test_codec_rejects_missing_fields_and_overlong_optionals():
    msg = event_messages(Timing(0, 0, "tracking", 1.0))[0][1]
    del msg["stage"]
    with pytest.raises(ValueError, match="stage"):
        E.encode(E.Timings.schema, msg)
    stats = event_messages(PoseEstimate(0, 0, np.eye(4), 1, 0.5, True, np.zeros(2)))[1][1]
    stats["loss"] = [1.0, 2.0]
    with pytest.raises(ValueError, match="at most 1"):
        E.encode(E.Tracking.schema, stats)


def test_splat_arrays_are_flat_typed_arrays():
    s = splats(4)
    d = splat_array(s)
    assert d["means"].shape == (12,) and d["quats"].shape == (16,) and d["active"].dtype == np.bool_
    back = E.decode(E.Snapshot.schema, E.encode(E.Snapshot.schema, {"header": M.header(0, "world"), "sequence": 0,
                                                               "splats": d}))
    assert back.splats.means.dtype == np.float32 and back.splats.ids.dtype == np.int64


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return a.shape == np.shape(b) and np.allclose(a, b, rtol=0, atol=1e-12, equal_nan=True)
    if isinstance(a, SplatArrays):
        return a.equals(b)
    if isinstance(a, float) and math.isnan(a):
        return math.isnan(b)
    return a == b


def test_recorded_events_read_back_as_the_same_events(tmp_path):
    events = all_events()
    path = tmp_path / "run.mcap"
    with RunRecorder(path, {R.RUN_METADATA: {"format_version": R.FORMAT_VERSION},
                            R.CONFIG_METADATA: {"seed": "0", "tracking.max_iterations": "120"}}) as rec:
        rec.record(events)
    with open_run(path) as run:
        assert run.config == {"seed": 0, "tracking": {"max_iterations": 120}}
        back = [e for _, _, e in run.iter_events()]
        # besides events: the pose, and the standard-schema copies for viewers (/tf, the map as points)
        assert set(run.topic_counts) - {R.POSE_TOPIC, R.TF_TOPIC, R.MAP_POINTS_TOPIC} <= set(EVENT_TOPICS)
    # log-time order keeps the recording order of events that share a stamp
    assert [type(e) for e in back] == [type(e) for e in events]
    for a, b in zip(events, back):
        for name in vars(a):
            assert _same(getattr(a, name), getattr(b, name)), (type(a).__name__, name)


def test_no_nan_reaches_the_file(tmp_path):
    path = tmp_path / "run.mcap"
    with RunRecorder(path, {R.RUN_METADATA: {}}) as rec:
        rec.record(all_events())
    with McapReader(path) as r:
        for m in r.raw_messages():
            assert not has_nan(E.decode(m.schema.name, m.data, m.schema.data.decode())), m.topic


def test_a_file_without_run_metadata_is_not_a_run(tmp_path, real_data):
    from gslog.errors import InputError

    with pytest.raises(InputError, match="not a gslog run"):
        open_run(real_data / "evo_mcap_example" / "nav2_turtlebot.mcap")


def test_trajectory_follows_applied_pose_graph_corrections(tmp_path):
    T = [rigid(RNG) for _ in range(3)]
    dT = rigid(RNG)
    z = np.zeros(2)
    events = [PoseEstimate(0, 0, T[0], 0, math.nan, False, z), KeyframeDecision(0, 0, True, 0, math.nan, math.nan, "first"),
              PoseEstimate(10, 1, T[1], 5, 0.1, True, z), KeyframeDecision(10, 1, False, -1, 0.95, 0.01, ""),
              PoseEstimate(20, 2, T[2], 5, 0.1, True, z), KeyframeDecision(20, 2, True, 1, 0.5, 0.2, "covisibility"),
              PoseGraphResult(20, 1.0, 0.1, 3, np.array([0]), T[0][None], (dT @ T[0])[None], False),
              PoseEstimate(30, 3, T[2], 5, 0.1, True, z), KeyframeDecision(30, 3, False, -1, 0.95, 0.01, ""),
              PoseGraphResult(30, 1.0, 0.1, 3, np.array([0]), T[0][None], (dT @ T[0])[None], True)]
    path = tmp_path / "run.mcap"
    with RunRecorder(path, {R.RUN_METADATA: {}}) as rec:
        rec.record(events)
    with open_run(path) as run:
        raw, final = run.trajectory(corrected=False), run.trajectory()
    np.testing.assert_allclose(raw.poses, [T[0], T[1], T[2], T[2]], atol=1e-12)
    # frames anchored to keyframe 0 moved with it, once (the first result was not applied); keyframe 1 is
    # newer than the graph (decided while the back-end worked, sync_lag > 0): its frames move with keyframe 0
    np.testing.assert_allclose(final.poses, [dT @ T[0], dT @ T[1], dT @ T[2], dT @ T[2]], atol=1e-12)


def test_a_correction_that_came_frames_after_its_keyframe_moves_the_frames_tracked_before_it(tmp_path):
    """A loop's result is stamped with its keyframe (log time 10) but reached the front-end after frame
    3: frames 2 and 3, tracked against the uncorrected map, move with it too. In log-time order the
    result would sit before them, so the reader rebuilds the trajectory in the order written."""
    T = [rigid(RNG) for _ in range(4)]
    dT = rigid(RNG)
    z = np.zeros(2)
    events = [PoseEstimate(0, 0, T[0], 0, math.nan, False, z), KeyframeDecision(0, 0, True, 0, math.nan, math.nan, "first"),
              PoseEstimate(10, 1, T[1], 5, 0.1, True, z), KeyframeDecision(10, 1, True, 1, 0.5, 0.2, "covisibility"),
              PoseEstimate(20, 2, T[2], 5, 0.1, True, z), KeyframeDecision(20, 2, False, -1, 0.95, 0.01, ""),
              PoseEstimate(30, 3, T[3], 5, 0.1, True, z), KeyframeDecision(30, 3, False, -1, 0.95, 0.01, ""),
              PoseGraphResult(10, 1.0, 0.1, 3, np.array([0, 1]), np.stack([T[0], T[1]]),
                              np.stack([T[0], dT @ T[1]]), True)]
    path = tmp_path / "run.mcap"
    with RunRecorder(path, {R.RUN_METADATA: {}}) as rec:
        for i in range(4):
            rec.record_frame(i, 10 * i, events[2 * i: 2 * i + 2] + (events[8:] if i == 3 else []))
    expected = [T[0], dT @ T[1], dT @ T[2], dT @ T[3]]
    np.testing.assert_allclose(corrected_trajectory(events)[2], expected, atol=1e-12)  # what the library reports
    recover(path, tmp_path / "copy.mcap")  # a recovered copy is written in log-time order, numbered as before
    for f in (path, tmp_path / "copy.mcap"):
        with open_run(f) as run:
            np.testing.assert_allclose(run.trajectory().poses, expected, atol=1e-12)
    with open_run(path) as run:
        logged = [e for _, _, e in run.iter_events([R.TRACKING_TOPIC, R.KEYFRAME_TOPIC, R.POSE_GRAPH_TOPIC])]
    assert not np.allclose(corrected_trajectory(logged)[2][2:], expected[2:])  # log-time order would not move them
