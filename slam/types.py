"""The plain-array inputs the SLAM library takes: camera intrinsics and RGB-D frames."""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics; pixel centres at integer coordinates (OpenCV convention)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def scaled(self, s: float) -> "Intrinsics":
        """Intrinsics of the image resized by factor ``s`` (pixel-centre convention kept)."""
        w, h = int(round(self.width * s)), int(round(self.height * s))
        sx, sy = w / self.width, h / self.height
        return replace(
            self,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=w,
            height=h,
        )

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)


@dataclass
class Frame:
    """One undistorted, depth-aligned RGB-D frame.

    color: HxWx3 uint8 RGB. depth: HxW float32 metres, 0 where invalid.
    loop_color, loop_depth: the same view's colour and depth at the session's own resolution (before
    ``input.scale``), which loop features are computed and lifted to 3D on; None: ``color`` and
    ``depth`` are those images.
    """

    index: int
    stamp_ns: int
    color: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    loop_color: np.ndarray | None = None
    loop_depth: np.ndarray | None = None
