"""TUM RGB-D benchmark folders (rgb.txt, depth.txt, groundtruth.txt, rgb/, depth/) as a Source.

- Pairs: colour and depth are associated exactly as TUM's ``associate.py``: every (rgb, depth)
  stamp pair closer than ``max_dt`` seconds is a candidate; candidates are taken greedily in order
  of increasing time difference (ties by rgb then depth stamp), each stamp used at most once; the
  pairs are then sorted by rgb stamp. A frame's stamp is its colour stamp.
- Ground truth: interpolated at the colour stamp (linear in translation, slerp in rotation)
  between the two ground-truth samples around it, when they are at most ``GT_MAX_GAP_S`` apart;
  frames outside the ground truth, or in a gap, have none. A row with a NaN/inf value or a zero
  quaternion is rejected (InputError naming the line): it would turn into NaN ground truth that
  passes a diff gate unseen. (Replica and ScanNet, whose files mark invalid poses with -inf, drop
  them and count them in ``invalid_poses``; ``gslog record`` says how many frames have no pose.)
- Camera: fr1 / fr2 / fr3 intrinsics and distortion (TUM's published calibration) chosen from the
  ``freiburgN`` in the folder name, or ``camera=`` a name ("fr1", "fr2", "fr3", "ros"), a
  gslog.source_types.Calibration, or values (fx, fy, cx, cy[, k1, k2, p1, p2, k3]) for the image size. Depth: uint16 PNG, metres = raw / depth_factor (5000).
"""
from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import click
import numpy as np

from converters.images import read_color, read_depth_png
from converters.registry import SourceFormat, SourceOptions, flag
from gslog.errors import InputError
from gslog.metrics import tum_associate
from gslog.source_types import Calibration, SourceFrame, SourceInfo
from gslog.trajectory import quat_xyzw_to_matrix, seconds_to_ns
from slam.types import Intrinsics

DEPTH_FACTOR = 5000.0
GT_MAX_GAP_S = 0.05
CAMERAS = {
    "fr1": Calibration(Intrinsics(517.306408, 516.469215, 318.643040, 255.313989, 640, 480),
                       "plumb_bob", (0.262383, -0.953104, -0.005358, 0.002628, 1.163314)),
    "fr2": Calibration(Intrinsics(520.908620, 521.007327, 325.141442, 249.701764, 640, 480),
                       "plumb_bob", (0.231222, -0.784899, -0.003257, -0.000105, 0.917205)),
    "fr3": Calibration(Intrinsics(535.4, 539.2, 320.1, 247.6, 640, 480)),
    "ros": Calibration(Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)),
}


def read_file_list(path: Path) -> dict[str, list[str]]:
    """``stamp -> fields`` of a TUM list file, as associate.py reads it (commas/tabs = spaces, # = comment).

    Keys stay the stamp strings as written, so names and nanosecond stamps are exact.
    """
    if not path.is_file():
        raise InputError(path, "missing (not a TUM RGB-D folder?)")
    out = {}
    for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        fields = line.replace(",", " ").replace("\t", " ").split()
        if not fields or fields[0].startswith("#") or len(fields) < 2:
            continue
        try:
            float(fields[0])
        except ValueError:
            raise InputError(path, f"line {n}: stamp {fields[0]!r} is not a number") from None
        out[fields[0]] = fields[1:]
    return out


def associate(first: list[str], second: list[str], max_dt: float = 0.02) -> list[tuple[str, str]]:
    """TUM associate.py's greedy one-to-one matching of two stamp lists (strings); sorted by ``first``."""
    i, j = tum_associate(np.array([float(x) for x in first]), np.array([float(x) for x in second]), max_dt)
    return [(first[a], second[b]) for a, b in zip(i.tolist(), j.tolist())]


def _slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    if np.dot(q0, q1) < 0:
        q1 = -q1
    d = float(np.clip(np.dot(q0, q1), -1.0, 1.0))
    if d > 0.9995:
        q = q0 + s * (q1 - q0)
    else:
        th = np.arccos(d)
        q = (np.sin((1 - s) * th) * q0 + np.sin(s * th) * q1) / np.sin(th)
    return q / np.linalg.norm(q)


def _pose(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = quat_xyzw_to_matrix(q)
    T[:3, 3] = t
    return T


def _line_of(path: Path, stamp: str) -> int:
    """The line number of the row of a TUM list file whose stamp field is ``stamp``."""
    for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        fields = line.replace(",", " ").replace("\t", " ").split()
        if fields and fields[0] == stamp:
            return n
    return 0


class GroundTruth:
    """TUM groundtruth.txt (stamp tx ty tz qx qy qz qw), interpolated at query stamps."""

    def __init__(self, path: Path):
        rows = read_file_list(path)
        keys = sorted(rows, key=float)
        try:
            self.stamps = np.array([float(k) for k in keys])
            vals = np.array([[float(x) for x in rows[k][:7]] for k in keys])
        except ValueError:
            raise InputError(path, "ground-truth rows must be: stamp tx ty tz qx qy qz qw") from None
        if vals.ndim != 2 or vals.shape[1] != 7:
            raise InputError(path, "ground-truth rows must be: stamp tx ty tz qx qy qz qw")
        bad = ~np.all(np.isfinite(vals), axis=1) | ~np.isfinite(self.stamps) | (np.linalg.norm(vals[:, 3:], axis=1) == 0)
        if bad.any():  # rejected, not dropped: a NaN pose would pass a diff gate unseen
            key = keys[int(np.argmax(bad))]
            raise InputError(path, f"line {_line_of(path, key)}: non-finite value or zero quaternion in ground truth")
        self.t, self.q = vals[:, :3], vals[:, 3:]

    def at(self, stamp: float) -> np.ndarray | None:
        i = int(np.searchsorted(self.stamps, stamp, side="right"))
        if i == 0 or i == len(self.stamps):
            return _pose(self.t[i - 1], self.q[i - 1]) if i and stamp == self.stamps[i - 1] else None
        t0, t1 = self.stamps[i - 1], self.stamps[i]
        if t1 - t0 > GT_MAX_GAP_S:
            return None
        s = (stamp - t0) / (t1 - t0)
        return _pose(self.t[i - 1] + s * (self.t[i] - self.t[i - 1]), _slerp(self.q[i - 1], self.q[i], s))


def _camera(folder: Path, camera, size: tuple[int, int]) -> tuple[Calibration, str]:
    """(calibration, how it was chosen) from a Calibration, a name, (fx, fy, cx, cy[, 5 distortion]) or None."""
    if isinstance(camera, Calibration):
        return camera, "given"
    if isinstance(camera, (tuple, list)):
        if len(camera) not in (4, 9):
            raise InputError(folder, "camera values must be fx, fy, cx, cy[, k1, k2, p1, p2, k3]")
        fx, fy, cx, cy = (float(v) for v in camera[:4])
        dist = tuple(float(v) for v in camera[4:]) or (0.0,) * 5
        return Calibration(Intrinsics(fx, fy, cx, cy, size[0], size[1]), "plumb_bob", dist), "given"
    if camera is None:
        m = re.search(r"freiburg([123])", folder.resolve().name)
        if m is None:
            raise InputError(folder, "cannot tell fr1/fr2/fr3 from the folder name; pass a camera (--camera)")
        camera = f"fr{m.group(1)}"
    if camera not in CAMERAS:
        raise InputError(folder, f"unknown TUM camera {camera!r} (one of {', '.join(CAMERAS)})")
    return CAMERAS[camera], camera


class TumSource:
    """gslog.source_types.Source over a TUM RGB-D sequence folder; see the module docstring."""

    def __init__(self, folder, max_dt: float = 0.02, camera=None, depth_factor: float = DEPTH_FACTOR):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise InputError(self.folder, "no such folder")
        rgb = read_file_list(self.folder / "rgb.txt")
        depth = read_file_list(self.folder / "depth.txt")
        self.pairs = [(a, rgb[a][0], b, depth[b][0]) for a, b in associate(list(rgb), list(depth), max_dt)]
        if not self.pairs:
            raise InputError(self.folder, f"no rgb/depth pairs within {max_dt} s")
        for _, rp, _, dp in self.pairs:
            for p in (self.folder / rp, self.folder / dp):
                if not p.is_file():
                    raise InputError(p, "missing image listed in rgb.txt/depth.txt")
        gt_path = self.folder / "groundtruth.txt"
        self.ground_truth = GroundTruth(gt_path) if gt_path.is_file() else None
        first = read_color(self.folder / self.pairs[0][1])
        calibration, cam_name = _camera(self.folder, camera, (first.shape[1], first.shape[0]))
        k = calibration.intrinsics
        if first.shape[:2] != (k.height, k.width):
            raise InputError(self.folder / self.pairs[0][1],
                             f"image is {first.shape[1]}x{first.shape[0]}, camera {cam_name} is {k.width}x{k.height}")
        h = hashlib.sha256()
        for name in ("rgb.txt", "depth.txt", "groundtruth.txt"):
            if (self.folder / name).is_file():
                h.update((self.folder / name).read_bytes())
        for _, rp, _, dp in self.pairs:
            h.update(f"{rp}:{(self.folder / rp).stat().st_size};{dp}:{(self.folder / dp).stat().st_size}".encode())
        self.depth_factor = depth_factor
        self.info = SourceInfo(
            source_format="tum",
            sequence=self.folder.resolve().name,
            calibration=calibration,
            depth_scale=1.0 / depth_factor,
            input_hash=f"sha256:{h.hexdigest()}",
            frame_count=len(self.pairs),
            extra={"camera": cam_name, "max_dt": str(max_dt), "depth_factor": str(depth_factor),
                   "ground_truth": "interpolated" if self.ground_truth else "none"},
        )

    def frames(self) -> Iterator[SourceFrame]:
        for rgb_stamp, rp, _, dp in self.pairs:
            color = read_color(self.folder / rp)
            depth = read_depth_png(self.folder / dp)
            if depth.shape != color.shape[:2]:
                raise InputError(self.folder / dp, f"depth is {depth.shape[1]}x{depth.shape[0]}, colour {color.shape[1]}x{color.shape[0]}")
            gt = self.ground_truth.at(float(rgb_stamp)) if self.ground_truth else None
            yield SourceFrame(seconds_to_ns(rgb_stamp), color, depth, gt)


def is_tum_folder(folder: str | Path) -> bool:
    return (Path(folder) / "rgb.txt").is_file() and (Path(folder) / "depth.txt").is_file()


def _intrinsics_values(ctx, param, text: str | None) -> tuple[float, ...] | None:
    """--intrinsics "fx,fy,cx,cy[,k1,k2,p1,p2,k3]" -> the values, or None."""
    if text is None:
        return None
    try:
        values = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise click.BadParameter("numbers separated by commas", param_hint="--intrinsics") from None
    if len(values) not in (4, 9):
        raise click.BadParameter("fx,fy,cx,cy or fx,fy,cx,cy,k1,k2,p1,p2,k3", param_hint="--intrinsics")
    return values


@dataclass(frozen=True)
class TumOptions(SourceOptions):
    """``camera``: None (from the folder name), a name, a Calibration or values; ``intrinsics`` wins over it."""

    max_dt: float = flag(0.02, "--max-dt", "TUM: rgb-depth association window (s, 0.02)",
                         type=click.FloatRange(min=0, min_open=True))
    camera: str | Calibration | tuple[float, ...] | None = flag(
        None, "--camera", "TUM: camera calibration (default from the folder name)",
        type=click.Choice(["fr1", "fr2", "fr3", "ros"]))
    intrinsics: tuple[float, ...] | None = flag(
        None, "--intrinsics", "TUM: calibration 'fx,fy,cx,cy[,k1,k2,p1,p2,k3]' (size from the images)",
        callback=_intrinsics_values)
    depth_factor: float = flag(DEPTH_FACTOR, "--depth-factor", "TUM: raw depth units per metre (5000)",
                               type=click.FloatRange(min=0, min_open=True))


FORMATS = (SourceFormat(
    "tum", "TUM RGB-D", "folder", is_tum_folder,
    lambda folder, o: TumSource(folder, o.max_dt, o.intrinsics if o.intrinsics is not None else o.camera,
                                o.depth_factor),
    TumOptions),)
