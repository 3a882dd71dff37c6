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
