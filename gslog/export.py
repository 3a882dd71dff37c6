"""`gslog export`: a run's map at a time as a Gaussian-splat PLY, and its trajectory as a TUM file
(given a session instead of a run: the session's ground truth as a TUM file).

PLY: binary little-endian, one vertex per splat, float32 properties in the layout of the 3DGS /
2DGS training code that splat viewers load: ``x y z`` (centre), ``nx ny nz`` (the splat normal,
its third rotation axis), ``f_dc_0..2`` (degree-0 spherical harmonics: ``(rgb - 0.5) / C0``),
``opacity`` (logit), ``scale_0 scale_1`` (log of the in-plane extents, metres) and ``scale_2 =
log(FLAT_SCALE)`` so 3D-Gaussian viewers draw a flat disk, ``rot_0..3`` (unit quaternion w x y z).
``sh_degree`` > 0 adds the zero ``f_rest_*`` fields (3·((d+1)²−1), after ``f_dc``) that loaders
built for that degree (INRIA's 3DGS) insist on; gslog's splats have only the view-independent colour.
Points PLY: ``x y z`` float and ``red green blue`` uchar, the colour point cloud Open3D,
CloudCompare and MeshLab read (they see no colour in the splat PLY).
TUM: ``timestamp tx ty tz qx qy qz qw`` camera-to-world lines, as evo reads them.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from gslog.errors import InputError
from gslog.outputs import atomic_output, check_outputs
from gslog.file_kind import SESSION, mcap_kind
from gslog.run_reader import open_run
from gslog.session import open_session
from gslog.trajectory import Trajectory, write_tum
from slam.events import SplatArrays

SH_C0 = 0.28209479177387814  # Y_0^0: colour = 0.5 + SH_C0 * f_dc
FLAT_SCALE = 1e-6  # metres: the third extent of a 2D splat seen as a 3D Gaussian
OPACITY_EPS = 1e-6  # opacities are clipped to [eps, 1 - eps] so the logit stays finite
PLY_PROPERTIES = ("x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
                  "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3")


def splat_normals(quats_wxyz: np.ndarray) -> np.ndarray:
    """(N,3) third column of each splat's rotation matrix (its normal)."""
    q = np.asarray(quats_wxyz, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], axis=1)


def ply_properties(sh_degree: int = 0) -> tuple[str, ...]:
    """:data:`PLY_PROPERTIES` with the ``f_rest_*`` fields of ``sh_degree`` after ``f_dc_2``."""
    rest = tuple(f"f_rest_{i}" for i in range(3 * (sh_degree + 1) ** 2 - 3))
    i = PLY_PROPERTIES.index("f_dc_2") + 1
    return PLY_PROPERTIES[:i] + rest + PLY_PROPERTIES[i:]


def ply_vertices(splats: SplatArrays, sh_degree: int = 0) -> np.ndarray:
    """The splats as a structured array with :func:`ply_properties` (float32; ``f_rest_*`` zero)."""
    n = len(splats)
    v = np.zeros(n, dtype=[(p, "<f4") for p in ply_properties(sh_degree)])
    q = splats.quats.astype(np.float64)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    normals = splat_normals(q)
    rgb = (splats.colors.astype(np.float64) - 0.5) / SH_C0
    a = np.clip(splats.opacities.astype(np.float64), OPACITY_EPS, 1 - OPACITY_EPS)
    scales = np.log(splats.scales.astype(np.float64))
    cols = {
        "x": splats.means[:, 0], "y": splats.means[:, 1], "z": splats.means[:, 2],
        "nx": normals[:, 0], "ny": normals[:, 1], "nz": normals[:, 2],
        "f_dc_0": rgb[:, 0], "f_dc_1": rgb[:, 1], "f_dc_2": rgb[:, 2],
        "opacity": np.log(a / (1 - a)),
        "scale_0": scales[:, 0], "scale_1": scales[:, 1], "scale_2": np.full(n, np.log(FLAT_SCALE)),
        "rot_0": q[:, 0], "rot_1": q[:, 1], "rot_2": q[:, 2], "rot_3": q[:, 3],
    }
    for name, values in cols.items():
        v[name] = values
    return v


def _write_binary_ply(path: str | os.PathLike, comment: str, vertices: np.ndarray) -> int:
    """One binary little-endian vertex element holding the fields of ``vertices`` (float32 / uint8)."""
    kinds = {np.dtype("<f4"): "float", np.dtype("u1"): "uchar"}
    header = ["ply", "format binary_little_endian 1.0", f"comment {comment}", f"element vertex {len(vertices)}"] \
        + [f"property {kinds[vertices.dtype[name]]} {name}" for name in vertices.dtype.names] + ["end_header"]
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(vertices.tobytes())
    return len(vertices)


def write_ply(path: str | os.PathLike, splats: SplatArrays, sh_degree: int = 0) -> int:
    """Write ``splats`` as a 3DGS-layout binary PLY; returns the vertex count."""
    return _write_binary_ply(path, "gslog 2D Gaussian splats (3DGS layout)", ply_vertices(splats, sh_degree))


def write_points_ply(path: str | os.PathLike, splats: SplatArrays) -> int:
    """Write the splat centres with their colours as a point-cloud PLY; returns the point count."""
    v = np.zeros(len(splats), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                     ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for i, axis in enumerate("xyz"):
        v[axis] = splats.means[:, i]
    rgb = np.clip(np.rint(splats.colors.astype(np.float64) * 255), 0, 255).astype(np.uint8)
    for i, channel in enumerate(("red", "green", "blue")):
        v[channel] = rgb[:, i]
    return _write_binary_ply(path, "gslog splat centres with colour", v)


def export_run(run_path: str | os.PathLike, ply: str | os.PathLike | None = None,
               tum: str | os.PathLike | None = None, time_ns: int | None = None, *,
               sh_degree: int = 0, points: str | os.PathLike | None = None) -> dict:
    """Write the map at ``time_ns`` (None: the end) to ``ply`` and the trajectory up to it to ``tum``;
    ``points``: also the splat centres with colour as a point-cloud PLY.

    Defaults: ``RUN.ply`` and ``RUN.tum`` beside the run file. Returns what was written. A session
    file instead of a run: its ground truth (:func:`export_ground_truth`).
    """
    run_path = Path(run_path)
    if mcap_kind(run_path) == SESSION:
        if ply is not None or points is not None:
            raise InputError(run_path, "a session has no map to write as --ply or --points (export a run of it)")
        return export_ground_truth(run_path, tum, time_ns)
    stem = run_path.with_suffix("") if run_path.suffix == ".mcap" else run_path
    ply = Path(ply) if ply is not None else stem.with_name(stem.name + ".ply")
    tum = Path(tum) if tum is not None else stem.with_name(stem.name + ".tum")
    check_outputs([ply, tum, points], [run_path])
    with open_run(run_path) as run:
        traj = run.trajectory()
        if time_ns is not None:
            if len(traj) and time_ns < traj.stamps_ns[0]:
                raise InputError(run_path, f"time {time_ns} ns is before the run's first frame ({traj.stamps_ns[0]} ns)")
            traj = traj.take(np.flatnonzero(traj.stamps_ns <= time_ns))
        splats = run.map_at(time_ns)
    if len(traj) == 0:
        raise InputError(run_path, "the run has no tracked poses")
    with atomic_output(ply) as ply_partial:  # all or none; a failed write names its own file
        n = write_ply(ply_partial, splats, sh_degree)
        with atomic_output(tum) as tum_partial:
            write_tum(tum_partial, traj)
            if points is not None:
                with atomic_output(points) as points_partial:
                    write_points_ply(points_partial, splats)
    out = {"ply": str(ply), "splats": n, "tum": str(tum), "poses": len(traj)}
    return out if points is None else {**out, "points": str(points)}


def export_ground_truth(session_path: str | os.PathLike, tum: str | os.PathLike | None = None,
                        time_ns: int | None = None) -> dict:
    """Write a session's ground truth (up to ``time_ns``) as a TUM file (default ``SESSION.gt.tum``),
    the reference evo compares an exported run with."""
    session_path = Path(session_path)
    stem = session_path.with_suffix("") if session_path.suffix == ".mcap" else session_path
    tum = Path(tum) if tum is not None else stem.with_name(stem.name + ".gt.tum")
    check_outputs([tum], [session_path])
    with open_session(session_path) as session:
        if not session.has_ground_truth:
            raise InputError(session_path, "the session has no ground truth to export")
        gt = Trajectory(*session.ground_truth())
    if time_ns is not None:
        gt = gt.take(np.flatnonzero(gt.stamps_ns <= time_ns))
        if not len(gt):
            raise InputError(session_path, f"no ground truth at or before time {time_ns} ns")
    with atomic_output(tum) as partial:
        write_tum(partial, gt)
    return {"tum": str(tum), "poses": len(gt)}
