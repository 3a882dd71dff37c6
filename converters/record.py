"""`gslog record`: find the source behind SOURCE (converters/registry.py), pick frames, write the session
with a progress bar.

SOURCE is ``synthetic``, ``realsense`` (live camera), a ``.sens`` file (ScanNet), a ``.bag`` or
``.db3`` file (RealSense recording), or a dataset folder: TUM RGB-D (rgb.txt + depth.txt), Replica
in the NICE-SLAM layout (traj.txt + results/) or exported ScanNet (color/ depth/ pose/ intrinsic/),
detected from its contents or named with ``fmt``. pyrealsense2 is imported only when a RealSense
source is opened, so a machine without it / libusb-1.0 records everything else and gets a one-line
message naming the missing library for RealSense input.

Frame selection: frames ``start <= i < end`` of the source, every ``stride``-th, at most ``max_frames``;
``scale`` resizes colour (area / linear) and depth (nearest, exact values) and scales the intrinsics
(pixel-centre convention). On Ctrl-C the frames recorded so far stay in a valid file.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any, Iterator, Mapping

import cv2
import numpy as np

from converters.registry import SourceOptions, find_format, formats
from gslog.errors import InputError
from gslog.outputs import check_outputs
from gslog.source_types import Source, SourceFrame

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


def record(source: str, output: str | os.PathLike, *, fmt: str | None = None,
           options: SourceOptions | Mapping[str, Any] | None = None, max_frames: int | None = None,
           start: int = 0, end: int | None = None, stride: int = 1, scale: float = 1.0,
           color_format: str | None = None, jpeg_quality: int = 95, progress: bool = True) -> dict:
    """Convert SOURCE into the session ``output``; returns write_session's summary.

    ``options``: the source's options dataclass, or command-line values by field name, from which the
    source takes its own; there ``frames`` caps a recorded source (synthetic and live ones count
    their own frames), as ``max_frames`` does.
    """
    from tqdm import tqdm

    from gslog.session import write_session

    # converters report unreadable images themselves, in one line; OpenCV's own log would add more
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    out = Path(output)
    named = any(f.kind == "name" and f.claims(source) for f in formats())
    check_outputs([out], [] if named else [source])
    found = find_format(source, fmt)
    if options is None or isinstance(options, Mapping):
        values = options or {}
        if not found.counts_frames and max_frames is None:
            max_frames = values.get("frames")
        options = found.options.from_flags(values)
    src = found.open(source, options)
    selected = SelectedSource(src, start, end, stride, max_frames, scale)
    with tqdm(total=selected.info.frame_count, unit="frame", desc=f"record {out.name}",
              disable=not progress, dynamic_ncols=True) as bar:
        return write_session(selected, out, color_format=color_format, jpeg_quality=jpeg_quality,
                             on_frame=lambda i: bar.update(1))
