"""Appearance retrieval: on real frames the most similar keyframe is the overlapping one."""
from __future__ import annotations


import cv2
import numpy as np
import pytest

from slam.loop import RetrievalCandidate, LoopDetector, OrbBowDetector, RetrievalParams, extract_orb
from slam.types import Intrinsics
from helpers import SHARED_REAL

REAL = SHARED_REAL / "slambook2_rgbd"
KINECT = Intrinsics(518.0, 519.0, 325.5, 253.5, 640, 480)
ALL = RetrievalParams(exclude_recent=0)


def _colors(folder):
    root = REAL / folder
    if not root.is_dir():
        pytest.skip(f"real test data not present at {root}")
    return [cv2.cvtColor(cv2.imread(str(root / "color" / f"{i}.png")), cv2.COLOR_BGR2RGB) for i in range(1, 6)]


@pytest.fixture(scope="module")
def kinect():
    """ORB features of the five slambook2 ch5 Kinect frames, keyed 1..5 like their files."""
    return {i + 1: extract_orb(c) for i, c in enumerate(_colors("ch5_rgbd_kinect"))}


def _detector(features, ids, params=ALL):
    det = OrbBowDetector(params)
    for i in ids:
        det.add_features(i, features[i])
    return det


def test_held_out_kinect_frame_retrieves_its_overlapping_neighbour(kinect):
    # frames 4 and 5 overlap most (0.67 of depth agrees under the true poses); 1 overlaps 2 most
    det = _detector(kinect, [1, 2, 3, 4])
    ranked = det.query_features(kinect[5])
    print("query 5:", [(c.kf_id, round(c.similarity, 4)) for c in ranked])
    assert [c.kf_id for c in ranked][0] == 4
    det = _detector(kinect, [2, 3, 4, 5])
    ranked = det.query_features(kinect[1])
    print("query 1:", [(c.kf_id, round(c.similarity, 4)) for c in ranked])
    assert ranked[0].kf_id == 2
    assert all(c.similarity > 0.0 for c in ranked)
    assert [c.similarity for c in ranked] == sorted((c.similarity for c in ranked), reverse=True)


def test_kinect_similarity_follows_the_sequence(kinect):
    det = _detector(kinect, [1, 2, 3, 4, 5])
    best = {}
    for a in range(1, 6):
        others = {b: det.similarity(a, b) for b in range(1, 6) if b != a}
        best[a] = max(others, key=others.get)
        assert det.similarity(a, a) == pytest.approx(1.0)
    print("best match per keyframe:", best)
    assert best == {1: 2, 2: 3, 3: 4, 4: 5, 5: 4}


def test_icl_nuim_frames_1_and_3_find_each_other():
    # of the five ICL-NUIM frames only 1 and 3 share textured surfaces (frames 4, 5 show bare walls)
    features = {i + 1: extract_orb(c) for i, c in enumerate(_colors("ch12_dense_rgbd_iclnuim/data"))}
    det = _detector(features, [1, 2, 4, 5])
    assert det.query_features(features[3])[0].kf_id == 1
    det = _detector(features, [2, 3, 4, 5])
    assert det.query_features(features[1])[0].kf_id == 3


def test_most_recent_keyframes_are_never_candidates(kinect):
    det = _detector(kinect, [1, 2, 3, 4, 5], RetrievalParams(exclude_recent=2))
    assert {c.kf_id for c in det.query_features(kinect[5])} == {1, 2, 3}
    assert [c.kf_id for c in det.query_features(kinect[5], top_k=1)] == [3]
    few = _detector(kinect, [1, 2], RetrievalParams(exclude_recent=2))
    assert few.query_features(kinect[5]) == []
    high = _detector(kinect, [1, 2, 3, 4], RetrievalParams(exclude_recent=0, min_similarity=0.05))
    assert [c.kf_id for c in high.query_features(kinect[5])] == [4]


def test_scores_are_deterministic_across_runs_and_thread_counts():
    colors = _colors("ch5_rgbd_kinect")
    before = cv2.getNumThreads()
    runs = []
    try:
        for threads in (1, 2):
            cv2.setNumThreads(threads)
            det: LoopDetector = OrbBowDetector(ALL)
            for i, c in enumerate(colors[:4]):
                det.add_keyframe(i, c, np.zeros(c.shape[:2], np.float32), KINECT)
            runs.append(det.query(colors[4], np.zeros(colors[4].shape[:2], np.float32), KINECT))
    finally:
        cv2.setNumThreads(before)
    assert runs[0] == runs[1]
    assert all(isinstance(c, RetrievalCandidate) for c in runs[0])


def test_duplicate_keyframe_is_refused(kinect):
    det = _detector(kinect, [1])
    with pytest.raises(ValueError, match="already indexed"):
        det.add_features(1, kinect[1])


def _reference_kmajority(bits, k, iterations, rng):
    """k-majority clustering spelled out over Python ints: the same k-means++ draws, then per cluster and
    bit a vote of its members, each descriptor to its nearest centre (ties: the first)."""
    n = len(bits)
    ints = [int.from_bytes(b.tobytes(), "big") for b in bits]

    def nearest(x, centres):
        return min(range(len(centres)), key=lambda j: ((x ^ centres[j]).bit_count(), j))

    first = int(rng.integers(n))
    centres = [ints[first]]
    d = np.array([float((x ^ centres[0]).bit_count()) for x in ints])
    for _ in range(1, k):
        w = d**2
        if w.sum() == 0:
            break
        nxt = int(rng.choice(n, p=w / w.sum()))
        centres.append(ints[nxt])
        d = np.minimum(d, [(x ^ ints[nxt]).bit_count() for x in ints])
    assign = [nearest(x, centres) for x in ints]
    for _ in range(iterations):
        for j in range(len(centres)):
            members = [x for x, a in zip(ints, assign) if a == j]
            if members:
                centres[j] = sum(1 << b for b in range(256) if 2 * sum(m >> b & 1 for m in members) >= len(members))
        new = [nearest(x, centres) for x in ints]
        if new == assign:
            break
        assign = new
    return np.array([np.frombuffer(c.to_bytes(32, "big"), np.uint8) for c in centres]), np.array(assign)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_vocabulary_clustering_matches_a_plain_reference(seed):
    from slam.loop.retrieval import _kmajority

    rng = np.random.default_rng(seed)
    modes = rng.integers(0, 256, (12, 32), dtype=np.uint8)
    flips = np.packbits(rng.uniform(size=(300, 256)) < 0.15, axis=1)
    bits = modes[rng.integers(0, len(modes), 300)] ^ flips
    centres, assign = _kmajority(bits, 10, 10, np.random.default_rng(seed + 10))
    ref_centres, ref_assign = _reference_kmajority(bits, 10, 10, np.random.default_rng(seed + 10))
    np.testing.assert_array_equal(centres, ref_centres)
    np.testing.assert_array_equal(assign, ref_assign)
    assert len(np.unique(assign)) > 5  # the test clusters, it does not only seed


def test_the_vocabulary_is_retrained_each_time_the_keyframe_count_doubles(kinect):
    det = OrbBowDetector(RetrievalParams(exclude_recent=0, freeze_after=4))
    seen = []
    for i in (1, 2, 3, 4, 5, 1, 2, 3, 4):
        det.add_features(len(det), kinect[i])
        seen.append(det.trained_at)
    assert seen == [1, 2, 2, 4, 4, 4, 4, 4, 4]  # at 1, 2 and 4 keyframes, then frozen (freeze_after)
