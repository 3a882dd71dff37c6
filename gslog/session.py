"""Session files: writing a gslog.source_types.Source to one .mcap, and reading it back as RGB-D frames.

Writing: ``write_session(source, out_path, color_format=None)`` writes, per frame and at the frame's
sensor time (log time = header stamp, ns):
- colour on ``COLOR_TOPIC`` as sensor_msgs/Image rgb8 (raw, lossless), or on
  ``COLOR_COMPRESSED_TOPIC`` as sensor_msgs/CompressedImage when ``color_format`` is "jpeg"/"png"
  or when the source hands over already-encoded bytes (kept byte for byte);
- depth on ``DEPTH_TOPIC`` as sensor_msgs/Image: 16UC1 millimetres when the source depth is uint16
  with a 1 mm unit, else 32FC1 metres (uint16 raw converted by ``depth_to_metres``); non-finite or
  negative depth is written as 0 (invalid);
- sensor_msgs/CameraInfo on ``COLOR_INFO_TOPIC`` and ``DEPTH_INFO_TOPIC`` (same calibration: depth is
  aligned to colour);
- ground truth, when the frame has it: geometry_msgs/PoseStamped camera-to-world on
  ``GROUND_TRUTH_TOPIC`` (frame "world") and a tf2_msgs/TFMessage world -> camera_color_optical_frame
  on ``TF_TOPIC``.
Metadata records ``gslog.session`` (written before the first frame), ``gslog.source``
(SourceInfo.extra) and ``gslog.session_summary`` (after the last frame or on Ctrl-C; absent from a
killed recording); their keys are listed in docs/format.md. Frame stamps must
increase strictly.
The writer discards the output on an error and finishes it on Ctrl-C (gslog.mcap_io).

Reading: ``open_session(path) -> SessionReader`` with ``.calibration``, ``.metadata``,
``.frame_count``, ``.has_ground_truth``, ``.ground_truth()`` -> (stamps_ns int64 (M,), poses
(M,4,4) camera-to-world) and ``.frames()`` yielding ``SessionFrame(index, stamp_ns, color HxWx3
uint8 RGB, depth HxW float32 metres (0 = invalid), gt_pose 4x4 or None)``. A frame is a colour
message; depth and ground truth are matched to it by equal stamp. Truncated sessions (a killed
recording) are read too, up to their last complete chunk.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np

from gslog.source_types import Calibration, Source, SourceInfo
from gslog import __version__
from gslog import messages as M
from gslog.errors import InputError
from gslog.mcap_io import McapReader, McapWriter

FORMAT_VERSION = "1"
SESSION_METADATA = "gslog.session"
SOURCE_METADATA = "gslog.source"
SUMMARY_METADATA = "gslog.session_summary"
MM = 0.001


def is_millimetres(depth_scale: float) -> bool:
    """A 1 mm depth unit, also when it went through float32 (RealSense reports 0.001f)."""
    return abs(depth_scale / MM - 1.0) < 1e-6


def depth_to_metres(raw: np.ndarray, depth_scale: float) -> np.ndarray:
    """Raw depth units -> float32 metres (the one conversion used for writing and for tests)."""
    if raw.dtype == np.float32:
        d = raw.copy()
    else:
        d = (raw.astype(np.float64) * depth_scale).astype(np.float32)
    d[~np.isfinite(d) | (d < 0)] = 0.0
    return d


def _converter_version(info: SourceInfo) -> str:
    return f"gslog {__version__} converters.{info.source_format}"


def _check_frame(info: SourceInfo, i: int, color, depth, color_format) -> None:
    k = info.calibration.intrinsics
    where = f"{info.sequence} frame {i}"
    if depth.shape != (k.height, k.width):
        raise InputError(where, f"depth is {depth.shape[1]}x{depth.shape[0]}, calibration is {k.width}x{k.height}")
    if color_format is None and (color.shape[:2] != (k.height, k.width) or color.ndim != 3 or color.dtype != np.uint8):
        raise InputError(where, f"colour is {color.shape} {color.dtype}, expected {k.height}x{k.width}x3 uint8")


def _encode_color(rgb: np.ndarray, fmt: str, jpeg_quality: int) -> bytes:
    ext, params = (".jpg", [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality]) if fmt == "jpeg" else (".png", [])
    ok, buf = cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise ValueError(f"could not encode colour as {fmt}")
    return buf.tobytes()


class _FrameWriter:
    """Writes the messages of one frame after another and keeps the counts for the metadata."""

    def __init__(self, w: McapWriter, info: SourceInfo, color_format: str | None, jpeg_quality: int):
        self.w, self.info, self.color_format, self.jpeg_quality = w, info, color_format, jpeg_quality
        self.depth_mm = is_millimetres(info.depth_scale)
        self.n = self.n_gt = 0
        self.color_enc = self.last_t = None
        self.meta = {
            "format_version": FORMAT_VERSION,
            "source_format": info.source_format,
            "sequence": info.sequence,
            "converter_version": _converter_version(info),
            "depth_units": "millimetres" if self.depth_mm else "metres",
            "depth_encoding": "16UC1" if self.depth_mm else "32FC1",
            "depth_unit_m": repr(float(info.depth_scale)),
            "input_hash": info.input_hash,
        }
        if info.frame_count is not None:
            self.meta["expected_frames"] = str(info.frame_count)

    def summary(self, interrupted: bool) -> dict:
        return {"frame_count": str(self.n), "ground_truth_poses": str(self.n_gt),
                "color_encoding": self.color_enc, "interrupted": str(interrupted).lower()}

    def add(self, i: int, f) -> None:
        info, w = self.info, self.w
        where = f"{info.sequence} frame {i}"
        t = int(f.stamp_ns)
        if self.last_t is not None and t <= self.last_t:
            raise InputError(where, f"stamp {t} ns is not after the previous {self.last_t} ns")
        _check_frame(info, i, f.color, f.depth, f.color_format)
        if self.depth_mm and f.depth.dtype != np.uint16:
            raise InputError(where, "depth unit is 1 mm but depth is not uint16")
        fmt = f.color_format or self.color_format or "rgb8"
        if self.color_enc is not None and fmt != self.color_enc:
            raise InputError(where, f"colour changes from {self.color_enc} to {fmt}")
        if fmt == "rgb8":
            w.write(M.COLOR_TOPIC, M.IMAGE, t, M.image(t, M.COLOR_OPTICAL_FRAME, f.color))
        else:
            data = f.color if f.color_format is not None else _encode_color(f.color, fmt, self.jpeg_quality)
            w.write(M.COLOR_COMPRESSED_TOPIC, M.COMPRESSED_IMAGE, t, M.compressed_image(t, M.COLOR_OPTICAL_FRAME, data, fmt))
        depth = f.depth if self.depth_mm else depth_to_metres(f.depth, info.depth_scale)
        w.write(M.DEPTH_TOPIC, M.IMAGE, t, M.image(t, M.COLOR_OPTICAL_FRAME, depth))
        cam = M.camera_info(t, M.COLOR_OPTICAL_FRAME, info.calibration)
        w.write(M.COLOR_INFO_TOPIC, M.CAMERA_INFO, t, cam)
        w.write(M.DEPTH_INFO_TOPIC, M.CAMERA_INFO, t, cam)
        if f.gt_pose is not None:
            T = np.asarray(f.gt_pose, dtype=np.float64)
            if not np.all(np.isfinite(T)):
                raise InputError(where, "ground-truth pose is not finite")
            w.write(M.GROUND_TRUTH_TOPIC, M.POSE_STAMPED, t, M.pose_stamped(t, M.WORLD_FRAME, T))
            w.write(M.TF_TOPIC, M.TF_MESSAGE, t, M.tf_message(t, M.WORLD_FRAME, M.COLOR_OPTICAL_FRAME, T))
            self.n_gt += 1
        self.color_enc, self.last_t = fmt, t
        self.n += 1


def write_session(
    source: Source,
    out_path: str | os.PathLike,
    *,
    color_format: str | None = None,
    jpeg_quality: int = 95,
    on_frame: Callable[[int], None] | None = None,
) -> dict:
    """Write every frame of ``source`` to ``out_path``; returns {"frames", "ground_truth", "path"}.

    ``color_format``: None (raw rgb8), "jpeg" or "png". ``on_frame(i)`` is called after each frame
    (progress bars). Raises InputError (and leaves no file) when a frame is bad; on Ctrl-C the
    frames so far are kept in a finished file (none: no file) and KeyboardInterrupt propagates.
    """
    if color_format not in (None, "jpeg", "png"):
        raise ValueError("color_format must be None, 'jpeg' or 'png'")
    info = source.info
    out_path = Path(out_path)
    with McapWriter(out_path) as w:
        fw = _FrameWriter(w, info, color_format, jpeg_quality)
        # What is known up front goes first (a killed recording keeps it); the counts go last.
        w.add_metadata(SESSION_METADATA, fw.meta)
        w.add_metadata(SOURCE_METADATA, dict(info.extra))
        try:
            for i, f in enumerate(source.frames()):
                fw.add(i, f)
                if on_frame is not None:
                    on_frame(i)
        except KeyboardInterrupt:
            if fw.n == 0:
                w.discard()
            else:
                w.add_metadata(SUMMARY_METADATA, fw.summary(interrupted=True))
            raise
        if fw.n == 0:
            raise InputError(info.sequence, "no frames to record")
        w.add_metadata(SUMMARY_METADATA, fw.summary(interrupted=False))
    return {"frames": fw.n, "ground_truth": fw.n_gt, "path": str(out_path)}


@dataclass
class SessionFrame:
    """One frame read back from a session."""

    index: int
    stamp_ns: int
    color: np.ndarray
    depth: np.ndarray
    gt_pose: np.ndarray | None


def _decode_compressed(msg, where) -> np.ndarray:
    bgr = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(where, f"colour is not a decodable {msg.format} image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _depth_metres(msg, unit: float) -> np.ndarray:
    a = M.image_array(msg)
    if msg.encoding in ("16UC1", "mono16"):
        return depth_to_metres(a, unit)
    return depth_to_metres(a.astype(np.float32), 1.0)


class SessionReader:
    """A session .mcap opened for reading; see the module docstring."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._mcap = McapReader(self.path)
        meta = self._mcap.metadata
        # session facts and the closing summary in one dict
        self.metadata: dict[str, str] = dict(meta.get(SESSION_METADATA, {})) | dict(meta.get(SUMMARY_METADATA, {}))
        self.source_metadata: dict[str, str] = dict(meta.get(SOURCE_METADATA, {}))
        counts = self._mcap.topic_counts()
        self.topic_counts = counts
        if M.COLOR_TOPIC in counts:
            self.color_topic = M.COLOR_TOPIC
        elif M.COLOR_COMPRESSED_TOPIC in counts:
            self.color_topic = M.COLOR_COMPRESSED_TOPIC
        else:
            raise InputError(self.path, f"not a session: no {M.COLOR_TOPIC} messages")
        if M.DEPTH_TOPIC not in counts:
            raise InputError(self.path, f"not a session: no {M.DEPTH_TOPIC} messages")
        # A truncated file may hold colour whose depth was cut off: count complete frames only.
        self.frame_count = min(counts[self.color_topic], counts[M.DEPTH_TOPIC])
        self.has_ground_truth = counts.get(M.GROUND_TRUTH_TOPIC, 0) > 0
        # 16UC1 raw units -> metres with the source's exact unit (ROS convention: 1 mm)
        unit = float(self.metadata.get("depth_unit_m", MM))
        self.depth_unit = unit if is_millimetres(unit) else MM
        info = next(self._mcap.messages([M.COLOR_INFO_TOPIC]), None)
        if info is None:
            raise InputError(self.path, f"not a session: no {M.COLOR_INFO_TOPIC} messages")
        self.calibration: Calibration = M.calibration_from_camera_info(info[2])
        self.truncated = self._mcap.truncated

    def ground_truth(self) -> tuple[np.ndarray, np.ndarray]:
        """(stamps_ns int64 (M,), poses (M,4,4) float64 camera-to-world) from the ground-truth topic."""
        stamps, poses = [], []
        for _, t, msg in self._mcap.messages([M.GROUND_TRUTH_TOPIC]):
            stamps.append(t)
            poses.append(self._gt_pose(msg, t))
        return np.array(stamps, dtype=np.int64), np.array(poses, dtype=np.float64).reshape(-1, 4, 4)

    def frames(self) -> Iterator[SessionFrame]:
        """Frames in time order: colour + depth (+ ground truth) sharing one stamp."""
        topics = [self.color_topic, M.DEPTH_TOPIC, M.GROUND_TRUTH_TOPIC]
        cur_t, parts, index = None, {}, 0
        for topic, t, msg in self._mcap.messages(topics):
            if cur_t is not None and t != cur_t:
                frame = self._assemble(index, cur_t, parts)
                if frame is not None:
                    yield frame
                    index += 1
                parts = {}
            cur_t = t
            parts[topic] = msg
        if cur_t is not None:
            frame = self._assemble(index, cur_t, parts)
            if frame is not None:
                yield frame

    def _assemble(self, index: int, t: int, parts: dict) -> SessionFrame | None:
        cmsg, dmsg = parts.get(self.color_topic), parts.get(M.DEPTH_TOPIC)
        if cmsg is None or dmsg is None:
            return None
        where = f"{self.path} frame {index}"
        try:
            color = _decode_compressed(cmsg, where) if self.color_topic == M.COLOR_COMPRESSED_TOPIC \
                else M.image_array(cmsg)
            depth = _depth_metres(dmsg, self.depth_unit)
        except ValueError as e:  # an image whose size fields do not fit its bytes, an unknown encoding
            raise InputError(where, f"bad image ({str(e).splitlines()[0]})") from None
        gt = parts.get(M.GROUND_TRUTH_TOPIC)
        return SessionFrame(index, t, color, depth, None if gt is None else self._gt_pose(gt, t))

    def _gt_pose(self, msg, t: int) -> np.ndarray:
        try:
            T = M.pose_matrix(msg.pose)
        except ValueError:  # a zero or NaN quaternion
            T = None
        if T is None or not np.all(np.isfinite(T)):
            raise InputError(self.path, f"ground truth at {t} ns is not a finite pose")
        return T

    def close(self) -> None:
        self._mcap.close()

    def __enter__(self) -> "SessionReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_session(path: str | os.PathLike) -> SessionReader:
    """Open a session .mcap (InputError when it is missing or not a session)."""
    return SessionReader(path)
