"""`gslog record`: find the source behind SOURCE, pick frames, write the session with a progress bar.

SOURCE is ``synthetic``, ``realsense`` (live camera), a ``.sens`` file (ScanNet), a ``.bag`` or
``.db3`` file (RealSense recording), or a dataset folder: TUM RGB-D (rgb.txt + depth.txt), Replica
in the NICE-SLAM layout (traj.txt + results/) or exported ScanNet (color/ depth/ pose/ intrinsic/),
detected from its contents or named with ``fmt``. Converters are imported only when used, so a
machine without pyrealsense2 / libusb-1.0 records everything else and gets a one-line message
naming the missing library for RealSense input.

Frame selection: frames ``start <= i < end`` of the source, every ``stride``-th, at most ``max_frames``;
``scale`` resizes colour (area / linear) and depth (nearest, exact values) and scales the intrinsics
(pixel-centre convention). On Ctrl-C the frames recorded so far stay in a valid file.
"""
from __future__ import annotations

import dataclasses
import importlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from gslog.source_types import Calibration, Source, SourceFrame
from gslog.errors import InputError
from gslog.outputs import check_outputs

FOLDER_FORMATS = ("tum", "replica", "scannet")
LIBUSB_HINT = "needs pyrealsense2 and the system library libusb-1.0 (Debian package libusb-1.0-0)"


@dataclass
class SourceOptions:
    """Per-source options from the command line; each source reads the ones that apply to it."""

    frames: int | None = None  # synthetic: count (default 60); live: stop after; datasets: at most
    duration_s: float | None = None  # live: stop after this long
    width: int | None = None
    height: int | None = None
    fps: float | None = None
    seed: int = 0
    trajectory: str = "loop"
    laps: float = 1.0  # synthetic "tour": times round the circle
    depth_noise: float = 0.0
    depth_mm: bool = False  # synthetic: uint16 millimetre depth
    max_dt: float = 0.02  # TUM association window
    camera: str | Calibration | None = None  # TUM camera
    depth_factor: float | None = None  # TUM depth factor


def _converter(name: str, what: str):
    """Import converters.<name>; for RealSense, a missing pyrealsense2 / libusb-1.0 is a one-line InputError."""
    if name == "realsense":
        try:
            importlib.import_module("pyrealsense2")
        except (ImportError, OSError) as e:  # OSError: the wheel is there, libusb-1.0.so.0 is not
            raise InputError(what, f"RealSense input {LIBUSB_HINT} ({e})") from None
    return importlib.import_module(f"converters.{name}")


def detect_folder_format(folder: Path) -> str:
    from converters.replica import is_replica_folder
    from converters.tum import is_tum_folder

    if is_tum_folder(folder):
        return "tum"
    if is_replica_folder(folder):
        return "replica"
    if all((folder / d).is_dir() for d in ("color", "depth", "pose", "intrinsic")):
        return "scannet"
    raise InputError(folder, "not a TUM RGB-D, Replica (NICE-SLAM) or exported ScanNet folder; name one with --format")


def open_source(source: str, fmt: str | None = None, opts: SourceOptions | None = None) -> Source:
    """The gslog.source_types.Source named by SOURCE (see the module docstring)."""
    opts = opts or SourceOptions()
    if source == "synthetic":
        from converters.synthetic import open_synthetic

        try:
            return open_synthetic(frames=opts.frames or 60, width=opts.width or 160, height=opts.height or 120,
                                  fps=opts.fps or 30.0, seed=opts.seed, trajectory=opts.trajectory,
                                  depth_noise=opts.depth_noise, depth_mm=opts.depth_mm, laps=opts.laps)
        except ValueError as e:
            raise InputError("synthetic", str(e)) from None
    if source == "realsense":
        rs = _converter("realsense", "realsense")
        return rs.open_live(frames=opts.frames, duration_s=opts.duration_s, width=opts.width or 640,
                            height=opts.height or 480, fps=opts.fps or 30)
    path = Path(source)
    if not path.exists():
        raise InputError(path, "no such file or folder")
    if path.is_file():
        suffix = path.suffix.lower()
        if suffix == ".sens":
            return _converter("scannet", source).open_sens(path)
        if suffix in (".bag", ".db3"):
            return _converter("realsense", source).open_recording(path)
        raise InputError(path, "not a recognised input (.sens, .bag, .db3, or a dataset folder)")
    fmt = fmt or detect_folder_format(path)
    if fmt == "tum":
        from converters.tum import DEPTH_FACTOR, open_tum

        return open_tum(path, max_dt=opts.max_dt, camera=opts.camera, depth_factor=opts.depth_factor or DEPTH_FACTOR)
    if fmt == "replica":
        from converters.replica import open_replica

        return open_replica(path, fps=opts.fps or 30.0)
    if fmt == "scannet":
        return _converter("scannet", source).open_exported(path)
    raise InputError(path, f"unknown format {fmt!r} (one of {', '.join(FOLDER_FORMATS)})")


def _decode(data: bytes, where: str) -> np.ndarray:
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(where, "colour image is not decodable")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


class SelectedSource:
    """A source seen through a frame range, a stride, a frame cap and a resolution scale."""

    def __init__(self, source: Source, start: int = 0, end: int | None = None, stride: int = 1,
                 max_frames: int | None = None, scale: float = 1.0):
        if start < 0 or stride < 1 or (end is not None and end <= start) or scale <= 0 \
                or (max_frames is not None and max_frames < 1):
            raise InputError(source.info.sequence,
                             "frame selection needs start >= 0, end > start, stride >= 1, frames >= 1, scale > 0")
        self.source, self.start, self.end, self.stride = source, start, end, stride
        self.max_frames, self.scale = max_frames, scale
        info = source.info
        count = None
        if info.frame_count is not None:
            count = len(range(start, min(end, info.frame_count) if end is not None else info.frame_count, stride))
            if count == 0:
                raise InputError(info.sequence, f"start {start} is past the last frame ({info.frame_count} frames)")
        elif end is not None:
            count = len(range(start, end, stride))
        if max_frames is not None:
            count = max_frames if count is None else min(count, max_frames)
        calibration = info.calibration
        if scale != 1.0:
            calibration = dataclasses.replace(calibration, intrinsics=calibration.intrinsics.scaled(scale))
        extra = dict(info.extra)
        if (start, end, stride, max_frames, scale) != (0, None, 1, None, 1.0):
            extra["selection"] = f"start={start} end={end} stride={stride} frames={max_frames} scale={scale}"
        self.info = dataclasses.replace(info, calibration=calibration, frame_count=count, extra=extra)

    def frames(self) -> Iterator[SourceFrame]:
        k = self.info.calibration.intrinsics
        kept = 0
        frames = self.source.frames()
        try:
            for i, f in enumerate(frames):
                if self.end is not None and i >= self.end:
                    break
                if i < self.start or (i - self.start) % self.stride:
                    continue
                if self.scale != 1.0:
                    color = _decode(f.color, f"{self.info.sequence} frame {i}") if f.color_format else f.color
                    shrink = self.scale < 1
                    color = cv2.resize(color, (k.width, k.height),
                                       interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
                    depth = cv2.resize(f.depth, (k.width, k.height), interpolation=cv2.INTER_NEAREST_EXACT)
                    f = dataclasses.replace(f, color=color, depth=depth, color_format=None)
                yield f
                kept += 1
                if self.max_frames is not None and kept >= self.max_frames:
                    break
        finally:
            close = getattr(frames, "close", None)
            if close is not None:
                close()  # stops a live camera / closes files as soon as we are done


def record(source: str, output: str | os.PathLike, *, fmt: str | None = None, opts: SourceOptions | None = None,
           start: int = 0, end: int | None = None, stride: int = 1, scale: float = 1.0,
           color_format: str | None = None, jpeg_quality: int = 95, progress: bool = True) -> dict:
    """Convert SOURCE into the session ``output``; returns write_session's summary."""
    from tqdm import tqdm

    from gslog.session import write_session

    # converters report unreadable images themselves, in one line; OpenCV's own log would add more
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    out = Path(output)
    check_outputs([out], [] if source in ("synthetic", "realsense") else [source])
    opts = opts or SourceOptions()
    src = open_source(source, fmt, opts)
    # synthetic and live sources take --frames themselves; for recorded data it caps the count
    max_frames = None if source in ("synthetic", "realsense") else opts.frames
    selected = SelectedSource(src, start, end, stride, max_frames, scale)
    with tqdm(total=selected.info.frame_count, unit="frame", desc=f"record {out.name}",
              disable=not progress, dynamic_ncols=True) as bar:
        return write_session(selected, out, color_format=color_format, jpeg_quality=jpeg_quality,
                             on_frame=lambda i: bar.update(1))
