"""The run file format's vocabulary: topics, frame ids, metadata records, the message definitions
that several events share (header, pose, splat arrays) and the value conventions below.

A run .mcap (written by ``gslog run``) holds what the SLAM did, one topic per kind of event
(docs/format.md, "Run files"); each event's message type and its mapping are in
:mod:`gslog.run_events`. Poses use the standard geometry_msgs/msg/PoseStamped; everything else
uses gslog's own messages. Splat arrays are typed arrays (``float32[] means`` with N·3 values,
row-major), so any ROS 2 tool can read them without gslog.

Values that do not exist for an event (the tracking loss of the first frame, the covisibility of
the first keyframe decision, loop scores of a stage not reached, the relative pose of a rejected
candidate) are empty ``[<=1]`` sequences, never NaN: a NaN in a run file is always a bug.
"""
from __future__ import annotations

import numpy as np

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
# 6: which rows and fields a delta updates as bits grouped by what the map coder knows of each row,
# a row's three or four steps in one byte, an added splat's second extent against its first; 5: added
# rows on grids coded in quanta (gslog_msgs/SplatRows); 4: updated rows only where they differ from their prediction, steps four bits each; 3: the map
# published on grids, updated rows in grid quanta; 2: updated map rows coded against their
# prediction (gslog.map_codec); 1: plain rows
FORMAT_VERSION = "6"
READABLE_VERSIONS = ("1", "2", "3", "4", "5", "6")
RUN_METADATA = "gslog.run"  # provenance: session hash, versions, platform, seed
CONFIG_METADATA = "gslog.config"  # the fully resolved config, dotted keys -> JSON values
SUMMARY_METADATA = "gslog.run_summary"  # written at the end (or on Ctrl-C)
RESOURCES_METADATA = "gslog.run_resources"  # wall time, fps, peak memory: the only wall-clock record

# --- shared message definitions (ros2msg); each event's own type is in gslog.run_events ------
SPLAT_ARRAY = "gslog_msgs/msg/SplatArray"
SPLAT_UPDATE = "gslog_msgs/msg/SplatUpdate"

_TIME = "int32 sec\nuint32 nanosec\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_POSE = "Point position\nQuaternion orientation\n"
_POINT = "float64 x\nfloat64 y\nfloat64 z\n"
_QUATERNION = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
HEADER_DEPS = (("std_msgs/Header", _HEADER), ("builtin_interfaces/Time", _TIME))
POSE_DEPS = (("geometry_msgs/Pose", _POSE), ("geometry_msgs/Point", _POINT),
             ("geometry_msgs/Quaternion", _QUATERNION))

SPLAT_ARRAY_DEFINITION = """\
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

SPLAT_ROWS_DEFINITION = """\
# N splats a map delta adds (formats 5 and 6, the map on grids: MapDelta.grid_bits), sorted by id, coded in
# grid quanta (gslog.map_codec.encode_added): each float's q = its value in whole quanta (absolute
# grids: value * 2^bits rounded; scales: the float's bits shifted down to the last of its significant
# bits, the leading bit counted). means and d_c carry each row's q minus the previous row's (the first
# row's minus 0), the other floats q itself; t_c and t_l each row's value minus the previous row's. All
# zigzag-coded (0, -1, 1, ... -> 0, 1, 2, ...) int64, row-major, as byte planes (every value's first
# byte, then every second byte, ...). A _fix field holds the bits of the values XOR those of their q's
# value (empty: all on the grid). Any field is empty when all its values are zero.
uint8[] id_steps         # N uint64 as byte planes: the first row's id, then each id minus the previous one
uint8[] means            # N*3 (quanta: 2^-means_bits m)
uint8[] means_fix
uint8[] quats            # N*4 (quanta: 2^-quats_bits)
uint8[] quats_fix
uint8[] scales           # N*2 (quanta: the last of scales_bits significant bits; format 6: the second q minus the first)
uint8[] scales_fix
uint8[] colors           # N*3 (quanta: 2^-colors_bits)
uint8[] colors_fix
uint8[] opacities        # N (quanta: 2^-opacities_bits)
uint8[] opacities_fix
uint8[] d_c              # N (quanta: 2^-d_c_bits m)
uint8[] d_c_fix
bool[] active            # N, plain
uint8[] t_c              # N
uint8[] t_l              # N
"""

# the last fields of gslog_msgs/SplatUpdate in formats 4 to 6
_ESCAPES_AND_FIXES = """\
uint8[] escapes          # the zigzag steps written as 15 above, in field order, as uint64 byte planes
uint8[] means_fix        # float32 XOR byte planes of the changed rows' values; empty when exact
uint8[] quats_fix
uint8[] scales_fix
uint8[] colors_fix
uint8[] opacities_fix
uint8[] d_c_fix
"""

SPLAT_UPDATE_DEFINITION = """\
# Rows of the map overwritten by a delta, coded against the values they are predicted to have
# (gslog.map_codec, format 6): their values before the delta, moved by the delta's correction when it
# has one (and back onto the delta's grids). `rows` says which rows of the map (before the delta, in
# id order) are updated and, for each of those N rows, which fields differ from the prediction (in
# their bits); only those carry anything: a float field on a grid (MapDelta.grid_bits) whole grid
# quanta from the prediction, and its _fix field the bits of the new values XOR those of prediction +
# steps (without grids: no steps, the _fix field XOR the prediction's bits); an integer field the
# difference (mod 2^64); a bool field is the prediction negated. The bits of `rows` are grouped by
# what the reader knows of each row from the deltas before (gslog.map_codec.MapCoder): a stable sort
# of the rows by a key, per part. A float's step is written negated when the value's trend is down:
# the sign of its last move in the run (none before any; NaN is no move). Steps are zigzag-coded
# (0, -1, 1, ... -> 0, 1, 2, ...), row-major; four-bit fields hold two to a byte (the first in the
# high four bits, a last odd one padded with 0), 15 meaning the step is the next one in escapes. Any
# field is empty when all its values are zero.
# rows: bits, most significant first. First one per map row (set: updated), the rows sorted by
# ((last + 1) * 2 + active) * 8 + age; then per field, in the order means quats scales colors
# opacities active t_c d_c t_l, one per updated row (set: differs from its prediction), the rows
# sorted by ((before << j) + chain) * 8 + age. last: the fields (bit j: field j) the row's last update
# changed, -1 if none since it was added; age: deltas since the one that last updated or added it, at
# most 7; before: bit j of last (2 when last is -1); chain: the row's bits of the fields before field j.
uint8[] rows             # empty when no row is updated
uint8[] means            # a byte per changed row: its 3 steps' zigzag values z, each capped at 5, as z0 + 6 z1 + 36 z2 (quanta: 2^-means_bits m)
uint8[] means_more       # z - 5 of the capped ones, row-major, four bits each
uint8[] quats            # a byte per changed row: 4 steps, each capped at 3, as z0 + 4 z1 + 16 z2 + 64 z3 (quanta: 2^-quats_bits)
uint8[] quats_more       # z - 3 of the capped ones, four bits each
uint8[] scales           # 2 steps per changed row, four bits each (quanta: the last of scales_bits significant bits, the leading bit counted)
uint8[] colors           # a byte per changed row: 3 steps, each capped at 5, as z0 + 6 z1 + 36 z2 (quanta: 2^-colors_bits)
uint8[] colors_more      # z - 5 of the capped ones, four bits each
uint8[] opacities        # 1 step per changed row, four bits each (quanta: 2^-opacities_bits)
uint8[] t_c              # 1 each, int64, four bits each
uint8[] d_c              # 1 each, four bits each (quanta: 2^-d_c_bits m)
uint8[] t_l              # 1 each, int64, four bits each
""" + _ESCAPES_AND_FIXES

# gslog_msgs/SplatUpdate of format versions 4 and 5 (still read; gslog.run_events.map_delta_v5_schema)
SPLAT_UPDATE_V5_DEFINITION = """\
# N rows of the map overwritten by a delta, coded against the values they are predicted to have
# (gslog.map_codec): their values before the delta, moved by the delta's correction when it has
# one (and back onto the delta's grids). Per field, only the rows whose value differs from the
# prediction (in its bits) carry anything, and `changed` marks them. Such a row's value is the
# prediction plus its steps: for a float field on a grid (MapDelta.grid_bits) whole grid quanta, and
# its _fix field the bits of the new values XOR those of prediction + steps (without grids: no steps,
# the _fix field XOR the prediction's bits); for an integer field the difference (mod 2^64); a bool
# field is the prediction negated. A float's step is written negated when the value's trend is down:
# the sign of its last move in the run (new minus old value in the last delta that moved it; none
# before any, and NaN is no move). Steps are zigzag-coded (0, -1, 1, ... -> 0, 1, 2, ...), row-major,
# two to a byte (the first in the high four bits, a last odd one padded with 0), 15 meaning the step
# is the next one in escapes. Any field is empty when all its values are zero.
uint8[] id_steps         # N uint64 as byte planes: the first row's id, then each id minus the previous one (sorted)
uint8[] changed          # a mask per field, in the order means quats scales colors opacities active t_c d_c t_l: N bits in ceil(N/8) bytes (most significant bit first), set for a row that differs from its prediction
uint8[] means            # steps of the changed rows, 3 each (quanta: 2^-means_bits m)
uint8[] quats            # 4 each (quanta: 2^-quats_bits)
uint8[] scales           # 2 each (quanta: the last of scales_bits significant bits, the leading bit counted)
uint8[] colors           # 3 each (quanta: 2^-colors_bits)
uint8[] opacities        # 1 each (quanta: 2^-opacities_bits)
uint8[] t_c              # 1 each, int64
uint8[] d_c              # 1 each (quanta: 2^-d_c_bits m)
uint8[] t_l              # 1 each, int64
""" + _ESCAPES_AND_FIXES

# gslog_msgs/SplatUpdate of format version 3 (still read; gslog.run_events.map_delta_v3_schema)
SPLAT_UPDATE_V3_DEFINITION = """\
# N rows of the map overwritten by a delta, coded against the values they are predicted to have
# (gslog.map_codec): their values before the delta, moved by the delta's correction when it has
# one (and back onto the delta's grids). Without grids (MapDelta.grid_bits empty) each field holds
# the bits of the new values XOR bits of the predicted ones (row-major, as in SplatArray), as byte
# planes (every value's first byte, then every second byte, ...). With grids, the float fields marked
# "quanta" hold instead the whole number of grid quanta k from prediction to new value, zigzag-coded
# (0, -1, 1, ... -> 0, 1, 2, ...) as int64 byte planes, and their _fix field the bits of the new
# values XOR those of prediction + k quanta. Any field is empty when all its values are zero.
uint8[] id_steps         # N uint64 as byte planes: the first row's id, then each id minus the previous one (sorted)
uint8[] means            # N*3 float32 (quanta: 2^-means_bits m)
uint8[] quats            # N*4 float32 (quanta: 2^-quats_bits)
uint8[] scales           # N*2 float32 (in halves of the last of scales_bits significant bits)
uint8[] colors           # N*3 float32 (quanta: 2^-colors_bits)
uint8[] opacities        # N float32 (quanta: 2^-opacities_bits)
uint8[] active           # N bool
uint8[] t_c              # N int64
uint8[] d_c              # N float32 (quanta: 2^-d_c_bits m)
uint8[] t_l              # N int64
uint8[] means_fix        # with grids: N*3 float32 XOR planes; empty when exact
uint8[] quats_fix
uint8[] scales_fix
uint8[] colors_fix
uint8[] opacities_fix
uint8[] d_c_fix
"""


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
