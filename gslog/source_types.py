"""What every source yields (calibration, frames, ground truth): the contract between converters/ and the format layer that writes it."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator, Protocol

import numpy as np

from slam.types import Intrinsics


@dataclass(frozen=True)
class Calibration:
    """Colour-camera calibration; depth is aligned to the colour camera.

    distortion_model follows sensor_msgs/CameraInfo ("plumb_bob": k1, k2, t1, t2, k3).
    """

    intrinsics: Intrinsics
    distortion_model: str = "plumb_bob"
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass
class SourceFrame:
    """One RGB-D frame as the source holds it.

    color: HxWx3 uint8 RGB, or encoded bytes (jpeg/png) when ``color_format`` is set.
    depth: HxW uint16 raw units (metres = raw * SourceInfo.depth_scale) or float32 metres.
    gt_pose: 4x4 camera-to-world ground truth at ``stamp_ns``, or None.
    """

    stamp_ns: int
    color: np.ndarray | bytes
    depth: np.ndarray
    gt_pose: np.ndarray | None = None
    color_format: str | None = None


@dataclass
class SourceInfo:
    """Per-session facts that go into CameraInfo and the MCAP metadata."""

    source_format: str
    sequence: str
    calibration: Calibration
    depth_scale: float
    input_hash: str
    frame_count: int | None = None
    extra: dict[str, str] = field(default_factory=dict)


class Source(Protocol):
    info: SourceInfo

    def frames(self) -> Iterator[SourceFrame]: ...
