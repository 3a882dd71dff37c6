"""Voxel occupancy of the active map, so new splats are only created in empty voxels (r_h)."""
from __future__ import annotations

import numpy as np

_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


class VoxelHash:
    """A set of occupied voxels of edge ``voxel_size``, keyed by packed int64 cell coordinates.

    Cells cover ±(2^20 · voxel_size) metres per axis (±52 km at 5 cm).
    """

    def __init__(self, voxel_size: float):
        if not voxel_size > 0:
            raise ValueError("voxel_size must be > 0")
        self.voxel_size = float(voxel_size)
        self._keys = np.zeros(0, dtype=np.int64)  # sorted, unique

    def in_range(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: the point is finite and inside the range the keys cover."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        ok = np.isfinite(p).all(axis=1)
        cells = np.floor(np.where(ok[:, None], p, 0.0) / self.voxel_size) + _OFFSET
        return ok & (cells >= 0).all(axis=1) & (cells <= _MASK).all(axis=1)

    def keys(self, points: np.ndarray) -> np.ndarray:
        """Packed cell keys of (N,3) world points."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if not self.in_range(p).all():
            raise ValueError("points outside the voxel hash range (non-finite or too far from the origin)")
        cells = np.floor(p / self.voxel_size).astype(np.int64) + _OFFSET
        return (cells[:, 0] << (2 * _BITS)) | (cells[:, 1] << _BITS) | cells[:, 2]

    def rebuild(self, points: np.ndarray) -> None:
        """Occupancy from scratch (the active map changed: splats added, moved or deactivated)."""
        self._keys = np.unique(self.keys(points))

    def insert(self, points: np.ndarray) -> None:
        self._keys = np.union1d(self._keys, self.keys(points))

    def occupied(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: the point's voxel holds a splat."""
        k = self.keys(points)
        if len(self._keys) == 0:
            return np.zeros(len(k), dtype=bool)
        pos = np.minimum(np.searchsorted(self._keys, k), len(self._keys) - 1)
        return self._keys[pos] == k

    def __len__(self) -> int:
        return len(self._keys)
