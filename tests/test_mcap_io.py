"""The MCAP layer: ROS 2 encoding round trip, custom schemas, truncated files, recover, error handling."""
import os
import signal
import time

import numpy as np
import pytest

from gslog import messages as M
from gslog.errors import InputError
from gslog.mcap_io import McapReader, McapWriter, sigint_held, recover

DELTA = "gslog_msgs/msg/MapDelta"
DELTA_TEXT = M.msgdef(
    "uint32 frame\nfloat32[] values\nItem[] items\n",
    ("gslog_msgs/Item", "string name\nfloat64 v\n"),
)


def _write(path, n=20, **kw):
    rng = np.random.default_rng(1)
    with McapWriter(path, {"test": {"k": "v"}}, schemas={DELTA: DELTA_TEXT}, **kw) as w:
        for i in range(n):
            img = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
            w.write(M.COLOR_TOPIC, M.IMAGE, 1000 + i, M.image(1000 + i, "cam", img))
            w.write("/delta", DELTA, 1000 + i, {"frame": i, "values": np.arange(3, dtype=np.float32) + i,
                                                 "items": [{"name": f"n{i}", "v": i / 2}]})
    return w


def test_round_trip_custom_schema_and_order(tmp_path):
    p = tmp_path / "a.mcap"
    _write(p)
    with McapReader(p) as r:
        assert not r.truncated
        assert r.metadata == {"test": {"k": "v"}}
        assert r.topic_counts() == {M.COLOR_TOPIC: 20, "/delta": 20}
        assert r.topic_schemas()["/delta"] == DELTA
        assert r.time_range() == (1000, 1019)
        times = [t for _, t, _ in r.messages()]
        assert times == sorted(times)
        deltas = [m for topic, _, m in r.messages(["/delta"])]
    assert [d.frame for d in deltas] == list(range(20))
    assert deltas[3].values == [3.0, 4.0, 5.0] and deltas[3].items[0].name == "n3"


def test_image_arrays_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    arrays = [rng.integers(0, 256, (5, 7, 3), dtype=np.uint8), rng.integers(0, 65536, (5, 7), dtype=np.uint16),
              rng.random((5, 7), dtype=np.float32)]
    p = tmp_path / "img.mcap"
    with McapWriter(p) as w:
        for i, a in enumerate(arrays):
            w.write(f"/img{i}", M.IMAGE, i, M.image(i, "cam", a))
    with McapReader(p) as r:
        back = {topic: M.image_array(m) for topic, _, m in r.messages()}
    for i, a in enumerate(arrays):
        assert back[f"/img{i}"].dtype == a.dtype
        np.testing.assert_array_equal(back[f"/img{i}"], a)


def test_truncated_file_keeps_complete_chunks_and_recovers(tmp_path):
    p = tmp_path / "full.mcap"
    # tiny chunks: each message closes one, so a cut keeps all messages before the cut chunk
    _write(p, n=40, chunk_size=1, flush_interval_s=None)
    data = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with McapReader(cut) as r:
        assert r.truncated
        counts = r.topic_counts()
        assert r.metadata == {"test": {"k": "v"}}
        frames = [m.frame for _, _, m in r.messages(["/delta"])]
    assert 10 < counts[M.COLOR_TOPIC] < 40
    assert frames == list(range(len(frames)))
    fixed = tmp_path / "fixed.mcap"
    assert recover(cut, fixed)["counts"] == counts
    with McapReader(fixed) as r:
        assert not r.truncated and r.topic_counts() == counts and r.metadata == {"test": {"k": "v"}}


def test_periodic_flush_puts_data_on_disk(tmp_path):
    p = tmp_path / "live.mcap"
    w = McapWriter(p, flush_interval_s=0.1)
    w.write(M.COLOR_TOPIC, M.IMAGE, 5, M.image(5, "cam", np.zeros((4, 4, 3), np.uint8)))
    time.sleep(0.5)  # no further writes: the background flush must still close the chunk
    assert not p.exists() and w.partial_path.name.startswith("live.mcap.")  # written beside, renamed at the end
    with McapReader(w.partial_path) as r:  # the file has no footer yet
        assert r.truncated and r.topic_counts() == {M.COLOR_TOPIC: 1}
    w.close()
    assert not w.partial_path.exists()
    with McapReader(p) as r:
        assert not r.truncated and r.topic_counts() == {M.COLOR_TOPIC: 1}


def test_error_removes_output_unless_kept(tmp_path):
    p = tmp_path / "bad.mcap"
    with pytest.raises(RuntimeError):
        with McapWriter(p) as w:
            w.write(M.COLOR_TOPIC, M.IMAGE, 1, M.image(1, "cam", np.zeros((4, 4, 3), np.uint8)))
            raise RuntimeError("boom")
    assert not p.exists()
    with pytest.raises(RuntimeError):
        with McapWriter(p, keep_on_error=True) as w:
            w.write(M.COLOR_TOPIC, M.IMAGE, 1, M.image(1, "cam", np.zeros((4, 4, 3), np.uint8)))
            raise RuntimeError("boom")
    with McapReader(p) as r:
        assert not r.truncated and r.topic_counts() == {M.COLOR_TOPIC: 1}


def test_keyboard_interrupt_finishes_file(tmp_path):
    p = tmp_path / "int.mcap"
    with pytest.raises(KeyboardInterrupt):
        with McapWriter(p) as w:
            w.write(M.COLOR_TOPIC, M.IMAGE, 1, M.image(1, "cam", np.zeros((4, 4, 3), np.uint8)))
            raise KeyboardInterrupt
    with McapReader(p) as r:
        assert not r.truncated and r.topic_counts() == {M.COLOR_TOPIC: 1}


def test_schema_misuse_and_bad_files(tmp_path):
    with McapWriter(tmp_path / "x.mcap") as w:
        with pytest.raises(ValueError, match="not registered"):
            w.write("/x", "pkg/msg/Unknown", 0, {})
        w.register_schema(DELTA, DELTA_TEXT)
        with pytest.raises(ValueError, match="different"):
            w.register_schema(DELTA, "uint8 x\n")
    with pytest.raises(InputError, match="no such file"):
        McapReader(tmp_path / "missing.mcap")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello, not an mcap")
    with pytest.raises(InputError, match="not an MCAP"):
        McapReader(junk)


def test_reads_rosbag2_file():
    """A file written by rosbag2 (shared real data) reads through the same layer."""
    from pathlib import Path

    p = Path(__file__).resolve().parents[2] / "shared/data/real/evo_mcap_example/nav2_turtlebot.mcap"
    if not p.exists():
        pytest.skip(f"{p} not present")
    with McapReader(p) as r:
        counts = r.topic_counts()
        topic, _, msg = next(r.messages(["/tf"]))
    assert counts["/tf"] > 0 and hasattr(msg, "transforms")


def test_truncated_file_with_out_of_order_chunks_is_sorted(tmp_path):
    p = tmp_path / "ooo.mcap"
    times = [50, 10, 40, 20, 30, 60, 70, 80]
    with McapWriter(p, schemas={DELTA: DELTA_TEXT}, chunk_size=1, flush_interval_s=None) as w:
        for i, t in enumerate(times):
            w.write("/delta", DELTA, t, {"frame": i, "values": [], "items": []})
    cut = tmp_path / "ooo_cut.mcap"
    cut.write_bytes(p.read_bytes()[:-200])  # drop the summary and footer
    with McapReader(cut) as r:
        assert r.truncated
        got = [t for _, t, _ in r.messages()]
    assert got == sorted(got) and len(got) >= 6 and set(got) <= set(times)


@pytest.fixture
def python_sigint():
    """Python's own Ctrl-C handler, also when the tests were started with SIGINT ignored (nohup, &)."""
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, inherited)


def test_ctrl_c_during_a_write_waits_for_the_write_then_interrupts(tmp_path, python_sigint):
    done = []
    with pytest.raises(KeyboardInterrupt):
        with sigint_held():
            os.kill(os.getpid(), signal.SIGINT)  # delivered now, held back ...
            done.append(True)  # ... so the write goes on to its end
    assert done and signal.getsignal(signal.SIGINT) is signal.default_int_handler
    path = tmp_path / "held.mcap"
    img = np.zeros((2, 2, 3), np.uint8)
    with pytest.raises(KeyboardInterrupt):
        with McapWriter(path, flush_interval_s=None) as w:
            w.write(M.COLOR_TOPIC, M.IMAGE, 1, M.image(1, "cam", img))
            add = w._w.add_message

            def interrupted_add(**kw):  # Ctrl-C lands in the middle of adding the second message
                os.kill(os.getpid(), signal.SIGINT)
                add(**kw)

            w._w.add_message = interrupted_add
            w.write(M.COLOR_TOPIC, M.IMAGE, 2, M.image(2, "cam", img))
            done.append("after")  # not reached: the interrupt is raised when the write is complete
    assert done == [True]
    with McapReader(path) as r:
        assert not r.truncated and [t for _, t, _ in r.messages()] == [1, 2]


def test_ctrl_c_while_a_frame_is_recorded_writes_the_whole_frame_and_counts_it(tmp_path, python_sigint, monkeypatch):
    from gslog import run_events as E
    from gslog import run_format as R
    from gslog.recorder import RunRecorder
    from slam.events import PoseEstimate

    encode = E.encode

    def interrupted_encode(schema, msg):  # Ctrl-C lands while the frame's messages are being encoded
        os.kill(os.getpid(), signal.SIGINT)
        return encode(schema, msg)

    path = tmp_path / "run.mcap"
    with pytest.raises(KeyboardInterrupt):
        with RunRecorder(path, {}) as rec:
            monkeypatch.setattr(E, "encode", interrupted_encode)
            rec.record([PoseEstimate(10 + i, i, np.eye(4), 5, 0.1, True, np.zeros(2)) for i in range(3)])
    assert rec.poses == 3  # what the run's summary counts as frames is what the file holds
    with McapReader(path) as r:
        assert not r.truncated and r.topic_counts()[R.POSE_TOPIC] == 3


def _records(path):
    """Everything a reader sees of a file but its chunking: header, schemas, channels and messages in file
    order, then metadata and attachments in file order (they stand outside chunks, so between them and
    the messages the order is the chunking's)."""
    from mcap.reader import make_reader
    from mcap.records import Attachment, Channel, DataEnd, Header, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    out, loose = [], []
    with open(path, "rb") as f:
        for rec in StreamReader(f).records:
            if isinstance(rec, DataEnd):
                break
            if isinstance(rec, (Metadata, Attachment)):
                loose.append(rec)
            elif isinstance(rec, (Header, Schema, Channel)):
                out.append(rec)
            elif isinstance(rec, Message):
                out.append((rec.channel_id, rec.sequence, rec.log_time, rec.publish_time, rec.data))
    with open(path, "rb") as f:
        chunks = len(make_reader(f).get_summary().chunk_indexes)
    return out + loose, chunks


def test_compact_level_rewrites_a_finished_file_smaller_with_every_record_kept(tmp_path):
    """A run is written in small chunks (flushed as it goes); finished with ``compact_level`` it is
    rewritten in size-bound chunks at that zstd level: the same records in the same order, fewer
    bytes, and no temporary file left."""
    plain, compacted = tmp_path / "plain.mcap", tmp_path / "compact.mcap"
    for path, level in ((plain, None), (compacted, 19)):
        with McapWriter(path, {"test": {"k": "v"}}, schemas={DELTA: DELTA_TEXT}, flush_interval_s=None,
                        compact_level=level) as w:
            rng = np.random.default_rng(1)
            for i in range(60):
                w.write("/delta", DELTA, 1000 + i, {"frame": i, "values": rng.integers(0, 9, 200).astype(np.float32),
                                                     "items": [{"name": f"n{i}", "v": i / 2}]})
                w.write(M.COLOR_TOPIC, M.IMAGE, 999 + i, M.image(999 + i, "cam", np.full((8, 8, 3), i, np.uint8)))
                if i % 5 == 4:
                    w.flush()  # what the recorder's timer does twice a second
            w.add_metadata("summary", {"frames": "60"})
    (a, chunks_a), (b, chunks_b) = _records(plain), _records(compacted)
    assert a == b and len(a) > 120
    assert chunks_a == 12 and chunks_b == 1
    assert compacted.stat().st_size < 0.8 * plain.stat().st_size
    assert sorted(p.name for p in tmp_path.iterdir()) == ["compact.mcap", "plain.mcap"]
    with McapReader(compacted) as r:
        assert r.metadata == {"test": {"k": "v"}, "summary": {"frames": "60"}}
        assert r.topic_counts() == {M.COLOR_TOPIC: 60, "/delta": 60}
