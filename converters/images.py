"""Reading the image files of dataset folders, with errors that name the file."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from gslog.errors import InputError


def read_color(path: Path) -> np.ndarray:
    """HxWx3 uint8 RGB of an image file (InputError when missing or unreadable)."""
    if not path.is_file():
        raise InputError(path, "missing image")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(path, "not a readable image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_depth_png(path: Path) -> np.ndarray:
    """HxW uint16 raw depth of a 16-bit PNG (InputError when missing, unreadable or not 16-bit)."""
    if not path.is_file():
        raise InputError(path, "missing depth image")
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None:
        raise InputError(path, "not a readable image")
    if d.dtype != np.uint16 or d.ndim != 2:
        raise InputError(path, f"depth must be a 16-bit single-channel PNG, not {d.dtype} x{1 if d.ndim == 2 else d.shape[2]}")
    return d
