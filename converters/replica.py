"""Replica sequences in the NICE-SLAM layout as a Source.

Layout: ``results/frameNNNNNN.jpg`` (colour), ``results/depthNNNNNN.png`` (uint16, metres = raw /
6553.5), ``traj.txt`` (one row-major 4x4 camera-to-world per line, OpenCV camera axes, one line
per frame). Intrinsics come from ``cam_params.json`` (``{"camera": {w, h, fx, fy, cx, cy,
scale}}``, in the sequence folder or its parent, as NICE-SLAM distributes it) when present, else
NICE-SLAM's Replica defaults (1200x680, f 600, c 599.5/339.5). Replica has no time stamps: frame
i is at i / fps seconds. A pose with a non-finite entry gives its frame no ground truth (counted in
the ``invalid_poses`` metadata).
"""
from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import click
import numpy as np

from converters.images import read_color, read_depth_png
from converters.registry import SourceFormat, SourceOptions, flag
from gslog.errors import InputError
from gslog.source_types import Calibration, SourceFrame, SourceInfo
from slam.types import Intrinsics

DEPTH_SCALE = 6553.5
DEFAULT_CAMERA = {"w": 1200, "h": 680, "fx": 600.0, "fy": 600.0, "cx": 599.5, "cy": 339.5, "scale": DEPTH_SCALE}
_FRAME = re.compile(r"frame(\d+)\.jpg$")


def read_cam_params(folder: Path) -> tuple[dict, Path | None]:
    """The camera block of cam_params.json (folder, then parent), or the defaults; and its path."""
    for p in (folder / "cam_params.json", folder.parent / "cam_params.json"):
        if p.is_file():
            try:
                cam = json.loads(p.read_text())["camera"]
                return {k: float(cam[k]) for k in ("w", "h", "fx", "fy", "cx", "cy")} | {
                    "scale": float(cam.get("scale", DEPTH_SCALE))}, p
            except (ValueError, KeyError, TypeError) as e:
                raise InputError(p, f"not a cam_params.json with camera w, h, fx, fy, cx, cy ({e})") from None
    return dict(DEFAULT_CAMERA), None


def read_traj(path: Path) -> np.ndarray:
    """(N, 4, 4) camera-to-world poses of traj.txt."""
    if not path.is_file():
        raise InputError(path, "missing (not a Replica folder?)")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            vals = [float(x) for x in line.split()]
        except ValueError:
            raise InputError(path, f"line {n}: not numbers") from None
        if len(vals) != 16:
            raise InputError(path, f"line {n}: {len(vals)} values, a 4x4 pose needs 16")
        rows.append(np.array(vals).reshape(4, 4))
    return np.array(rows).reshape(-1, 4, 4)


class ReplicaSource:
    """gslog.source_types.Source over a NICE-SLAM Replica sequence folder."""

    def __init__(self, folder, fps: float = 30.0):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise InputError(self.folder, "no such folder")
        if fps <= 0:
            raise InputError(self.folder, f"fps must be positive, not {fps}")
        results = self.folder / "results"
        if not results.is_dir():
            raise InputError(results, "missing (not a Replica folder?)")
        found = sorted((int(m.group(1)), p.name) for p in results.iterdir() if (m := _FRAME.search(p.name)))
        if not found:
            raise InputError(results, "no frameNNNNNN.jpg images")
        self.indices = [i for i, _ in found]
        if self.indices != list(range(len(self.indices))):
            raise InputError(results, "frame numbers are not 0, 1, 2, ... without gaps")
        width = len(found[0][1]) - len("frame.jpg")
        self.color_paths = [results / name for _, name in found]
        self.depth_paths = [results / f"depth{i:0{width}d}.png" for i in self.indices]
        for p in self.depth_paths:
            if not p.is_file():
                raise InputError(p, "missing depth image")
        self.poses = read_traj(self.folder / "traj.txt")
        if len(self.poses) != len(self.color_paths):
            raise InputError(self.folder / "traj.txt", f"{len(self.poses)} poses for {len(self.color_paths)} frames")
        cam, cam_path = read_cam_params(self.folder)
        self.fps = fps
        calibration = Calibration(Intrinsics(cam["fx"], cam["fy"], cam["cx"], cam["cy"], int(cam["w"]), int(cam["h"])))
        first = read_color(self.color_paths[0])
        if first.shape[:2] != (int(cam["h"]), int(cam["w"])):
            raise InputError(self.color_paths[0], f"image is {first.shape[1]}x{first.shape[0]}, "
                             f"camera is {int(cam['w'])}x{int(cam['h'])}")
        h = hashlib.sha256((self.folder / "traj.txt").read_bytes())
        if cam_path is not None:
            h.update(cam_path.read_bytes())
        for c, d in zip(self.color_paths, self.depth_paths):
            h.update(f"{c.name}:{c.stat().st_size};{d.name}:{d.stat().st_size}".encode())
        self.info = SourceInfo(
            source_format="replica",
            sequence=self.folder.resolve().name,
            calibration=calibration,
            depth_scale=1.0 / cam["scale"],
            input_hash=f"sha256:{h.hexdigest()}",
            frame_count=len(self.color_paths),
            extra={"fps": str(fps), "cam_params": str(cam_path) if cam_path else "defaults",
                   "invalid_poses": str(int((~np.isfinite(self.poses).all(axis=(1, 2))).sum()))},
        )

    def frames(self) -> Iterator[SourceFrame]:
        for i, (cp, dp) in enumerate(zip(self.color_paths, self.depth_paths)):
            color = read_color(cp)
            depth = read_depth_png(dp)
            if depth.shape != color.shape[:2]:
                raise InputError(dp, f"depth is {depth.shape[1]}x{depth.shape[0]}, colour {color.shape[1]}x{color.shape[0]}")
            pose = self.poses[i].copy() if np.all(np.isfinite(self.poses[i])) else None
            yield SourceFrame(int(round(i * 1e9 / self.fps)), color, depth, pose)


def is_replica_folder(folder: str | Path) -> bool:
    return (Path(folder) / "traj.txt").is_file() and (Path(folder) / "results").is_dir()


@dataclass(frozen=True)
class ReplicaOptions(SourceOptions):
    fps: float = flag(30.0, "--fps", "Replica: frame rate (30)", type=click.FloatRange(min=0, min_open=True))


FORMATS = (SourceFormat("replica", "Replica (NICE-SLAM)", "folder", is_replica_folder,
                        lambda folder, o: ReplicaSource(folder, o.fps), ReplicaOptions),)
