"""What the SLAM emits: plain dataclasses of numpy arrays, ints, floats and strings.

This is the contract with the recorder. Every event carries ``stamp_ns``, the sensor time of the
frame that caused it; wall-clock values appear only in :class:`Timing`.

The map travels as :class:`MapDelta` events. Applying every delta in order with
:func:`apply_map_delta`, starting from :meth:`SplatArrays.empty`, gives the map at that point; a
delta with ``synced=True`` is a point where the back-end handed its map to the front-end, and the
result is exactly the map the tracker uses from then on. :func:`corrected_trajectory` gives every
frame's pose with the loop corrections that came after it.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

_SPLAT_FIELDS = {
    "ids": (np.int64, ()),
    "means": (np.float32, (3,)),
    "quats": (np.float32, (4,)),
    "scales": (np.float32, (2,)),
    "colors": (np.float32, (3,)),
    "opacities": (np.float32, ()),
    "active": (np.bool_, ()),
    "t_c": (np.int64, ()),
    "d_c": (np.float32, ()),
    "t_l": (np.int64, ()),
}


@dataclass
class SplatArrays:
    """A set of splats with all parameters (activated values) and SLAM bookkeeping, one row each.

    ids: stable int64 ids, assigned in creation order. means (N,3) world; quats (N,4) wxyz unit;
    scales (N,2) metres; colors (N,3) in [0,1]; opacities (N,) in (0,1); active: in M_A;
    t_c: closest observing keyframe id (the anchor a splat follows in map correction);
    d_c: distance to that keyframe's camera centre; t_l: last observing keyframe id.
    Rows are sorted by id.
    """

    ids: np.ndarray
    means: np.ndarray
    quats: np.ndarray
    scales: np.ndarray
    colors: np.ndarray
    opacities: np.ndarray
    active: np.ndarray
    t_c: np.ndarray
    d_c: np.ndarray
    t_l: np.ndarray

    def __post_init__(self) -> None:
        for name, (dtype, shape) in _SPLAT_FIELDS.items():
            a = np.ascontiguousarray(getattr(self, name), dtype=dtype)
            setattr(self, name, a.reshape((-1,) + shape))
        n = len(self.ids)
        for name in _SPLAT_FIELDS:
            if len(getattr(self, name)) != n:
                raise ValueError(f"SplatArrays.{name} has {len(getattr(self, name))} rows, ids has {n}")

    @classmethod
    def empty(cls) -> "SplatArrays":
        return cls(**{name: np.zeros((0,) + shape, dtype) for name, (dtype, shape) in _SPLAT_FIELDS.items()})

    def __len__(self) -> int:
        return len(self.ids)

    def take(self, index: np.ndarray) -> "SplatArrays":
        """Rows selected by a boolean mask or an index array."""
        return SplatArrays(**{name: getattr(self, name)[index] for name in _SPLAT_FIELDS})

    def equals(self, other: "SplatArrays") -> bool:
        """Exact equality of ids, parameters and bookkeeping."""
        return all(np.array_equal(getattr(self, n), getattr(other, n)) for n in _SPLAT_FIELDS)

    @staticmethod
    def concat(parts: list["SplatArrays"]) -> "SplatArrays":
        if not parts:
            return SplatArrays.empty()
        return SplatArrays(**{n: np.concatenate([getattr(p, n) for p in parts]) for n in _SPLAT_FIELDS})


@dataclass
class PoseEstimate:
    """The tracked pose of one frame (camera-to-world) and how tracking went."""

    stamp_ns: int
    frame_index: int
    T_wc: np.ndarray  # (4,4) float64
    iterations: int
    loss: float  # final tracking loss
    converged: bool  # ||tau|| fell below the threshold before the iteration limit
    exposure: np.ndarray  # (2,) float64: gain a and offset b, colour ≈ exp(a)·render + b


@dataclass
class KeyframeDecision:
    """Whether a frame became a keyframe, with the numbers that decided it."""

    stamp_ns: int
    frame_index: int
    is_keyframe: bool
    keyframe_id: int  # -1 when not a keyframe
    covisibility: float  # S(current, last keyframe); NaN for the first frame
    distance: float  # camera-centre distance to the last keyframe (m); NaN for the first frame
    reason: str  # "first", "covisibility", "distance", "covisibility+distance" or "" (not a keyframe)


@dataclass
class MapDelta:
    """A change of the back-end map since the previous delta.

    Apply in order: drop ``removed_ids``, overwrite rows in ``updated`` (all fields), append
    ``added``, then set ``active`` for ``activated_ids`` / ``deactivated_ids``.
    """

    stamp_ns: int
    frame_index: int  # frame of the keyframe message that caused it
    keyframe_id: int
    sequence: int  # 0, 1, 2, ... over the run
    synced: bool  # the front-end takes this map now (False: a debug per-iteration delta)
    reason: str  # "init", "keyframe", "loop", "iteration", "refine" (realtime idle work), "final" (slam.publish: the held rows)
    added: SplatArrays
    removed_ids: np.ndarray  # int64
    updated: SplatArrays
    activated_ids: np.ndarray  # int64
    deactivated_ids: np.ndarray  # int64
    n_splats: int  # after the delta
    n_active: int
    iterations: int  # mapping iterations done since the previous delta
    loss: float  # mean mapping loss over those iterations (NaN if none)


@dataclass
class MapSnapshot:
    """The whole back-end map right after the delta with ``sequence`` (for quick rebuilds)."""

    stamp_ns: int
    sequence: int
    splats: SplatArrays


@dataclass
class DroppedFrame:
    """Realtime mode: a frame skipped because tracking lagged behind the sensor clock."""

    stamp_ns: int
    frame_index: int


@dataclass
class Timing:
    """Wall-clock cost of one stage; the only event with wall-clock values."""

    stamp_ns: int
    frame_index: int
    stage: str  # "tracking", "mapping", "loop"
    wall_ms: float


@dataclass
class LoopCandidate:
    """A loop closure the back-end examined, with its scores and verdict."""

    stamp_ns: int
    frame_index: int
    keyframe_id: int  # the current keyframe
    candidate_keyframe_id: int
    trigger: str  # "retrieval" or "revisit"
    similarity: float  # retrieval score (NaN for revisit)
    inliers: int  # RANSAC inliers (-1 if not reached)
    overlap: float  # O_lc (NaN if not reached)
    tracking_error: float  # e_t: masked depth error of the active map rendered at the relocalized pose (NaN if not reached)
    accepted: bool
    reason: str  # why accepted / rejected
    relative_pose: np.ndarray  # (4,4) T_candidate_current (camera-to-camera), NaN if none


@dataclass
class LoopEdge:
    """An accepted loop constraint added to the pose graph."""

    stamp_ns: int
    from_keyframe: int
    to_keyframe: int
    relative_pose: np.ndarray  # (4,4) pose of ``to`` in ``from``'s camera frame
    information: np.ndarray  # (6,6) GTSAM order (rotation, translation)


@dataclass
class PoseGraphResult:
    """One pose-graph optimisation and the keyframe poses it corrected (camera-to-world)."""

    stamp_ns: int
    error_before: float
    error_after: float
    iterations: int
    keyframe_ids: np.ndarray  # (K,) int64
    poses_before: np.ndarray  # (K,4,4) float64
    poses_after: np.ndarray  # (K,4,4) float64
    applied: bool  # the loop was kept: keyframes, map and front-end took poses_after


Event = (
    PoseEstimate | KeyframeDecision | MapDelta | MapSnapshot | DroppedFrame | Timing
    | LoopCandidate | LoopEdge | PoseGraphResult
)


def apply_map_delta(state: SplatArrays, delta: MapDelta) -> SplatArrays:
    """The map after ``delta``; rows stay sorted by id."""
    keep = ~np.isin(state.ids, delta.removed_ids)
    state = state.take(keep)
    if len(delta.updated):
        pos = np.searchsorted(state.ids, delta.updated.ids)
        if np.any(pos >= len(state)) or not np.array_equal(state.ids[np.minimum(pos, len(state) - 1)], delta.updated.ids):
            raise ValueError(f"map delta {delta.sequence} updates ids that are not in the map")
        for f in fields(SplatArrays):
            getattr(state, f.name)[pos] = getattr(delta.updated, f.name)
    if len(delta.added):
        if len(state) and delta.added.ids.min() <= state.ids.max():
            raise ValueError(f"map delta {delta.sequence} adds ids that are not new")
        state = SplatArrays.concat([state, delta.added])
    if len(delta.activated_ids):
        state.active[np.isin(state.ids, delta.activated_ids)] = True
    if len(delta.deactivated_ids):
        state.active[np.isin(state.ids, delta.deactivated_ids)] = False
    return state


def diff_maps(old: SplatArrays, new: SplatArrays) -> tuple[SplatArrays, np.ndarray, SplatArrays, np.ndarray, np.ndarray]:
    """(added, removed_ids, updated, activated_ids, deactivated_ids) turning ``old`` into ``new``.

    A row whose only change is its active flag appears only in activated/deactivated.
    """
    removed = old.ids[~np.isin(old.ids, new.ids)]
    added = new.take(~np.isin(new.ids, old.ids))
    common_new = new.take(np.isin(new.ids, old.ids))
    common_old = old.take(np.isin(old.ids, new.ids))
    changed = np.zeros(len(common_new), dtype=bool)
    for name in _SPLAT_FIELDS:
        if name in ("ids", "active"):
            continue
        a, b = getattr(common_new, name), getattr(common_old, name)
        d = a != b
        changed |= d.reshape(len(d), -1).any(axis=1) if d.ndim > 1 and len(d) else d.reshape(len(d))
    updated = common_new.take(changed)
    flip = common_new.active != common_old.active
    activated = common_new.ids[flip & common_new.active & ~changed]
    deactivated = common_new.ids[flip & ~common_new.active & ~changed]
    return added, removed, updated, activated, deactivated


def corrected_trajectory(events) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frame indices, stamps_ns, (N,4,4) camera-to-world) of every tracked frame, with each applied
    pose-graph correction that came after it: a frame moves with the last keyframe at or before it, or
    with the graph's newest keyframe when its own is newer still (tracked while the correction was under way)."""
    index, stamps, poses, anchor = [], [], [], []
    last_kf = -1
    for e in events:
        if isinstance(e, PoseEstimate):
            index.append(e.frame_index)
            stamps.append(e.stamp_ns)
            poses.append(np.array(e.T_wc, dtype=np.float64))
            anchor.append(last_kf)
        elif isinstance(e, KeyframeDecision) and e.is_keyframe:
            last_kf = e.keyframe_id
            if index and index[-1] == e.frame_index:
                anchor[-1] = last_kf
        elif isinstance(e, PoseGraphResult) and e.applied:
            dT = {int(k): a @ np.linalg.inv(b) for k, b, a in zip(e.keyframe_ids, e.poses_before, e.poses_after)}
            newest = max(dT, default=-1)
            for i, a in enumerate(anchor):
                if a in dT or a > newest >= 0:
                    poses[i] = dT[min(a, newest)] @ poses[i]
    return np.array(index, dtype=np.int64), np.array(stamps, dtype=np.int64), np.array(poses).reshape(-1, 4, 4)
