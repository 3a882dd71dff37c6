"""gslog eval: image metrics against hand-computed cases and scikit-image; a map placed from the
synthetic room's exact geometry scores near-perfect depth L1 and mesh F1, a map displaced along
the surface normals scores worse by what the geometry predicts; meshes open in Open3D and trimesh."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from converters.synthetic import look_at, SyntheticSource, room_mesh
from gslog import image_metrics
from gslog import run_format as R
from gslog.evaluation import evaluate_run, headline
from gslog.recorder import RunRecorder
from gslog.hashing import file_sha256
from gslog.replay import flatten_config
from gslog.session import write_session
from gslog.trajectory import matrix_to_quat_xyzw
from slam.config import load_config
from slam.events import KeyframeDecision, LoopCandidate, MapDelta, PoseEstimate, SplatArrays

W, H, FRAMES = 64, 48, 4
KEYFRAMES = (0, 2)


# --- image metrics ----------------------------------------------------------------------------
def test_psnr_hand_computed():
    target = np.full((8, 8, 3), 0.5)
    assert image_metrics.psnr(target + 0.1, target) == pytest.approx(20.0, abs=1e-9)  # MSE 0.01
    assert image_metrics.psnr(target, target) == math.inf
    # values where the input is 0 (undistortion borders) are left out
    t = target.copy()
    t[:4] = 0.0
    r = t + 0.1
    r[:4] = 0.9
    assert image_metrics.psnr(r, t) == pytest.approx(20.0, abs=1e-9)
    # uint8 input is scaled by 1/255
    assert image_metrics.psnr(np.full((4, 4, 3), 110, np.uint8), np.full((4, 4, 3), 100, np.uint8)) == \
        pytest.approx(20 * math.log10(25.5), abs=1e-9)


def test_ssim_hand_computed():
    rng = np.random.default_rng(0)
    a = rng.random((20, 24, 3))
    assert image_metrics.ssim(a, a) == pytest.approx(1.0, abs=1e-12)
    # constant images: no variance, SSIM = (2ab + C1) / (a² + b² + C1)
    x, y, c1 = 0.3, 0.6, 0.01**2
    assert image_metrics.ssim(np.full((16, 16, 3), x), np.full((16, 16, 3), y)) == \
        pytest.approx((2 * x * y + c1) / (x * x + y * y + c1), abs=1e-12)
    assert math.isnan(image_metrics.ssim(a[:10], a[:10]))  # smaller than the window


def test_psnr_ssim_match_scikit_image():
    skm = pytest.importorskip("skimage.metrics")
    import cv2

    rng = np.random.default_rng(1)
    target = cv2.GaussianBlur(rng.random((48, 64, 3)), (0, 0), 2.0) * 0.8 + 0.1  # no zeros: nothing masked
    render = np.clip(target + rng.normal(0, 0.05, target.shape), 0, 1)
    assert image_metrics.psnr(render, target) == pytest.approx(
        skm.peak_signal_noise_ratio(target, render, data_range=1.0), abs=1e-9)
    ref = skm.structural_similarity(target, render, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                    data_range=1.0, channel_axis=2)
    assert image_metrics.ssim(render, target) == pytest.approx(ref, abs=1e-9)


def test_depth_l1_counts_holes():
    depth = np.array([[1.0, 2.0], [0.0, 4.0]])  # one invalid pixel
    render = np.array([[1.1, 0.0], [9.0, 4.0]])  # one hole
    l1, coverage = image_metrics.depth_l1(render, depth)
    assert l1 == pytest.approx((0.1 + 2.0 + 0.0) / 3)
    assert coverage == pytest.approx(2 / 3)


# --- a map from the exact geometry ------------------------------------------------------------
def _quats_wxyz(rot: np.ndarray) -> np.ndarray:
    q = matrix_to_quat_xyzw(rot)
    return np.concatenate([q[:, 3:], q[:, :3]], axis=1)


def exact_splats(src, displace: float = 0.0) -> SplatArrays:
    """One splat per pixel of the keyframes: on the surface it sees (exact ray-cast depth), oriented
    with the surface normal, the input colour, its axes and extents 0.8 of the pixel's footprint
    on that surface (so that neighbours overlap on the plane even where it is seen at a grazing
    angle); moved ``displace`` metres along its normal (towards the free space)."""
    k = src.intrinsics
    vv, uu = np.mgrid[0:k.height, 0:k.width]
    rays = np.stack([(uu - k.cx) / k.fx, (vv - k.cy) / k.fy, np.ones_like(uu, float)], -1).reshape(-1, 3)
    means, rots, colors, scales = [], [], [], []
    for i in KEYFRAMES:
        T = src.poses[i]
        color, depth = src.render(T)
        z = depth.reshape(-1, 1).astype(np.float64)
        n_w = src.normals(T).reshape(-1, 3)
        n = n_w @ T[:3, :3]  # camera frame
        nr = np.einsum("ij,ij->i", n, rays)[:, None]
        # the surface point's change per pixel step: d(z r) with z = c / (n·r)
        steps = []
        for dr in (np.array([1 / k.fx, 0, 0]), np.array([0, 1 / k.fy, 0])):
            steps.append(z * dr - z * (n @ dr)[:, None] / nr * rays)
        t1 = steps[0] / np.linalg.norm(steps[0], axis=1, keepdims=True)
        t2 = np.cross(n, t1)
        s_u = np.maximum(np.abs(np.einsum("ij,ij->i", steps[0], t1)), np.abs(np.einsum("ij,ij->i", steps[1], t1)))
        s_v = np.maximum(np.abs(np.einsum("ij,ij->i", steps[0], t2)), np.abs(np.einsum("ij,ij->i", steps[1], t2)))
        means.append((z * rays) @ T[:3, :3].T + T[:3, 3] + displace * n_w)
        rots.append(T[:3, :3] @ np.stack([t1, t2, n], axis=2))
        colors.append(color.reshape(-1, 3) / 255.0)
        scales.append(0.8 * np.stack([s_u, s_v], 1))
    means = np.concatenate(means)
    n = len(means)
    return SplatArrays(ids=np.arange(n), means=means, quats=_quats_wxyz(np.concatenate(rots)),
                       scales=np.concatenate(scales), colors=np.concatenate(colors), opacities=np.full(n, 0.99),
                       active=np.ones(n, bool), t_c=np.zeros(n), d_c=np.ones(n), t_l=np.zeros(n))


def write_run(path: Path, session: Path, src, splats: SplatArrays, last_events: tuple = (), poses=None,
              syncs: dict | None = None) -> Path:
    """A run file whose poses are ``poses`` (default: the ground truth) and whose map is ``splats`` (one delta, at
    frame 0), with an empty synced delta written after frame i for each ``syncs`` i: j, stamped with frame j (the
    keyframe it answers, as the pipeline stamps a delta that reaches the front-end ``sync_lag`` keyframes later);
    the last frame also records ``last_events``."""
    cfg = load_config(None)
    meta = {R.RUN_METADATA: {"format_version": R.FORMAT_VERSION, "session": session.name,
                             "session_hash": file_sha256(session)},
            R.CONFIG_METADATA: flatten_config(cfg.to_dict())}
    with RunRecorder(path, meta) as rec:
        empty = np.zeros(0, np.int64)
        for i, T in enumerate(src.poses):
            stamp = src.stamp_ns(i)
            rec.ground_truth(stamp, T)
            events = [PoseEstimate(stamp, i, T if poses is None else poses[i], 10 + i, 0.01 * i, True, np.zeros(2)),
                      KeyframeDecision(stamp, i, i in KEYFRAMES, KEYFRAMES.index(i) if i in KEYFRAMES else -1,
                                       math.nan, math.nan, "first" if i == 0 else "distance" if i in KEYFRAMES else "")]
            if i == 0:
                events.append(MapDelta(stamp, 0, 0, 0, True, "init", splats, empty, SplatArrays.empty(), empty, empty,
                                       len(splats), len(splats), 0, math.nan))
            elif i in (syncs or {}):
                events.append(MapDelta(src.stamp_ns(syncs[i]), syncs[i], 0, sorted(syncs).index(i) + 1, True, "keyframe",
                                       SplatArrays.empty(), empty, SplatArrays.empty(), empty, empty, len(splats),
                                       len(splats), 1, 0.0))
            rec.record(events + (list(last_events) if i == len(src.poses) - 1 else []))
    return path


def wall_source():
    """The synthetic room seen by cameras that look at its x = -3 wall from 2 m, turned up to 12°
    and tilted up to 8°: every pixel on one plane, none at a grazing angle or on a silhouette (where
    the renderer's screen-space low-pass filter blends neighbours' centre depths), so the geometry
    alone predicts the depth error."""
    src = SyntheticSource(frames=FRAMES, width=W, height=H)
    yaw = np.radians([0.0, 12.0, -6.0, 6.0])
    pitch = np.radians([0.0, 8.0, -4.0, 0.0])
    pos = np.array([[-1.0, -1.0, 1.4], [-1.1, -0.8, 1.45], [-1.0, -0.9, 1.45], [-1.0, -1.1, 1.4]])
    src.poses = look_at(pos, np.stack([-np.ones(4), np.tan(yaw), np.tan(pitch)], 1))
    return src


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    d = tmp_path_factory.mktemp("eval")
    session = d / "room.mcap"
    src = wall_source()
    write_session(src, session)
    from gslog.mesh import triangle_mesh, write_mesh

    write_mesh(d / "room.ply", triangle_mesh(*room_mesh()))
    perfect = write_run(d / "perfect.mcap", session, src, exact_splats(src))
    return d, session, src, perfect


def test_room_mesh_is_the_ray_cast_geometry(room):
    """Every pixel's exact depth point lies on a face of the written mesh (distance ~0)."""
    d, _, src, _ = room
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(d / "room.ply"))))
    k = src.intrinsics
    vv, uu = np.mgrid[0:k.height, 0:k.width]
    T = src.poses[2]
    _, depth = src.render(T)
    cam = np.stack([(uu - k.cx) / k.fx * depth, (vv - k.cy) / k.fy * depth, depth], -1).reshape(-1, 3)
    pts = (cam @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
    dist = scene.compute_distance(o3d.core.Tensor(pts)).numpy()
    assert dist.max() < 1e-5


def test_perfect_map_scores_near_perfect(room, tmp_path):
    d, session, _, perfect = room
    report = evaluate_run(perfect, every=4, reference_mesh=d / "room.ply", mesh_out=tmp_path / "mesh.ply",
                          density=10_000)
    h = headline(report)
    r = report["rendering"]
    assert r["keyframes"]["frames"] == list(KEYFRAMES) and r["every_4"]["frames"] == [0]
    assert "not computed" in r["lpips"]
    assert h["ate_rmse_m"] < 1e-9
    assert h["depth_l1_keyframes_cm"] < 0.01  # every splat on the wall plane: the depth is exact
    assert r["keyframes"]["coverage"] > 0.999
    # colour: one pixel's colour per splat, blended with its neighbours' — a blurred copy of the texture
    assert h["psnr_keyframes_db"] > 20 and h["ssim_keyframes"] > 0.6
    # two independent samplings of one plane at ρ points/m² alone put a point's nearest neighbour
    # 0.5/√ρ away on average and within r with probability 1 - exp(-πr²ρ): 0.5 cm and 95.7% here
    rho = 10_000
    assert h["mesh_accuracy_cm"] == pytest.approx(100 * 0.5 / math.sqrt(rho), rel=0.1)
    assert h["mesh_completion_cm"] == pytest.approx(100 * 0.5 / math.sqrt(rho), rel=0.1)
    assert h["mesh_f1"] == pytest.approx(1 - math.exp(-math.pi * 0.01**2 * rho), abs=0.02)
    # map size: 13 float32 parameters + bookkeeping per splat; the PLY has 17 float32 per splat
    n = report["map"]["splats"]
    assert n == len(KEYFRAMES) * W * H
    assert report["map"]["ply_mb"] == pytest.approx(n * 17 * 4 / 1e6, rel=0.01)
    assert report["loops"] == {"candidates": 0, "accepted": 0, "rejected": 0, "pose_graph_applied": 0, "false": 0,
                               "checked_against_ground_truth": 0, "worst_m": None, "worst_deg": None}
    assert "unavailable" in report["resources"]  # written by gslog run only


@pytest.mark.parametrize("delta", [0.005, 0.02])
def test_displaced_map_scores_worse_by_the_geometry(room, tmp_path, delta):
    """Splats moved δ along their normals. Depth: the z-depth at a pixel changes by δ / |n·r| (r: the
    pixel's ray with unit z). Mesh: a sample's nearest reference point lies √(δ² + s²) away, s the
    in-plane gap of two independent samplings of density ρ (P(s < x) = 1 - exp(-πρx²)), so
    precision = recall = 1 - exp(-πρ(τ² - δ²)) for δ < τ = 1 cm, and 0 beyond."""
    d, session, src, perfect = room
    rho, tau = 10_000, 0.01
    moved = write_run(tmp_path / "moved.mcap", session, src, exact_splats(src, displace=delta))
    h = headline(evaluate_run(moved, session=session, every=100, reference_mesh=d / "room.ply", density=rho))
    k = src.intrinsics
    vv, uu = np.mgrid[0:k.height, 0:k.width]
    rays = np.stack([(uu - k.cx) / k.fx, (vv - k.cy) / k.fy, np.ones_like(uu, float)], -1)
    cos = [np.abs(np.einsum("hwc,hwc->hw", src.normals(src.poses[i]) @ src.poses[i][:3, :3], rays)) for i in KEYFRAMES]
    assert h["depth_l1_keyframes_cm"] == pytest.approx(100 * np.mean([np.mean(delta / c) for c in cos]), rel=0.01)
    s = np.linspace(0, 0.05, 20001)
    density = 2 * math.pi * rho * s * np.exp(-math.pi * rho * s * s)
    expected_accuracy = np.trapezoid(np.sqrt(delta**2 + s * s) * density, s)
    assert h["mesh_accuracy_cm"] == pytest.approx(100 * expected_accuracy, rel=0.05)
    assert h["mesh_completion_cm"] == pytest.approx(100 * expected_accuracy, rel=0.05)
    expected_f1 = 1 - math.exp(-math.pi * rho * (tau**2 - delta**2)) if delta < tau else 0.0
    assert h["mesh_f1"] == pytest.approx(expected_f1, abs=0.03)


def test_cli_eval_json_and_export_mesh_open_in_open3d_and_trimesh(room, tmp_path, gslog_cli):
    import open3d as o3d
    import trimesh

    d, session, _, perfect = room
    p = gslog_cli("eval", perfect, "--every", "3", "--json", "--no-progress")
    assert p.returncode == 0, p.stderr
    report = json.loads(p.stdout)
    assert report["rendering"]["every_3"]["frames"] == [0, 3]
    assert report["session"] == str(session)
    p = gslog_cli("export", perfect, "--mesh", tmp_path / "m.ply", "--ply", tmp_path / "m-splats.ply",
               "--tum", tmp_path / "m.tum", "--voxel", "0.02")
    assert p.returncode == 0, p.stderr
    o = o3d.io.read_triangle_mesh(str(tmp_path / "m.ply"))
    t = trimesh.load(tmp_path / "m.ply", force="mesh")
    assert len(o.triangles) == len(t.faces) > 1000
    lo, hi = np.asarray(o.vertices).min(0), np.asarray(o.vertices).max(0)
    assert np.all(lo > [-3.05, -3.05, -0.05]) and np.all(hi < [3.05, 3.05, 2.85])  # inside the room


def test_cli_eval_bad_input(room, tmp_path, gslog_cli):
    d, session, _, perfect = room
    bad = tmp_path / "bad.ply"
    bad.write_text("not a mesh")
    p = gslog_cli("eval", perfect, "--reference-mesh", bad)
    assert p.returncode == 2 and "bad.ply" in p.stderr and "Traceback" not in p.stderr
    p = gslog_cli("record", tmp_path, "-o", tmp_path / "x.mcap", "--mesh", tmp_path / "x.ply")
    assert p.returncode == 2 and "--mesh" in p.stderr and "synthetic" in p.stderr
    p = gslog_cli("eval", session)  # a session, not a run
    assert p.returncode == 2 and "not a gslog run" in p.stderr


def test_diff_compares_eval_metrics_with_tolerances(room, gslog_cli):
    """gslog diff of the perfect map and one displaced 2 cm: the depth L1 delta is the displacement's,
    --max-depth-l1-increase below it fails (exit 1), above it passes; PSNR deltas are reported."""
    d, session, src, perfect = room
    moved = write_run(d / "moved-2cm.mcap", session, src, exact_splats(src, displace=0.02))
    p = gslog_cli("diff", perfect, moved, "--eval", "--max-depth-l1-increase", "1.5", "--max-psnr-drop", "5",
               "--json")
    assert p.returncode == 1, p.stderr
    report = json.loads(p.stdout)
    assert report["eval"]["depth_l1_keyframes_cm"]["delta"] == pytest.approx(2.0, rel=0.02)
    assert report["eval"]["psnr_keyframes_db"]["a"] > report["eval"]["psnr_keyframes_db"]["b"]
    assert [v["check"] for v in report["violations"]] == ["max_depth_l1_increase"]
    p = gslog_cli("diff", perfect, moved, "--max-depth-l1-increase", "2.5")
    assert p.returncode == 0, p.stdout + p.stderr
    assert "depth_l1_keyframes_cm" in p.stdout and "within tolerance" in p.stdout
    p = gslog_cli("diff", perfect, moved, "--max-fps-drop", "1")  # written without gslog run
    assert p.returncode == 2 and "max_fps_drop" in p.stderr


def test_eval_at_a_time(room):
    """--time: the poses and keyframes up to it, the map as it was then."""
    _, _, src, perfect = room
    report = evaluate_run(perfect, time_ns=src.stamp_ns(1), every=1, render=False)
    assert report["trajectory"]["frames"] == 2 and report["trajectory"]["keyframes"] == 1
    assert report["map"]["splats"] == len(KEYFRAMES) * W * H
    assert "unavailable" in report["rendering"]


def test_reference_mesh_in_scannet_layout(tmp_path):
    """A ScanNet _vh_clean_2.ply (binary, float xyz, uchar RGBA, uchar-counted int faces) reads as a mesh."""
    from gslog.mesh import read_mesh

    v, t = room_mesh()
    verts = np.zeros(len(v), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
                                    ("blue", "u1"), ("alpha", "u1")])
    verts["x"], verts["y"], verts["z"], verts["alpha"] = v[:, 0], v[:, 1], v[:, 2], 255
    faces = np.zeros(len(t), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    faces["n"], faces["i"] = 3, t
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\nproperty float x\nproperty float y\n"
              "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\n"
              f"element face {len(t)}\nproperty list uchar int vertex_indices\nend_header\n")
    path = tmp_path / "scene0000_00_vh_clean_2.ply"
    path.write_bytes(header.encode() + verts.tobytes() + faces.tobytes())
    mesh = read_mesh(path)
    assert len(mesh.triangles) == len(t)
    assert mesh.get_surface_area() == pytest.approx(152.18)


def test_eval_of_a_real_run_reports_its_speed_and_memory(room, tmp_path, gslog_cli):
    """gslog run records wall time, frames/s and peak memory; gslog eval reports them."""
    d, session, _, _ = room
    run = d / "slam-run.mcap"
    r = gslog_cli("run", session, "-o", run, "--no-progress", "--set", "tracking.max_iterations=5",
                  "--set", "mapping.first_iterations=10", "--set", "mapping.iterations=2")
    assert r.returncode == 0, r.stderr
    r = gslog_cli("eval", run, "--json", "--no-progress")
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    res = report["resources"]
    assert res["fps"] == pytest.approx(FRAMES / res["wall_s"])
    assert res["peak_rss_mb"] > 100 and res["peak_rss_mb_backend"] > 50  # torch alone is more
    assert report["rendering"]["keyframes"]["count"] >= 1 and report["rendering"]["keyframes"]["psnr_db"] > 10
    r = gslog_cli("eval", run, "--no-progress")
    assert "frames/s" in r.stdout and "LPIPS       not computed" in r.stdout


def test_eval_counts_false_loops_against_the_ground_truth(room, tmp_path, gslog_cli):
    """An accepted loop whose relative pose is more than 5 cm or 2 deg off the ground truth's is false
    (issue 18); rejected candidates without a pose are not counted; the worst accepted loop is named."""
    d, session, src, _ = room
    last = len(src.poses) - 1
    true = np.linalg.inv(src.poses[0]) @ src.poses[last]  # the last frame in keyframe 0's camera
    off = true.copy()
    off[:3, 3] += [0.06, 0.0, 0.0]

    def candidate(rel, accepted):
        return LoopCandidate(src.stamp_ns(last), last, 1, 0, "retrieval", 0.5, 40, 0.6, 0.01, accepted,
                             "accepted" if accepted else "too few matches", rel)

    run = write_run(tmp_path / "loops.mcap", session, src, exact_splats(src),
                    (candidate(true, True), candidate(off, True), candidate(np.full((4, 4), np.nan), False)))
    r = gslog_cli("eval", run, "--json", "--no-progress", "--every", "100")
    assert r.returncode == 0, r.stderr
    loops = json.loads(r.stdout)["loops"]
    assert (loops["accepted"], loops["rejected"], loops["false"], loops["checked_against_ground_truth"]) == (2, 1, 1, 2)
    assert loops["worst_m"] == pytest.approx(0.06, abs=1e-9) and loops["worst_deg"] == pytest.approx(0.0, abs=1e-6)
    assert "1 false (> 5 cm or 2° off the ground truth), worst 6.0 cm" in gslog_cli("eval", run, "--no-progress",
                                                                                    "--every", "100").stdout


def test_eval_lists_the_worst_frame_to_frame_steps_as_evo_measures_them(tmp_path, gslog_cli):
    """Two jumps put into an otherwise exact trajectory (2 cm at frame 5, 1 cm at frame 11, each the first frame
    tracked on a newly synced map) are the two worst steps, in that order, with evo's per-pair RPE; the flags say
    which frames came after the front-end took up a map, which is when the run wrote its delta, not the stamp the
    delta carries (the keyframe it answers: frame 2 for the map taken up after frame 4), and the other steps are exact."""
    from evo.core import metrics as evo_metrics
    from evo.core.trajectory import PoseTrajectory3D

    src = SyntheticSource(frames=16, width=32, height=24)
    session = tmp_path / "loop.mcap"
    write_session(src, session)
    def shifted(T, dx, dy):  # the camera moved in the world frame
        S = np.eye(4)
        S[:2, 3] = dx, dy
        return S @ T
    poses = [T if i < 5 else shifted(T, 0.02, 0) if i < 11 else shifted(T, 0.02, 0.01) for i, T in enumerate(src.poses)]
    run = write_run(tmp_path / "jumps.mcap", session, src, SplatArrays.empty(), poses=poses, syncs={4: 2, 10: 10})
    r = gslog_cli("eval", run, "--json", "--no-progress", "--worst", "3", "--every", "100")
    assert r.returncode == 0, r.stderr
    worst = json.loads(r.stdout)["trajectory"]["worst_steps"]
    steps = worst["steps"]
    assert [s["frame"] for s in steps[:2]] == [5, 11] and len(steps) == 3
    assert steps[0]["translation_m"] == pytest.approx(0.02, abs=1e-9)
    assert steps[1]["translation_m"] == pytest.approx(0.01, abs=1e-9)
    assert steps[2]["translation_m"] < 1e-9
    assert [s["after_sync"] for s in steps[:2]] == [True, True] and (steps[0]["keyframe"], steps[1]["keyframe"]) == (False, False)
    assert (steps[0]["tracking_iterations"], steps[0]["tracking_loss"]) == (15, pytest.approx(0.05))
    assert (worst["all_steps"], worst["all_after_sync"]) == (15, 3)  # frames 1 (the first map), 5 and 11
    # evo's RPE (1 frame, translation part) of the same two trajectories, pair by pair
    stamps = np.array([src.stamp_ns(i) for i in range(len(poses))]) / 1e9
    rpe = evo_metrics.RPE(evo_metrics.PoseRelation.translation_part, 1.0, evo_metrics.Unit.frames, all_pairs=False)
    rpe.process_data((PoseTrajectory3D(poses_se3=list(src.poses), timestamps=stamps),
                      PoseTrajectory3D(poses_se3=poses, timestamps=stamps)))
    assert [s["translation_m"] for s in steps] == pytest.approx(sorted(rpe.error, reverse=True)[:3], abs=1e-12)
    text = gslog_cli("eval", run, "--no-progress", "--worst", "2", "--every", "100").stdout
    assert "worst steps 2 by translation error; 2 of them the first frame on a newly synced map (3 of all 15 steps are)" in text
    assert "  frame 5      2.00 cm, 0.000 deg  (first on a new map, 15 tracking steps, loss 0.0500)" in text
