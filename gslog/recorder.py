"""The run recorder: every SLAM event becomes one message of the run .mcap, written as it comes.

Each event is written at its sensor time (log time = header stamp = ``event.stamp_ns``) on the
topic of its kind (:mod:`gslog.run_events`). The file is flushed at least twice a second, so a
killed run keeps what it recorded up to half a second before; a Ctrl-C or an error finishes the
file with what was recorded (``gslog.mcap_io.McapWriter`` with ``keep_on_error``). A finished file
is rewritten once in size-bound chunks at zstd level ``COMPACT_LEVEL`` (``gslog.mcap_io.compact``).
"""
from __future__ import annotations

import json
import os
import time
from typing import Iterable

import numpy as np

from gslog import messages as M
from gslog import run_events as E
from gslog import run_format as R
from gslog.map_codec import grids_of_config
from gslog.mcap_io import McapWriter, sigint_held
from slam.events import Timing

# zstd level of the finished run file (gslog.mcap_io.compact; the sample at 320x240: 3 -> 19 in one
# size-bound chunk instead of twice-a-second ones cost about a second at the end of a run)
COMPACT_LEVEL = 19


def event_messages(event, ctx: E.Context | None = None) -> list[tuple[str, dict]]:
    """The (topic, message dict) pairs that record ``event`` (:mod:`gslog.run_events`); ``ctx``: the
    run so far (a map delta is coded against its map; default: a fresh one)."""
    spec = E.BY_EVENT.get(type(event))
    if spec is None:
        raise TypeError(f"no run topic for event {type(event).__name__}")
    return spec.messages(event, E.Context() if ctx is None else ctx)


class RunRecorder:
    """A run .mcap being written; ``seconds`` is the wall time spent recording (for the time split),
    ``poses`` the pose estimates written (counted by the writer with each write: what the summary calls frames)."""

    def __init__(self, path: str | os.PathLike, metadata: dict[str, dict[str, str]]):
        self._w = McapWriter(path, metadata, schemas=E.SCHEMAS, keep_on_error=True, flush_interval_s=0.5,
                             compact_level=COMPACT_LEVEL)
        self.path = self._w.path
        self.seconds = 0.0
        self.finish_seconds = 0.0  # finishing the file (its rewrite at COMPACT_LEVEL), after the summary was written
        config = metadata.get(R.CONFIG_METADATA) or {}
        self._ctx = E.Context(grids_of_config(config))  # the grids the back-end publishes its map on
        self._final_points = json.loads(config.get("record.final_points", "false")) is True

    @property
    def poses(self) -> int:
        return self._w.topic_counts[R.POSE_TOPIC]

    def _write(self, topic: str, stamp_ns: int, msg: dict) -> None:
        schema = E.TOPIC_SCHEMAS[topic]
        self._w.write_encoded(topic, schema, stamp_ns, E.encode(schema, msg))

    def record(self, events: Iterable) -> None:
        """Write events in the order given, all of them or (Ctrl-C before the first) none."""
        t0 = time.perf_counter()
        with sigint_held():
            for e in events:
                for topic, msg in event_messages(e, self._ctx):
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
        evo reads it from the MCAP), ``map_in_world`` as the static map->world transform, stamped
        at the first frame so viewers that trust frame ids draw estimate and ground truth together,
        and with ``record.final_points`` the final map's splat centres and colours as a PointCloud2
        at the last frame (the map the deltas built: what viewers without gslog_msgs can draw)."""
        for t, T in zip(stamps_ns.tolist(), poses):
            self._write(R.CORRECTED_TRAJECTORY_TOPIC, t, M.pose_stamped(t, R.MAP_FRAME, T))
        if len(stamps_ns):
            t0 = int(stamps_ns[0])
            self._write(R.TF_STATIC_TOPIC, t0, M.tf_message(t0, M.WORLD_FRAME, R.MAP_FRAME, map_in_world))
        final = self._ctx.coder.state
        if self._final_points and len(stamps_ns) and len(final):
            t1 = int(stamps_ns[-1])
            self._write(R.MAP_POINTS_TOPIC, t1, M.point_cloud(t1, R.MAP_FRAME, final.means, final.colors))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._w.add_metadata(name, data)

    def close(self) -> None:
        self.__exit__(None, None, None)

    def __enter__(self) -> "RunRecorder":
        return self

    def __exit__(self, *exc) -> None:
        t0 = time.perf_counter()
        self._w.__exit__(*exc)
        self.finish_seconds = time.perf_counter() - t0
