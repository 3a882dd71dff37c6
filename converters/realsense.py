"""Intel RealSense sources through pyrealsense2: playback of ``.bag`` (ROS 1) / ``.db3`` (ROS 2) recordings,
and live capture from a connected camera.

Frames: one RGB-D frame per colour frame, with depth aligned to colour by ``rs.align`` and the
calibration of the colour stream (distortion as the RealSense ROS driver names it: Brown-Conrady
variants -> "plumb_bob", Kannala-Brandt -> "equidistant"; the librealsense model is kept in
``extra["realsense_distortion"]``). Depth stays raw uint16 with the depth sensor's unit as
``depth_scale``. Stamps are the colour frames' own timestamps (ms, the recorded clock domain) in ns.

Playback is deterministic: librealsense drops frames of a sensor that has not started yet, and a
pipeline pairs frames by arrival, so each stream is read by its own playback device (one sensor
each, ``set_real_time(False)``) and every colour frame is paired with the depth frame nearest in time
(the earlier one on a tie). A queue that is full blocks the playback reader inside librealsense calls
that Python is waiting on (a deadlock), so the queues never fill: a reader that gets
``QUEUE_HIGH`` frames ahead is paused and resumed once we are back to ``QUEUE_LOW``. The end of the file is
the playback status turning "stopped" while the queue stays empty; no wait is unbounded.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import click
import numpy as np

from converters.registry import SourceFormat, SourceOptions, flag
from gslog.errors import InputError
from gslog.hashing import file_sha256
from gslog.source_types import Calibration, SourceFrame, SourceInfo
from slam.types import Intrinsics

LIVE = "realsense"
QUEUE_CAPACITY = 1 << 16  # never reached: see QUEUE_HIGH
QUEUE_HIGH, QUEUE_LOW = 16, 4  # frames a playback reader may run ahead before it is paused / resumed
WAIT_MS = 200
STALL_S = 10.0  # playback that neither yields a frame nor stops for this long is reported, not waited on
LIVE_TIMEOUT_MS = 5000
LIBUSB_HINT = "needs pyrealsense2 and the system library libusb-1.0 (Debian package libusb-1.0-0)"


def _rs(what):
    """pyrealsense2, or a one-line InputError about ``what`` naming the libraries it needs."""
    try:
        import pyrealsense2 as rs
    except (ImportError, OSError) as e:  # OSError: the wheel is there, libusb-1.0.so.0 is not
        raise InputError(what, f"RealSense input {LIBUSB_HINT} ({_one_line(e)})") from None
    return rs


def _one_line(e: Exception) -> str:
    return " ".join(str(e).split())


def _depth_scale(sensor) -> float:
    """The depth unit in metres; librealsense keeps it as float32, so 0.001 comes back as 0.0010000000475."""
    return float(str(np.float32(sensor.as_depth_sensor().get_depth_scale())))


def _calibration(rs, color_profile) -> tuple[Calibration, str]:
    k = color_profile.as_video_stream_profile().get_intrinsics()
    intrinsics = Intrinsics(fx=k.fx, fy=k.fy, cx=k.ppx, cy=k.ppy, width=k.width, height=k.height)
    name = str(k.model).split(".")[-1]
    if k.model == rs.distortion.kannala_brandt4:
        return Calibration(intrinsics, "equidistant", tuple(float(c) for c in k.coeffs[:4])), name
    if k.model in (rs.distortion.none, rs.distortion.brown_conrady, rs.distortion.modified_brown_conrady,
                   rs.distortion.inverse_brown_conrady):
        return Calibration(intrinsics, "plumb_bob", tuple(float(c) for c in k.coeffs[:5])), name
    raise InputError(LIVE, f"colour distortion model {name} is not supported")


def _color_array(rs, frame) -> np.ndarray:
    """A colour frame as HxWx3 uint8 RGB (a copy: librealsense reuses its buffers)."""
    import cv2

    fmt = frame.get_profile().format()
    data = np.asanyarray(frame.get_data())
    if fmt == rs.format.rgb8:
        return data.copy()
    if fmt == rs.format.bgr8:
        return data[..., ::-1].copy()
    if fmt == rs.format.rgba8:
        return data[..., :3].copy()
    if fmt == rs.format.bgra8:
        return data[..., 2::-1].copy()
    if fmt == rs.format.yuyv:
        return cv2.cvtColor(data.reshape(frame.get_height(), frame.get_width(), 2), cv2.COLOR_YUV2RGB_YUYV)
    raise InputError(LIVE, f"colour format {fmt} is not supported (rgb8, bgr8, rgba8, bgra8, yuyv)")


def _stamp_ns(frame) -> int:
    return int(round(frame.get_timestamp() * 1e6))


class _Aligner:
    """rs.align on a (depth, colour) pair: the pair becomes one frameset through a processing block."""

    def __init__(self, rs):
        self._pair = None
        self._block = rs.processing_block(lambda f, src: src.frame_ready(src.allocate_composite_frame(list(self._pair))))
        self._out = rs.frame_queue(1, keep_frames=True)
        self._block.start(self._out)
        self._align = rs.align(rs.stream.color)

    def __call__(self, depth, color):
        self._pair = (depth, color)
        self._block.invoke(depth)
        frameset = self._out.wait_for_frame(LIVE_TIMEOUT_MS).as_frameset()
        self._pair = None
        return self._align.process(frameset).get_depth_frame()


def _nearest_depth(colors: Iterator, depths: Iterator) -> Iterator[tuple]:
    """(depth, colour) pairs: each colour frame with the depth frame nearest in time (earlier on a tie)."""
    prev, nxt = None, next(depths, None)
    for c in colors:
        t = c.get_timestamp()
        while nxt is not None and nxt.get_timestamp() <= t:
            prev, nxt = nxt, next(depths, None)
        candidates = [d for d in (prev, nxt) if d is not None]
        if not candidates:
            return
        yield min(candidates, key=lambda d: (abs(d.get_timestamp() - t), d.get_timestamp())), c


class _StreamPlayback:
    """One stream of a recording, played by its own playback device, frame by frame, until the file ends.

    ``peers`` (this one included) are the playbacks read together: each read keeps all of them throttled.
    """

    def __init__(self, rs, path: Path, stream, peers: list):
        self.rs, self.path, self.peers = rs, path, peers
        self.device = _load(rs, path)
        self.playback = self.device.as_playback()
        self.playback.set_real_time(False)
        self.sensor, self.profile = _find_stream(rs, self.device, stream, path)
        self.queue = rs.frame_queue(QUEUE_CAPACITY, keep_frames=True)
        self.paused = False
        self.sensor.open(self.profile)
        self.sensor.start(self.queue)
        peers.append(self)

    def throttle(self) -> None:
        queued = self.queue.size()
        if not self.paused and queued >= QUEUE_HIGH and self.playback.current_status() == self.rs.playback_status.playing:
            self.playback.pause()
            self.paused = True
        elif self.paused and queued <= QUEUE_LOW:
            self.playback.resume()
            self.paused = False

    def frames(self) -> Iterator:
        idle_since = time.monotonic()
        while True:
            for p in self.peers:
                p.throttle()
            ok, frame = self.queue.try_wait_for_frame(WAIT_MS)
            if ok:
                idle_since = time.monotonic()
                yield frame
            elif self.paused:
                continue  # throttle() resumes it now that the queue is empty
            elif self.playback.current_status() == self.rs.playback_status.stopped:
                ok, frame = self.queue.try_wait_for_frame(WAIT_MS)  # a frame dispatched as the reader stopped
                if not ok:
                    return
                yield frame
            elif time.monotonic() - idle_since > STALL_S:
                raise InputError(self.path, f"playback stalled: no frame and no end of file for {STALL_S:g} s")

    def close(self) -> None:
        self.sensor.stop()
        self.sensor.close()


def _load(rs, path: Path):
    try:
        return rs.context().load_device(str(path))
    except RuntimeError as e:
        raise InputError(path, f"librealsense cannot read it (truncated or corrupt?): {_one_line(e)}") from None


def _find_stream(rs, device, stream, path: Path):
    """The sensor and first profile of ``stream`` (depth must be z16)."""
    for sensor in device.query_sensors():
        for profile in sensor.get_stream_profiles():
            if profile.stream_type() == stream and profile.is_video_stream_profile():
                if stream == rs.stream.depth and profile.format() != rs.format.z16:
                    raise InputError(path, f"depth stream is {profile.format()}, expected z16")
                return sensor, profile
    raise InputError(path, f"the recording has no {str(stream).split('.')[-1]} stream")


class RecordingSource:
    """A RealSense ``.bag`` / ``.db3`` recording (see the module docstring for pairing and timing)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(self.path, "no such file")
        kind = {".bag": "realsense-bag", ".db3": "realsense-db3"}.get(self.path.suffix.lower())
        if kind is None:
            raise InputError(self.path, "not a RealSense recording (.bag or .db3)")
        self.rs = rs = _rs(self.path)
        device = _load(rs, self.path)
        depth_sensor, depth_profile = _find_stream(rs, device, rs.stream.depth, self.path)
        _, color_profile = _find_stream(rs, device, rs.stream.color, self.path)
        calibration, model = _calibration(rs, color_profile)
        self.info = SourceInfo(
            source_format=kind,
            sequence=self.path.stem,
            calibration=calibration,
            depth_scale=_depth_scale(depth_sensor),
            input_hash=file_sha256(self.path),
            extra={
                "device": _device_name(rs, device),
                "depth_stream": f"{depth_profile.as_video_stream_profile().width()}x"
                                f"{depth_profile.as_video_stream_profile().height()} z16 @ {depth_profile.fps()} fps",
                "color_stream": f"{calibration.intrinsics.width}x{calibration.intrinsics.height} "
                                f"{str(color_profile.format()).split('.')[-1]} @ {color_profile.fps()} fps",
                "realsense_distortion": model,
                "timestamps": "colour frame timestamps",
            },
        )

    def frames(self) -> Iterator[SourceFrame]:
        rs = self.rs
        peers: list[_StreamPlayback] = []
        try:
            depth = _StreamPlayback(rs, self.path, rs.stream.depth, peers)
            color = _StreamPlayback(rs, self.path, rs.stream.color, peers)
        except BaseException:
            for p in peers:
                p.close()
            raise
        try:
            # the two profiles live on two devices: give depth -> colour the recorded extrinsics
            _, color_of_depth_device = _find_stream(rs, depth.device, rs.stream.color, self.path)
            depth.profile.register_extrinsics_to(color.profile, depth.profile.get_extrinsics_to(color_of_depth_device))
            align = _Aligner(rs)
            last = None
            for d, c in _nearest_depth(color.frames(), depth.frames()):
                stamp = _stamp_ns(c)
                if last is not None and stamp <= last:
                    continue  # a repeated or backwards colour stamp: the session's time must increase
                aligned = align(d, c)
                yield SourceFrame(stamp_ns=stamp, color=_color_array(rs, c),
                                  depth=np.asanyarray(aligned.get_data()).copy())
                last = stamp
        finally:
            for p in peers:
                p.close()


def _device_name(rs, device) -> str:
    parts = [device.get_info(i) for i in (rs.camera_info.name, rs.camera_info.serial_number)
             if device.supports(i)]
    return " ".join(parts)


class LiveSource:
    """A connected camera, streaming depth (z16) and colour (rgb8) through a pipeline until it is told to stop."""

    def __init__(self, frames: int | None, duration_s: float | None, width: int = 640, height: int = 480,
                 fps: float = 30):
        self.rs = rs = _rs(LIVE)
        context = rs.context()
        if len(context.query_devices()) == 0:
            raise InputError(LIVE, "no RealSense camera connected")
        self.max_frames, self.duration_s = frames, duration_s
        self.pipeline = rs.pipeline(context)
        config = rs.config()
        config.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        try:
            profile = self.pipeline.start(config)
        except RuntimeError as e:
            raise InputError(LIVE, f"cannot stream depth and colour at {width}x{height} {fps} fps: {_one_line(e)}") from None
        device = profile.get_device()
        calibration, model = _calibration(rs, profile.get_stream(rs.stream.color))
        name = _device_name(rs, device)
        self.info = SourceInfo(
            source_format="realsense-live",
            sequence=f"realsense-{device.get_info(rs.camera_info.serial_number)}",
            calibration=calibration,
            depth_scale=_depth_scale(device.first_depth_sensor()),
            # a live stream has no input file to hash: the session names the camera instead
            input_hash=f"live:{name}",
            frame_count=frames,
            extra={"device": name, "color_stream": f"{width}x{height} rgb8 @ {fps} fps",
                   "realsense_distortion": model, "timestamps": "colour frame timestamps"},
        )

    def frames(self) -> Iterator[SourceFrame]:
        """Frames until ``frames`` / ``duration_s`` (sensor time) or Ctrl-C; the generator then ends normally."""
        rs = self.rs
        align = rs.align(rs.stream.color)
        n, first, last = 0, None, None
        try:
            while self.max_frames is None or n < self.max_frames:
                ok, frameset = self.pipeline.try_wait_for_frames(LIVE_TIMEOUT_MS)
                if not ok:
                    raise InputError(LIVE, f"no frames for {LIVE_TIMEOUT_MS / 1000:g} s (camera disconnected?)")
                aligned = align.process(frameset)
                depth, color = aligned.get_depth_frame(), aligned.get_color_frame()
                if not depth or not color:
                    continue
                stamp = _stamp_ns(color)
                if last is not None and stamp <= last:
                    continue
                first = stamp if first is None else first
                if self.duration_s is not None and stamp - first >= self.duration_s * 1e9:
                    return
                yield SourceFrame(stamp_ns=stamp, color=_color_array(rs, color),
                                  depth=np.asanyarray(depth.get_data()).copy())
                n, last = n + 1, stamp
        except KeyboardInterrupt:
            return
        finally:
            self.pipeline.stop()


@dataclass(frozen=True)
class LiveOptions(SourceOptions):
    """Live capture: stops after ``frames`` or ``duration_s`` or on Ctrl-C, leaving the writer a valid file."""

    frames: int | None = flag(None, "--frames", "live camera: stop after N", type=click.IntRange(min=1))
    duration_s: float | None = flag(None, "--duration", "live camera: stop after this many seconds",
                                    type=click.FloatRange(min=0, min_open=True))
    width: int = flag(640, "--width", "live camera: width (640)", type=click.IntRange(min=8))
    height: int = flag(480, "--height", "live camera: height (480)", type=click.IntRange(min=8))
    fps: float = flag(30, "--fps", "live camera: frame rate (30)", type=click.FloatRange(min=0, min_open=True))


FORMATS = (
    SourceFormat("realsense", "a live RealSense camera", "name", lambda s: s == LIVE,
                 lambda _, o: LiveSource(o.frames, o.duration_s, o.width, o.height, o.fps), LiveOptions),
    SourceFormat("realsense-recording", ".bag, .db3", "file", lambda s: Path(s).suffix.lower() in (".bag", ".db3"),
                 lambda path, _: RecordingSource(path)),
)
