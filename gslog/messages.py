"""The standard ROS 2 messages gslog writes (ros2msg text), the topic names, and dict builders.

Sessions use well-known ROS 2 schemas so Rerun, Foxglove and ROS 2 tools open them without gslog.
Definitions are in the rosbag2 layout: the top-level type, then each dependency after a line of
``=`` and ``MSG: pkg/Type``. Builders return plain dicts that ``gslog.mcap_io.McapWriter.write``
encodes to CDR. Topic names follow the RealSense ROS 2 driver (``realsense2_camera``).
"""
from __future__ import annotations

import numpy as np

from gslog.source_types import Calibration
from gslog.trajectory import matrix_to_quat_xyzw, quat_xyzw_to_matrix
from slam.types import Intrinsics

# --- topics ---------------------------------------------------------------------------------
COLOR_TOPIC = "/camera/color/image_raw"
COLOR_COMPRESSED_TOPIC = "/camera/color/image_raw/compressed"
COLOR_INFO_TOPIC = "/camera/color/camera_info"
DEPTH_TOPIC = "/camera/aligned_depth_to_color/image_raw"
DEPTH_INFO_TOPIC = "/camera/aligned_depth_to_color/camera_info"
GROUND_TRUTH_TOPIC = "/ground_truth/pose"
TF_TOPIC = "/tf"

# --- frame ids ------------------------------------------------------------------------------
WORLD_FRAME = "world"
COLOR_OPTICAL_FRAME = "camera_color_optical_frame"
GT_CAMERA_FRAME = "ground_truth_camera"

# --- message definitions (ros2msg) ----------------------------------------------------------
_SEP = "=" * 80

_TIME = "int32 sec\nuint32 nanosec\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_REGION = "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n"
_POINT = "float64 x\nfloat64 y\nfloat64 z\n"
_VECTOR3 = "float64 x\nfloat64 y\nfloat64 z\n"
_QUATERNION = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
_POSE = "Point position\nQuaternion orientation\n"
_TRANSFORM = "Vector3 translation\nQuaternion rotation\n"


def msgdef(main: str, *deps: tuple[str, str]) -> str:
    """A ros2msg schema text: the main definition followed by its dependencies (name, text)."""
    parts = [main.rstrip("\n")]
    for name, text in deps:
        parts.append(f"{_SEP}\nMSG: {name}\n{text.rstrip(chr(10))}")
    return "\n".join(parts) + "\n"


_HEADER_DEPS = (("std_msgs/Header", _HEADER), ("builtin_interfaces/Time", _TIME))

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
_POINT_FIELD = ("uint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\nuint8 INT32=5\nuint8 UINT32=6\n"
                "uint8 FLOAT32=7\nuint8 FLOAT64=8\nstring name\nuint32 offset\nuint8 datatype\nuint32 count\n")

SCHEMAS: dict[str, str] = {
    IMAGE: msgdef(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
        "uint8 is_bigendian\nuint32 step\nuint8[] data\n",
        *_HEADER_DEPS,
    ),
    COMPRESSED_IMAGE: msgdef("std_msgs/Header header\nstring format\nuint8[] data\n", *_HEADER_DEPS),
    CAMERA_INFO: msgdef(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\n"
        "float64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\n"
        "uint32 binning_y\nRegionOfInterest roi\n",
        *_HEADER_DEPS,
        ("sensor_msgs/RegionOfInterest", _REGION),
    ),
    POSE_STAMPED: msgdef(
        "std_msgs/Header header\nPose pose\n",
        *_HEADER_DEPS,
        ("geometry_msgs/Pose", _POSE),
        ("geometry_msgs/Point", _POINT),
        ("geometry_msgs/Quaternion", _QUATERNION),
    ),
    POINT_CLOUD2: msgdef(
        "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\nbool is_bigendian\n"
        "uint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n",
        *_HEADER_DEPS,
        ("sensor_msgs/PointField", _POINT_FIELD),
    ),
    TF_MESSAGE: msgdef(
        "geometry_msgs/TransformStamped[] transforms\n",
        (
            "geometry_msgs/TransformStamped",
            "std_msgs/Header header\nstring child_frame_id\nTransform transform\n",
        ),
        ("geometry_msgs/Transform", _TRANSFORM),
        ("geometry_msgs/Vector3", _VECTOR3),
        ("geometry_msgs/Quaternion", _QUATERNION),
        *_HEADER_DEPS,
    ),
}


# --- builders -------------------------------------------------------------------------------
def stamp(stamp_ns: int) -> dict:
    """builtin_interfaces/Time from integer nanoseconds."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return {"sec": sec, "nanosec": nanosec}


def stamp_ns(time_msg) -> int:
    """Integer nanoseconds from a decoded builtin_interfaces/Time."""
    return int(time_msg.sec) * 1_000_000_000 + int(time_msg.nanosec)


def header(stamp_ns_: int, frame_id: str) -> dict:
    return {"stamp": stamp(stamp_ns_), "frame_id": frame_id}


_IMAGE_ENCODINGS = {
    ("uint8", 3): "rgb8",
    ("uint8", 1): "mono8",
    ("uint16", 1): "16UC1",
    ("float32", 1): "32FC1",
}
_ENCODING_DTYPES = {"rgb8": (np.uint8, 3), "bgr8": (np.uint8, 3), "mono8": (np.uint8, 1),
                    "16UC1": (np.uint16, 1), "mono16": (np.uint16, 1), "32FC1": (np.float32, 1)}


def image(stamp_ns_: int, frame_id: str, array: np.ndarray) -> dict:
    """sensor_msgs/Image from HxWx3 uint8 (rgb8), HxW uint16 (16UC1) or HxW float32 (32FC1)."""
    a = np.ascontiguousarray(array)
    channels = 1 if a.ndim == 2 else a.shape[2]
    enc = _IMAGE_ENCODINGS.get((a.dtype.name, channels))
    if enc is None:
        raise ValueError(f"no sensor_msgs/Image encoding for {a.dtype} x{channels}")
    a = a.astype(a.dtype.newbyteorder("<"), copy=False)
    return {
        "header": header(stamp_ns_, frame_id),
        "height": a.shape[0],
        "width": a.shape[1],
        "encoding": enc,
        "is_bigendian": 0,
        "step": a.shape[1] * channels * a.dtype.itemsize,
        "data": a.tobytes(),
    }


def image_array(msg) -> np.ndarray:
    """The pixels of a decoded sensor_msgs/Image: HxWx3 for 3-channel encodings, else HxW."""
    if msg.encoding not in _ENCODING_DTYPES:
        raise ValueError(f"unsupported image encoding {msg.encoding!r}")
    dtype, channels = _ENCODING_DTYPES[msg.encoding]
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    rows = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(msg.height, msg.step)
    row_bytes = msg.width * channels * dt.itemsize
    a = np.ascontiguousarray(rows[:, :row_bytes]).view(dt)
    a = a.reshape(msg.height, msg.width, channels) if channels > 1 else a.reshape(msg.height, msg.width)
    a = a.astype(dt.newbyteorder("="))
    return a[..., ::-1].copy() if msg.encoding == "bgr8" else a


def compressed_image(stamp_ns_: int, frame_id: str, data: bytes, fmt: str) -> dict:
    """sensor_msgs/CompressedImage; ``fmt`` is "jpeg" or "png" (RGB colour)."""
    return {"header": header(stamp_ns_, frame_id), "format": fmt, "data": bytes(data)}


def camera_info(stamp_ns_: int, frame_id: str, calibration) -> dict:
    """sensor_msgs/CameraInfo from a gslog.source_types.Calibration (rectified P = K | 0)."""
    k = calibration.intrinsics
    return {
        "header": header(stamp_ns_, frame_id),
        "height": k.height,
        "width": k.width,
        "distortion_model": calibration.distortion_model,
        "d": [float(x) for x in calibration.distortion],
        "k": [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
        "r": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        "p": [k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        "binning_x": 0,
        "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
    }


def calibration_from_camera_info(msg):
    """gslog.source_types.Calibration from a decoded sensor_msgs/CameraInfo."""
    k = list(msg.k)
    intr = Intrinsics(fx=k[0], fy=k[4], cx=k[2], cy=k[5], width=int(msg.width), height=int(msg.height))
    return Calibration(intr, msg.distortion_model, tuple(float(x) for x in msg.d))


def pose_stamped(stamp_ns_: int, frame_id: str, T: np.ndarray) -> dict:
    """geometry_msgs/PoseStamped of a 4x4 rigid transform (the pose of the child in ``frame_id``)."""
    q = matrix_to_quat_xyzw(T[:3, :3])[0]
    t = T[:3, 3]
    return {
        "header": header(stamp_ns_, frame_id),
        "pose": {
            "position": {"x": float(t[0]), "y": float(t[1]), "z": float(t[2])},
            "orientation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
        },
    }


def pose_matrix(pose_msg) -> np.ndarray:
    """4x4 matrix of a decoded geometry_msgs/Pose."""
    p, o = pose_msg.position, pose_msg.orientation
    T = np.eye(4)
    T[:3, :3] = quat_xyzw_to_matrix([o.x, o.y, o.z, o.w])
    T[:3, 3] = [p.x, p.y, p.z]
    return T


def tf_message(stamp_ns_: int, parent: str, child: str, T: np.ndarray) -> dict:
    """tf2_msgs/TFMessage with one transform: ``child`` expressed in ``parent``."""
    q = matrix_to_quat_xyzw(T[:3, :3])[0]
    t = T[:3, 3]
    return {
        "transforms": [
            {
                "header": header(stamp_ns_, parent),
                "child_frame_id": child,
                "transform": {
                    "translation": {"x": float(t[0]), "y": float(t[1]), "z": float(t[2])},
                    "rotation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
                },
            }
        ]
    }


def point_cloud(stamp_ns_: int, frame_id: str, points: np.ndarray, colors: np.ndarray) -> dict:
    """sensor_msgs/PointCloud2 of (N,3) points with (N,3) RGB colours in [0, 1]: float32 ``x y z``
    and the colour packed as PCL's float32 ``rgb`` (0x00RRGGBB), which Foxglove, RViz and Rerun draw."""
    n = len(points)
    rgb = np.clip(np.rint(np.asarray(colors, np.float64) * 255), 0, 255).astype(np.uint32)
    v = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4")])
    v["x"], v["y"], v["z"] = np.asarray(points, np.float32).T
    v["rgb"] = (rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]
    fields = [{"name": name, "offset": 4 * i, "datatype": 7, "count": 1} for i, name in enumerate(("x", "y", "z", "rgb"))]
    return {"header": header(stamp_ns_, frame_id), "height": 1, "width": n, "fields": fields, "is_bigendian": False,
            "point_step": 16, "row_step": 16 * n, "data": np.frombuffer(v.tobytes(), np.uint8), "is_dense": True}
