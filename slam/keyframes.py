"""Keyframe selection: covisibility of visible splat sets and camera distance (paper Sec. Tracking)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from slam.config import KeyframeConfig


def visible_ids(contribution: np.ndarray, ids: np.ndarray, threshold: float) -> np.ndarray:
    """Sorted ids of the splats whose contribution C_k exceeds ``threshold``."""
    return np.sort(ids[np.asarray(contribution) > threshold])


def covisibility(a: np.ndarray, b: np.ndarray) -> float:
    """S = |G_A ∩ G_B| / |G_A ∪ G_B| of two sorted id sets (0 when both are empty)."""
    union = len(np.union1d(a, b))
    return len(np.intersect1d(a, b, assume_unique=True)) / union if union else 0.0


@dataclass
class Decision:
    is_keyframe: bool
    covisibility: float
    distance: float
    reason: str


class KeyframeSelector:
    """Compares each tracked frame with the last keyframe; new keyframe when S < c_k or distance > d_k."""

    def __init__(self, cfg: KeyframeConfig):
        self.cfg = cfg
        self._T_wc: np.ndarray | None = None
        self._visible = np.zeros(0, dtype=np.int64)

    def set_reference(self, T_wc: np.ndarray, visible: np.ndarray) -> None:
        """The last keyframe's pose and its visible set (in the map synced after it)."""
        self._T_wc = np.asarray(T_wc, dtype=np.float64)
        self._visible = visible

    def move_reference(self, dT: np.ndarray) -> None:
        """A loop correction moved the last keyframe by ``dT`` (world frame)."""
        if self._T_wc is not None:
            self._T_wc = dT @ self._T_wc

    def decide(self, T_wc: np.ndarray, visible: np.ndarray) -> Decision:
        if self._T_wc is None:
            return Decision(True, math.nan, math.nan, "first")
        s = covisibility(visible, self._visible)
        d = float(np.linalg.norm(np.asarray(T_wc)[:3, 3] - self._T_wc[:3, 3]))
        reasons = []
        if s < self.cfg.covisibility:
            reasons.append("covisibility")
        if d > self.cfg.distance:
            reasons.append("distance")
        return Decision(bool(reasons), s, d, "+".join(reasons))
