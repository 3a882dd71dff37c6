"""Independent references for the RealSense tests.

- ``write_db3``: a ROS 2 ``.db3`` RealSense recording made the way librealsense 2.59 records one
  (software_device + rs.recorder), with known frames, intrinsics, extrinsics and depth unit.
- ``read_bag``: the raw messages of a ROS 1 ``.bag`` read with the ``rosbags`` package (no librealsense).
- ``align_depth_to_color``: librealsense's documented depth-to-colour alignment (each depth pixel's
  corners deprojected, moved to the colour camera, projected; the covered colour pixels take the
  nearest depth), written in numpy from the intrinsics and extrinsics alone.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class Camera:
    width: int
    height: int
    fx: float
    fy: float
    ppx: float
    ppy: float
    coeffs: tuple = (0.0, 0.0, 0.0, 0.0, 0.0)  # Brown-Conrady k1 k2 p1 p2 k3


def _project(cam: Camera, p: np.ndarray) -> np.ndarray:
    x, y = p[..., 0] / p[..., 2], p[..., 1] / p[..., 2]
    k1, k2, p1, p2, k3 = cam.coeffs
    r2 = x * x + y * y
    f = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
    xd = x * f + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * f + 2 * p2 * x * y + p1 * (r2 + 2 * y * y)
    return np.stack([xd * cam.fx + cam.ppx, yd * cam.fy + cam.ppy], -1)


def align_depth_to_color(raw: np.ndarray, depth_cam: Camera, color_cam: Camera, r: np.ndarray, t,
                         depth_unit: float) -> np.ndarray:
    """Raw uint16 depth (undistorted depth camera) -> raw uint16 depth on the colour camera's pixels.

    ``r`` (3x3), ``t`` (metres): the depth -> colour transform, p_colour = r @ p_depth + t.
    """
    r, t = np.asarray(r, np.float64), np.asarray(t, np.float64)
    h, w = raw.shape
    ys, xs = np.nonzero(raw)
    z = raw[ys, xs].astype(np.float64) * depth_unit
    corners = []
    for off in (-0.5, 0.5):
        px, py = xs + off, ys + off
        pts = np.stack([(px - depth_cam.ppx) / depth_cam.fx * z, (py - depth_cam.ppy) / depth_cam.fy * z, z], -1)
        corners.append(np.floor(_project(color_cam, pts @ r.T + t) + 0.5).astype(np.int64))
    (x0, y0), (x1, y1) = corners[0].T, corners[1].T
    inside = (x0 >= 0) & (y0 >= 0) & (x1 < color_cam.width) & (y1 < color_cam.height)
    out = np.full((color_cam.height, color_cam.width), np.iinfo(np.uint32).max, np.uint32)
    vals = raw[ys, xs].astype(np.uint32)
    span_x, span_y = int((x1 - x0)[inside].max(initial=0)), int((y1 - y0)[inside].max(initial=0))
    for dy in range(span_y + 1):
        for dx in range(span_x + 1):
            m = inside & (x0 + dx <= x1) & (y0 + dy <= y1)
            np.minimum.at(out, (y0[m] + dy, x0[m] + dx), vals[m])
    out[out == np.iinfo(np.uint32).max] = 0
    return out.astype(np.uint16)


def quaternion_matrix(x, y, z, w) -> np.ndarray:
    n = np.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def agreement(a: np.ndarray, b: np.ndarray) -> float:
    """Fraction of pixels where two depth images are equal (0 counted too)."""
    return float(np.mean(a == b))


# --- a .db3 recording, written by librealsense itself ------------------------------------------

DB3_DEPTH = Camera(64, 48, 52.0, 51.0, 31.2, 23.7)
DB3_COLOR = Camera(64, 48, 60.5, 60.25, 32.3, 24.1, (0.02, -0.01, 0.001, -0.002, 0.0))
DB3_ROTATION = (0.9998, 0.0175, -0.0087, -0.0174, 0.9998, 0.0044, 0.0088, -0.0043, 0.99995)  # column-major, as rs stores it
DB3_TRANSLATION = (0.015, -0.001, 0.0005)
DB3_DEPTH_UNIT = 0.0005


def _intrinsics(rs, cam: Camera):
    k = rs.intrinsics()
    k.width, k.height, k.fx, k.fy, k.ppx, k.ppy = cam.width, cam.height, cam.fx, cam.fy, cam.ppx, cam.ppy
    k.model = rs.distortion.brown_conrady
    k.coeffs = list(cam.coeffs)
    return k


def db3_frames(n: int):
    """The frames the recording holds: (timestamp ms, depth uint16, colour RGB uint8)."""
    yy, xx = np.mgrid[0:48, 0:64]
    out = []
    for k in range(n):
        depth = (1600 + 8 * xx + 5 * yy + 40 * k).astype(np.uint16)
        depth[:4, :4] = 0
        color = np.stack([(xx * 4 + k * 9) % 256, (yy * 5) % 256, np.full_like(xx, 30 * k % 256)], -1).astype(np.uint8)
        out.append((1000.0 + 33.25 * k, depth, color))
    return out


def write_db3(path: Path, n: int = 5) -> list:
    """Record ``n`` depth+colour frames to ``path`` (a ROS 2 .db3) through librealsense; returns them."""
    import pyrealsense2 as rs

    frames = db3_frames(n)
    dev = rs.software_device()
    depth_sensor, color_sensor = dev.add_sensor("Stereo Module"), dev.add_sensor("RGB Camera")
    profiles = []
    for sensor, cam, stream, fmt, bpp, uid in ((depth_sensor, DB3_DEPTH, rs.stream.depth, rs.format.z16, 2, 0),
                                              (color_sensor, DB3_COLOR, rs.stream.color, rs.format.rgb8, 3, 1)):
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = stream, 0, uid, cam.width, cam.height, 30, bpp, fmt
        vs.intrinsics = _intrinsics(rs, cam)
        profiles.append(sensor.add_video_stream(vs).as_video_stream_profile())
    depth_sensor.add_read_only_option(rs.option.depth_units, DB3_DEPTH_UNIT)
    extrinsics = rs.extrinsics()
    extrinsics.rotation, extrinsics.translation = list(DB3_ROTATION), list(DB3_TRANSLATION)
    profiles[0].register_extrinsics_to(profiles[1], extrinsics)
    recorder = rs.recorder(str(path), dev)
    queue = rs.frame_queue(4 * n + 4, keep_frames=True)
    for sensor, profile in zip((depth_sensor, color_sensor), profiles):
        sensor.open(profile)
        sensor.start(queue)
    for k, (stamp, depth, color) in enumerate(frames):
        for sensor, profile, data, bpp in ((depth_sensor, profiles[0], depth, 2), (color_sensor, profiles[1], color, 3)):
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride = data, bpp, data.shape[1] * bpp
            f.timestamp, f.domain, f.frame_number, f.profile = stamp, rs.timestamp_domain.hardware_clock, k, profile
            if sensor is depth_sensor:
                f.depth_units = DB3_DEPTH_UNIT
            sensor.on_video_frame(f)
    deadline = time.monotonic() + 5
    while queue.size() < 2 * n and time.monotonic() < deadline:  # the recorder writes from the sensors' threads
        time.sleep(0.01)
    for sensor in (depth_sensor, color_sensor):
        sensor.stop()
        sensor.close()
    recorder.pause()
    del recorder
    return frames


# --- raw messages of a ROS 1 bag ---------------------------------------------------------------


def read_bag(path: Path) -> dict:
    """Topic -> [(log time ns, message)] for the RealSense topics the tests compare against."""
    from rosbags.rosbag1 import Reader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    known = {"sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo", "std_msgs/msg/Float32",
             "geometry_msgs/msg/Transform"}
    out: dict = {}
    with Reader(path) as reader:
        conns = [c for c in reader.connections if c.msgtype in known]
        for conn, t, raw in reader.messages(connections=conns):
            out.setdefault(conn.topic, []).append((t, store.deserialize_ros1(raw, conn.msgtype)))
    return out
