"""RealSense converters: the real D435 .bag, a .db3 recorded by librealsense 2.59, bad files, no camera.

What is independent of the converter: the .bag's raw messages come from the ``rosbags`` package
(a pure-Python bag reader, no librealsense), the alignment reference is numpy (tests/_realsense_ref.py).
The .db3 is written by librealsense itself from frames the test chose.
"""
from __future__ import annotations

import builtins
import hashlib
import shutil

import numpy as np
import pytest

from _realsense_ref import (DB3_COLOR, DB3_DEPTH, DB3_DEPTH_UNIT, DB3_ROTATION, DB3_TRANSLATION, Camera, agreement,
                            align_depth_to_color, quaternion_matrix, read_bag, write_db3)
from helpers import SHARED_REAL
from converters.realsense import LiveSource, RecordingSource
from gslog.errors import InputError

BAG = SHARED_REAL / "librealsense_bag" / "single_depth_color_640x480.bag"
DEPTH = "/device_0/sensor_0/Depth_0"
COLOR = "/device_0/sensor_1/Color_0"


@pytest.fixture(scope="module")
def bag_messages():
    pytest.importorskip("rosbags", reason="the independent bag reader (pip install rosbags)")
    return read_bag(BAG)


def _camera(info) -> Camera:
    k = info.K
    return Camera(info.width, info.height, k[0], k[4], k[2], k[5], tuple(info.D))


def test_real_bag_frames_depth_and_intrinsics(bag_messages):
    src = RecordingSource(BAG)
    info = src.info
    assert info.source_format == "realsense-bag" and info.sequence == "single_depth_color_640x480"
    assert info.input_hash == "sha256:" + hashlib.sha256(BAG.read_bytes()).hexdigest()

    # intrinsics and distortion equal the recorded colour CameraInfo
    color_info = bag_messages[f"{COLOR}/info/camera_info"][0][1]
    k = info.calibration.intrinsics
    assert (k.width, k.height) == (640, 480) == (color_info.width, color_info.height)
    assert [k.fx, k.fy, k.cx, k.cy] == [color_info.K[0], color_info.K[4], color_info.K[2], color_info.K[5]]
    assert info.calibration.distortion_model == "plumb_bob" and color_info.distortion_model == "Brown Conrady"
    assert list(info.calibration.distortion) == list(color_info.D)
    # the depth unit is the recorded float32 option (1 mm)
    unit = bag_messages["/device_0/sensor_0/option/Depth Units/value"][0][1].data
    assert np.float32(info.depth_scale) == np.float32(unit) and info.depth_scale == 0.001

    frames = list(src.frames())
    # 2 depth frames and 1 colour frame: one RGB-D frame, stamped with the colour frame's own header stamp
    assert len(frames) == 1
    f = frames[0]
    (_, color_msg), = bag_messages[f"{COLOR}/image/data"]
    assert color_msg.encoding == "rgb8"
    assert f.stamp_ns == color_msg.header.stamp.sec * 10**9 + color_msg.header.stamp.nanosec
    assert f.color.shape == (480, 640, 3) and f.depth.shape == (480, 640) and f.depth.dtype == np.uint16
    assert np.array_equal(f.color, np.frombuffer(color_msg.data, np.uint8).reshape(480, 640, 3))

    # depth: the raw mono16 frame nearest the colour frame (#169, 0.10 s before #170's 0.27 s), aligned to colour
    raw = {m.header.seq: np.frombuffer(m.data, np.uint16).reshape(m.height, m.width)
           for _, m in bag_messages[f"{DEPTH}/image/data"]}
    assert all(m.encoding == "mono16" for _, m in bag_messages[f"{DEPTH}/image/data"])
    tf = bag_messages[f"{COLOR}/tf/0"][0][1]
    r = quaternion_matrix(tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w)
    t = (tf.translation.x, tf.translation.y, tf.translation.z)
    depth_cam = _camera(bag_messages[f"{DEPTH}/info/camera_info"][0][1])
    refs = {seq: align_depth_to_color(d, depth_cam, _camera(color_info), r, t, unit) for seq, d in raw.items()}
    assert agreement(refs[169], f.depth) > 0.99 > 0.5 > agreement(refs[170], f.depth)
    values = np.unique(f.depth[f.depth > 0])
    assert np.isin(values, raw[169]).all()  # every aligned value is a raw value: metres = raw x unit


@pytest.mark.parametrize("fraction", [0.05, 0.6, 0.999])
def test_truncated_bag_is_one_line_input_error(tmp_path, fraction):
    data = BAG.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: int(len(data) * fraction)])
    with pytest.raises(InputError) as e:
        list(RecordingSource(cut).frames())
    assert e.value.path == str(cut)
    assert "truncated or corrupt" in e.value.problem and "\n" not in str(e.value)


def test_not_a_recording(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        RecordingSource(tmp_path / "missing.bag")
    other = tmp_path / "x.mp4"
    shutil.copy(BAG, other)
    with pytest.raises(InputError, match="not a RealSense recording"):
        RecordingSource(other)


def test_db3_recording(tmp_path):
    path = tmp_path / "rec.db3"
    written = write_db3(path, n=5)
    src = RecordingSource(path)
    info = src.info
    assert info.source_format == "realsense-db3" and info.sequence == "rec"
    assert np.float32(info.depth_scale) == np.float32(DB3_DEPTH_UNIT)
    k = info.calibration.intrinsics
    assert (k.width, k.height) == (DB3_COLOR.width, DB3_COLOR.height)
    np.testing.assert_allclose([k.fx, k.fy, k.cx, k.cy], [DB3_COLOR.fx, DB3_COLOR.fy, DB3_COLOR.ppx, DB3_COLOR.ppy],
                               rtol=1e-6)
    np.testing.assert_allclose(info.calibration.distortion, DB3_COLOR.coeffs, atol=1e-7)

    frames = list(src.frames())
    assert len(frames) == 5
    r = np.asarray(DB3_ROTATION).reshape(3, 3).T  # rs stores it column-major
    for f, (stamp_ms, depth, color) in zip(frames, written):
        assert f.stamp_ns == round(stamp_ms * 1e6)
        assert np.array_equal(f.color, color)  # librealsense stores .db3 colour as PNG: lossless
        ref = align_depth_to_color(depth, DB3_DEPTH, DB3_COLOR, r, DB3_TRANSLATION, DB3_DEPTH_UNIT)
        # 64x48 pixels: many lie on a footprint edge, where librealsense's float rounding may differ
        assert agreement(ref, f.depth) > 0.85
        assert np.isin(np.unique(f.depth[f.depth > 0]), depth).all()
    # playing twice gives the same frames (pairing does not depend on thread timing)
    again = list(RecordingSource(path).frames())
    assert all(np.array_equal(a.depth, b.depth) and a.stamp_ns == b.stamp_ns for a, b in zip(frames, again))


def test_live_without_camera():
    import pyrealsense2 as rs

    if len(rs.context().query_devices()):
        pytest.skip("a RealSense camera is connected")
    with pytest.raises(InputError) as e:
        LiveSource(frames=3, duration_s=None)
    assert (e.value.path, e.value.problem) == ("realsense", "no RealSense camera connected")


def test_missing_libusb_is_named(monkeypatch):
    real_import = builtins.__import__

    def no_libusb(name, *args, **kwargs):
        if name == "pyrealsense2":
            raise ImportError("libusb-1.0.so.0: cannot open shared object file: No such file or directory")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_libusb)
    with pytest.raises(InputError) as e:
        RecordingSource(BAG)
    assert "libusb-1.0" in e.value.problem and "libusb-1.0-0" in e.value.problem


# --- end to end: `gslog record` -> session .mcap -> gslog.session reader ------------------------


def _recorded(out, src):
    from gslog.session import depth_to_metres, open_session

    expected = list(src.frames())
    with open_session(out) as s:
        assert s.metadata["source_format"] == src.info.source_format
        assert s.metadata["input_hash"] == src.info.input_hash
        assert s.calibration == src.info.calibration and not s.has_ground_truth
        frames = list(s.frames())
    assert len(frames) == len(expected)
    for f, e in zip(frames, expected):
        assert f.stamp_ns == e.stamp_ns
        assert np.array_equal(f.color, e.color)
        assert np.array_equal(f.depth, depth_to_metres(e.depth, src.info.depth_scale))  # exact, in metres
    return frames, s


def test_record_bag_end_to_end(tmp_path, gslog_cli, bag_messages):
    out = tmp_path / "bag.mcap"
    r = gslog_cli("record", BAG, "-o", out, "--no-progress")
    assert r.returncode == 0, r.stderr
    frames, s = _recorded(out, RecordingSource(BAG))
    assert len(frames) == 1 and frames[0].depth.shape == (480, 640) and s.metadata["depth_encoding"] == "16UC1"
    (_, color_msg), = bag_messages[f"{COLOR}/image/data"]
    assert np.array_equal(frames[0].color, np.frombuffer(color_msg.data, np.uint8).reshape(480, 640, 3))
    raw169 = next(np.frombuffer(m.data, np.uint16) for _, m in bag_messages[f"{DEPTH}/image/data"] if m.header.seq == 169)
    metres = np.unique(frames[0].depth[frames[0].depth > 0])
    assert np.isin(metres, (np.unique(raw169[raw169 > 0]) * 0.001).astype(np.float32)).all()


def test_record_db3_end_to_end(tmp_path, gslog_cli):
    rec = tmp_path / "rec.db3"
    write_db3(rec, n=3)
    out = tmp_path / "db3.mcap"
    r = gslog_cli("record", rec, "-o", out, "--no-progress")
    assert r.returncode == 0, r.stderr
    frames, s = _recorded(out, RecordingSource(rec))
    assert len(frames) == 3 and s.metadata["depth_encoding"] == "32FC1"  # 0.5 mm units are stored in metres


def test_record_truncated_bag_fails_cleanly(tmp_path, gslog_cli):
    cut = tmp_path / "cut.bag"
    cut.write_bytes(BAG.read_bytes()[:500_000])
    out = tmp_path / "t.mcap"
    r = gslog_cli("record", cut, "-o", out, "--no-progress")
    assert r.returncode == 2 and r.stderr.count("\n") == 1
    assert r.stderr.startswith(f"gslog: error: {cut}: librealsense cannot read it (truncated or corrupt?)")
    assert not out.exists()
