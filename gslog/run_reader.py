"""Reading a run .mcap back: slam.events dataclasses, the estimated trajectory, config, and the map at any time.

    with open_run("run.mcap") as run:
        run.trajectory()              # Trajectory (camera-to-world), pose-graph corrections applied
        run.events(TRACKING_TOPIC)    # [(log_time_ns, PoseEstimate), ...] in log-time order
        run.map_at(t_ns)              # SplatArrays: latest snapshot at or before t_ns + the deltas after it
        run.config, run.metadata

This is the shared reader of ``gslog export``, ``gslog diff`` and ``gslog view``. A truncated run
(a killed ``gslog run``) is read up to its last complete chunk.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from gslog import messages as M
from gslog import run_format as R
from gslog.errors import InputError
from gslog.map_codec import MapCoder, correction_from
from gslog.mcap_io import McapReader, RawMessage
from gslog.trajectory import Trajectory
from slam.events import (
    DroppedFrame, KeyframeDecision, LoopCandidate, LoopEdge, MapDelta, MapSnapshot, PoseEstimate,
    PoseGraphResult, SplatArrays, Timing, apply_map_delta, corrected_trajectory,
)


def splats_of(msg) -> SplatArrays:
    """SplatArrays of a decoded gslog_msgs/SplatArray."""
    return SplatArrays(ids=msg.ids, means=msg.means, quats=msg.quats, scales=msg.scales, colors=msg.colors,
                       opacities=msg.opacities, active=msg.active, t_c=msg.t_c, d_c=msg.d_c, t_l=msg.t_l)


def _tracking(m, pose: np.ndarray) -> PoseEstimate:
    return PoseEstimate(M.stamp_ns(m.header.stamp), m.frame_index, pose, m.iterations, R.optional_value(m.loss),
                        m.converged, np.array([m.exposure_gain, m.exposure_offset]))


def _keyframe(m) -> KeyframeDecision:
    return KeyframeDecision(M.stamp_ns(m.header.stamp), m.frame_index, m.is_keyframe, m.keyframe_id,
                            R.optional_value(m.covisibility), R.optional_value(m.distance), m.reason)


def _map_delta(m, coder: MapCoder) -> MapDelta:
    """A decoded gslog_msgs/MapDelta; version 2 updated rows are decoded against ``coder``'s map
    (every delta before this one, in order), version 1 rows are plain."""
    plain = hasattr(m.updated, "ids")  # version 1: a SplatArray
    d = MapDelta(
        stamp_ns=M.stamp_ns(m.header.stamp), frame_index=m.frame_index, keyframe_id=m.keyframe_id,
        sequence=m.sequence, synced=m.synced, reason=m.reason, added=splats_of(m.added),
        removed_ids=m.removed_ids, updated=splats_of(m.updated) if plain else SplatArrays.empty(),
        activated_ids=m.activated_ids, deactivated_ids=m.deactivated_ids, n_splats=m.n_splats, n_active=m.n_active,
        iterations=m.iterations, loss=R.optional_value(m.loss))
    if plain:
        coder.state = apply_map_delta(coder.state, d)
        return d
    return coder.decode(d, m.updated, correction_from(m))


def _snapshot(m) -> MapSnapshot:
    return MapSnapshot(M.stamp_ns(m.header.stamp), m.sequence, splats_of(m.splats))


def _loop_candidate(m) -> LoopCandidate:
    rel = M.pose_matrix(m.relative_pose[0]) if m.relative_pose else np.full((4, 4), np.nan)
    return LoopCandidate(M.stamp_ns(m.header.stamp), m.frame_index, m.keyframe_id, m.candidate_keyframe_id,
                         m.trigger, R.optional_value(m.similarity), m.inliers, R.optional_value(m.overlap),
                         R.optional_value(m.tracking_error), m.accepted, m.reason, rel)


def _loop_edge(m) -> LoopEdge:
    return LoopEdge(M.stamp_ns(m.header.stamp), m.from_keyframe, m.to_keyframe, M.pose_matrix(m.relative_pose),
                    np.asarray(m.information, np.float64).reshape(6, 6))


def _pose_graph(m) -> PoseGraphResult:
    stack = lambda poses: np.array([M.pose_matrix(p) for p in poses]).reshape(-1, 4, 4)  # noqa: E731
    return PoseGraphResult(M.stamp_ns(m.header.stamp), m.error_before, m.error_after, m.iterations,
                           m.keyframe_ids.astype(np.int64), stack(m.poses_before), stack(m.poses_after), m.applied)


_EVENTS = {
    R.KEYFRAME_TOPIC: _keyframe,
    R.MAP_SNAPSHOT_TOPIC: _snapshot,
    R.LOOP_CANDIDATE_TOPIC: _loop_candidate,
    R.LOOP_EDGE_TOPIC: _loop_edge,
    R.POSE_GRAPH_TOPIC: _pose_graph,
    R.DROPPED_FRAME_TOPIC: lambda m: DroppedFrame(M.stamp_ns(m.header.stamp), m.frame_index),
    R.TIMING_TOPIC: lambda m: Timing(M.stamp_ns(m.header.stamp), m.frame_index, m.stage, m.wall_ms),
}
EVENT_TOPICS = (R.TRACKING_TOPIC, R.MAP_DELTA_TOPIC, *_EVENTS)  # the topics that decode to slam.events


def unflatten(flat: dict[str, str]) -> dict[str, Any]:
    """The nested config of a ``gslog.config`` record (dotted keys, JSON values)."""
    out: dict[str, Any] = {}
    for key, text in flat.items():
        node = out
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = json.loads(text)
    return out


class RunReader:
    """A run .mcap opened for reading; see the module docstring."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._mcap = McapReader(self.path)
        self.metadata: dict[str, dict[str, str]] = self._mcap.metadata
        if R.RUN_METADATA not in self.metadata:
            self._mcap.close()
            raise InputError(self.path, f"not a gslog run file (no {R.RUN_METADATA} metadata)")
        version = self.metadata[R.RUN_METADATA].get("format_version", "1")
        if version not in R.READABLE_VERSIONS:
            self._mcap.close()
            raise InputError(self.path, f"run format version {version}; this gslog reads versions "
                                        f"{', '.join(R.READABLE_VERSIONS)} (a newer gslog wrote it)")
        try:
            self.config: dict[str, Any] = unflatten(self.metadata.get(R.CONFIG_METADATA, {}))
        except (ValueError, AttributeError, TypeError) as e:  # a damaged record of a killed run (no CRC covers it)
            self._mcap.close()
            raise InputError(self.path, f"damaged {R.CONFIG_METADATA} metadata ({type(e).__name__})") from None
        self.topic_counts = self._mcap.topic_counts()
        self.truncated = self._mcap.truncated
        self._deltas: list[tuple[int, MapDelta]] | None = None

    # --- messages ------------------------------------------------------------------------------
    def raw_messages(self, topics: Iterable[str] | None = None) -> Iterator[RawMessage]:
        """Encoded messages in log-time order (ties in file order)."""
        return self._mcap.raw_messages(topics)

    def decoded(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, Any]]:
        """``(topic, log_time_ns, msg)`` with the run format's codec (primitive arrays as numpy)."""
        for m in self.raw_messages(topics):
            yield m.topic, m.log_time_ns, R.decode(m.schema.name, m.data, m.schema.data.decode())

    def iter_events(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, Any]]:
        """``(topic, log_time_ns, event)`` as slam.events dataclasses, in log-time order (ties in
        file order). ``topics``: a subset of :data:`EVENT_TOPICS` (default: all of them).

        A frame's PoseEstimate comes from its TRACKING_TOPIC message with the pose from POSE_TOPIC.
        """
        wanted = set(EVENT_TOPICS if topics is None else topics)
        unknown = wanted - set(EVENT_TOPICS)
        if unknown:
            raise ValueError(f"topics {sorted(unknown)} do not hold SLAM events")
        read = wanted | ({R.POSE_TOPIC} if R.TRACKING_TOPIC in wanted else set())
        poses: dict[int, np.ndarray] = {}
        coder = MapCoder()
        for topic, t, m in self.decoded(read):
            if topic == R.POSE_TOPIC:
                poses[M.stamp_ns(m.header.stamp)] = M.pose_matrix(m.pose)
            elif topic == R.TRACKING_TOPIC:
                stamp = M.stamp_ns(m.header.stamp)
                if stamp not in poses:
                    raise InputError(self.path, f"tracking stats at {stamp} ns without a pose on {R.POSE_TOPIC}")
                yield topic, t, _tracking(m, poses.pop(stamp))
            elif topic == R.MAP_DELTA_TOPIC:
                try:
                    yield topic, t, _map_delta(m, coder)
                except ValueError as e:  # a delta that does not fit the map before it
                    raise InputError(self.path, f"{R.MAP_DELTA_TOPIC}: {e}") from None
            else:
                yield topic, t, _EVENTS[topic](m)

    def events(self, topic: str) -> list[tuple[int, Any]]:
        """``(log_time_ns, event)`` of one event topic, in log-time order."""
        return [(t, e) for _, t, e in self.iter_events([topic])]

    def _poses(self, topic: str) -> Trajectory:
        stamps, poses = [], []
        for _, _, m in self.decoded([topic]):
            stamps.append(M.stamp_ns(m.header.stamp))
            poses.append(M.pose_matrix(m.pose))
        return Trajectory(np.array(stamps, dtype=np.int64), np.array(poses).reshape(-1, 4, 4))

    def trajectory(self, corrected: bool = True) -> Trajectory:
        """The estimated camera-to-world pose of every tracked frame.

        ``corrected``: with every applied pose-graph correction that came after a frame (the run's
        final estimate, what evaluations use); False: each pose as tracked at its time (/slam/pose).
        """
        if not corrected or not self.topic_counts.get(R.POSE_GRAPH_TOPIC):
            return self._poses(R.POSE_TOPIC)
        events = (e for _, _, e in self.iter_events([R.TRACKING_TOPIC, R.KEYFRAME_TOPIC, R.POSE_GRAPH_TOPIC]))
        _, stamps, poses = corrected_trajectory(events)
        return Trajectory(stamps, poses)

    def ground_truth(self) -> Trajectory | None:
        """The session's ground truth copied into the run, or None."""
        if not self.topic_counts.get(R.GROUND_TRUTH_TOPIC):
            return None
        return self._poses(R.GROUND_TRUTH_TOPIC)

    # --- the map -------------------------------------------------------------------------------
    def map_deltas(self) -> list[tuple[int, MapDelta]]:
        """Every map delta, in sequence order (decoded once, then kept)."""
        if self._deltas is None:
            self._deltas = sorted(self.events(R.MAP_DELTA_TOPIC), key=lambda td: td[1].sequence)
        return self._deltas

    def map_states(self) -> Iterator[tuple[int, MapDelta, SplatArrays]]:
        """``(log_time_ns, delta, map after it)`` for every delta, in order (e.g. for a viewer)."""
        state = SplatArrays.empty()
        for t, d in self.map_deltas():
            state = apply_map_delta(state, d)
            yield t, d, state

    def map_at(self, time_ns: int | None = None) -> SplatArrays:
        """The map after every delta logged at or before ``time_ns`` (None: the end of the run).

        Starts from the latest snapshot at or before ``time_ns`` and applies the deltas after it.
        """
        end = np.iinfo(np.int64).max if time_ns is None else int(time_ns)
        snapshot = None
        for m in self.raw_messages([R.MAP_SNAPSHOT_TOPIC]):  # log-time order: keep the last one in time
            if m.log_time_ns > end:
                break
            snapshot = m
        start_seq, state = -1, SplatArrays.empty()
        if snapshot is not None:
            snap = _snapshot(R.decode(snapshot.schema.name, snapshot.data, snapshot.schema.data.decode()))
            start_seq, state = snap.sequence, snap.splats
        for t, d in self.map_deltas():
            if t <= end and d.sequence > start_seq:
                state = apply_map_delta(state, d)
        return state

    # --- summaries -----------------------------------------------------------------------------
    def map_sizes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(stamps_ns, total, active) splat counts after each map sync."""
        synced = [(t, d) for t, d in self.map_deltas() if d.synced]
        return (np.array([t for t, _ in synced], dtype=np.int64),
                np.array([d.n_splats for _, d in synced], dtype=np.int64),
                np.array([d.n_active for _, d in synced], dtype=np.int64))

    def close(self) -> None:
        self._mcap.close()

    def __enter__(self) -> "RunReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def find_session(run_path: str | os.PathLike, run_meta: dict[str, str],
                 override: str | os.PathLike | None = None) -> tuple[Path | None, str | None]:
    """The session a run was made from, or (None, why not) when it cannot be found.

    ``override`` (``--session``) is used if given; otherwise the run's recorded location
    (``session_path`` relative to the run's folder, then ``session_abspath``), then the session's
    file name beside the run and in the working directory. A file found (or given) must have the
    content hash the run recorded (``session_content_hash``; older runs: the file's
    ``session_hash``): one that does not is bad input (InputError), never silently used.
    """
    from gslog.replay import file_sha256, session_content_hash

    run_path = Path(run_path)

    def check(path: Path) -> Path:
        if run_meta.get("session_content_hash"):
            same = session_content_hash(path) == run_meta["session_content_hash"]
        elif run_meta.get("session_hash"):
            same = file_sha256(path) == run_meta["session_hash"]
        else:
            same = True
        if not same:
            raise InputError(path, f"not the session run {run_path.name} was made from (its content hash differs); "
                                   "give the right one with --session")
        return path

    if override is not None:
        path = Path(override)
        if not path.is_file():
            raise InputError(path, "no such file")
        return check(path), None
    name = run_meta.get("session", "")
    candidates = [run_path.parent / run_meta["session_path"]] if run_meta.get("session_path") else []
    candidates += [Path(run_meta["session_abspath"])] if run_meta.get("session_abspath") else []
    candidates += [run_path.parent / name, Path(name)] if name else []
    for candidate in candidates:
        if candidate.is_file():
            return check(candidate), None
    if not candidates:
        return None, "the run names no session; give --session"
    if run_meta.get("session_abspath"):
        return None, f"session {run_meta['session_abspath']} not found, nor {name} beside the run; give --session"
    return None, f"session {name} not found beside the run; give --session"


def open_run(path: str | os.PathLike) -> RunReader:
    """Open a run .mcap (InputError when it is missing or not a run)."""
    return RunReader(path)
