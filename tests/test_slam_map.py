"""Splat initialisation, the voxel hash, the map's bookkeeping and the map-delta contract."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from converters.synthetic import SyntheticSource
from slam.config import Config
from slam.events import MapDelta, SplatArrays, apply_map_delta, diff_maps
from slam.gaussian_map import GaussianMap
from slam.render.reference import quat_to_rotmat
from slam.mapping import Keyframe, Mapper, frame_tensors
from slam.splat_init import backproject, bilateral_filter, depth_normals, init_splats, inverse_depth_noise, lift_depth, valid_depth
from slam.voxel_hash import VoxelHash


@pytest.fixture(scope="module")
def frame():
    src = SyntheticSource(frames=60, width=64, height=48)
    sf = next(iter(src.frames()))
    return src.intrinsics, sf.color, sf.depth, sf.gt_pose


def test_splats_only_where_depth_is_valid(frame):
    K, color, depth, T_wc = frame
    depth = depth.copy()
    depth[:, :20] = 0.0  # a hole
    depth[30:, 40:] = np.nan  # garbage
    depth[5:10, 30:50] = 9.0  # beyond depth_max
    cfg = Config().splat_init
    cfg.smooth_scale = 0.0  # lifted with the raw depth: each splat at its pixel's depth
    c = init_splats(color, depth, K, T_wc, cfg, np.random.default_rng(0), 1.0)
    assert len(c.means) > 500
    for a in (c.means, c.quats, c.scales, c.colors, c.opacities, c.distances):
        assert np.isfinite(a).all()
    # every splat lies on the surface seen through a valid pixel
    cam = (c.means - T_wc[:3, 3]) @ T_wc[:3, :3]
    u = np.round(cam[:, 0] / cam[:, 2] * K.fx + K.cx).astype(int)
    v = np.round(cam[:, 1] / cam[:, 2] * K.fy + K.cy).astype(int)
    assert (u >= 20).all() and not ((v >= 30) & (u >= 40)).any() and not ((v >= 5) & (v < 10) & (u >= 30) & (u < 50)).any()
    np.testing.assert_allclose(cam[:, 2], depth[v, u], rtol=1e-5)
    # normals (third rotation column) face the camera; scales positive; alpha 0.99
    n = quat_to_rotmat(torch.as_tensor(c.quats, dtype=torch.float64))[:, :, 2].numpy()
    assert ((n * (c.means - T_wc[:3, 3])).sum(1) < 0).all()
    assert (c.scales > 0).all() and np.allclose(c.opacities, 0.99)


def test_lifting_smooths_a_noisy_sensors_depth_and_only_that():
    """A Kinect-like frame's splats face the way the surface does (raw central differences of its noisy,
    stepped depth tilt them by ~20 degrees); an exact frame is lifted as it is, bit for bit."""
    exact = next(iter(SyntheticSource(frames=60, width=160, height=120).frames()))
    noisy = next(iter(SyntheticSource(frames=60, width=160, height=120, noise="kinect").frames()))
    K, T = SyntheticSource(frames=60, width=160, height=120).intrinsics, exact.gt_pose
    cfg = Config().splat_init
    true_n, defined = depth_normals(backproject(exact.depth, K), valid_depth(exact.depth, cfg), cfg.max_depth_jump)

    def normal_error(scale: float) -> float:
        cfg.smooth_scale = scale
        c = init_splats(noisy.color, noisy.depth, K, T, cfg, np.random.default_rng(0), 1.0)
        cam = (c.means - T[:3, 3]) @ T[:3, :3]
        u = np.round(cam[:, 0] / cam[:, 2] * K.fx + K.cx).astype(int)
        v = np.round(cam[:, 1] / cam[:, 2] * K.fy + K.cy).astype(int)
        n = quat_to_rotmat(torch.as_tensor(c.quats, dtype=torch.float64))[:, :, 2].numpy() @ T[:3, :3]
        ok = defined[v, u]
        return float(np.median(np.degrees(np.arccos(np.clip((n[ok] * true_n[v, u][ok]).sum(1), -1, 1)))))

    raw, smoothed = normal_error(0.0), normal_error(Config().splat_init.smooth_scale)
    assert raw > 15 and smoothed < raw / 1.8, (raw, smoothed)
    cfg = Config().splat_init
    for d in (exact.depth, np.round(exact.depth * 1000) / 1000):  # rendered, and as a noise-free sensor stores it
        assert lift_depth(d, valid_depth(d, cfg), cfg) is d


def test_the_depth_noise_estimate_tells_a_sensor_from_exact_depth(real_data):
    """The estimate that decides lifting: the Kinect model's disparity noise (0.5 units of 2.85e-3 1/m, with
    its integer steps), real Kinect frames of TUM fr2 at full resolution, and renders that are exact."""
    cfg = Config().splat_init
    noisy = next(iter(SyntheticSource(frames=60, width=160, height=120, noise="kinect").frames())).depth
    expected = 2.85e-3 * np.sqrt(0.5 ** 2 + 1 / 12)  # Gaussian noise, then rounding to whole units
    assert abs(inverse_depth_noise(noisy, valid_depth(noisy, cfg)) / expected - 1) < 0.15

    def noise_at_median_depth(path: Path, scale: float) -> float:
        d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float32) / scale
        v = valid_depth(d, cfg)
        return inverse_depth_noise(d, v) * float(np.median(d[v])) ** 2

    root = real_data / "slambook2_rgbd"
    for name in ("1_depth.png", "2_depth.png"):
        assert noise_at_median_depth(root / "ch7_tum_fr2_pair" / name, 5000.0) > 2 * cfg.smooth_min_noise
    for path in sorted((root / "ch12_dense_rgbd_iclnuim" / "data" / "depth").iterdir()):  # ICL-NUIM renders
        assert noise_at_median_depth(path, 5000.0) < cfg.smooth_min_noise


def test_the_depth_filter_keeps_edges_and_invalid_pixels():
    rng = np.random.default_rng(3)
    step = np.where(np.arange(40)[None, :] < 20, 1.0, 1.5) * np.ones((30, 1))
    depth = (step + rng.normal(0, 0.004, step.shape)).astype(np.float32)
    depth[:, 5] = 0.0  # no depth
    valid = depth > 0
    out = bilateral_filter(depth, valid, 0.03)
    assert (out[:, 5] == 0).all()
    assert np.abs(out[:, 18:22] - step[:, 18:22]).max() < 0.015  # beside the edge: each side its own level
    assert np.std(out[:, 8:17] - 1.0) < 0.6 * np.std(depth[:, 8:17] - 1.0)
    assert bilateral_filter(depth, valid, 0.0) is depth
    lifted = lift_depth(depth, valid, Config().splat_init)
    assert (lifted[:, 5] == 0).all() and np.abs(lifted[:, 18:22] - step[:, 18:22]).max() < 0.015
    assert np.std(lifted[:, 8:17] - 1.0) < 0.6 * np.std(depth[:, 8:17] - 1.0)


def test_a_sample_isolated_by_a_depth_hole_gets_a_disk_as_wide_in_the_image_as_the_others():
    """One near sample inside a hole has its nearest neighbour metres away, on the far wall; its disk is
    capped at ``max_scale_ratio`` times the keyframe's median angular size (scale / depth) at its own depth.
    Ten times the median in metres let a near one become a disk 24 px wide in a 160x120 image (docs/accuracy.md)."""
    from slam.types import Intrinsics

    K = Intrinsics(fx=100.0, fy=100.0, cx=31.5, cy=23.5, width=64, height=48)
    depth = np.full((48, 64), 4.0, np.float32)  # a far wall
    depth[14:34, 22:42] = 0.0  # a hole in its depth
    depth[23:26, 31:34] = 0.5  # a near 3x3 patch inside: its centre alone has a normal
    cfg = Config().splat_init
    c = init_splats(np.full((48, 64, 3), 128, np.uint8), depth, K, np.eye(4), cfg, np.random.default_rng(0), 1.0)
    z, pixels = c.means[:, 2], c.scales[:, 0] * K.fx / c.means[:, 2]  # disk sizes in pixels
    near = z < 1.0
    assert near.sum() == 1 and len(z) > 1000
    assert pixels[near][0] <= cfg.max_scale_ratio * np.median(pixels) * (1 + 1e-5)
    assert pixels[near][0] < 10  # 6 here (ten times the wall's 0.6 px); 48 with the cap in metres


def test_sampling_is_seeded(frame):
    K, color, depth, T_wc = frame
    cfg = Config().splat_init
    a = init_splats(color, depth, K, T_wc, cfg, np.random.default_rng(1), 0.1)
    b = init_splats(color, depth, K, T_wc, cfg, np.random.default_rng(1), 0.1)
    c = init_splats(color, depth, K, T_wc, cfg, np.random.default_rng(2), 0.1)
    assert np.array_equal(a.means, b.means) and np.array_equal(a.quats, b.quats)
    assert not np.array_equal(a.means, c.means)


def test_voxel_hash():
    h = VoxelHash(0.05)
    h.insert(np.array([[0.01, 0.01, 0.01], [-0.01, 0.0, 0.0]]))
    q = np.array([[0.04, 0.0, 0.0], [0.06, 0.0, 0.0], [-0.04, 0.01, 0.01], [0.0, -0.001, 0.0]])
    assert h.occupied(q).tolist() == [True, False, True, False]
    assert len(h) == 2
    h.rebuild(np.zeros((0, 3)))
    assert not h.occupied(q).any()


def test_voxel_hash_blocks_duplicates_of_a_keyframe(frame):
    K, color, depth, T_wc = frame
    cfg = Config()
    mapper = Mapper(cfg, K, torch.device("cpu"))
    c, d = frame_tensors(color, depth, "cpu")
    kf = lambda i: Keyframe(i, i, i, c, d, color, depth, T_wc)  # noqa: E731
    n0 = mapper.add_splats(kf(0), 1.0)
    n1 = mapper.add_splats(kf(1), 1.0)  # the same view again: its voxels are all taken
    assert n0 > 50 and n1 == 0
    mapper.map.active[:] = False  # inactive splats do not occupy the active map's voxels
    assert mapper.add_splats(kf(2), 0.2) > 50


def _arrays(m: GaussianMap) -> SplatArrays:
    return m.export()


def test_map_ids_removal_and_deltas():
    m = GaussianMap()
    rng = np.random.default_rng(0)
    def add(n, kf):
        q = rng.normal(size=(n, 4))
        return m.add(rng.normal(size=(n, 3)), q, np.full((n, 2), 0.02), rng.random((n, 3)), np.full(n, 0.99), kf,
                     np.ones(n))
    assert add(5, 0).tolist() == [0, 1, 2, 3, 4]
    s0 = m.export()
    assert np.allclose(np.linalg.norm(s0.quats, axis=1), 1) and np.allclose(s0.opacities, 0.99, atol=1e-6)
    m.remove(np.array([False, True, False, False, True]))
    assert add(2, 1).tolist() == [5, 6]  # ids are never reused
    with torch.no_grad():
        m.params["means"][0] += 1.0
    m.active[1] = False
    s1 = m.export()
    added, removed, updated, act, deact = diff_maps(s0, s1)
    assert added.ids.tolist() == [5, 6] and removed.tolist() == [1, 4]
    assert updated.ids.tolist() == [0] and deact.tolist() == [2] and act.tolist() == []
    delta = MapDelta(0, 0, 1, 0, True, "keyframe", added, removed, updated, act, deact, len(s1), int(s1.active.sum()), 0, 0.0)
    assert apply_map_delta(s0, delta).equals(s1)


def test_adam_moves_only_rows_with_gradient():
    m = GaussianMap()
    m.add(np.zeros((3, 3)), np.tile([1.0, 0, 0, 0], (3, 1)), np.full((3, 2), 0.1), np.full((3, 3), 0.5),
          np.full(3, 0.9), 0, np.ones(3))
    before = m.export()
    loss = m.splats(np.array([0, 2]))
    (loss.means.sum() + loss.colors.sum()).backward()
    assert m.adam_step({"means": 0.1, "quats": 0.1, "log_scales": 0.1, "colors": 0.1, "opacity_logits": 0.1}) == 2
    after = m.export()
    assert np.array_equal(after.means[1], before.means[1])
    assert np.allclose(after.means[[0, 2]], before.means[[0, 2]] - 0.1, atol=1e-5)


def test_adam_skips_rows_with_a_non_finite_gradient():
    m = GaussianMap()
    m.add(np.zeros((3, 3)), np.tile([1.0, 0, 0, 0], (3, 1)), np.full((3, 2), 0.1), np.full((3, 3), 0.5),
          np.full(3, 0.9), 0, np.ones(3))
    before = m.export()
    s = m.splats()
    poison = torch.tensor([1.0, float("nan"), 1.0])  # row 1's colour gradient is NaN
    (s.means.sum() + (s.colors.sum(1) * poison).sum()).backward()
    assert m.adam_step({"means": 0.1, "quats": 0.1, "log_scales": 0.1, "colors": 0.1, "opacity_logits": 0.1}) == 2
    after = m.export()
    assert np.array_equal(after.means[1], before.means[1]) and np.array_equal(after.colors[1], before.colors[1])
    assert all(np.isfinite(getattr(after, f)).all() for f in ("means", "quats", "scales", "colors", "opacities"))
    assert np.allclose(after.means[[0, 2]], before.means[[0, 2]] - 0.1, atol=1e-5)


def test_non_finite_or_far_candidates_never_reach_the_voxel_hash(frame):
    K, color, depth, T_wc = frame
    h = VoxelHash(0.05)
    pts = np.array([[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0], [0.0, np.inf, 0.0], [1e6, 0.0, 0.0], [-5e4, 0.0, 0.0]])
    assert h.in_range(pts).tolist() == [True, False, False, False, True]
    with pytest.raises(ValueError, match="outside the voxel hash range"):
        h.occupied(pts)
    mapper = Mapper(Config(), K, torch.device("cpu"))
    c, d = frame_tensors(color, depth, "cpu")
    n_good = mapper.add_splats(Keyframe(0, 0, 0, c, d, color, depth, T_wc), 0.2)
    assert n_good > 50
    for i, bad in enumerate([np.full((4, 4), np.nan), np.diag([1.0, 1.0, 1.0, 1.0]) + np.eye(4, k=3) * 1e6], 1):
        assert mapper.add_splats(Keyframe(i, i, i, c, d, color, depth, bad), 0.2) == 0
    assert len(mapper.map) == n_good and np.isfinite(mapper.map.world_means()).all()


def test_nearest_neighbour_distance_is_exact():
    """The KD-tree distances equal brute force; a duplicate has distance 0, a non-finite point NaN."""
    from slam.splat_init import nearest_neighbour_distance

    p = np.random.default_rng(0).normal(size=(500, 3))
    p[7] = p[3]
    p[11] = np.nan
    d = nearest_neighbour_distance(p)
    ok = np.isfinite(p).all(axis=1)
    q = p[ok]
    brute = np.sqrt(((q[:, None] - q[None]) ** 2).sum(-1))
    np.fill_diagonal(brute, np.inf)
    np.testing.assert_allclose(d[ok], brute.min(1), rtol=0, atol=1e-12)
    assert d[3] == d[7] == 0 and np.isnan(d[11])
    assert np.isinf(nearest_neighbour_distance(p[:1])).all()


def _random_map(seed: int, n: int = 200) -> GaussianMap:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    m = GaussianMap()
    m.add(rng.normal(size=(n, 3)), q / np.linalg.norm(q, axis=1, keepdims=True), rng.uniform(0.01, 0.1, (n, 2)),
          rng.uniform(0, 1, (n, 3)), rng.uniform(0.1, 0.9, n), 0, np.ones(n))
    return m


def test_compiled_adam_step_matches_its_torch_reference():
    """Several steps with gradients on changing rows (some rows never, one NaN): the kernel's one pass and
    the torch code agree to float32 rounding, row counts and step counts exactly."""
    from slam.render import build

    if build.get() is None:
        pytest.skip("compiled renderer unavailable")
    lrs = {"means": 0.01, "quats": 0.002, "log_scales": 0.005, "colors": 0.02, "opacity_logits": 0.05}
    maps = [_random_map(3), _random_map(3)]
    rng = np.random.default_rng(4)
    for it in range(6):
        rows = rng.random(200) < 0.6
        rows[:10] = False  # never touched
        grads = {n: torch.from_numpy(rng.normal(size=tuple(p.shape)).astype(np.float32)) * torch.from_numpy(
            rows.reshape((-1,) + (1,) * (p.dim() - 1)).astype(np.float32)) for n, p in maps[0].params.items()}
        grads["colors"][20, 1] = float("nan") if it == 2 else grads["colors"][20, 1]
        counts = []
        for k, m in enumerate(maps):
            for n, p in m.params.items():
                p.grad = None if (n == "quats" and it == 1) else grads[n].clone()
            counts.append(m.adam_step(lrs) if k == 0 else m._adam_step_torch(lrs))
            m.zero_grad()
        assert counts[0] == counts[1] > 0
    a, b = maps[0].export(), maps[1].export()
    assert torch.equal(maps[0]._steps, maps[1]._steps)
    for f in ("means", "quats", "scales", "colors", "opacities"):
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=2e-6, atol=1e-6)  # 1e-4 of a step
    assert np.array_equal(a.means[:10], _random_map(3).export().means[:10])
