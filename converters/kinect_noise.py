"""A Kinect-like (structured-light, v1 / PrimeSense) sensor model for the synthetic source.

``--noise kinect`` turns the synthetic room's exact frames into what such a sensor delivers:

1. Depth noise and quantisation in the disparity domain, where the sensor measures. The sensor
   triangulates depth from the disparity of its projected pattern, ``z = 1 / (k · d)`` with ``d`` in
   the sensor's disparity units and ``k = DISPARITY_K = 2.85e-3`` 1/m, the value of m/(f·b) that
   Khoshelham & Elberink (2012, "Accuracy and Resolution of Kinect Depth Data for Indoor Mapping
   Applications", Sensors 12(2):1437-1454, Sec. 3) calibrated. Hence:
   - noise: ``d`` gets Gaussian noise of ``DISPARITY_SIGMA = 0.5`` units (their σ_d), so depth
     noise is ``σ(z) = 0.5 · k · z² = 1.425e-3 · z²`` m (their Eq. 19: a few mm at 1 m, ~3.6 cm at
     5 m, "about 4 cm at the maximum range");
   - quantisation: ``d`` is an integer, so depth comes in steps of ``k · z²`` (2.9 mm at 1 m,
     7 cm at 5 m: their "depth resolution ... 7 cm at the maximum range");
   - storage: the driver (OpenNI) writes depth as 16-bit millimetres, so the result is rounded to
     whole millimetres (0 = no depth), as TUM RGB-D's Kinect recordings hold it.
2. Missing depth: beyond ``RANGE`` (0.5-5 m, the sensor's operating range in the same paper);
   where the surface is seen at more than ``MAX_INCIDENCE_DEG`` = 75° from its normal (Nguyen,
   Izadi & Lovell 2012, "Modeling Kinect Sensor Noise for Improved 3D Reconstruction and
   Tracking", 3DIMPVT, Fig. 6: axial noise grows without bound towards 90° and measurements
   beyond ~70-80° are mostly missing); and at silhouettes, on the background side of a depth
   discontinuity (the projector-camera baseline leaves a shadow behind every foreground edge that
   no pattern reaches): a pixel whose neighbourhood holds depth more than ``SHADOW_JUMP`` · z
   nearer loses its depth. The band is ``SHADOW_PX_AT_640`` pixels wide at 640 px width, scaled to
   the image width.
3. Exposure: every frame's colour gets a gain ``1 + N(0, GAIN_SIGMA)`` and an offset
   ``N(0, OFFSET_SIGMA)`` grey levels (auto-exposure flicker between frames; a modelling choice of
   ours, small enough for photometric tracking's own exposure compensation to absorb).

Not modelled: lateral noise, the IR/RGB misalignment and rolling shutter. Noise is seeded per
frame, so the same arguments give the same frames.
"""
from __future__ import annotations

import cv2
import numpy as np

DISPARITY_K = 2.85e-3  # 1/m: z = 1 / (k d), Khoshelham & Elberink 2012
DISPARITY_SIGMA = 0.5  # disparity units, ibid.
RANGE = (0.5, 5.0)  # metres
MAX_INCIDENCE_DEG = 75.0
SHADOW_JUMP = 0.05  # relative depth step that casts a shadow
SHADOW_PX_AT_640 = 2
GAIN_SIGMA = 0.02
OFFSET_SIGMA = 2.0  # grey levels


def kinect_frame(color: np.ndarray, depth: np.ndarray, cos_incidence: np.ndarray, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(colour, depth) as the sensor would deliver the exact ``color`` (HxWx3 uint8) and ``depth`` (HxW
    float32 metres), given the cosine of each pixel's angle between viewing ray and surface normal.

    The depth returned is float32 metres holding whole millimetres (0 where missing).
    """
    z = depth.astype(np.float64)
    d = 1.0 / (DISPARITY_K * np.maximum(z, 1e-6))
    d = np.rint(d + rng.normal(0.0, DISPARITY_SIGMA, d.shape))
    zq = 1.0 / (DISPARITY_K * np.maximum(d, 1.0))
    valid = (z >= RANGE[0]) & (z <= RANGE[1])
    valid &= cos_incidence >= np.cos(np.radians(MAX_INCIDENCE_DEG))
    valid &= ~_shadow(depth)
    out_depth = np.where(valid, np.rint(zq * 1000.0) / 1000.0, 0.0).astype(np.float32)
    gain = 1.0 + rng.normal(0.0, GAIN_SIGMA)
    offset = rng.normal(0.0, OFFSET_SIGMA)
    out_color = np.clip(color.astype(np.float64) * gain + offset + 0.5, 0, 255).astype(np.uint8)
    return out_color, out_depth


def _shadow(depth: np.ndarray) -> np.ndarray:
    """Pixels on the far side of a depth discontinuity, within the shadow band of the nearer edge."""
    radius = max(1, round(SHADOW_PX_AT_640 * depth.shape[1] / 640))
    nearest = cv2.erode(depth.astype(np.float32), np.ones((2 * radius + 1, 2 * radius + 1), np.uint8))
    return depth - nearest > SHADOW_JUMP * depth
