"""Meshes: TSDF fusion of depth images into a triangle mesh, and a mesh's accuracy / completion /
precision / recall / F1 against a reference mesh, computed the way NICE-SLAM's ``eval_recon.py``
(which Point-SLAM, Loopy-SLAM, LoopSplat and 2DGS-SLAM report with) does.

Fusion: Open3D's TSDF integration (voxel ``voxel`` m, truncation ``4 * voxel``, RGB), each view
integrated at its camera-to-world pose, depth beyond ``depth_max`` left out; the mesh is its
marching-cubes surface (:func:`fuse_tsdf` says why the volume is tiled).

Metrics (:func:`mesh_metrics`): points are sampled uniformly by area on both meshes (Open3D,
seeded; ``density`` points per m², so the sampling's own nearest-neighbour gap is the same whatever
the room size; :data:`DEFAULT_DENSITY` says what it costs a perfect mesh). Both point sets are culled to what the cameras
saw: a point is kept when at least one view sees it (it projects inside the image, in front of the
camera, no more than ``CULL_MARGIN`` behind that view's input depth at the pixel), so surfaces no
camera saw, or saw only through others, count neither as missing nor as extra. Nearest neighbours
with scipy's ``cKDTree``:

- accuracy (m): mean distance from reconstructed points to the nearest reference point,
- completion (m): mean distance from reference points to the nearest reconstructed point,
- completion ratio: reference points within 5 cm (NICE-SLAM's "comp. ratio"),
- precision / recall: reconstructed / reference points within ``threshold`` (1 cm) of the other
  set, F1 their harmonic mean.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gslog.errors import InputError
from slam.types import Intrinsics

CULL_MARGIN = 0.05  # m behind the input depth a point may lie and still count as seen
COMPLETION_RATIO_RADIUS = 0.05  # m, NICE-SLAM's completion ratio
# points per m²: two samplings of one surface put a point's nearest neighbour 0.5/√ρ = 5 mm away on
# average and within 1 cm with probability 1 - exp(-π ρ (1 cm)²) = 95.7%: the floor of accuracy /
# completion and the ceiling of precision / recall a perfect mesh scores (tests check both). 4x the
# density halves the floor, at 4x the time: points far from the other surface cost most.
DEFAULT_DENSITY = 10_000.0


@dataclass
class DepthView:
    """One camera's depth image (metres, 0 = none) at camera-to-world ``T_wc``; ``color`` optional uint8 RGB."""

    T_wc: np.ndarray
    intrinsics: Intrinsics
    depth: np.ndarray
    color: np.ndarray | None = None


def _o3d():
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    return o3d


TILE_VOXELS = 32  # voxels along each side of one fusion tile (sample session: 3.4x faster than 128)


def _backproject(v: DepthView, depth_max: float, stride: int = 2) -> np.ndarray:
    """World points of (every ``stride``-th pixel of) a view's depth in (0, ``depth_max``]."""
    k, d = v.intrinsics, np.asarray(v.depth)[::stride, ::stride]
    vv, uu = np.nonzero((d > 0) & (d <= depth_max))
    z = d[vv, uu]
    p = np.stack([(uu * stride - k.cx) / k.fx * z, (vv * stride - k.cy) / k.fy * z, z], 1)
    T = np.asarray(v.T_wc, np.float64)
    return p @ T[:3, :3].T + T[:3, 3]


def fuse_tsdf(views, voxel: float = 0.01, depth_max: float = 5.0):
    """An Open3D TriangleMesh fused from ``views`` (DepthView) by TSDF integration.

    Open3D's ScalableTSDFVolume (and the tensor VoxelBlockGrid) integrate nothing in open3d-cpu
    0.20 (a flat wall at 2 m gives 0 triangles), so the volume is tiled: one UniformTSDFVolume of
    ``TILE_VOXELS``³ voxels for each tile the views' depth (grown by the truncation) reaches, tiles
    one voxel apart in overlap so their surfaces meet, each fed the views whose depth reaches it
    (a view that only looks through a tile does not carve its free space there).
    """
    o3d = _o3d()
    trunc = 4 * voxel
    views = list(views)
    step = (TILE_VOXELS - 1) * voxel  # tiles share one voxel plane
    shifts = np.array([[0, 0, 0]] + [[sx * trunc, 0, 0] for sx in (-1, 1)] + [[0, sy * trunc, 0] for sy in (-1, 1)]
                      + [[0, 0, sz * trunc] for sz in (-1, 1)])
    tiles: dict[tuple, list[int]] = {}
    for i, v in enumerate(views):
        p = _backproject(v, depth_max)
        keys = np.unique(np.floor((p[None] + shifts[:, None]).reshape(-1, 3) / step).astype(np.int64), axis=0)
        for key in map(tuple, keys):
            tiles.setdefault(key, []).append(i)
    rgbd, intr = [], []
    for v in views:
        k = v.intrinsics
        color = v.color if v.color is not None else np.full((k.height, k.width, 3), 128, np.uint8)
        rgbd.append(o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(color, np.uint8)),
            o3d.geometry.Image(np.ascontiguousarray(v.depth, np.float32)),
            depth_scale=1.0, depth_trunc=depth_max, convert_rgb_to_intensity=False))
        intr.append(o3d.camera.PinholeCameraIntrinsic(k.width, k.height, k.fx, k.fy, k.cx, k.cy))
    mesh = o3d.geometry.TriangleMesh()
    for key in sorted(tiles):
        # voxel centres at origin + (i + 0.5) voxel: shift so the tile grids coincide with one world grid
        origin = np.array(key, np.float64) * step - 0.5 * voxel
        vol = o3d.pipelines.integration.UniformTSDFVolume(
            length=TILE_VOXELS * voxel, resolution=TILE_VOXELS, sdf_trunc=trunc,
            color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8, origin=origin)
        for i in tiles[key]:
            vol.integrate(rgbd[i], intr[i], np.linalg.inv(np.asarray(views[i].T_wc, np.float64)))
        mesh += vol.extract_triangle_mesh()
    mesh.merge_close_vertices(voxel * 1e-3)
    mesh.remove_duplicated_triangles()
    mesh.compute_vertex_normals()
    return mesh


def triangle_mesh(vertices: np.ndarray, triangles: np.ndarray):
    """An Open3D TriangleMesh of (V,3) vertices and (F,3) vertex indices."""
    o3d = _o3d()
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
                                     o3d.utility.Vector3iVector(np.asarray(triangles, np.int32)))
    mesh.compute_vertex_normals()
    return mesh


def write_mesh(path: str | os.PathLike, mesh) -> None:
    """Binary PLY (Open3D, trimesh, MeshLab and Blender read it)."""
    if not _o3d().io.write_triangle_mesh(str(path), mesh, write_ascii=False):
        raise InputError(path, "cannot write the mesh")


def read_mesh(path: str | os.PathLike):
    """A triangle mesh file (PLY, OBJ, STL, ...) with at least one triangle, e.g. a ScanNet ``_vh_clean_2.ply``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    mesh = _o3d().io.read_triangle_mesh(str(path))
    if len(mesh.triangles) == 0:
        raise InputError(path, "not a triangle mesh (no faces read)")
    return mesh


def transformed(mesh, T: np.ndarray):
    """A copy of ``mesh`` moved by the 4x4 transform ``T``."""
    import copy

    return copy.deepcopy(mesh).transform(np.asarray(T, np.float64))


def sample_points(mesh, density: float = DEFAULT_DENSITY, seed: int = 0) -> np.ndarray:
    """(N,3) points uniform by area on ``mesh``, N = area · ``density`` (at least 1000), seeded."""
    o3d = _o3d()
    n = max(1000, int(math.ceil(mesh.get_surface_area() * density)))
    o3d.utility.random.seed(seed)
    return np.asarray(mesh.sample_points_uniformly(number_of_points=n).points)


def seen_by(points: np.ndarray, views, margin: float = CULL_MARGIN) -> np.ndarray:
    """(N,) bool: the points at least one view sees (inside its image, in front, at most ``margin``
    behind its depth at that pixel; pixels without depth see nothing)."""
    seen = np.zeros(len(points), bool)
    for v in views:
        todo = np.flatnonzero(~seen)
        if not len(todo):
            break
        T_cw = np.linalg.inv(np.asarray(v.T_wc, np.float64))
        p = points[todo] @ T_cw[:3, :3].T + T_cw[:3, 3]
        k = v.intrinsics
        z = p[:, 2]
        front = z > 1e-6
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.round(k.fx * p[:, 0] / z + k.cx)
            w = np.round(k.fy * p[:, 1] / z + k.cy)
        inside = front & (u >= 0) & (u < k.width) & (w >= 0) & (w < k.height)
        idx = np.flatnonzero(inside)
        d = np.asarray(v.depth)[w[idx].astype(np.int64), u[idx].astype(np.int64)]
        ok = (d > 0) & (z[idx] <= d + margin)
        seen[todo[idx[ok]]] = True
    return seen


def mesh_metrics(reconstruction, reference, reconstruction_views, reference_views, *, threshold: float = 0.01,
                 density: float = DEFAULT_DENSITY, seed: int = 0) -> dict:
    """Accuracy, completion (m), completion ratio, precision, recall and F1 at ``threshold`` (see the
    module docstring). ``*_views``: the cameras (poses in that mesh's frame, input depth) that cull it."""
    from scipy.spatial import cKDTree

    rec = sample_points(reconstruction, density, seed)
    ref = sample_points(reference, density, seed + 1)
    rec_kept, ref_kept = rec[seen_by(rec, reconstruction_views)], ref[seen_by(ref, reference_views)]
    out = {"threshold_m": threshold, "samples_per_m2": density, "cull_margin_m": CULL_MARGIN,
           "reconstruction_points": len(rec_kept), "reference_points": len(ref_kept),
           "reconstruction_points_sampled": len(rec), "reference_points_sampled": len(ref)}
    if not len(rec_kept) or not len(ref_kept):
        return {**out, "accuracy_m": math.nan, "completion_m": math.nan, "completion_ratio": math.nan,
                "precision": math.nan, "recall": math.nan, "f1": math.nan}
    tree = dict(balanced_tree=False, compact_nodes=False)  # same answers; 2.6x faster on far points here
    d_rec = cKDTree(ref_kept, **tree).query(rec_kept, workers=-1)[0]
    d_ref = cKDTree(rec_kept, **tree).query(ref_kept, workers=-1)[0]
    precision, recall = float(np.mean(d_rec < threshold)), float(np.mean(d_ref < threshold))
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {**out, "accuracy_m": float(d_rec.mean()), "completion_m": float(d_ref.mean()),
            "completion_ratio": float(np.mean(d_ref < COMPLETION_RATIO_RADIUS)),
            "precision": precision, "recall": recall, "f1": f1}
