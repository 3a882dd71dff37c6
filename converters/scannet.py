"""ScanNet sources: the raw ``.sens`` file (version 4) and the exported color/depth/pose/intrinsic layout.

Both yield frames in the depth camera's geometry: colour is resized to the depth resolution and the
calibration is ``intrinsic_depth`` (ScanNet gives no distortion), so colour and depth share one camera,
as the SLAM expects. Depth stays the raw uint16 (``depth_scale = 1 / depth_shift``; 0.001 for ScanNet's
millimetres). Poses with a non-finite entry (ScanNet writes -inf where tracking failed) are never copied
into ground truth: the frame is kept with ``gt_pose=None``, and ``SourceInfo.extra["invalid_poses"]``
holds their count and ``extra["invalid_pose_frames"]`` their frame numbers (e.g. ``"3,10-12"``).

Timestamps: a ``.sens`` file's own timestamps (microseconds) are used when every frame has one and they
increase — depth stamps first, else colour stamps; otherwise, and always for an exported folder (which has
none), frame number N gets N / fps seconds (30 fps by default). ``extra["timestamps"]`` says which.
"""
from __future__ import annotations

import hashlib
import re
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Iterator

import numpy as np

from gslog.source_types import Calibration, SourceFrame, SourceInfo
from converters.images import read_depth_png
from converters.registry import SourceFormat
from gslog.errors import InputError
from gslog.hashing import file_sha256, update_with_file
from slam.types import Intrinsics

SENS_VERSION = 4
DEFAULT_FPS = 30.0
COLOR_CODECS = {0: "raw", 1: "png", 2: "jpeg"}
DEPTH_CODECS = {0: "raw_ushort", 1: "zlib_ushort"}

# Little-endian, as sensorData.h writes it on x86: version, then the sensor name's uint64 length.
_HEADER_AFTER_NAME = struct.Struct("<16f16f16f16fiiIIIIfQ")
_FRAME_HEADER = struct.Struct("<16fQQQQ")


def _frame_ranges(indices: list[int]) -> str:
    """Frame numbers as compact ranges: [3, 10, 11, 12] -> "3,10-12"."""
    parts: list[str] = []
    start = prev = None
    for i in indices:
        if prev is not None and i == prev + 1:
            prev = i
            continue
        if start is not None:
            parts.append(str(start) if start == prev else f"{start}-{prev}")
        start = prev = i
    if start is not None:
        parts.append(str(start) if start == prev else f"{start}-{prev}")
    return ",".join(parts)


def _valid_pose(c2w: np.ndarray) -> np.ndarray | None:
    """The camera-to-world pose as float64, or None when ScanNet marked it invalid (-inf / NaN)."""
    return c2w.astype(np.float64) if np.all(np.isfinite(c2w)) else None


def _depth_calibration(k: np.ndarray, width: int, height: int) -> Calibration:
    return Calibration(
        Intrinsics(fx=float(k[0, 0]), fy=float(k[1, 1]), cx=float(k[0, 2]), cy=float(k[1, 2]),
                   width=int(width), height=int(height))
    )


def _to_depth_size(rgb: np.ndarray, width: int, height: int) -> np.ndarray:
    """Colour resized to the depth resolution (area averaging); unchanged when the sizes already match."""
    import cv2

    if rgb.shape[1] == width and rgb.shape[0] == height:
        return rgb
    return cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)


def _decode_image(data: bytes, path, what: str) -> np.ndarray:
    """JPEG/PNG bytes -> HxWx3 uint8 RGB."""
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if img is None:
        raise InputError(path, f"{what} cannot be decoded (corrupt or empty image)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _report(timestamps: str, invalid: list[int], color_size: tuple[int, int], depth_size: tuple[int, int]):
    extra = {
        "timestamps": timestamps,
        "invalid_poses": str(len(invalid)),
        "invalid_pose_frames": _frame_ranges(invalid),
    }
    if color_size != depth_size:
        extra["color_resized_from"] = f"{color_size[0]}x{color_size[1]}"
    return extra


# --- raw .sens ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class _SensFrame:
    """Where one frame's bytes lie in the file, and its per-frame header."""

    camera_to_world: np.ndarray
    timestamp_color: int
    timestamp_depth: int
    color_offset: int
    color_size: int
    depth_size: int


class SensSource:
    """A ScanNet ``.sens`` file, indexed (and checked for truncation) when opened, decoded frame by frame."""

    def __init__(self, path: str | Path, fps: float = DEFAULT_FPS):
        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(self.path, "no such file")
        file_size = self.path.stat().st_size
        with open(self.path, "rb") as f:
            self._read_header(f, file_size)
            self._frames = self._index_frames(f, file_size)

        invalid = [i for i, fr in enumerate(self._frames) if _valid_pose(fr.camera_to_world) is None]
        self._stamps_ns, timestamps = self._choose_stamps(fps)
        self.info = SourceInfo(
            source_format="scannet-sens",
            sequence=self.path.stem,
            calibration=_depth_calibration(self.intrinsic_depth, self.depth_width, self.depth_height),
            depth_scale=1.0 / self.depth_shift,
            input_hash=file_sha256(self.path),
            frame_count=len(self._frames),
            extra={
                "sensor": self.sensor_name,
                **_report(timestamps, invalid, (self.color_width, self.color_height),
                         (self.depth_width, self.depth_height)),
            },
        )

    def _read(self, f: BinaryIO, n: int, what: str) -> bytes:
        data = f.read(n)
        if len(data) != n:
            raise InputError(self.path, f"truncated .sens file: it ends inside the {what}")
        return data

    def _read_header(self, f: BinaryIO, file_size: int) -> None:
        (version,) = struct.unpack("<I", self._read(f, 4, "header"))
        if version != SENS_VERSION:
            raise InputError(self.path, f"not a ScanNet .sens version {SENS_VERSION} file (version field is {version})")
        (name_len,) = struct.unpack("<Q", self._read(f, 8, "header"))
        if name_len > file_size:
            raise InputError(self.path, f"corrupt .sens header (sensor name length {name_len})")
        self.sensor_name = self._read(f, name_len, "header").decode("utf-8", "replace")
        fields = _HEADER_AFTER_NAME.unpack(self._read(f, _HEADER_AFTER_NAME.size, "header"))
        mats = np.array(fields[:64], dtype=np.float32).reshape(4, 4, 4)
        self.intrinsic_color, self.extrinsic_color, self.intrinsic_depth, self.extrinsic_depth = mats
        color_type, depth_type = fields[64], fields[65]
        self.color_width, self.color_height, self.depth_width, self.depth_height = fields[66:70]
        self.depth_shift, self.num_frames = float(fields[70]), int(fields[71])
        if color_type not in COLOR_CODECS:
            raise InputError(self.path, f"unsupported colour compression type {color_type} (supported: raw, png, jpeg)")
        if depth_type not in DEPTH_CODECS:
            raise InputError(self.path, f"unsupported depth compression type {depth_type} (supported: raw_ushort, zlib_ushort)")
        self.color_codec, self.depth_codec = COLOR_CODECS[color_type], DEPTH_CODECS[depth_type]
        if min(self.color_width, self.color_height, self.depth_width, self.depth_height) == 0:
            raise InputError(self.path, "corrupt .sens header (an image size is zero)")
        if not (np.isfinite(self.depth_shift) and self.depth_shift > 0):
            raise InputError(self.path, f"corrupt .sens header (depth shift {self.depth_shift})")

    def _index_frames(self, f: BinaryIO, file_size: int) -> list[_SensFrame]:
        frames = []
        pos = f.tell()
        if self.num_frames * _FRAME_HEADER.size > file_size - pos:
            raise InputError(self.path, f"truncated or corrupt .sens file: the header announces {self.num_frames} "
                                        f"frames but only {file_size} bytes are there")
        for i in range(self.num_frames):
            what = f"header of frame {i} of {self.num_frames}"
            if pos + _FRAME_HEADER.size > file_size:
                raise InputError(self.path, f"truncated .sens file: it ends inside the {what}")
            f.seek(pos)
            fields = _FRAME_HEADER.unpack(f.read(_FRAME_HEADER.size))
            color_size, depth_size = fields[18], fields[19]
            color_offset = pos + _FRAME_HEADER.size
            pos = color_offset + color_size + depth_size
            if pos > file_size:
                raise InputError(self.path, f"truncated .sens file: frame {i} of {self.num_frames} needs "
                                            f"{pos - file_size} more bytes than the file holds")
            frames.append(_SensFrame(np.array(fields[:16], dtype=np.float32).reshape(4, 4),
                                     fields[16], fields[17], color_offset, color_size, depth_size))
        return frames

    def _choose_stamps(self, fps: float) -> tuple[list[int], str]:
        for name in ("timestamp_depth", "timestamp_color"):
            us = [getattr(fr, name) for fr in self._frames]
            if us and all(t > 0 for t in us) and all(b > a for a, b in zip(us, us[1:])):
                return [t * 1000 for t in us], f".sens {name} (microseconds)"
        return [round(i * 1e9 / fps) for i in range(len(self._frames))], f"frame index at {fps:g} fps"

    def _color(self, data: bytes, i: int) -> np.ndarray:
        what = f"colour image of frame {i}"
        if self.color_codec == "raw":
            if len(data) != self.color_width * self.color_height * 3:
                raise InputError(self.path, f"{what} has {len(data)} bytes, expected {self.color_width}x{self.color_height}x3")
            rgb = np.frombuffer(data, np.uint8).reshape(self.color_height, self.color_width, 3)
        else:
            rgb = _decode_image(data, self.path, what)
        if rgb.shape[:2] != (self.color_height, self.color_width):
            raise InputError(self.path, f"{what} is {rgb.shape[1]}x{rgb.shape[0]}, the header says "
                                        f"{self.color_width}x{self.color_height}")
        return _to_depth_size(rgb, self.depth_width, self.depth_height)

    def _depth(self, data: bytes, i: int) -> np.ndarray:
        if self.depth_codec == "zlib_ushort":
            try:
                data = zlib.decompress(data)
            except zlib.error as e:
                raise InputError(self.path, f"depth image of frame {i} cannot be decompressed ({e})") from None
        expected = self.depth_width * self.depth_height * 2
        if len(data) != expected:
            raise InputError(self.path, f"depth image of frame {i} has {len(data)} bytes, expected {expected} "
                                        f"({self.depth_width}x{self.depth_height} uint16)")
        return np.frombuffer(data, "<u2").reshape(self.depth_height, self.depth_width).astype(np.uint16)

    def frames(self) -> Iterator[SourceFrame]:
        with open(self.path, "rb") as f:
            for i, fr in enumerate(self._frames):
                f.seek(fr.color_offset)
                color = self._read(f, fr.color_size, f"colour image of frame {i}")
                depth = self._read(f, fr.depth_size, f"depth image of frame {i}")
                yield SourceFrame(stamp_ns=self._stamps_ns[i], color=self._color(color, i),
                                  depth=self._depth(depth, i), gt_pose=_valid_pose(fr.camera_to_world))


# --- exported folder ---------------------------------------------------------------------------


def _load_matrix(path: Path) -> np.ndarray:
    """A whitespace-separated 4x4 matrix file, as SensorData.py exports poses and intrinsics."""
    try:
        m = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as e:
        raise InputError(path, f"not a 4x4 matrix text file ({e})") from None
    if m.shape != (4, 4):
        raise InputError(path, f"expected a 4x4 matrix, found shape {m.shape}")
    return m


class ExportedSource:
    """A folder written by ScanNet's SensorData.py export: ``color/N.jpg``, ``depth/N.png``, ``pose/N.txt``,
    ``intrinsic/intrinsic_depth.txt``; frame N is stamped N / fps seconds."""

    def __init__(self, folder: str | Path, fps: float = DEFAULT_FPS):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise InputError(self.folder, "no such folder")
        missing = [p for p in ("color", "depth", "pose", "intrinsic/intrinsic_depth.txt")
                   if not (self.folder / p).exists()]
        if missing:
            raise InputError(self.folder, f"not an exported ScanNet folder: missing {', '.join(missing)}")
        self.intrinsic_depth = _load_matrix(self.folder / "intrinsic" / "intrinsic_depth.txt")
        numbers = sorted(int(p.stem) for p in (self.folder / "depth").glob("*.png") if re.fullmatch(r"\d+", p.stem))
        if not numbers:
            raise InputError(self.folder / "depth", "no depth images named N.png")
        self._files = [self._frame_files(n) for n in numbers]
        self._numbers = numbers
        self._fps = fps
        self._poses = [_valid_pose(_load_matrix(pose)) for _, _, pose in self._files]

        first_depth = read_depth_png(self._files[0][1])
        first_color = self._read_color(self._files[0][0])
        self.depth_size = (first_depth.shape[1], first_depth.shape[0])
        self.color_size = (first_color.shape[1], first_color.shape[0])
        invalid = [n for n, pose in zip(numbers, self._poses) if pose is None]
        self.info = SourceInfo(
            source_format="scannet-exported",
            sequence=self.folder.name,
            calibration=_depth_calibration(self.intrinsic_depth, *self.depth_size),
            depth_scale=0.001,
            input_hash=self._hash(),
            frame_count=len(numbers),
            extra=_report(f"frame index at {fps:g} fps", invalid, self.color_size, self.depth_size),
        )

    def _frame_files(self, n: int) -> tuple[Path, Path, Path]:
        depth = self.folder / "depth" / f"{n}.png"
        color = next((p for p in (self.folder / "color" / f"{n}.jpg", self.folder / "color" / f"{n}.png")
                      if p.is_file()), None)
        if color is None:
            raise InputError(self.folder / "color" / f"{n}.jpg", f"missing (depth/{n}.png has no colour image)")
        pose = self.folder / "pose" / f"{n}.txt"
        if not pose.is_file():
            raise InputError(pose, f"missing (depth/{n}.png has no pose)")
        return color, depth, pose

    def _hash(self) -> str:
        """sha256 over every input file, each preceded by its path relative to the folder."""
        digest = hashlib.sha256()
        intrinsics = sorted(p for p in (self.folder / "intrinsic").glob("*.txt"))
        for p in intrinsics + [p for files in self._files for p in files]:
            digest.update(p.relative_to(self.folder).as_posix().encode() + b"\0")
            update_with_file(digest, p)
        return "sha256:" + digest.hexdigest()

    @staticmethod
    def _read_color(path: Path) -> np.ndarray:
        return _decode_image(path.read_bytes(), path, "colour image")

    def frames(self) -> Iterator[SourceFrame]:
        for n, (color_path, depth_path, _), pose in zip(self._numbers, self._files, self._poses):
            depth = read_depth_png(depth_path)
            if (depth.shape[1], depth.shape[0]) != self.depth_size:
                raise InputError(depth_path, f"depth is {depth.shape[1]}x{depth.shape[0]}, the first frame's is "
                                             f"{self.depth_size[0]}x{self.depth_size[1]}")
            color = self._read_color(color_path)
            if (color.shape[1], color.shape[0]) != self.color_size:
                raise InputError(color_path, f"colour is {color.shape[1]}x{color.shape[0]}, the first frame's is "
                                             f"{self.color_size[0]}x{self.color_size[1]}")
            yield SourceFrame(stamp_ns=round(n * 1e9 / self._fps), color=_to_depth_size(color, *self.depth_size),
                              depth=depth, gt_pose=pose)


def is_exported_folder(folder: str | Path) -> bool:
    return all((Path(folder) / d).is_dir() for d in ("color", "depth", "pose", "intrinsic"))


FORMATS = (
    SourceFormat("scannet-sens", ".sens", "file", lambda s: Path(s).suffix.lower() == ".sens",
                 lambda path, _: SensSource(path)),
    SourceFormat("scannet", "exported ScanNet", "folder", is_exported_folder, lambda folder, _: ExportedSource(folder)),
)
