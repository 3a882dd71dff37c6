"""Trajectory metrics reproduce evo 1.38.1 on real TUM trajectories, and each building block is
checked against a plain re-statement of its definition."""
from __future__ import annotations

import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gslog.errors import InputError
from gslog.metrics import associate, ate, fit_alignment, pose_differences, rpe, umeyama
from gslog.trajectory import Trajectory, matrix_to_quat_xyzw, seconds, quat_xyzw_to_matrix, read_tum, write_tum
from helpers import SHARED_REAL

EVO = SHARED_REAL / "evo_tum_trajectories"


def _expected_blocks():
    """(command, flags, ref, est, stats) for every evo_ape/evo_rpe block of EXPECTED_RESULTS.txt."""
    text = (EVO / "EXPECTED_RESULTS.txt").read_text()
    blocks = []
    for m in re.finditer(r"^\$ (evo_ape|evo_rpe) tum (\S+) (\S+) (-a|-as)\b.*?\n(.*?)(?=^\$|^#|\Z)", text, re.M | re.S):
        stats = dict((k, v) for k, v in re.findall(r"^\s+(\w+)\s+([0-9.]+)\s*$", m.group(5), re.M))
        blocks.append((m.group(1), m.group(4), m.group(2), m.group(3), stats))
    return blocks


BLOCKS = _expected_blocks()


def test_expected_results_parsed():
    assert len(BLOCKS) == 6 and all(len(s) == 7 for *_, s in BLOCKS)


@pytest.mark.parametrize("command,flags,ref,est,stats", BLOCKS, ids=[f"{c}{f}:{e}" for c, f, _, e, _ in BLOCKS])
def test_reproduces_evo_printout(command, flags, ref, est, stats):
    align = "sim3" if flags == "-as" else "se3"
    if command == "evo_ape":
        r = ate(read_tum(EVO / est), read_tum(EVO / ref), align=align, assoc="evo").translation
    else:
        r = rpe(read_tum(EVO / est), read_tum(EVO / ref), delta=1, align=align, assoc="evo").translation
    for name, printed in stats.items():
        assert f"{getattr(r, name):.6f}" == printed, name


def test_issue_values():
    gt, orb = read_tum(EVO / "fr2_desk_groundtruth.txt"), read_tum(EVO / "fr2_desk_ORB.txt")
    r = ate(orb, gt)
    assert len(r.association) == 2174 and abs(r.rmse - 0.008119) <= 5e-7
    assert abs(ate(orb, gt, align="sim3").rmse - 0.006123) <= 5e-7
    r = ate(read_tum(EVO / "freiburg1_xyz-rgbdslam.txt"), read_tum(EVO / "freiburg1_xyz-groundtruth.txt"))
    assert abs(r.rmse - 0.013470) <= 5e-7


def test_tum_association_reproduces_evaluate_ate_line():
    """EXPECTED_RESULTS' own TUM-style line: associate.py 0.02 s, 2223 pairs."""
    text = (EVO / "EXPECTED_RESULTS.txt").read_text()
    gt, orb = read_tum(EVO / "fr2_desk_groundtruth.txt"), read_tum(EVO / "fr2_desk_ORB.txt")
    for scale, align in (("no", "se3"), ("yes", "sim3")):
        line = re.search(rf"^TUM associate 0\.02.*scale={scale} (.*)$", text, re.M).group(1)
        want = dict(re.findall(r"(\w+)=([0-9.]+)", line))
        r = ate(orb, gt, align=align, assoc="tum")
        assert len(r.association) == int(want["pairs"])
        for k in ("rmse", "mean", "median", "std", "min", "max"):
            assert f"{getattr(r.translation, k):.6f}" == want[k], k
        assert f"{r.alignment.scale:.6f}" == want["scale"]


# --- association against the definitions ---------------------------------------------------
def _evo_reference(ref_s, est_s, max_diff):
    """evo.core.sync as written: the shorter list's stamps, np.argmin over the longer, <= max_diff."""
    est_longer = len(est_s) > len(ref_s)
    short, long_ = (ref_s, est_s) if est_longer else (est_s, ref_s)
    i_s, i_l = [], []
    for i, t in enumerate(short):
        d = np.abs(long_ - t)
        j = int(np.argmin(d))
        if d[j] <= max_diff:
            i_s.append(i)
            i_l.append(j)
    return (i_s, i_l) if est_longer else (i_l, i_s)


def _tum_reference(ref_s, est_s, max_diff):
    """TUM associate.py as written (on indices, so duplicate stamps stay distinct)."""
    cands = sorted((abs(a - b), a, b, i, j) for i, a in enumerate(ref_s) for j, b in enumerate(est_s)
                   if abs(a - b) < max_diff)
    fa, fb, out = set(range(len(ref_s))), set(range(len(est_s))), []
    for _, a, b, i, j in cands:
        if i in fa and j in fb:
            fa.remove(i)
            fb.remove(j)
            out.append((a, b, i, j))
    out.sort()
    return [o[2] for o in out], [o[3] for o in out]


def _traj(stamps_ns):
    return Trajectory(np.asarray(stamps_ns, np.int64), np.tile(np.eye(4), (len(stamps_ns), 1, 1)))


@pytest.mark.parametrize("seed", range(4))
def test_association_matches_definitions(seed):
    rng = np.random.default_rng(seed)
    base = 1_305_031_102_000_000_000
    ref = base + np.sort(rng.integers(0, 3_000_000_000, 120)) // 1000 * 1000
    est = base + np.sort(rng.integers(0, 3_000_000_000, 90)) // 1000 * 1000
    est[5] = est[4]                                    # a duplicate stamp
    est[10] = ref[20] + 5_000_000                      # exactly 5 ms from two reference stamps
    ref[21] = ref[20] + 10_000_000
    est = est if seed % 2 else rng.permutation(est)    # order must not matter
    for method, window in (("evo", 0.01), ("tum", 0.02), ("evo", 0.004)):
        a = associate(_traj(ref), _traj(est), method, window if window != 0.01 else None)
        fn = _evo_reference if method == "evo" else _tum_reference
        want = fn(seconds(ref), seconds(est), window)
        assert a.ref_idx.tolist() == want[0] and a.est_idx.tolist() == want[1], method
    with pytest.raises(ValueError, match="no matching stamps"):
        associate(_traj(ref), _traj(ref + 60 * 10**9))


# --- alignment, ATE, RPE --------------------------------------------------------------------
def _random_trajectory(rng, n=50):
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=rng.integers(1 << 31)).as_matrix()
    poses[:, :3, 3] = np.cumsum(rng.normal(0, 0.1, (n, 3)), axis=0)
    return Trajectory(np.arange(n, dtype=np.int64) * 33_333_333, poses)


def test_umeyama_recovers_sim3_and_se3():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(40, 3))
    r = Rotation.random(random_state=3).as_matrix()
    y = 1.7 * x @ r.T + [1.0, -2.0, 0.5]
    rr, t, c = umeyama(x, y, with_scale=True)
    assert np.allclose(rr, r, atol=1e-12) and np.allclose(t, [1.0, -2.0, 0.5]) and abs(c - 1.7) < 1e-12
    rr, t, c = umeyama(x, x @ r.T + 3.0, with_scale=False)
    assert np.allclose(rr, r, atol=1e-12) and c == 1.0
    with pytest.raises(ValueError, match="degenerate"):
        umeyama(np.ones((5, 3)), np.ones((5, 3)), with_scale=False)


def test_ate_is_zero_for_a_transformed_copy_and_sees_noise():
    rng = np.random.default_rng(1)
    ref = _random_trajectory(rng)
    g = np.eye(4)
    g[:3, :3] = Rotation.random(random_state=7).as_matrix()
    g[:3, 3] = [4.0, 5.0, 6.0]
    moved = Trajectory(ref.stamps_ns, np.linalg.inv(g) @ ref.poses)
    res = ate(moved, ref)
    assert res.rmse < 1e-12 and res.rotation.max < 1e-9
    assert np.allclose(res.alignment.matrix(), g, atol=1e-12)
    scaled = moved.poses.copy()
    scaled[:, :3, 3] *= 0.5
    assert ate(Trajectory(ref.stamps_ns, scaled), ref, align="sim3").rmse < 1e-12
    assert ate(Trajectory(ref.stamps_ns, scaled), ref, align="se3").rmse > 0.01
    noisy = ref.poses.copy()
    noisy[:, :3, 3] += rng.normal(0, 0.01, (len(ref), 3))
    res = ate(Trajectory(ref.stamps_ns, noisy), ref, align="none")
    assert np.isclose(res.rmse, np.sqrt(np.mean(np.sum((noisy[:, :3, 3] - ref.positions) ** 2, axis=1))))


def test_rpe_definition():
    rng = np.random.default_rng(2)
    ref = _random_trajectory(rng, 30)
    assert rpe(ref, ref).translation.max < 1e-12
    # one bad step: the estimate jumps 5 cm (in the camera frame) between frames 9 and 10
    kick = np.eye(4)
    kick[:3, 3] = [0.05, 0.0, 0.0]
    est = ref.poses.copy()
    rel = np.linalg.inv(ref.poses[9]) @ ref.poses[10:]
    est[10:] = ref.poses[9] @ kick @ rel
    r = rpe(Trajectory(ref.stamps_ns, est), ref)
    assert r.translation.count == 29 and np.isclose(r.translation.max, 0.05) and np.isclose(r.translation.sse, 0.05**2)
    r2 = rpe(Trajectory(ref.stamps_ns, est), ref, delta=2)
    assert r2.translation.count == 14 and np.isclose(r2.translation.sse, 0.05**2)
    with pytest.raises(ValueError):
        rpe(ref, ref, delta=0)


def test_pose_differences_raw():
    rng = np.random.default_rng(3)
    a = _random_trajectory(rng, 10)
    p = a.poses.copy()
    p[4, :3, 3] += [0.0, 0.3, 0.4]
    p[6, :3, :3] = p[6, :3, :3] @ Rotation.from_euler("z", 2.0, degrees=True).as_matrix()
    d = pose_differences(a, Trajectory(a.stamps_ns, p))
    assert np.isclose(d.translation_m[4], 0.5) and np.isclose(d.rotation_deg[6], 2.0)
    assert np.count_nonzero(d.translation_m) == 1 and np.count_nonzero(d.rotation_deg > 1e-9) == 1


def test_fit_alignment_none_is_identity():
    al = fit_alignment(np.zeros((3, 3)), np.ones((3, 3)), "none")
    assert np.array_equal(al.matrix(), np.eye(4))


# --- TUM files ------------------------------------------------------------------------------
def test_tum_round_trip_exact(tmp_path):
    src = read_tum(EVO / "freiburg1_xyz-rgbdslam.txt")
    write_tum(tmp_path / "t.txt", src)
    back = read_tum(tmp_path / "t.txt")
    assert np.array_equal(back.stamps_ns, src.stamps_ns)
    assert np.array_equal(back.positions, src.positions)
    assert np.abs(back.rotations - src.rotations).max() < 1e-14
    first = [ln for ln in (tmp_path / "t.txt").read_text().splitlines() if not ln.startswith("#")][0]
    assert first.split()[0] == "1305031102.160407"
    # evo parses the stamp text itself; ours is the same float
    assert float(first.split()[0]) == back.seconds()[0]


def test_tum_reader_accepts_comments_commas_and_rejects_bad_lines(tmp_path):
    f = tmp_path / "a.txt"
    f.write_text("# header\n\n1.5,1,2,3,0,0,0,2\n2.000000001 1 2 3 0 0 0 1\n")
    t = read_tum(f)
    assert t.stamps_ns.tolist() == [1_500_000_000, 2_000_000_001]
    assert np.allclose(t.poses[0], [[1, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]])
    for body, problem in (("1 2 3\n", "line 1: expected 8"), ("1 2 3 4 x 0 0 1\n", "not a number"),
                          ("1 2 3 4 0 0 0 0\n", "zero quaternion"), ("# only\n", "no poses"),
                          ("1 nan 3 4 0 0 0 1\n", "non-finite")):
        f.write_text(body)
        with pytest.raises(InputError, match=problem):
            read_tum(f)
    with pytest.raises(InputError, match="no such file"):
        read_tum(tmp_path / "missing.txt")


def test_quaternion_conversions_match_scipy():
    q = Rotation.random(500, random_state=5).as_quat()
    q[:3] = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]]  # each Shepperd branch
    m = quat_xyzw_to_matrix(q * 3.0)
    assert np.abs(m - Rotation.from_quat(q).as_matrix()).max() < 1e-15
    back = matrix_to_quat_xyzw(m)
    q[q[:, 3] < 0] *= -1
    assert np.abs(back - q).max() < 1e-15 and np.all(back[:, 3] >= 0)
