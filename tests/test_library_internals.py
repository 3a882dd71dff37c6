"""The private internals gslog uses (gslog/library_internals.py) still do their job: fails on an
upgrade of mcap or mcap-ros2-support that renames or changes them (issue 12)."""
from __future__ import annotations

import io
from importlib.metadata import version

import numpy as np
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


def test_serialize_dynamic_writes_the_cdr_rosbags_writes():
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    msg = M.pose_stamped(1_500_000_123, "map", np.array([[0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1.0]]))
    mine = L.serialize_dynamic(M.POSE_STAMPED, M.SCHEMAS[M.POSE_STAMPED])[M.POSE_STAMPED](msg)
    T = store.types
    ref = T["geometry_msgs/msg/PoseStamped"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=500_000_123), frame_id="map"),
        pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](**msg["pose"]["position"]),
            orientation=T["geometry_msgs/msg/Quaternion"](**msg["pose"]["orientation"])))
    assert bytes(mine) == bytes(store.serialize_cdr(ref, "geometry_msgs/msg/PoseStamped"))


def test_parse_message_string_gives_fields_and_constants():
    spec = L.parse_message_string("sensor_msgs", "PointField", M.SCHEMAS[M.POINT_CLOUD2].split("MSG: sensor_msgs/PointField\n")[1])
    assert isinstance(spec, L.MessageSpecification)
    assert [f.name for f in spec.fields] == ["name", "offset", "datatype", "count"]
    assert {c.name: c.value for c in spec.constants}["FLOAT32"] == 7
