"""ORB features of an RGB-D frame, shared by retrieval and relocalization.

ORB is OpenCV's, so it needs no learned weights; its output depends only on the image (no RNG,
no dependence on OpenCV's thread count), which keeps loop detection deterministic.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class OrbParams:
    """ORB detector settings (OpenCV defaults except the feature budget)."""

    n_features: int = 2000
    scale_factor: float = 1.2
    n_levels: int = 8
    fast_threshold: int = 20


@dataclass
class FrameFeatures:
    """Keypoints and descriptors of one image.

    keypoints: (N, 2) float64 pixel coordinates (x, y); descriptors: (N, 32) uint8 (256-bit ORB);
    scales: (N,) float64 pyramid scale of each keypoint (scale_factor**octave), its localisation
    uncertainty in pixels relative to a level-0 keypoint.
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    scales: np.ndarray

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])


def extract_orb(color: np.ndarray, params: OrbParams = OrbParams()) -> FrameFeatures:
    """ORB keypoints and descriptors of an HxWx3 uint8 RGB (or HxW grey) image."""
    if color.dtype != np.uint8 or color.ndim not in (2, 3):
        raise ValueError(f"color must be an HxW or HxWx3 uint8 image, got {color.dtype} {color.shape}")
    gray = color if color.ndim == 2 else cv2.cvtColor(color, cv2.COLOR_RGB2GRAY)
    orb = cv2.ORB_create(
        nfeatures=params.n_features,
        scaleFactor=params.scale_factor,
        nlevels=params.n_levels,
        fastThreshold=params.fast_threshold,
    )
    kps, desc = orb.detectAndCompute(gray, None)
    if desc is None or len(kps) == 0:
        return FrameFeatures(np.zeros((0, 2)), np.zeros((0, 32), np.uint8), np.zeros(0))
    return FrameFeatures(
        np.array([k.pt for k in kps], dtype=np.float64),
        desc,
        params.scale_factor ** np.array([k.octave for k in kps], dtype=np.float64),
    )
