"""Reading the image files of dataset folders, with errors that name the file."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from gslog.errors import InputError


def _imread(path: Path, flags: int, what: str) -> np.ndarray:
    import cv2

    if not path.is_file():
        raise InputError(path, f"missing {what}")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise InputError(path, "not a readable image")
    return img


def read_color(path: Path) -> np.ndarray:
    """HxWx3 uint8 RGB of an image file (InputError when missing or unreadable)."""
    import cv2

    return cv2.cvtColor(_imread(path, cv2.IMREAD_COLOR, "image"), cv2.COLOR_BGR2RGB)


def read_depth_png(path: Path) -> np.ndarray:
    """HxW uint16 raw depth of a 16-bit PNG (InputError when missing, unreadable or not 16-bit)."""
    import cv2

    d = _imread(path, cv2.IMREAD_UNCHANGED, "depth image")
    if d.dtype != np.uint16 or d.ndim != 2:
        raise InputError(path, f"depth must be a 16-bit single-channel PNG, not {d.dtype} x{1 if d.ndim == 2 else d.shape[2]}")
    return d
