"""Small ScanNet inputs written byte for byte in the real on-disk formats, for the converter tests.

The .sens writer follows ScanNet's sensorData.h (writeHeaderToFile / RGBDFrame::saveToFile) field by
field with explicit little-endian struct formats, independent of converters/scannet.py.
"""
from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

INTRINSIC_DEPTH = np.array([[28.9, 0, 15.5, 0], [0, 29.1, 11.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]], np.float32)
INTRINSIC_COLOR = np.array([[58.2, 0, 31.7, 0], [0, 58.0, 23.6, 0], [0, 0, 1, 0], [0, 0, 0, 1]], np.float32)


@dataclass
class Scene:
    """What the test files hold: per-frame RGB images, uint16 mm depth, c2w poses, timestamps (µs)."""

    colors: list[np.ndarray]
    depths: list[np.ndarray]
    poses: list[np.ndarray]
    timestamps_us: list[int]
    invalid: list[int] = field(default_factory=list)


def make_scene(n=4, depth_size=(32, 24), color_size=(64, 48), invalid=(1,), timestamps=False, seed=0) -> Scene:
    """A textured, smoothly varying scene; frames listed in ``invalid`` get ScanNet's all -inf pose."""
    rng = np.random.default_rng(seed)
    (dw, dh), (cw, ch) = depth_size, color_size
    yy, xx = np.mgrid[0:ch, 0:cw]
    colors, depths, poses = [], [], []
    for i in range(n):
        base = np.stack([(xx * 4 + 20 * i) % 256, (yy * 5 + 7 * i) % 256, ((xx + yy) * 3) % 256], -1)
        colors.append(np.clip(base + rng.integers(0, 8, base.shape), 0, 255).astype(np.uint8))
        d = (800 + 40 * i + rng.integers(0, 3000, (dh, dw))).astype(np.uint16)
        d[0, :3] = 0  # invalid depth pixels survive as 0
        depths.append(d)
        pose = np.eye(4, dtype=np.float32)
        pose[:3, 3] = [0.1 * i, -0.05 * i, 0.02 * i]
        c, s = np.cos(0.1 * i), np.sin(0.1 * i)
        pose[:2, :2] = [[c, -s], [s, c]]
        if i in invalid:
            pose[:] = -np.inf
        poses.append(pose)
    stamps = [1_000_000 + 33_333 * i for i in range(n)] if timestamps else [0] * n
    return Scene(colors, depths, poses, stamps, list(invalid))


def jpeg_bytes(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return buf.tobytes()


def write_sens(path: Path, scene: Scene, *, depth_shift=1000.0, version=4, sensor="StructureSensor",
               corrupt_depth_frame: int | None = None) -> Path:
    """A version-4 .sens: jpeg colour (type 2), zlib_ushort depth (type 1), then zero IMU frames.

    ``corrupt_depth_frame``: that frame's depth bytes are replaced by non-zlib bytes of the same length.
    """
    ch, cw = scene.colors[0].shape[:2]
    dh, dw = scene.depths[0].shape
    out = bytearray()
    out += struct.pack("<I", version)
    out += struct.pack("<Q", len(sensor)) + sensor.encode()
    extrinsic = np.eye(4, dtype=np.float32)
    for m in (INTRINSIC_COLOR, extrinsic, INTRINSIC_DEPTH, extrinsic):
        out += struct.pack("<16f", *m.astype(np.float32).ravel())
    out += struct.pack("<ii", 2, 1)
    out += struct.pack("<IIII", cw, ch, dw, dh)
    out += struct.pack("<f", depth_shift)
    out += struct.pack("<Q", len(scene.colors))
    for i, (color, depth, pose, t) in enumerate(zip(scene.colors, scene.depths, scene.poses, scene.timestamps_us)):
        c = jpeg_bytes(color)
        d = zlib.compress(depth.astype("<u2").tobytes())
        if i == corrupt_depth_frame:
            d = b"\xff" * len(d)
        out += struct.pack("<16f", *pose.astype(np.float32).ravel())
        out += struct.pack("<QQQQ", t, t, len(c), len(d))
        out += c + d
    out += struct.pack("<Q", 0)  # number of IMU frames
    path.write_bytes(bytes(out))
    return path


def write_exported(folder: Path, scene: Scene, numbers=None) -> Path:
    """The layout SensorData.py's export_* functions write (poses and intrinsics with fmt '%f')."""
    numbers = list(range(len(scene.colors))) if numbers is None else numbers
    for sub in ("color", "depth", "pose", "intrinsic"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    for n, color, depth, pose in zip(numbers, scene.colors, scene.depths, scene.poses):
        (folder / "color" / f"{n}.jpg").write_bytes(jpeg_bytes(color))
        assert cv2.imwrite(str(folder / "depth" / f"{n}.png"), depth)
        np.savetxt(folder / "pose" / f"{n}.txt", pose, fmt="%f")
    np.savetxt(folder / "intrinsic" / "intrinsic_depth.txt", INTRINSIC_DEPTH, fmt="%f")
    np.savetxt(folder / "intrinsic" / "intrinsic_color.txt", INTRINSIC_COLOR, fmt="%f")
    np.savetxt(folder / "intrinsic" / "extrinsic_depth.txt", np.eye(4), fmt="%f")
    np.savetxt(folder / "intrinsic" / "extrinsic_color.txt", np.eye(4), fmt="%f")
    return folder
