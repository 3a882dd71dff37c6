"""ORB features of an RGB-D frame, shared by retrieval and relocalization.

ORB is OpenCV's, so it needs no learned weights; its output depends only on the image (no RNG,
no dependence on OpenCV's thread count), which keeps loop detection deterministic.

``loop_features`` is what the SLAM uses. It makes the features independent of the resolution the
SLAM runs at: they are computed on the session's own colour image (before ``input.scale``), resized
to a fixed working width (``LoopFeatureParams.working_width``, 640 px: a Kinect/RealSense frame), so a
session run at ``--scale`` 0.25 or 1 sees the same corners; the FAST threshold adapts to the image's
contrast, halving from ``fast_threshold`` until ``min_keypoints`` corners are found (or
``min_fast_threshold`` is reached: a faint image gets a low threshold, a contrasty one keeps the
first). A fixed working width also keeps the retrieval score's scale: the selective match kernel
is normalised by both images' self-similarity, and with the same image size the images bring
about the same number of descriptors, so s_r means the same whatever the SLAM's resolution.
The keypoints are then expressed in the SLAM image's pixels, their pyramid scales (localisation
uncertainty) in SLAM pixels too. Given the session's own depth image, each keypoint also takes its
depth there (``FrameFeatures.depths``, at the session pixel under the corner, 0 on a depth edge or
where invalid), so its 3D point is as fine as the session, not the SLAM image: at ``--scale`` 0.25
a SLAM pixel's depth is one sample of a 4×4 block, whose spread on a slanted surface moved
relocalized poses by centimetres. A scale is then never below one session pixel; without that depth
it is never below one SLAM pixel (the keypoint is lifted with its SLAM pixel's depth).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np


@dataclass(frozen=True)
class OrbParams:
    """ORB detector settings (OpenCV defaults except the feature budget)."""

    n_features: int = 2000
    scale_factor: float = 1.2
    n_levels: int = 8
    fast_threshold: int = 20


@dataclass(frozen=True)
class LoopFeatureParams:
    """How the SLAM's loop features are made from a frame (module docstring)."""

    orb: OrbParams = field(default_factory=OrbParams)
    working_width: int = 640  # the colour image is resized to this width before ORB
    min_keypoints: int = 1000  # the FAST threshold halves until this many corners are found ...
    min_fast_threshold: int = 1  # ... or it reaches this


@dataclass
class FrameFeatures:
    """Keypoints and descriptors of one image.

    keypoints: (N, 2) float64 pixel coordinates (x, y); descriptors: (N, 32) uint8 (256-bit ORB);
    scales: (N,) float64 pyramid scale of each keypoint (scale_factor**octave), its localisation
    uncertainty in pixels relative to a level-0 keypoint; depths: (N,) float64 metres of each keypoint
    from a finer depth image than the one its pixels refer to (0: none), or None (lift from that image).
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    scales: np.ndarray
    depths: np.ndarray | None = None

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


def loop_features(color: np.ndarray, size: tuple[int, int], params: LoopFeatureParams = LoopFeatureParams(),
                  depth: np.ndarray | None = None, depth_edge: float = 0.05) -> FrameFeatures:
    """ORB features of the colour image ``color`` (any resolution of the session's view) in the pixel
    frame of a ``size`` = (width, height) image of the same view (the SLAM's input). ``depth``: the
    depth image aligned with ``color`` (metres, 0 invalid) that gives each keypoint its ``depths``
    (``lift_depth`` with ``depth_edge``)."""
    h, w = color.shape[:2]
    if depth is not None and depth.shape != (h, w):
        raise ValueError(f"loop depth {depth.shape} and colour {color.shape[:2]} differ in size")
    work_w = params.working_width
    work_h = max(round(h * work_w / w), 1)
    if (w, h) != (work_w, work_h):
        color = cv2.resize(color, (work_w, work_h), interpolation=cv2.INTER_AREA if w > work_w else cv2.INTER_LINEAR)
    threshold = params.orb.fast_threshold
    while True:
        feats = extract_orb(color, replace(params.orb, fast_threshold=threshold))
        if len(feats) >= params.min_keypoints or threshold <= params.min_fast_threshold:
            break
        threshold = max(threshold // 2, params.min_fast_threshold)
    sx, sy = size[0] / work_w, size[1] / work_h
    uv = np.stack([(feats.keypoints[:, 0] + 0.5) * sx - 0.5, (feats.keypoints[:, 1] + 0.5) * sy - 0.5], axis=1)
    if depth is None:
        return FrameFeatures(uv.reshape(-1, 2), feats.descriptors, np.maximum(feats.scales * max(sx, sy), 1.0))
    at = np.stack([(feats.keypoints[:, 0] + 0.5) * w / work_w - 0.5, (feats.keypoints[:, 1] + 0.5) * h / work_h - 0.5],
                  axis=1).reshape(-1, 2)
    session_px = max(size[0] / w, size[1] / h)  # one session pixel in SLAM pixels
    return FrameFeatures(uv.reshape(-1, 2), feats.descriptors, np.maximum(feats.scales * max(sx, sy), session_px),
                         lift_depth(depth, at, depth_edge))


def lift_depth(depth: np.ndarray, uv: np.ndarray, depth_edge: float, depth_min: float = 0.1,
               depth_max: float = 10.0) -> np.ndarray:
    """Depth (float64 metres) at each of the (N, 2) pixels ``uv``' nearest pixel; 0 where invalid, outside
    [depth_min, depth_max] or on a depth edge (its 3×3 neighbourhood spans more than ``depth_edge`` of its
    depth: ORB corners sit on object boundaries, where the depth mixes fore- and background)."""
    d = depth.astype(np.float32)
    valid = (d >= depth_min) & (d <= depth_max)
    kernel = np.ones((3, 3), np.uint8)
    lo = cv2.erode(np.where(valid, d, np.inf).astype(np.float32), kernel)
    hi = cv2.dilate(np.where(valid, d, 0).astype(np.float32), kernel)
    h, w = d.shape
    x = np.clip(np.rint(uv[:, 0]).astype(int), 0, w - 1)
    y = np.clip(np.rint(uv[:, 1]).astype(int), 0, h - 1)
    z = d[y, x]
    ok = valid[y, x] & ((hi[y, x] - lo[y, x]) <= depth_edge * z)
    return np.where(ok, z, 0.0).astype(np.float64)
