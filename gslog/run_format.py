"""The run file format: topics, metadata records and the gslog_msgs ROS 2 message definitions.

A run .mcap (written by ``gslog run``) holds what the SLAM did, one topic per kind of event
(docs/format.md, "Run files"). Poses use the standard geometry_msgs/msg/PoseStamped; everything
else uses gslog's own messages below. Splat arrays are typed arrays (``float32[] means`` with N·3
values, row-major), so any ROS 2 tool can read them without gslog.

Values that do not exist for an event (the tracking loss of the first frame, the covisibility of
the first keyframe decision, loop scores of a stage not reached, the relative pose of a rejected
candidate) are empty ``[<=1]`` sequences, never NaN: a NaN in a run file is always a bug.

:func:`encode` / :func:`decode` bind these definitions to the CDR codec (:mod:`gslog.cdr`).
"""
from __future__ import annotations

import numpy as np

from gslog import cdr
from gslog import messages as M

# --- topics ---------------------------------------------------------------------------------
POSE_TOPIC = "/slam/pose"  # geometry_msgs/msg/PoseStamped, camera-to-map, every tracked frame
CORRECTED_TRAJECTORY_TOPIC = "/slam/trajectory_corrected"  # PoseStamped: the final estimate, written at the end
TF_STATIC_TOPIC = "/tf_static"  # tf2_msgs/msg/TFMessage: map in world (the ATE's alignment), written at the end
TF_TOPIC = M.TF_TOPIC  # tf2_msgs/msg/TFMessage: the estimated camera in map, every tracked frame
MAP_POINTS_TOPIC = "/slam/map/points"  # sensor_msgs/msg/PointCloud2: splat centres with colour, with each snapshot
TRACKING_TOPIC = "/slam/tracking"
KEYFRAME_TOPIC = "/slam/keyframe"
MAP_DELTA_TOPIC = "/slam/map/delta"
MAP_SNAPSHOT_TOPIC = "/slam/map/snapshot"
LOOP_CANDIDATE_TOPIC = "/slam/loop/candidate"
LOOP_EDGE_TOPIC = "/slam/loop/edge"
POSE_GRAPH_TOPIC = "/slam/pose_graph"
DROPPED_FRAME_TOPIC = "/slam/dropped_frame"
TIMING_TOPIC = "/slam/timing"  # the only topic with wall-clock values
GROUND_TRUTH_TOPIC = M.GROUND_TRUTH_TOPIC  # copied from the session, for diff and view

# --- frame ids ------------------------------------------------------------------------------
MAP_FRAME = "map"  # the SLAM's own frame (its first camera): every estimate and the map are in it
CAMERA_FRAME = "slam_camera"  # the estimated camera (child of map in /tf)

# --- metadata records -----------------------------------------------------------------------
FORMAT_VERSION = "2"  # 2: updated map rows coded against their prediction (gslog.map_codec); 1: plain rows
READABLE_VERSIONS = ("1", "2")
RUN_METADATA = "gslog.run"  # provenance: session hash, versions, platform, seed
CONFIG_METADATA = "gslog.config"  # the fully resolved config, dotted keys -> JSON values
SUMMARY_METADATA = "gslog.run_summary"  # written at the end (or on Ctrl-C)
RESOURCES_METADATA = "gslog.run_resources"  # wall time, fps, peak memory: the only wall-clock record

# --- message definitions (ros2msg, rosbag2 layout) -------------------------------------------
TRACKING_STATS = "gslog_msgs/msg/TrackingStats"
KEYFRAME_DECISION = "gslog_msgs/msg/KeyframeDecision"
SPLAT_ARRAY = "gslog_msgs/msg/SplatArray"
SPLAT_UPDATE = "gslog_msgs/msg/SplatUpdate"
MAP_DELTA = "gslog_msgs/msg/MapDelta"
MAP_SNAPSHOT = "gslog_msgs/msg/MapSnapshot"
LOOP_CANDIDATE = "gslog_msgs/msg/LoopCandidate"
LOOP_EDGE = "gslog_msgs/msg/LoopEdge"
POSE_GRAPH_RESULT = "gslog_msgs/msg/PoseGraphResult"
DROPPED_FRAME = "gslog_msgs/msg/DroppedFrame"
TIMING = "gslog_msgs/msg/Timing"

_TIME = "int32 sec\nuint32 nanosec\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_POSE = "Point position\nQuaternion orientation\n"
_POINT = "float64 x\nfloat64 y\nfloat64 z\n"
_QUATERNION = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
_HEADER_DEPS = (("std_msgs/Header", _HEADER), ("builtin_interfaces/Time", _TIME))
_POSE_DEPS = (("geometry_msgs/Pose", _POSE), ("geometry_msgs/Point", _POINT),
              ("geometry_msgs/Quaternion", _QUATERNION))

_SPLAT_ARRAY = """\
# N splats, one row each, sorted by id. Parameters are activated values.
int64[] ids              # stable ids, assigned in creation order
float32[] means          # N*3: centre x y z, map frame (m)
float32[] quats          # N*4: rotation w x y z (unit); the third axis is the splat normal
float32[] scales         # N*2: extent along the two in-plane axes (m)
float32[] colors         # N*3: RGB in [0, 1]
float32[] opacities      # N: in (0, 1)
bool[] active            # N: in the active map M_A
int64[] t_c              # N: closest observing keyframe id (the anchor in map correction)
float32[] d_c            # N: distance to that keyframe's camera centre (m)
int64[] t_l              # N: last observing keyframe id
"""

_SPLAT_UPDATE = """\
# N rows of the map overwritten by a delta, coded against the values they are predicted to have
# (gslog.map_codec): their values before the delta, moved by the delta's correction when it has
# one. Each field: bits of the new values XOR bits of the predicted ones (row-major, as in
# SplatArray), as byte planes (every value's first byte, then every second byte, ...); empty when
# no row's value changed.
int64[] id_steps         # N: the first row's id, then each id minus the previous one (rows sorted by id)
uint8[] means            # N*3 float32
uint8[] quats            # N*4 float32
uint8[] scales           # N*2 float32
uint8[] colors           # N*3 float32
uint8[] opacities        # N float32
uint8[] active           # N bool
uint8[] t_c              # N int64
uint8[] d_c              # N float32
uint8[] t_l              # N int64
"""

_DEFS: dict[str, tuple[str, tuple[tuple[str, str], ...]]] = {
    TRACKING_STATS: ("""\
# How tracking of one frame went (its pose is on /slam/pose at the same stamp).
std_msgs/Header header   # stamp: the frame's sensor time
uint32 frame_index
uint32 iterations
float64[<=1] loss        # final tracking loss; empty for the first frame (not tracked)
bool converged           # |tau| fell below the threshold before the iteration limit
float64 exposure_gain    # a: colour ~ exp(a) * render + b
float64 exposure_offset  # b
""", _HEADER_DEPS),
    KEYFRAME_DECISION: ("""\
# Whether a frame became a keyframe, with the numbers that decided it.
std_msgs/Header header
uint32 frame_index
bool is_keyframe
int32 keyframe_id          # -1 when not a keyframe
float64[<=1] covisibility  # S(current, last keyframe); empty for the first frame
float64[<=1] distance      # camera-centre distance to the last keyframe (m); empty for the first frame
string reason              # first, covisibility, distance, covisibility+distance, or empty
""", _HEADER_DEPS),
    SPLAT_ARRAY: (_SPLAT_ARRAY, ()),
    SPLAT_UPDATE: (_SPLAT_UPDATE, ()),
    MAP_DELTA: ("""\
# A change of the back-end map. Apply in sequence order: drop removed_ids, overwrite the rows of
# updated (all fields; decoded against the map before this delta), append added, then set active
# for activated_ids / deactivated_ids.
std_msgs/Header header   # stamp: the sensor time of the keyframe that caused it
uint32 frame_index
int32 keyframe_id
uint32 sequence          # 0, 1, 2, ... over the run
bool synced              # the front-end tracks against this map from now on
string reason            # init, keyframe, loop, refine, iteration
SplatArray added
int64[] removed_ids
SplatUpdate updated
int64[] activated_ids
int64[] deactivated_ids
int32[] correction_keyframes  # a loop correction: the keyframes it moved (their splats move with them)
float64[] correction     # 16 per keyframe: row-major 4x4 map motion T_after * T_before^-1
uint32 n_splats          # after the delta
uint32 n_active
uint32 iterations        # mapping iterations since the previous delta
float64[<=1] loss        # mean mapping loss over them; empty when there were none
""", (("gslog_msgs/SplatArray", _SPLAT_ARRAY), ("gslog_msgs/SplatUpdate", _SPLAT_UPDATE), *_HEADER_DEPS)),
    MAP_SNAPSHOT: ("""\
# The whole back-end map right after the delta with this sequence number.
std_msgs/Header header
uint32 sequence
SplatArray splats
""", (("gslog_msgs/SplatArray", _SPLAT_ARRAY), *_HEADER_DEPS)),
    LOOP_CANDIDATE: ("""\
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
""", (*_HEADER_DEPS, *_POSE_DEPS)),
    LOOP_EDGE: ("""\
# An accepted loop constraint added to the pose graph.
std_msgs/Header header
int32 from_keyframe
int32 to_keyframe
geometry_msgs/Pose relative_pose   # pose of to_keyframe in from_keyframe's camera frame
float64[36] information            # row-major 6x6, GTSAM order (rotation, translation)
""", (*_HEADER_DEPS, *_POSE_DEPS)),
    POSE_GRAPH_RESULT: ("""\
# One pose-graph optimisation and the keyframe poses (camera-to-map) it corrected.
std_msgs/Header header
float64 error_before
float64 error_after
uint32 iterations
int32[] keyframe_ids
geometry_msgs/Pose[] poses_before
geometry_msgs/Pose[] poses_after
bool applied             # the loop was kept: keyframes, map and front-end took poses_after
""", (*_HEADER_DEPS, *_POSE_DEPS)),
    DROPPED_FRAME: ("""\
# Realtime mode: a frame skipped because tracking lagged behind the sensor clock.
std_msgs/Header header
uint32 frame_index
""", _HEADER_DEPS),
    TIMING: ("""\
# Wall-clock cost of one stage for one frame (the only wall-clock values in a run).
std_msgs/Header header
uint32 frame_index
string stage             # tracking, mapping, loop, recording
float64 wall_ms
""", _HEADER_DEPS),
}

SCHEMAS: dict[str, str] = {name: M.msgdef(main, *deps) for name, (main, deps) in _DEFS.items()}
SCHEMAS[M.POSE_STAMPED] = M.SCHEMAS[M.POSE_STAMPED]
SCHEMAS[M.TF_MESSAGE] = M.SCHEMAS[M.TF_MESSAGE]
SCHEMAS[M.POINT_CLOUD2] = M.SCHEMAS[M.POINT_CLOUD2]



def map_delta_v1_schema() -> str:
    """gslog_msgs/MapDelta as format version 1 defined it (updated rows as a plain SplatArray, no
    correction), for writing version-1 files to compare with (tests, benchmarks/run_size.py)."""
    sep = M.msgdef("", ("x", "")).splitlines()[1] + "\n"
    main, *deps = SCHEMAS[MAP_DELTA].split(sep)
    main = main.replace("SplatUpdate updated", "SplatArray updated")
    main = "\n".join(line for line in main.splitlines() if not line.startswith(("int32[] correction", "float64[] correction")))
    return main + "\n" + "".join(sep + d for d in deps if not d.startswith("MSG: gslog_msgs/SplatUpdate"))


def map_delta_v1_message(message: dict, updated) -> dict:
    """A format-2 MapDelta message dict as version 1 wrote it, with ``updated`` (gslog_msgs/SplatArray) rows."""
    return {**{k: v for k, v in message.items() if not k.startswith("correction")}, "updated": updated}


TOPIC_SCHEMAS: dict[str, str] = {
    POSE_TOPIC: M.POSE_STAMPED,
    TRACKING_TOPIC: TRACKING_STATS,
    KEYFRAME_TOPIC: KEYFRAME_DECISION,
    MAP_DELTA_TOPIC: MAP_DELTA,
    MAP_SNAPSHOT_TOPIC: MAP_SNAPSHOT,
    LOOP_CANDIDATE_TOPIC: LOOP_CANDIDATE,
    LOOP_EDGE_TOPIC: LOOP_EDGE,
    POSE_GRAPH_TOPIC: POSE_GRAPH_RESULT,
    DROPPED_FRAME_TOPIC: DROPPED_FRAME,
    TIMING_TOPIC: TIMING,
    GROUND_TRUTH_TOPIC: M.POSE_STAMPED,
    CORRECTED_TRAJECTORY_TOPIC: M.POSE_STAMPED,
    TF_STATIC_TOPIC: M.TF_MESSAGE,
    TF_TOPIC: M.TF_MESSAGE,
    MAP_POINTS_TOPIC: M.POINT_CLOUD2,
}


# --- optional values ------------------------------------------------------------------------
def optional(value: float) -> list[float]:
    """A float that may not exist (NaN in slam.events) as a ``[<=1]`` sequence."""
    return [] if value is None or np.isnan(value) else [float(value)]


def optional_value(seq) -> float:
    """The inverse of :func:`optional`: NaN for an empty sequence."""
    return float(seq[0]) if len(seq) else float("nan")


def pose(T: np.ndarray) -> dict:
    """geometry_msgs/Pose of a 4x4 rigid transform."""
    return M.pose_stamped(0, "", T)["pose"]


# --- CDR ------------------------------------------------------------------------------------
def encode(schema_name: str, msg: dict, text: str | None = None) -> bytes:
    """CDR bytes of ``msg`` (every field given) by :mod:`gslog.cdr`; ``text``: the definition
    (default: the run format's own, :data:`SCHEMAS`)."""
    return cdr.encode(schema_name, msg, SCHEMAS[schema_name] if text is None else text)


def decode(schema_name: str, data: bytes, text: str | None = None):
    """The message in ``data`` (attributes per field, primitive arrays as numpy arrays)."""
    return cdr.decode(schema_name, data, SCHEMAS[schema_name] if text is None else text)
