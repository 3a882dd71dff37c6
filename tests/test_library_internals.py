"""The private internals gslog uses (gslog/library_internals.py) still do their job: fails on an
upgrade of mcap that renames or changes them (issue 12)."""
from __future__ import annotations

import io
from importlib.metadata import version

from mcap.reader import make_reader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import Writer

from gslog import library_internals as L
from gslog import messages as M


def test_installed_versions_are_the_known_good_ones():
    for package, known in L.KNOWN_GOOD.items():
        assert version(package).split(".")[:2] == known.split("."), (package, version(package), known)


def test_finalize_chunk_writes_the_open_chunk_now():
    buf = io.BytesIO()
    w = Writer(buf, chunk_size=1 << 20)
    w.start(profile="ros2", library="test")
    sid = w.register_schema(M.POSE_STAMPED, SchemaEncoding.ROS2, M.SCHEMAS[M.POSE_STAMPED].encode())
    cid = w.register_channel("/p", MessageEncoding.CDR, sid)
    w.add_message(cid, log_time=1, data=b"\x00\x01\x00\x00", publish_time=1)
    before = buf.tell()
    L.finalize_chunk(w)
    assert buf.tell() > before + 4  # the chunk record is out, far below chunk_size
    L.finalize_chunk(w)  # nothing open: nothing written, no error
    w.add_message(cid, log_time=2, data=b"\x00\x01\x00\x00", publish_time=2)
    w.finish()
    buf.seek(0)
    assert [m.log_time for _, _, m in make_reader(buf).iter_messages()] == [1, 2]
    assert len(make_reader(io.BytesIO(buf.getvalue())).get_summary().chunk_indexes) == 2


def _file(level: int | None) -> bytes:
    import numpy as np

    buf = io.BytesIO()
    w = Writer(buf, chunk_size=1 << 22)
    w.start(profile="ros2", library="test")
    sid = w.register_schema(M.POSE_STAMPED, SchemaEncoding.ROS2, M.SCHEMAS[M.POSE_STAMPED].encode())
    cid = w.register_channel("/p", MessageEncoding.CDR, sid)
    rng = np.random.default_rng(0)
    for i in range(400):  # compressible, not trivially: small ints in float32
        w.add_message(cid, log_time=i, data=rng.integers(0, 40, 256).astype(np.float32).tobytes(), publish_time=i)
    if level is None:
        w.finish()
    else:
        with L.zstd_level(level):
            w.finish()
    return buf.getvalue()


def test_zstd_level_sets_the_chunk_compression_level_of_mcap_writers():
    default, strong = _file(None), _file(19)
    assert len(strong) < 0.97 * len(default), (len(strong), len(default))
    read = [[(m.log_time, m.data) for _, _, m in make_reader(io.BytesIO(b)).iter_messages()] for b in (default, strong)]
    assert read[0] == read[1] and len(read[0]) == 400
    assert _file(None) == default  # the level is back to mcap's own after the block
