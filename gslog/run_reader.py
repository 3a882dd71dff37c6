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
from gslog import run_events as E
from gslog import run_format as R
from gslog.errors import InputError
from gslog.mcap_io import McapReader, RawMessage
from gslog.trajectory import Trajectory
from slam.events import MapDelta, SplatArrays, apply_map_delta, corrected_trajectory

EVENT_TOPICS = tuple(E.BY_TOPIC)  # the topics that decode to slam.events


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
        for topic, t, _, msg in self._decoded(topics):
            yield topic, t, msg

    def _decoded(self, topics: Iterable[str] | None) -> Iterator[tuple[str, int, int, Any]]:
        for m in self.raw_messages(topics):
            yield m.topic, m.log_time_ns, m.sequence, E.decode(m.schema.name, m.data, m.schema.data.decode())

    def iter_events(self, topics: Iterable[str] | None = None, written_order: bool = False
                    ) -> Iterator[tuple[str, int, Any]]:
        """``(topic, log_time_ns, event)`` as slam.events dataclasses, in log-time order (ties in
        file order). ``topics``: a subset of :data:`EVENT_TOPICS` (default: all of them).

        ``written_order``: in the order the SLAM gave them instead (the messages' MCAP sequence; runs
        before gslog numbered messages keep log-time order). A loop's pose-graph result is stamped with
        its keyframe but reaches the front-end frames later; which frames it corrects follows from when
        it came (:func:`slam.events.corrected_trajectory`), so the trajectory is rebuilt in this order.

        A frame's PoseEstimate comes from its TRACKING_TOPIC message with the pose from POSE_TOPIC
        (a spec's ``needs``: :mod:`gslog.run_events`).
        """
        wanted = set(EVENT_TOPICS if topics is None else topics)
        unknown = wanted - set(EVENT_TOPICS)
        if unknown:
            raise ValueError(f"topics {sorted(unknown)} do not hold SLAM events")
        needed = {t for topic in wanted for t in E.BY_TOPIC[topic].needs}
        events = self._events(wanted, needed)
        if written_order:
            yield from (x[1:] for x in sorted(events, key=lambda x: x[0]))  # stable: unnumbered runs keep log order
        else:
            yield from (x[1:] for x in events)

    def _events(self, wanted: set[str], needed: set[str]) -> Iterator[tuple[int, str, int, Any]]:
        ctx = E.Context()
        for topic, t, seq, m in self._decoded(wanted | needed):
            if topic not in wanted:  # a companion message, taken back by the event at its stamp
                ctx.companions.setdefault(topic, {})[M.stamp_ns(m.header.stamp)] = m
                continue
            try:
                yield seq, topic, t, E.BY_TOPIC[topic].read(m, ctx)
            except ValueError as e:  # a message that does not fit the ones before it
                raise InputError(self.path, f"{topic}: {e}") from None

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
        events = (e for _, _, e in self.iter_events([R.TRACKING_TOPIC, R.KEYFRAME_TOPIC, R.POSE_GRAPH_TOPIC],
                                                    written_order=True))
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
            snap = E.BY_TOPIC[R.MAP_SNAPSHOT_TOPIC].read(
                E.decode(snapshot.schema.name, snapshot.data, snapshot.schema.data.decode()), E.Context())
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
    from gslog.hashing import file_sha256
    from gslog.replay import session_content_hash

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
