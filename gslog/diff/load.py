"""Every `gslog diff` input as a :class:`RunRecord` (:func:`load_record`): a TUM trajectory file is its
poses; a session MCAP is its ground truth; a run MCAP (read with gslog.run_reader) adds its ground
truth, keyframe decisions, loop candidates and edges, map sizes, final map, config and per-topic
message digests (of the map deltas' decoded content: the same deltas coded by two format versions
compare equal)."""
from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gslog.errors import InputError
from gslog.trajectory import Trajectory, read_tum
from slam.events import KeyframeDecision, LoopCandidate, LoopEdge, SplatArrays

MCAP_MAGIC = b"\x89MCAP0\r\n"
POSE_TOPIC = "pose"  # divergence label for the trajectory itself


@dataclass
class MapSizes:
    """Splat counts after each map sync."""

    stamps_ns: np.ndarray
    total: np.ndarray
    active: np.ndarray


@dataclass
class RunRecord:
    """What gslog diff compares, whatever file it came from. Fields a source lacks stay None."""

    path: str
    kind: str  # "tum", "session" or "run"
    trajectory: Trajectory  # the poses this input stands for (a session: its ground truth)
    ground_truth: Trajectory | None = None
    keyframes: list[KeyframeDecision] | None = None
    loop_candidates: list[LoopCandidate] | None = None
    loop_edges: list[LoopEdge] | None = None
    map_sizes: MapSizes | None = None
    final_map: SplatArrays | None = None
    config: dict | None = None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    streams: dict[str, list[tuple[int, bytes]]] | None = None  # topic -> [(log_time_ns, sha256)]

    def summary(self) -> dict:
        return {"path": self.path, "kind": self.kind, "poses": len(self.trajectory),
                "ground_truth": self.ground_truth is not None}


def is_mcap(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except OSError as e:
        raise InputError(path, f"cannot read ({e.strerror})") from None


def _stream_digests(reader, skip: set[str]) -> dict[str, list[tuple[int, bytes]]]:
    streams: dict[str, list[tuple[int, bytes]]] = {}
    for m in reader.raw_messages():
        if m.topic not in skip:
            streams.setdefault(m.topic, []).append((m.log_time_ns, hashlib.sha256(m.data).digest()))
    return streams


def event_digest(event) -> bytes:
    """sha256 of a decoded event's fields (arrays by dtype and bytes, the rest by repr), in field order."""
    h = hashlib.sha256()

    def feed(v) -> None:
        if dataclasses.is_dataclass(v):
            for f in dataclasses.fields(v):
                feed(getattr(v, f.name))
        elif isinstance(v, np.ndarray):
            h.update(f"{v.dtype}{v.shape}".encode())
            h.update(np.ascontiguousarray(v).tobytes())
        else:
            h.update(repr(v).encode())

    feed(event)
    return h.digest()


def _run_digests(run) -> dict[str, list[tuple[int, bytes]]]:
    """Every topic's message digests but the timing topic's (wall-clock); the map deltas' of what they
    decode to, since their bytes depend on the format version that coded them (gslog.map_codec)."""
    from gslog import run_format as R

    streams = _stream_digests(run, {R.TIMING_TOPIC, R.MAP_DELTA_TOPIC})
    deltas = run.map_deltas()
    if deltas:
        streams[R.MAP_DELTA_TOPIC] = [(t, event_digest(e)) for t, e in deltas]
    return streams


def load_session(path: Path, with_streams: bool) -> RunRecord:
    from gslog.mcap_io import McapReader
    from gslog.session import SESSION_METADATA, SOURCE_METADATA, open_session

    with open_session(path) as s:
        if not s.has_ground_truth:
            raise InputError(path, "session has no ground truth poses to compare")
        gt = Trajectory(*s.ground_truth())
        meta = {SESSION_METADATA: dict(s.metadata), SOURCE_METADATA: dict(s.source_metadata)}
    streams = None
    if with_streams:
        with McapReader(path) as r:
            streams = _stream_digests(r, set())
    return RunRecord(str(path), "session", gt, ground_truth=gt, metadata=meta, streams=streams)


def load_run(path: Path, with_streams: bool) -> RunRecord:
    """A run file through gslog.run_reader; the timing topic (wall-clock) is left out of the streams."""
    from gslog import run_format as R
    from gslog.run_reader import open_run

    with open_run(path) as run:
        trajectory = run.trajectory()
        if len(trajectory) == 0:
            raise InputError(path, "run has no tracked poses")
        stamps, total, active = run.map_sizes()
        return RunRecord(
            str(path), "run", trajectory, ground_truth=run.ground_truth(),
            keyframes=[e for _, e in run.events(R.KEYFRAME_TOPIC)],
            loop_candidates=[e for _, e in run.events(R.LOOP_CANDIDATE_TOPIC)],
            loop_edges=[e for _, e in run.events(R.LOOP_EDGE_TOPIC)],
            map_sizes=MapSizes(stamps, total, active), final_map=run.map_at(None), config=run.config,
            metadata=run.metadata, streams=_run_digests(run) if with_streams else None)


def load_record(path, with_streams: bool = False) -> RunRecord:
    """Any gslog diff input as a RunRecord; ``with_streams`` also digests every message (MCAP inputs)."""
    path = Path(path)
    if not is_mcap(path):
        return RunRecord(str(path), "tum", read_tum(path))
    from gslog.file_kind import RUN, SESSION, mcap_kind

    kind = mcap_kind(path)
    if kind == RUN:
        return load_run(path, with_streams)
    if kind == SESSION:
        return load_session(path, with_streams)
    raise InputError(path, "MCAP file without gslog session metadata: gslog diff reads sessions, "
                           "run files and TUM trajectory files")


def session_of(rec: RunRecord) -> str | None:
    """What identifies the session a run was made from: its content hash, else its file hash."""
    from gslog.run_format import RUN_METADATA

    meta = rec.metadata.get(RUN_METADATA, {}) if rec.kind == "run" else {}
    return meta.get("session_content_hash") or meta.get("session_hash") or None


def different_sessions(a: RunRecord, b: RunRecord) -> bool:
    """True for two runs that name different sessions (runs that name none are not told apart)."""
    sa, sb = session_of(a), session_of(b)
    return sa is not None and sb is not None and sa != sb


# Compared quantities (report sections) that must be finite; the chamfer distance of an empty and

def run_sessions(records: list[RunRecord], session=None) -> Path | None:
    """The session the run inputs were made from: ``session`` (``--session``), checked against every
    run's recorded content hash (InputError if one was made from another), else the first one found
    where a run recorded it (gslog.run_reader.find_session); None when there is none."""
    from gslog.run_format import RUN_METADATA
    from gslog.run_reader import find_session

    found = None
    for r in records:
        if r.kind == "run":
            path, _ = find_session(r.path, r.metadata.get(RUN_METADATA, {}), session)
            found = found or path
    return found

