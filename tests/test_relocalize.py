"""Relocalization on five real Kinect frames (slambook2 ch5): right or rejected, never wrong."""
from __future__ import annotations

import itertools

import cv2
import numpy as np
import pytest

from slam.loop import RelocalizationParams, extract_orb, overlap_scores, relocalize
from slam.loop.features import lift_depth
from slam.loop.relocalize import guided_matches
from slam.types import Intrinsics
from helpers import SHARED_REAL

KINECT = Intrinsics(518.0, 519.0, 325.5, 253.5, 640, 480)
REAL = SHARED_REAL


def _quat_to_R(qx, qy, qz, qw):
    return np.array([
        [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
        [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
        [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)],
    ])


@pytest.fixture(scope="module")
def kinect():
    """(colours RGB, depths in metres, camera-to-world poses) of the five frames."""
    root = REAL / "slambook2_rgbd" / "ch5_rgbd_kinect"
    if not root.is_dir():
        pytest.skip(f"real test data not present at {root}")
    colors, depths, poses = [], [], []
    for i in range(1, 6):
        colors.append(cv2.cvtColor(cv2.imread(str(root / "color" / f"{i}.png")), cv2.COLOR_BGR2RGB))
        raw = cv2.imread(str(root / "depth" / f"{i}.pgm"), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint16
        depths.append(raw.astype(np.float32) / 1000.0)  # millimetres (data/README.md)
    for line in (root / "pose.txt").read_text().split("\n"):
        if line.strip():
            tx, ty, tz, qx, qy, qz, qw = map(float, line.split())
            T = np.eye(4)
            T[:3, :3] = _quat_to_R(qx, qy, qz, qw)
            T[:3, 3] = (tx, ty, tz)
            poses.append(T)
    return colors, depths, poses


def _error(T_est, T_true):
    E = np.linalg.inv(T_true) @ T_est
    angle = np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(E[:3, 3])), float(angle)


def _run(kinect, candidate, current, features=None):
    colors, depths, poses = kinect
    f = features or {}
    r = relocalize(colors[current], depths[current], KINECT, colors[candidate], depths[candidate], KINECT,
                   current_features=f.get(current), candidate_features=f.get(candidate))
    truth = np.linalg.inv(poses[candidate]) @ poses[current]
    return r, truth


def test_frames_4_to_5_recovered_within_2cm_1deg(kinect):
    for candidate, current in ((3, 4), (4, 3)):
        r, truth = _run(kinect, candidate, current)
        assert r.accepted, r.reason
        t, a = _error(r.T_candidate_current, truth)
        assert t < 0.02 and a < 1.0, (candidate + 1, current + 1, t, a)


def test_every_pair_is_recovered_or_rejected_never_wrong(kinect):
    colors = kinect[0]
    features = {i: extract_orb(c) for i, c in enumerate(colors)}
    accepted = 0
    for candidate, current in itertools.permutations(range(5), 2):
        r, truth = _run(kinect, candidate, current, features)
        t, a = _error(r.T_candidate_current, truth) if r.T_candidate_current is not None else (np.nan, np.nan)
        print(f"{candidate + 1}->{current + 1} {'accepted' if r.accepted else 'rejected'}: "
              f"error {t * 100:.1f} cm {a:.2f} deg, matches {r.n_matches}, inliers {r.n_inliers} "
              f"({r.inlier_ratio:.2f}), overlap {r.overlap:.2f}, ncc {r.photometric_ncc:.2f} {r.reason}")
        if r.accepted:
            accepted += 1
            assert t < 0.05 and a < 3.0, (candidate + 1, current + 1, t, a)
            assert r.reason == ""
            assert r.overlap >= 0.5 and r.n_inliers >= 30
        else:
            assert r.reason
    # consecutive pairs 2-3, 3-4, 4-5 overlap enough to be recovered in at least one direction
    assert accepted >= 4


def test_unrelated_frames_are_rejected(kinect, real_data):
    root = real_data / "slambook2_rgbd" / "ch12_dense_rgbd_iclnuim" / "data"
    color = cv2.cvtColor(cv2.imread(str(root / "color" / "1.png")), cv2.COLOR_BGR2RGB)
    depth = cv2.imread(str(root / "depth" / "1.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 5000.0
    icl = Intrinsics(481.2, -480.0, 319.5, 239.5, 640, 480)
    colors, depths, _ = kinect
    for k in range(5):
        r = relocalize(color, depth, icl, colors[k], depths[k], KINECT)
        assert not r.accepted and r.reason


def test_deterministic_across_runs_and_thread_counts(kinect):
    before = cv2.getNumThreads()
    try:
        outs = []
        for threads in (1, 2, 1):
            cv2.setNumThreads(threads)
            r, _ = _run(kinect, 1, 2)
            outs.append(r)
    finally:
        cv2.setNumThreads(before)
    for o in outs[1:]:
        assert o.accepted == outs[0].accepted and o.reason == outs[0].reason
        assert np.array_equal(o.T_candidate_current, outs[0].T_candidate_current)
        assert o.scores() == outs[0].scores()


def test_seed_changes_only_the_sampling(kinect):
    colors, depths, poses = kinect
    a = relocalize(colors[4], depths[4], KINECT, colors[3], depths[3], KINECT, RelocalizationParams(seed=0))
    b = relocalize(colors[4], depths[4], KINECT, colors[3], depths[3], KINECT, RelocalizationParams(seed=7))
    assert a.accepted and b.accepted
    truth = np.linalg.inv(poses[3]) @ poses[4]
    for r in (a, b):
        t, ang = _error(r.T_candidate_current, truth)
        assert t < 0.02 and ang < 1.0


def test_guided_matching_finds_the_matches_the_ratio_test_drops(kinect):
    """Pairs 8-10 deg apart: from the RANSAC pose of the ratio-test matches, search by projection
    finds more true matches and a better pose (ratio test alone: 3.9-8.8 cm off)."""
    colors, depths, poses = kinect
    for candidate, current in ((1, 3), (3, 1), (4, 1)):
        truth = np.linalg.inv(poses[candidate]) @ poses[current]
        args = (colors[current], depths[current], KINECT, colors[candidate], depths[candidate], KINECT)
        plain = relocalize(*args, RelocalizationParams(guided_rounds=0))
        guided = relocalize(*args)
        t_plain, _ = _error(plain.T_candidate_current, truth)
        t, a = _error(guided.T_candidate_current, truth)
        print(candidate + 1, current + 1, "inliers", plain.n_inliers, "->", guided.n_inliers, "error", t_plain, "->", t)
        assert guided.n_inliers > 1.5 * plain.n_inliers, (candidate + 1, current + 1)
        assert t < 0.03 and a < 1.0 and t < 0.7 * t_plain, (candidate + 1, current + 1, t, t_plain)


def test_guided_matching_from_a_wrong_pose_finds_few_matches(kinect):
    colors, depths, poses = kinect
    p = RelocalizationParams()
    fc, fk = extract_orb(colors[4], p.orb), extract_orb(colors[3], p.orb)
    z_c = lift_depth(depths[4], fc.keypoints, p.depth_edge)
    z_k = lift_depth(depths[3], fk.keypoints, p.depth_edge)
    truth = np.linalg.inv(poses[3]) @ poses[4]
    K = KINECT.matrix()
    right = guided_matches(fc, fk, z_c, z_k, truth, K, K, p)
    off = truth.copy()
    off[0, 3] += 0.15
    wrong = guided_matches(fc, fk, z_c, z_k, off, K, K, p)
    print("guided matches at the true pose", len(right[0]), "15 cm off", len(wrong[0]))
    assert len(right[0]) > 200 and len(wrong[0]) < 0.1 * len(right[0])
    for ia, ib in (right, wrong):  # one-to-one
        assert len(set(ia.tolist())) == len(ia) and len(set(ib.tolist())) == len(ib)


def test_mismatched_color_and_depth_is_an_error(kinect):
    colors, depths, _ = kinect
    with pytest.raises(ValueError, match="differ in size"):
        relocalize(colors[0], depths[0][:100], KINECT, colors[1], depths[1], KINECT)


def _textured_wall():
    """A fronto-parallel wall 1.5 m away with a random grey texture, seen by a 160x120 camera."""
    intr = Intrinsics(120.0, 120.0, 79.5, 59.5, 160, 120)
    rng = np.random.default_rng(3)
    texture = cv2.resize(rng.integers(0, 256, (30, 40), dtype=np.uint8), (160, 120), interpolation=cv2.INTER_CUBIC)
    color = np.repeat(texture[:, :, None], 3, axis=2)
    depth = np.full((120, 160), 1.5, np.float32)
    return color, depth, intr


def test_overlap_test_catches_depth_errors_and_ncc_catches_sliding_along_a_wall():
    color, depth, intr = _textured_wall()
    ident = np.eye(4)
    o, o_frame, ncc = overlap_scores(depth, color, intr, depth, color, intr, ident)
    assert o == 1.0 and o_frame == 1.0 and ncc > 0.99
    toward = np.eye(4)
    toward[2, 3] = 0.1  # 10 cm along the view axis: depths disagree by more than tau_d
    o, _, _ = overlap_scores(depth, color, intr, depth, color, intr, toward)
    assert o == 0.0
    slide = np.eye(4)
    slide[0, 3] = 0.1  # 10 cm along the wall: depths still agree, the texture does not
    o, o_frame, ncc = overlap_scores(depth, color, intr, depth, color, intr, slide)
    assert o == 1.0 and o_frame < 1.0
    assert ncc < RelocalizationParams().min_photometric_ncc


def test_intrinsics_of_another_size_are_an_error(kinect):
    colors, depths, _ = kinect
    with pytest.raises(ValueError, match="intrinsics are for 320x240"):
        relocalize(colors[0], depths[0], KINECT.scaled(0.5), colors[1], depths[1], KINECT)


def test_without_verification_wrong_poses_would_be_accepted(kinect):
    """The checks are what keeps the far pairs out: with them off, RANSAC poses 8-12 cm off pass."""
    inf = float("inf")
    lax = RelocalizationParams(min_matches=10, min_inliers=10, min_inlier_ratio=0.0, min_coverage=0.0,
                               max_rms_px=inf, max_sigma_translation=inf, max_sigma_rotation_deg=inf,
                               overlap_ratio=0.0, min_photometric_ncc=-1.0)
    colors, depths, poses = kinect
    wrong = []
    for candidate, current in ((0, 2), (0, 3), (2, 0)):
        strict = relocalize(colors[current], depths[current], KINECT, colors[candidate], depths[candidate], KINECT)
        loose = relocalize(colors[current], depths[current], KINECT, colors[candidate], depths[candidate], KINECT,
                           lax)
        assert not strict.accepted
        t, _ = _error(loose.T_candidate_current, np.linalg.inv(poses[candidate]) @ poses[current])
        if loose.accepted and t > 0.05:
            wrong.append((candidate + 1, current + 1, round(t, 3)))
    print("accepted wrongly without verification:", wrong)
    assert wrong
