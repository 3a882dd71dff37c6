"""The run recorder: every SLAM event becomes one message of the run .mcap, written as it comes.

Each event is written at its sensor time (log time = header stamp = ``event.stamp_ns``) on the
topic of its kind (:mod:`gslog.run_format`). The file is flushed at least twice a second, so a
killed run keeps what it recorded up to half a second before; a Ctrl-C or an error finishes the
file with what was recorded (``gslog.mcap_io.McapWriter`` with ``keep_on_error``).
"""
from __future__ import annotations

import os
import time
from typing import Iterable

import numpy as np

from gslog import messages as M
from gslog import run_format as R
from gslog.map_codec import MapCoder
from gslog.mcap_io import McapWriter
from slam.events import (
    DroppedFrame, KeyframeDecision, LoopCandidate, LoopEdge, MapDelta, MapSnapshot, PoseEstimate,
    PoseGraphResult, SplatArrays, Timing,
)


def splat_array(s: SplatArrays) -> dict:
    """gslog_msgs/SplatArray of a set of splats (flat row-major typed arrays)."""
    return {name: getattr(s, name).reshape(-1) for name in
            ("ids", "means", "quats", "scales", "colors", "opacities", "active", "t_c", "d_c", "t_l")}


def _header(stamp_ns: int) -> dict:
    return M.header(stamp_ns, R.MAP_FRAME)


def _pose_estimate(e: PoseEstimate) -> list[tuple[str, dict]]:
    stats = {"header": _header(e.stamp_ns), "frame_index": e.frame_index, "iterations": e.iterations,
             "loss": R.optional(e.loss), "converged": bool(e.converged),
             "exposure_gain": float(e.exposure[0]), "exposure_offset": float(e.exposure[1])}
    return [(R.POSE_TOPIC, M.pose_stamped(e.stamp_ns, R.MAP_FRAME, e.T_wc)), (R.TRACKING_TOPIC, stats),
            (R.TF_TOPIC, M.tf_message(e.stamp_ns, R.MAP_FRAME, R.CAMERA_FRAME, e.T_wc))]


def _keyframe(e: KeyframeDecision) -> list[tuple[str, dict]]:
    return [(R.KEYFRAME_TOPIC, {
        "header": _header(e.stamp_ns), "frame_index": e.frame_index, "is_keyframe": bool(e.is_keyframe),
        "keyframe_id": e.keyframe_id, "covisibility": R.optional(e.covisibility),
        "distance": R.optional(e.distance), "reason": e.reason})]


def map_delta_message(e: MapDelta, coder: MapCoder) -> dict:
    """gslog_msgs/MapDelta of ``e``, its updated rows coded against ``coder``'s map (which moves on)."""
    update, correction = coder.encode(e)
    return {
        "header": _header(e.stamp_ns), "frame_index": e.frame_index, "keyframe_id": e.keyframe_id,
        "sequence": e.sequence, "synced": bool(e.synced), "reason": e.reason,
        "added": splat_array(e.added), "removed_ids": e.removed_ids, "updated": update,
        "activated_ids": e.activated_ids, "deactivated_ids": e.deactivated_ids, **correction,
        "n_splats": e.n_splats, "n_active": e.n_active, "iterations": e.iterations, "loss": R.optional(e.loss)}


def _snapshot(e: MapSnapshot) -> list[tuple[str, dict]]:
    return [(R.MAP_SNAPSHOT_TOPIC, {"header": _header(e.stamp_ns), "sequence": e.sequence,
                                    "splats": splat_array(e.splats)}),
            (R.MAP_POINTS_TOPIC, M.point_cloud(e.stamp_ns, R.MAP_FRAME, e.splats.means, e.splats.colors))]


def _loop_candidate(e: LoopCandidate) -> list[tuple[str, dict]]:
    rel = np.asarray(e.relative_pose, dtype=np.float64)
    return [(R.LOOP_CANDIDATE_TOPIC, {
        "header": _header(e.stamp_ns), "frame_index": e.frame_index, "keyframe_id": e.keyframe_id,
        "candidate_keyframe_id": e.candidate_keyframe_id, "trigger": e.trigger,
        "similarity": R.optional(e.similarity), "inliers": e.inliers, "overlap": R.optional(e.overlap),
        "tracking_error": R.optional(e.tracking_error), "accepted": bool(e.accepted), "reason": e.reason,
        "relative_pose": [R.pose(rel)] if np.all(np.isfinite(rel)) else []})]


def _loop_edge(e: LoopEdge) -> list[tuple[str, dict]]:
    return [(R.LOOP_EDGE_TOPIC, {
        "header": _header(e.stamp_ns), "from_keyframe": e.from_keyframe, "to_keyframe": e.to_keyframe,
        "relative_pose": R.pose(e.relative_pose), "information": np.asarray(e.information, np.float64).reshape(-1)})]


def _pose_graph(e: PoseGraphResult) -> list[tuple[str, dict]]:
    return [(R.POSE_GRAPH_TOPIC, {
        "header": _header(e.stamp_ns), "error_before": float(e.error_before), "error_after": float(e.error_after),
        "iterations": e.iterations, "keyframe_ids": e.keyframe_ids,
        "poses_before": [R.pose(T) for T in e.poses_before], "poses_after": [R.pose(T) for T in e.poses_after],
        "applied": bool(e.applied)})]


def _dropped(e: DroppedFrame) -> list[tuple[str, dict]]:
    return [(R.DROPPED_FRAME_TOPIC, {"header": _header(e.stamp_ns), "frame_index": e.frame_index})]


def _timing(e: Timing) -> list[tuple[str, dict]]:
    return [(R.TIMING_TOPIC, {"header": _header(e.stamp_ns), "frame_index": e.frame_index,
                              "stage": e.stage, "wall_ms": float(e.wall_ms)})]


_MESSAGES = {
    PoseEstimate: _pose_estimate, KeyframeDecision: _keyframe, MapSnapshot: _snapshot,
    LoopCandidate: _loop_candidate, LoopEdge: _loop_edge, PoseGraphResult: _pose_graph,
    DroppedFrame: _dropped, Timing: _timing,
}


def event_messages(event, coder: MapCoder | None = None) -> list[tuple[str, dict]]:
    """The (topic, message dict) pairs that record ``event``; ``coder``: the map so far (map deltas
    are coded against it, and an applied pose-graph correction is kept for the next delta)."""
    if isinstance(event, MapDelta):
        return [(R.MAP_DELTA_TOPIC, map_delta_message(event, MapCoder() if coder is None else coder))]
    if isinstance(event, PoseGraphResult) and coder is not None:
        coder.pose_graph(event)
    fn = _MESSAGES.get(type(event))
    if fn is None:
        raise TypeError(f"no run topic for event {type(event).__name__}")
    return fn(event)


class RunRecorder:
    """A run .mcap being written; ``seconds`` is the wall time spent recording (for the time split)."""

    def __init__(self, path: str | os.PathLike, metadata: dict[str, dict[str, str]]):
        self._w = McapWriter(path, metadata, schemas=R.SCHEMAS, keep_on_error=True, flush_interval_s=0.5)
        self.path = self._w.path
        self.seconds = 0.0
        self._map = MapCoder()

    def _write(self, topic: str, stamp_ns: int, msg: dict) -> None:
        schema = R.TOPIC_SCHEMAS[topic]
        self._w.write_encoded(topic, schema, stamp_ns, R.encode(schema, msg))

    def record(self, events: Iterable) -> None:
        """Write events in the order given."""
        t0 = time.perf_counter()
        for e in events:
            for topic, msg in event_messages(e, self._map):
                self._write(topic, e.stamp_ns, msg)
        self.seconds += time.perf_counter() - t0

    def record_frame(self, frame_index: int, stamp_ns: int, events: Iterable) -> None:
        """Write one frame's events, then what writing them cost (a "recording" timing message)."""
        t0 = time.perf_counter()
        self.record(events)
        self.record([Timing(stamp_ns, frame_index, "recording", (time.perf_counter() - t0) * 1e3)])

    def ground_truth(self, stamp_ns: int, T_wc: np.ndarray) -> None:
        """The session's ground-truth pose of a frame, copied so the run file stands alone."""
        self._write(R.GROUND_TRUTH_TOPIC, stamp_ns, M.pose_stamped(stamp_ns, M.WORLD_FRAME, T_wc))

    def final_estimate(self, stamps_ns: np.ndarray, poses: np.ndarray, map_in_world: np.ndarray) -> None:
        """At the end: the corrected trajectory (one PoseStamped per tracked frame, at its stamp, so
        evo reads it from the MCAP) and ``map_in_world`` as the static map->world transform, stamped
        at the first frame so viewers that trust frame ids draw estimate and ground truth together."""
        for t, T in zip(stamps_ns.tolist(), poses):
            self._write(R.CORRECTED_TRAJECTORY_TOPIC, t, M.pose_stamped(t, R.MAP_FRAME, T))
        if len(stamps_ns):
            t0 = int(stamps_ns[0])
            self._write(R.TF_STATIC_TOPIC, t0, M.tf_message(t0, M.WORLD_FRAME, R.MAP_FRAME, map_in_world))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._w.add_metadata(name, data)

    def close(self) -> None:
        self._w.close()

    def __enter__(self) -> "RunRecorder":
        return self

    def __exit__(self, *exc) -> None:
        self._w.__exit__(*exc)
