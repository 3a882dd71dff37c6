"""One spec per run-file event: its topic, its message definition and the mapping between the
``slam.events`` dataclass and the message, both directions side by side.

The recorder (:mod:`gslog.recorder`) and the reader (:mod:`gslog.run_reader`) loop over
:data:`SPECS`; adding an event kind means one dataclass in ``slam/events.py`` and one spec here.
A spec's message may come with companion messages of standard ROS 2 types (the pose of a tracked
frame on ``/slam/pose`` and ``/tf``, the point cloud of a snapshot) so tools that do not know
``gslog_msgs`` see them too; a spec that reads a companion back names its topic in ``needs``.
Topics, frames and the shared definitions (header, pose, splat arrays) are in :mod:`gslog.run_format`.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from gslog import cdr
from gslog import messages as M
from gslog import run_format as R
from gslog.map_codec import MapCoder, correction_from, decode_added, encode_added, grids_from, id_steps, ids_of
from slam.events import (
    DroppedFrame, KeyframeDecision, LoopCandidate, LoopEdge, MapDelta, MapSnapshot, PoseEstimate,
    PoseGraphResult, SplatArrays, Timing, apply_map_delta,
)

SPLAT_FIELDS = ("ids", "means", "quats", "scales", "colors", "opacities", "active", "t_c", "d_c", "t_l")


def splat_array(s: SplatArrays) -> dict:
    """gslog_msgs/SplatArray of a set of splats (flat row-major typed arrays)."""
    return {name: getattr(s, name).reshape(-1) for name in SPLAT_FIELDS}


def splats_of(msg) -> SplatArrays:
    """SplatArrays of a decoded gslog_msgs/SplatArray."""
    return SplatArrays(**{name: getattr(msg, name) for name in SPLAT_FIELDS})


def _header(stamp_ns: int) -> dict:
    return M.header(stamp_ns, R.MAP_FRAME)


def _stamp(m) -> int:
    return M.stamp_ns(m.header.stamp)


class Context:
    """What coding an event may depend on besides the event: the map so far (map deltas are coded
    against it; an applied pose-graph correction is kept for the next delta; when writing, the grids
    the map is published on) and, when reading, the companion messages not yet claimed, by topic and
    header stamp."""

    def __init__(self, grids: dict[str, int] | None = None, version: str = R.FORMAT_VERSION) -> None:
        self.coder = MapCoder(grids, version)  # version: of the updated rows written ("3" for files to compare with)
        self.companions: dict[str, dict[int, Any]] = {}


class EventSpec:
    """How one kind of event is recorded. Subclasses set the class attributes and :meth:`write` / :meth:`read`."""

    event: type
    topic: str
    schema: str  # message type, e.g. gslog_msgs/msg/Timing
    definition: str  # ros2msg text of the type itself
    deps: tuple[tuple[str, str], ...] = R.HEADER_DEPS  # definitions of the types it uses
    needs: tuple[str, ...] = ()  # topics of companion messages that read() takes back

    def write(self, e, ctx: Context) -> dict:
        """The message dict of ``e``."""
        raise NotImplementedError

    def companions(self, e) -> list[tuple[str, dict]]:
        """Standard-type messages written after the event's own: (topic, message dict)."""
        return []

    def read(self, m, ctx: Context):
        """The event of decoded message ``m`` (ValueError when it does not fit what came before)."""
        raise NotImplementedError

    def messages(self, e, ctx: Context) -> list[tuple[str, dict]]:
        return [(self.topic, self.write(e, ctx)), *self.companions(e)]


class Tracking(EventSpec):
    event, topic, schema = PoseEstimate, R.TRACKING_TOPIC, "gslog_msgs/msg/TrackingStats"
    definition = """\
# How tracking of one frame went (its pose is on /slam/pose at the same stamp).
std_msgs/Header header   # stamp: the frame's sensor time
uint32 frame_index
uint32 iterations
float64[<=1] loss        # final tracking loss; empty for the first frame (not tracked)
bool converged           # |tau| fell below the threshold before the iteration limit
float64 exposure_gain    # a: colour ~ exp(a) * render + b
float64 exposure_offset  # b
"""
    needs = (R.POSE_TOPIC,)

    def messages(self, e: PoseEstimate, ctx: Context) -> list[tuple[str, dict]]:  # the pose first, as always
        return [(R.POSE_TOPIC, M.pose_stamped(e.stamp_ns, R.MAP_FRAME, e.T_wc)), (self.topic, self.write(e, ctx)),
                (R.TF_TOPIC, M.tf_message(e.stamp_ns, R.MAP_FRAME, R.CAMERA_FRAME, e.T_wc))]

    def write(self, e: PoseEstimate, ctx: Context) -> dict:
        return {"header": _header(e.stamp_ns), "frame_index": e.frame_index, "iterations": e.iterations,
                "loss": R.optional(e.loss), "converged": bool(e.converged),
                "exposure_gain": float(e.exposure[0]), "exposure_offset": float(e.exposure[1])}

    def read(self, m, ctx: Context) -> PoseEstimate:
        pose = ctx.companions.get(R.POSE_TOPIC, {}).pop(_stamp(m), None)
        if pose is None:
            raise ValueError(f"tracking stats at {_stamp(m)} ns without a pose on {R.POSE_TOPIC}")
        return PoseEstimate(_stamp(m), m.frame_index, M.pose_matrix(pose.pose), m.iterations,
                            R.optional_value(m.loss), m.converged, np.array([m.exposure_gain, m.exposure_offset]))


class Keyframe(EventSpec):
    event, topic, schema = KeyframeDecision, R.KEYFRAME_TOPIC, "gslog_msgs/msg/KeyframeDecision"
    definition = """\
# Whether a frame became a keyframe, with the numbers that decided it.
std_msgs/Header header
uint32 frame_index
bool is_keyframe
int32 keyframe_id          # -1 when not a keyframe
float64[<=1] covisibility  # S(current, last keyframe); empty for the first frame
float64[<=1] distance      # camera-centre distance to the last keyframe (m); empty for the first frame
string reason              # first, covisibility, distance, covisibility+distance, or empty
"""

    def write(self, e: KeyframeDecision, ctx: Context) -> dict:
        return {"header": _header(e.stamp_ns), "frame_index": e.frame_index, "is_keyframe": bool(e.is_keyframe),
                "keyframe_id": e.keyframe_id, "covisibility": R.optional(e.covisibility),
                "distance": R.optional(e.distance), "reason": e.reason}

    def read(self, m, ctx: Context) -> KeyframeDecision:
        return KeyframeDecision(_stamp(m), m.frame_index, m.is_keyframe, m.keyframe_id,
                                R.optional_value(m.covisibility), R.optional_value(m.distance), m.reason)


ID_LISTS = ("removed_ids", "activated_ids", "deactivated_ids")


def _id_lists(e: MapDelta, version: str) -> dict:
    """A delta's id lists as its message holds them: id steps (format 6), plain int64 before."""
    if version == "6":
        return {name[:-1] + "_steps": id_steps(getattr(e, name)) for name in ID_LISTS}
    return {name: getattr(e, name) for name in ID_LISTS}


def _id_lists_of(m) -> dict:
    if hasattr(m, "removed_id_steps"):
        return {name: ids_of(getattr(m, name[:-1] + "_steps")) for name in ID_LISTS}
    return {name: np.asarray(getattr(m, name), np.int64) for name in ID_LISTS}


class Delta(EventSpec):
    event, topic, schema = MapDelta, R.MAP_DELTA_TOPIC, "gslog_msgs/msg/MapDelta"
    definition = """\
# A change of the back-end map. Apply in sequence order: drop the removed ids, overwrite the rows of
# updated (all fields; decoded against the map before this delta), append added (added_rows when
# the map is on grids, added otherwise), then set active for the activated / deactivated ids. Ids are
# sorted, written as id steps: uint64 byte planes of the first id, then each id minus the previous one.
std_msgs/Header header   # stamp: the sensor time of the keyframe that caused it
uint32 frame_index
int32 keyframe_id
uint32 sequence          # 0, 1, 2, ... over the run
bool synced              # the front-end tracks against this map from now on
string reason            # init, keyframe, loop, refine, iteration
SplatArray added         # plain, when the map is published at full precision (grid_bits empty)
SplatRows added_rows     # coded in grid quanta, when it is on grids
uint8[] removed_id_steps
SplatUpdate updated
uint8[] activated_id_steps
uint8[] deactivated_id_steps
int32[] correction_keyframes  # a loop correction: the keyframes it moved (their splats move with them)
float64[] correction     # 16 per keyframe: row-major 4x4 map motion T_after * T_before^-1
uint8[] grid_bits        # published map's grids b: means (2^-b m), quats, scales (b significant bits), colors, opacities, d_c; empty: exact
uint32 n_splats          # after the delta
uint32 n_active
uint32 iterations        # mapping iterations since the previous delta
float64[<=1] loss        # mean mapping loss over them; empty when there were none
"""
    deps = (("gslog_msgs/SplatArray", R.SPLAT_ARRAY_DEFINITION), ("gslog_msgs/SplatRows", R.SPLAT_ROWS_DEFINITION),
            ("gslog_msgs/SplatUpdate", R.SPLAT_UPDATE_DEFINITION), *R.HEADER_DEPS)

    def write(self, e: MapDelta, ctx: Context) -> dict:
        """Its updated rows coded against the context's map (which moves on to the map after it), its
        added rows in grid quanta when the map is on grids."""
        coded = ctx.coder.code_added
        update, correction = ctx.coder.encode(e)
        added = {"added": splat_array(SplatArrays.empty() if coded else e.added),  # (older schemas: no added_rows)
                 "added_rows": encode_added(e.added if coded else SplatArrays.empty(), ctx.coder.grids or {},
                                            ctx.coder.version)}
        return {
            "header": _header(e.stamp_ns), "frame_index": e.frame_index, "keyframe_id": e.keyframe_id,
            "sequence": e.sequence, "synced": bool(e.synced), "reason": e.reason,
            **added, **_id_lists(e, ctx.coder.version), "updated": update, **correction,
            "n_splats": e.n_splats, "n_active": e.n_active, "iterations": e.iterations, "loss": R.optional(e.loss)}

    def read(self, m, ctx: Context) -> MapDelta:
        """Added rows of versions 5 and 6 are decoded from their quanta; updated rows of versions 2 to 6
        against the context's map (every delta before this one, in order; the message's own fields say
        which version coded them); version 1 rows are plain."""
        plain = hasattr(m.updated, "ids")  # version 1: a SplatArray
        coded = hasattr(m, "added_rows") and len(m.added_rows.id_steps) > 0  # versions 5 and 6, on grids
        version = "6" if hasattr(m.updated, "rows") else "5"
        d = MapDelta(
            stamp_ns=_stamp(m), frame_index=m.frame_index, keyframe_id=m.keyframe_id,
            sequence=m.sequence, synced=m.synced, reason=m.reason,
            added=decode_added(m.added_rows, grids_from(m), version) if coded else splats_of(m.added),
            **_id_lists_of(m), updated=splats_of(m.updated) if plain else SplatArrays.empty(), n_splats=m.n_splats,
            n_active=m.n_active, iterations=m.iterations, loss=R.optional_value(m.loss))
        if plain:
            ctx.coder.state = apply_map_delta(ctx.coder.state, d)
            return d
        return ctx.coder.decode(d, m.updated, correction_from(m), grids_from(m))


class Snapshot(EventSpec):
    event, topic, schema = MapSnapshot, R.MAP_SNAPSHOT_TOPIC, "gslog_msgs/msg/MapSnapshot"
    definition = """\
# The whole back-end map right after the delta with this sequence number.
std_msgs/Header header
uint32 sequence
SplatArray splats
"""
    deps = (("gslog_msgs/SplatArray", R.SPLAT_ARRAY_DEFINITION), *R.HEADER_DEPS)

    def write(self, e: MapSnapshot, ctx: Context) -> dict:
        return {"header": _header(e.stamp_ns), "sequence": e.sequence, "splats": splat_array(e.splats)}

    def companions(self, e: MapSnapshot) -> list[tuple[str, dict]]:
        return [(R.MAP_POINTS_TOPIC, M.point_cloud(e.stamp_ns, R.MAP_FRAME, e.splats.means, e.splats.colors))]

    def read(self, m, ctx: Context) -> MapSnapshot:
        return MapSnapshot(_stamp(m), m.sequence, splats_of(m.splats))


class Candidate(EventSpec):
    event, topic, schema = LoopCandidate, R.LOOP_CANDIDATE_TOPIC, "gslog_msgs/msg/LoopCandidate"
    definition = """\
# A loop closure the back-end examined, with its scores and verdict.
std_msgs/Header header
uint32 frame_index
int32 keyframe_id             # the current keyframe
int32 candidate_keyframe_id
string trigger                # retrieval or revisit
float64[<=1] similarity       # retrieval score; empty for revisit
int32 inliers                 # RANSAC inliers; -1 if not reached
float64[<=1] overlap          # O_lc; empty if not reached
float64[<=1] tracking_error   # e_t after refinement (m); empty if not reached
bool accepted
string reason
geometry_msgs/Pose[<=1] relative_pose  # pose of the current camera in the candidate's; empty if none
"""
    deps = (*R.HEADER_DEPS, *R.POSE_DEPS)

    def write(self, e: LoopCandidate, ctx: Context) -> dict:
        rel = np.asarray(e.relative_pose, dtype=np.float64)
        return {"header": _header(e.stamp_ns), "frame_index": e.frame_index, "keyframe_id": e.keyframe_id,
                "candidate_keyframe_id": e.candidate_keyframe_id, "trigger": e.trigger,
                "similarity": R.optional(e.similarity), "inliers": e.inliers, "overlap": R.optional(e.overlap),
                "tracking_error": R.optional(e.tracking_error), "accepted": bool(e.accepted), "reason": e.reason,
                "relative_pose": [R.pose(rel)] if np.all(np.isfinite(rel)) else []}

    def read(self, m, ctx: Context) -> LoopCandidate:
        rel = M.pose_matrix(m.relative_pose[0]) if m.relative_pose else np.full((4, 4), np.nan)
        return LoopCandidate(_stamp(m), m.frame_index, m.keyframe_id, m.candidate_keyframe_id, m.trigger,
                             R.optional_value(m.similarity), m.inliers, R.optional_value(m.overlap),
                             R.optional_value(m.tracking_error), m.accepted, m.reason, rel)


class Edge(EventSpec):
    event, topic, schema = LoopEdge, R.LOOP_EDGE_TOPIC, "gslog_msgs/msg/LoopEdge"
    definition = """\
# An accepted loop constraint added to the pose graph.
std_msgs/Header header
int32 from_keyframe
int32 to_keyframe
geometry_msgs/Pose relative_pose   # pose of to_keyframe in from_keyframe's camera frame
float64[36] information            # row-major 6x6, GTSAM order (rotation, translation)
"""
    deps = (*R.HEADER_DEPS, *R.POSE_DEPS)

    def write(self, e: LoopEdge, ctx: Context) -> dict:
        return {"header": _header(e.stamp_ns), "from_keyframe": e.from_keyframe, "to_keyframe": e.to_keyframe,
                "relative_pose": R.pose(e.relative_pose),
                "information": np.asarray(e.information, np.float64).reshape(-1)}

    def read(self, m, ctx: Context) -> LoopEdge:
        return LoopEdge(_stamp(m), m.from_keyframe, m.to_keyframe, M.pose_matrix(m.relative_pose),
                        np.asarray(m.information, np.float64).reshape(6, 6))


class PoseGraph(EventSpec):
    event, topic, schema = PoseGraphResult, R.POSE_GRAPH_TOPIC, "gslog_msgs/msg/PoseGraphResult"
    definition = """\
# One pose-graph optimisation and the keyframe poses (camera-to-map) it corrected.
std_msgs/Header header
float64 error_before
float64 error_after
uint32 iterations
int32[] keyframe_ids
geometry_msgs/Pose[] poses_before
geometry_msgs/Pose[] poses_after
bool applied             # the loop was kept: keyframes, map and front-end took poses_after
"""
    deps = (*R.HEADER_DEPS, *R.POSE_DEPS)

    def write(self, e: PoseGraphResult, ctx: Context) -> dict:
        """Also hands an applied correction to the context's map coder, for the delta that applies it."""
        ctx.coder.pose_graph(e)
        return {"header": _header(e.stamp_ns), "error_before": float(e.error_before),
                "error_after": float(e.error_after), "iterations": e.iterations, "keyframe_ids": e.keyframe_ids,
                "poses_before": [R.pose(T) for T in e.poses_before], "poses_after": [R.pose(T) for T in e.poses_after],
                "applied": bool(e.applied)}

    def read(self, m, ctx: Context) -> PoseGraphResult:
        def stack(poses):
            return np.array([M.pose_matrix(p) for p in poses]).reshape(-1, 4, 4)

        return PoseGraphResult(_stamp(m), m.error_before, m.error_after, m.iterations,
                               m.keyframe_ids.astype(np.int64), stack(m.poses_before), stack(m.poses_after), m.applied)


class Dropped(EventSpec):
    event, topic, schema = DroppedFrame, R.DROPPED_FRAME_TOPIC, "gslog_msgs/msg/DroppedFrame"
    definition = """\
# Realtime mode: a frame skipped because tracking lagged behind the sensor clock.
std_msgs/Header header
uint32 frame_index
"""

    def write(self, e: DroppedFrame, ctx: Context) -> dict:
        return {"header": _header(e.stamp_ns), "frame_index": e.frame_index}

    def read(self, m, ctx: Context) -> DroppedFrame:
        return DroppedFrame(_stamp(m), m.frame_index)


class Timings(EventSpec):
    event, topic, schema = Timing, R.TIMING_TOPIC, "gslog_msgs/msg/Timing"
    definition = """\
# Wall-clock cost of one stage for one frame (the only wall-clock values in a run).
std_msgs/Header header
uint32 frame_index
string stage             # tracking, mapping, loop, recording
float64 wall_ms
"""

    def write(self, e: Timing, ctx: Context) -> dict:
        return {"header": _header(e.stamp_ns), "frame_index": e.frame_index, "stage": e.stage,
                "wall_ms": float(e.wall_ms)}

    def read(self, m, ctx: Context) -> Timing:
        return Timing(_stamp(m), m.frame_index, m.stage, m.wall_ms)


SPECS: tuple[EventSpec, ...] = (Tracking(), Keyframe(), Delta(), Snapshot(), Candidate(), Edge(), PoseGraph(),
                                Dropped(), Timings())
BY_EVENT: dict[type, EventSpec] = {s.event: s for s in SPECS}
BY_TOPIC: dict[str, EventSpec] = {s.topic: s for s in SPECS}

# every message type of a run file and its full definition (rosbag2 layout), and each topic's type
SCHEMAS: dict[str, str] = {s.schema: M.msgdef(s.definition, *s.deps) for s in SPECS}
SCHEMAS.update({name: M.SCHEMAS[name] for name in (M.POSE_STAMPED, M.TF_MESSAGE, M.POINT_CLOUD2)})
TOPIC_SCHEMAS: dict[str, str] = {s.topic: s.schema for s in SPECS}
TOPIC_SCHEMAS.update({R.POSE_TOPIC: M.POSE_STAMPED, R.TF_TOPIC: M.TF_MESSAGE, R.MAP_POINTS_TOPIC: M.POINT_CLOUD2,
                      R.GROUND_TRUTH_TOPIC: M.POSE_STAMPED, R.CORRECTED_TRAJECTORY_TOPIC: M.POSE_STAMPED,
                      R.TF_STATIC_TOPIC: M.TF_MESSAGE})


def encode(schema_name: str, msg: dict, text: str | None = None) -> bytes:
    """CDR bytes of ``msg`` (every field given); ``text``: the definition (default: this format's, :data:`SCHEMAS`)."""
    return cdr.encode(schema_name, msg, SCHEMAS[schema_name] if text is None else text)


def decode(schema_name: str, data: bytes, text: str | None = None):
    """The message in ``data`` (attributes per field, primitive arrays as numpy arrays)."""
    return cdr.decode(schema_name, data, SCHEMAS[schema_name] if text is None else text)


_SEP = M.msgdef("", ("x", "")).splitlines()[1] + "\n"  # between a definition and each dependency's


def map_delta_v5_schema() -> str:
    """gslog_msgs/MapDelta as format version 5 defined it (its SplatUpdate: ids, a mask per field, four
    bits a step), for writing version-5 files to compare with (tests, benchmarks/run_size.py;
    ``Context(grids, version="5")``)."""
    text = SCHEMAS[Delta.schema].replace(R.SPLAT_UPDATE_DEFINITION.rstrip("\n"), R.SPLAT_UPDATE_V5_DEFINITION.rstrip("\n"))
    for name in ID_LISTS:
        text = text.replace(f"uint8[] {name[:-1]}_steps\n", f"int64[] {name}\n")
    return text


def map_delta_v4_schema() -> str:
    """gslog_msgs/MapDelta as format version 4 defined it (added rows plain only), for writing version-4
    files to compare with (tests, benchmarks/run_size.py; ``Context(grids, version="4")``)."""
    main, *deps = map_delta_v5_schema().split(_SEP)
    main = "\n".join(line for line in main.splitlines() if not line.startswith("SplatRows added_rows")) + "\n"
    return main + "".join(_SEP + d for d in deps if not d.startswith("MSG: gslog_msgs/SplatRows"))


def map_delta_v1_schema() -> str:
    """gslog_msgs/MapDelta as format version 1 defined it (updated rows as a plain SplatArray, no
    correction), for writing version-1 files to compare with (tests, benchmarks/run_size.py)."""
    sep = _SEP
    main, *deps = map_delta_v4_schema().split(sep)
    main = main.replace("SplatUpdate updated", "SplatArray updated")
    main = "\n".join(line for line in main.splitlines()
                     if not line.startswith(("int32[] correction", "float64[] correction", "uint8[] grid_bits")))
    return main + "\n" + "".join(sep + d for d in deps if not d.startswith("MSG: gslog_msgs/SplatUpdate"))


def map_delta_v3_schema() -> str:
    """gslog_msgs/MapDelta as format version 3 defined it (its SplatUpdate: every row of every
    field), for writing version-3 files to compare with (tests, benchmarks/run_size.py; their
    updated rows from ``Context(grids, version="3")``)."""
    return map_delta_v4_schema().replace(R.SPLAT_UPDATE_V5_DEFINITION.rstrip("\n"), R.SPLAT_UPDATE_V3_DEFINITION.rstrip("\n"))


def map_delta_v1_message(message: dict, updated) -> dict:
    """A format-2 MapDelta message dict as version 1 wrote it, with ``updated`` (gslog_msgs/SplatArray) rows."""
    return {**{k: v for k, v in message.items() if not k.startswith(("correction", "grid_bits"))}, "updated": updated}
