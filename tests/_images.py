"""Test images that fit real dataset layouts: deterministic colour and 16-bit depth written as files."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def color_image(i: int, width: int, height: int) -> np.ndarray:
    """HxWx3 uint8 RGB, different for every ``i``."""
    rng = np.random.default_rng(1000 + i)
    return rng.integers(0, 256, (height, width, 3), dtype=np.uint8)


def depth_image(i: int, width: int, height: int, high: int = 20000) -> np.ndarray:
    """HxW uint16 raw depth with some zeros (invalid), different for every ``i``."""
    rng = np.random.default_rng(5000 + i)
    d = rng.integers(500, high, (height, width), dtype=np.uint16)
    d[rng.random((height, width)) < 0.05] = 0
    return d


def write_color(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def write_depth(path: Path, depth: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), depth)


def read_back_color(path: Path) -> np.ndarray:
    """What a decoder gives for the file (JPEG is lossy: compare against this, not the array written)."""
    return cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
