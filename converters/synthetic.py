"""A built-in RGB-D source with exact ground truth: an analytic ray caster of a textured box room.

The room (6 x 6 x 2.8 m, z up) holds five boxes. Every face carries its own procedural texture
(multi-octave value noise mixed between two colours, times a soft checker / stripe / dot pattern),
lit by one point light, so there are corners for ORB and smooth gradients for photometric
tracking. Depth is the exact z-distance (float32 metres; or rounded to uint16 millimetres on request); optional
Gaussian noise is seeded per frame; ``noise="kinect"`` makes frames look like a Kinect's instead
(converters.kinect_noise: depth-dependent disparity noise, quantisation, missing depth, exposure). The camera (OpenCV axes, ~60 degree horizontal field of view) follows either
- "loop": a closed ellipse with gentle yaw/pitch/roll; frame N would equal frame 0, so the last
  frames revisit the first (at 60 frames a step is <= 4 cm and <= 4 degrees), or
- "open": a sweep across the room that never comes back to a place, or
- "tour": a walk round a circle of 0.8 m radius, looking ahead (``laps`` times; frame N/laps
  equals frame 0), so every wall is seen and the start leaves the view for most of a lap before
  the walk returns to it — where odometry drift shows and loop closure has work to do.
The same arguments give the same frames, bit for bit.
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from typing import Iterator

import click
import numpy as np

from converters.registry import SourceFormat, SourceOptions, flag
from gslog.errors import InputError
from gslog.source_types import Calibration, SourceFrame, SourceInfo
from slam.types import Intrinsics

ROOM_LO = np.array([-3.0, -3.0, 0.0])
ROOM_HI = np.array([3.0, 3.0, 2.8])
# (centre, size) of the boxes in the room, metres
BOXES = [
    ((0.0, 1.2, 0.4), (1.0, 0.6, 0.8)),
    ((-1.4, 1.5, 0.6), (0.5, 0.5, 1.2)),
    ((1.3, 0.9, 0.25), (0.6, 0.8, 0.5)),
    ((0.9, 2.4, 1.1), (0.5, 0.4, 0.5)),
    ((-0.9, -2.0, 0.35), (0.7, 0.6, 0.7)),
]
LIGHT = np.array([0.4, 0.2, 2.6])
TRAJECTORIES = ("loop", "open", "tour")
NOISE_MODELS = ("none", "kinect")
START_NS = 1_767_225_600 * 10**9  # frame 0 at 2026-01-01T00:00:00Z (fixed): bag tools show a real date, not 1970
_NOISE_GRID = 64


def look_at(position, forward, roll=0.0) -> np.ndarray:
    """Camera-to-world 4x4 (OpenCV axes: x right, y down, z forward) with world z up.

    Broadcasts: ``position``/``forward`` (..., 3) and ``roll`` (...) give (..., 4, 4).
    """
    f = np.asarray(forward, float)
    f = f / np.linalg.norm(f, axis=-1, keepdims=True)
    x = np.cross(f, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(f, x)
    c, s = np.cos(roll)[..., None], np.sin(roll)[..., None]
    x, y = c * x + s * y, -s * x + c * y
    T = np.zeros(f.shape[:-1] + (4, 4))
    T[..., :3, 0], T[..., :3, 1], T[..., :3, 2], T[..., :3, 3] = x, y, f, position
    T[..., 3, 3] = 1.0
    return T


def _direction(yaw, pitch) -> np.ndarray:
    """Viewing direction: yaw about world z from +y (positive turns left), pitch up from level."""
    return np.stack([-np.sin(yaw) * np.cos(pitch), np.cos(yaw) * np.cos(pitch), np.sin(pitch)], -1)


def trajectory(kind: str, n: int, laps: float = 1.0) -> np.ndarray:
    """(n, 4, 4) camera-to-world poses of the named trajectory; a "tour" goes ``laps`` times round."""
    if kind not in TRAJECTORIES:
        raise ValueError(f"trajectory must be one of {TRAJECTORIES}, not {kind!r}")
    i = np.arange(n, dtype=float)
    if kind == "loop":
        phi = 2 * np.pi * i / n
        pos = np.stack([0.3 * np.sin(phi), -0.8 + 0.2 * (1 - np.cos(phi)), 1.3 + 0.05 * np.sin(2 * phi)], -1)
        yaw = np.radians(15) * np.sin(phi)
        pitch = np.radians(-15 + 6 * np.sin(2 * phi))
        roll = np.radians(3) * np.sin(phi)
    elif kind == "tour":
        phi = 2 * np.pi * laps * i / n
        pos = np.stack([0.8 * np.cos(phi), -0.3 + 0.8 * np.sin(phi), 1.3 + 0.05 * np.sin(2 * phi)], -1)
        yaw = phi  # looking ahead along the circle
        pitch = np.radians(-10 + 4 * np.sin(phi))
        roll = np.zeros(n)
    else:
        s = i / max(n - 1, 1)
        pos = np.stack([-1.0 + 2.0 * s, -1.2 + 0.4 * s, 1.2 + 0.2 * s], -1)
        yaw = np.radians(20 - 40 * s)
        pitch = np.full(n, np.radians(-12))
        roll = np.zeros(n)
    return look_at(pos, _direction(yaw, pitch), roll)


class _Textures:
    """Per-surface procedural albedo from one seeded noise grid (each surface reads its own part)."""

    def __init__(self, n_surfaces: int, seed: int):
        rng = np.random.default_rng(seed)
        self.grid = rng.random((_NOISE_GRID, _NOISE_GRID))
        self.offset = rng.uniform(0, _NOISE_GRID, (n_surfaces, 2))
        self.color_a = rng.uniform(0.15, 0.95, (n_surfaces, 3))
        self.color_b = rng.uniform(0.15, 0.95, (n_surfaces, 3))
        self.pattern = rng.integers(0, 3, n_surfaces)  # 0 checker, 1 stripes, 2 dots
        self.period = rng.uniform(0.25, 0.6, n_surfaces)
        self.angle = rng.uniform(0, math.pi, n_surfaces)

    def _noise(self, u, v):
        """Bilinear value noise with smoothstep weights, wrapping on the grid."""
        u0, v0 = np.floor(u), np.floor(v)
        fu, fv = u - u0, v - v0
        fu, fv = fu * fu * (3 - 2 * fu), fv * fv * (3 - 2 * fv)
        i0 = u0.astype(np.int64) % _NOISE_GRID
        j0 = v0.astype(np.int64) % _NOISE_GRID
        i1, j1 = (i0 + 1) % _NOISE_GRID, (j0 + 1) % _NOISE_GRID
        g = self.grid
        top = g[i0, j0] * (1 - fu) + g[i1, j0] * fu
        bottom = g[i0, j1] * (1 - fu) + g[i1, j1] * fu
        return top * (1 - fv) + bottom * fv

    def albedo(self, sid, u, v):
        """RGB albedo in [0, 1] at face coordinates (u, v) metres on surfaces ``sid``."""
        ou, ov = self.offset[sid, 0], self.offset[sid, 1]
        n = 0.0
        for octave, (freq, amp) in enumerate(((2.0, 0.5), (5.0, 0.3), (13.0, 0.2))):
            n = n + amp * self._noise(u * freq + ou + 17 * octave, v * freq + ov + 31 * octave)
        n = np.clip(2.2 * (n - 0.5) + 0.5, 0.0, 1.0)  # stretch: blotches of both colours
        base = self.color_a[sid] * (1 - n[:, None]) + self.color_b[sid] * n[:, None]
        p = self.period[sid]
        ca, sa = np.cos(self.angle[sid]), np.sin(self.angle[sid])
        ru, rv = (ca * u - sa * v) / p, (sa * u + ca * v) / p
        soft = lambda x: 0.5 + 0.5 * np.tanh(4.0 * x)  # noqa: E731 - soft edges against aliasing
        checker = soft(np.sin(2 * np.pi * ru) * np.sin(2 * np.pi * rv))
        stripes = soft(np.sin(2 * np.pi * ru))
        du, dv = ru - np.round(ru), rv - np.round(rv)
        dots = soft(3.0 * (0.3 - np.sqrt(du * du + dv * dv)))
        kind = self.pattern[sid]
        pattern = np.where(kind == 0, checker, np.where(kind == 1, stripes, dots))
        return base * (0.6 + 0.4 * pattern[:, None])


class _Room:
    """Ray casting against the room's inside and the boxes' outsides."""

    def __init__(self, seed: int):
        lo = [np.array(c) - np.array(s) / 2 for c, s in BOXES]
        hi = [np.array(c) + np.array(s) / 2 for c, s in BOXES]
        self.box_lo, self.box_hi = np.array(lo), np.array(hi)
        self.textures = _Textures(6 * (1 + len(BOXES)), seed)

    def cast(self, origin: np.ndarray, dirs: np.ndarray):
        """Distance t along ``dirs`` (N,3) to the first hit, its surface id and outward normal axis."""
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / dirs
            # room interior: leave through the nearest far slab
            t_far = np.maximum((ROOM_LO - origin) * inv, (ROOM_HI - origin) * inv)
            axis = np.argmin(t_far, axis=1)
            t = t_far[np.arange(len(dirs)), axis]
            side = (dirs[np.arange(len(dirs)), axis] > 0).astype(np.int64)
            sid = axis * 2 + side
            normal_sign = np.where(side == 1, -1.0, 1.0)  # room normals point inwards
            for b in range(len(BOXES)):
                t1 = (self.box_lo[b] - origin) * inv
                t2 = (self.box_hi[b] - origin) * inv
                tn, tx = np.minimum(t1, t2), np.maximum(t1, t2)
                tmin = np.maximum(np.maximum(tn[:, 0], tn[:, 1]), tn[:, 2])
                tmax = np.minimum(np.minimum(tx[:, 0], tx[:, 1]), tx[:, 2])
                hit = (tmax >= tmin) & (tmin > 1e-6) & (tmin < t)
                if not hit.any():
                    continue
                a = np.argmax(tn[hit], axis=1)
                d_a = dirs[hit][np.arange(hit.sum()), a]
                t[hit] = tmin[hit]
                axis[hit] = a
                s = (d_a < 0).astype(np.int64)  # entering through the face that faces the ray
                sid[hit] = 6 * (b + 1) + a * 2 + s
                normal_sign[hit] = np.where(s == 1, 1.0, -1.0)
        return t, sid, axis, normal_sign

    def shade(self, points, sid, axis, normal_sign):
        """uint8 RGB of hit points: textured albedo times ambient + diffuse point light."""
        tangent = np.array([[1, 2], [0, 2], [0, 1]])[axis]
        rows = np.arange(len(points))
        u, v = points[rows, tangent[:, 0]], points[rows, tangent[:, 1]]
        albedo = self.textures.albedo(sid, u, v)
        to_light = LIGHT - points
        dist2 = np.einsum("ij,ij->i", to_light, to_light)
        cos = normal_sign * to_light[rows, axis] / np.sqrt(dist2)
        light = 0.35 + 0.9 * np.clip(cos, 0, None) / (1.0 + 0.05 * dist2)
        return np.clip(albedo * light[:, None] * 255.0 + 0.5, 0, 255).astype(np.uint8)


# the 12 triangles of an axis-aligned box as corner indices (bit 0: x, 1: y, 2: z), wound outwards
_BOX_TRIANGLES = np.array([
    [0, 2, 3], [0, 3, 1], [4, 5, 7], [4, 7, 6],  # z low, z high
    [0, 1, 5], [0, 5, 4], [2, 6, 7], [2, 7, 3],  # y low, y high
    [0, 4, 6], [0, 6, 2], [1, 3, 7], [1, 7, 5],  # x low, x high
])


def _box_corners(lo, hi) -> np.ndarray:
    return np.array([[(hi if i & 1 else lo)[0], (hi if i & 2 else lo)[1], (hi if i & 4 else lo)[2]] for i in range(8)])


def room_mesh() -> tuple[np.ndarray, np.ndarray]:
    """The exact surfaces the ray caster hits, as (V,3) vertices and (F,3) triangles (world frame,
    metres; the room's faces wound inwards, the boxes' outwards): a reference for mesh metrics."""
    boxes = [(ROOM_LO, ROOM_HI, True)] + [(np.subtract(c, np.divide(s, 2)), np.add(c, np.divide(s, 2)), False)
                                          for c, s in BOXES]
    verts, tris = [], []
    for i, (lo, hi, inward) in enumerate(boxes):
        verts.append(_box_corners(lo, hi))
        tris.append((_BOX_TRIANGLES[:, ::-1] if inward else _BOX_TRIANGLES) + 8 * i)
    return np.concatenate(verts), np.concatenate(tris)


def default_intrinsics(width: int, height: int, hfov_deg: float = 60.0) -> Intrinsics:
    f = width / (2 * math.tan(math.radians(hfov_deg) / 2))
    return Intrinsics(fx=f, fy=f, cx=(width - 1) / 2, cy=(height - 1) / 2, width=width, height=height)


class SyntheticSource:
    """gslog.source_types.Source of the synthetic room; frames are rendered on demand."""

    def __init__(self, frames: int = 60, width: int = 160, height: int = 120, fps: float = 30.0,
                 seed: int = 0, trajectory_kind: str = "loop", depth_noise: float = 0.0, depth_mm: bool = False,
                 laps: float = 1.0, noise: str = "none"):
        if frames < 1 or width < 8 or height < 8 or fps <= 0 or depth_noise < 0 or not laps > 0:
            raise InputError("synthetic", "frames >= 1, width/height >= 8, fps > 0, depth_noise >= 0, laps > 0")
        if trajectory_kind not in TRAJECTORIES:
            raise InputError("synthetic", f"trajectory must be one of {TRAJECTORIES}, not {trajectory_kind!r}")
        if noise not in NOISE_MODELS:
            raise InputError("synthetic", f"noise must be one of {NOISE_MODELS}, not {noise!r}")
        self.n, self.fps, self.seed, self.depth_noise, self.depth_mm = frames, fps, seed, depth_noise, depth_mm
        self.noise = noise
        self.poses = trajectory(trajectory_kind, frames, laps)
        self.intrinsics = default_intrinsics(width, height)
        self._room = _Room(seed)
        params = dict(frames=frames, width=width, height=height, fps=fps, seed=seed,
                      trajectory=trajectory_kind, depth_noise=depth_noise, depth_mm=depth_mm)
        if trajectory_kind == "tour":
            params["laps"] = laps
        if noise != "none":
            params["noise"] = noise
        digest = hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()
        self.info = SourceInfo(
            source_format="synthetic",
            sequence=f"synthetic_{trajectory_kind}_{width}x{height}_seed{seed}",
            calibration=Calibration(self.intrinsics),
            depth_scale=0.001 if depth_mm else 1.0,
            input_hash=f"sha256:{digest}",
            frame_count=frames,
            extra={k: str(v) for k, v in params.items()},
        )
        k = self.intrinsics
        uu, vv = np.meshgrid(np.arange(k.width), np.arange(k.height))
        self._rays_cam = np.stack([(uu - k.cx) / k.fx, (vv - k.cy) / k.fy, np.ones_like(uu, float)], -1).reshape(-1, 3)

    def render(self, T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(colour HxWx3 uint8, noiseless depth HxW float32 metres) seen from camera-to-world ``T_wc``."""
        k = self.intrinsics
        origin = T_wc[:3, 3]
        dirs = self._rays_cam @ T_wc[:3, :3].T
        t, sid, axis, nsign = self._room.cast(origin, dirs)
        points = origin + t[:, None] * dirs
        color = self._room.shade(points, sid, axis, nsign).reshape(k.height, k.width, 3)
        # rays have unit z in the camera, so the ray parameter is the depth
        return color, t.reshape(k.height, k.width).astype(np.float32)

    def normals(self, T_wc: np.ndarray) -> np.ndarray:
        """(H,W,3) world-frame unit normals (towards the free space) of the surfaces seen from ``T_wc``."""
        k = self.intrinsics
        _, _, axis, nsign = self._room.cast(T_wc[:3, 3], self._rays_cam @ T_wc[:3, :3].T)
        n = np.zeros((len(axis), 3))
        n[np.arange(len(axis)), axis] = nsign
        return n.reshape(k.height, k.width, 3)

    def stamp_ns(self, i: int) -> int:
        return START_NS + int(round(i * 1e9 / self.fps))

    def frames(self) -> Iterator[SourceFrame]:
        for i, T in enumerate(self.poses):
            color, depth = self.render(T)
            if self.noise == "kinect":
                from converters.kinect_noise import kinect_frame

                rays = self._rays_cam @ T[:3, :3].T
                cos = -np.einsum("ij,ij->i", self.normals(T).reshape(-1, 3), rays) / np.linalg.norm(rays, axis=1)
                color, depth = kinect_frame(color, depth, cos.reshape(depth.shape), np.random.default_rng([self.seed, i, 1]))
            if self.depth_noise > 0:
                rng = np.random.default_rng([self.seed, i])
                depth = np.maximum(depth + rng.normal(0, self.depth_noise, depth.shape).astype(np.float32), 0)
            if self.depth_mm:
                depth = np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16)
            yield SourceFrame(self.stamp_ns(i), color, depth, T.copy())


@dataclass(frozen=True)
class SyntheticOptions(SourceOptions):
    """``trajectory`` "loop", "open" or "tour" (``laps`` times round), ``depth_noise`` std in metres,
    ``depth_mm``: depth as uint16 millimetres (rounded, like a RealSense) instead of exact float32 metres;
    ``noise`` "kinect": a Kinect-like sensor (converters.kinect_noise)."""

    frames: int = flag(60, "--frames", "synthetic: frame count (60)", type=click.IntRange(min=1))
    width: int = flag(160, "--width", "synthetic: width (160)", type=click.IntRange(min=8))
    height: int = flag(120, "--height", "synthetic: height (120)", type=click.IntRange(min=8))
    fps: float = flag(30.0, "--fps", "synthetic: frame rate (30)", type=click.FloatRange(min=0, min_open=True))
    seed: int = flag(0, "--seed", "synthetic: texture and noise seed (0)", type=int)
    trajectory: str = flag("loop", "--trajectory", "synthetic: small closed loop (the default), never-revisiting "
                           "path, or a walk round the room back to the start", type=click.Choice(list(TRAJECTORIES)))
    laps: float = flag(1.0, "--laps", "synthetic tour: times round the room (1; past 1 the walk goes on over "
                       "mapped ground)", type=click.FloatRange(min=0, min_open=True))
    depth_noise: float = flag(0.0, "--depth-noise", "synthetic: Gaussian depth noise std (m, 0)",
                              type=click.FloatRange(min=0))
    depth_mm: bool = flag(False, "--depth-mm", "synthetic: depth as uint16 millimetres (like a RealSense)",
                          is_flag=True)
    noise: str = flag("none", "--noise", "synthetic: sensor model; kinect: depth noise and quantisation, missing "
                      "depth, exposure changes (converters/kinect_noise.py)", type=click.Choice(list(NOISE_MODELS)))


FORMATS = (SourceFormat(
    "synthetic", "the synthetic room", "name", lambda s: s == "synthetic",
    lambda _, o: SyntheticSource(o.frames, o.width, o.height, o.fps, o.seed, o.trajectory, o.depth_noise, o.depth_mm,
                                 o.laps, o.noise),
    SyntheticOptions),)
