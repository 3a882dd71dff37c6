"""Loop features independent of the SLAM's resolution (slam.loop.features.loop_features)."""
from __future__ import annotations

import numpy as np

from converters.synthetic import SyntheticSource
from slam.loop import OrbBowDetector, RetrievalParams
from slam.loop.features import LoopFeatureParams, loop_features

REVISIT, PLACES = 118, range(0, 60, 6)  # a 1.25-lap tour of 150 frames: frame 120 is frame 0 again


def _frames(width: int, height: int, which) -> dict:
    src = SyntheticSource(frames=150, width=width, height=height, trajectory_kind="tour", laps=1.25)
    return {i: src.render(src.poses[i])[0] for i in which}


def test_a_scaled_session_sees_the_same_corners_in_its_own_pixels():
    full = _frames(640, 480, [0])[0]
    f1 = loop_features(full, (640, 480))
    f4 = loop_features(full, (160, 120))  # the same session run at --scale 0.25
    assert len(f1) >= LoopFeatureParams().min_keypoints
    assert np.array_equal(f1.descriptors, f4.descriptors)
    np.testing.assert_allclose(f4.keypoints, (f1.keypoints + 0.5) * 0.25 - 0.5)
    assert f4.keypoints.min() >= -0.5 and f4.keypoints[:, 0].max() < 160 and f4.keypoints[:, 1].max() < 120
    assert f4.scales.min() >= 1.0  # never finer than the SLAM pixel whose depth lifts it (no session depth given)


def test_the_corner_threshold_adapts_to_contrast():
    img = _frames(320, 240, [0])[0]
    faint = (128 + (img.astype(np.int16) - 128) // 4).astype(np.uint8)  # a quarter of the contrast
    params = LoopFeatureParams()
    assert len(loop_features(faint, (320, 240), params)) >= params.min_keypoints
    fixed = LoopFeatureParams(min_keypoints=0)  # the first threshold only
    assert len(loop_features(faint, (320, 240), fixed)) < params.min_keypoints


def test_similarity_means_the_same_at_every_image_size():
    best = {}
    for w, h in ((160, 120), (320, 240), (640, 480)):
        imgs = _frames(w, h, [*PLACES, REVISIT])
        det = OrbBowDetector(RetrievalParams(exclude_recent=0))
        for i in PLACES:
            det.add_features(i, loop_features(imgs[i], (w, h)))
        ranked = det.query_features(loop_features(imgs[REVISIT], (w, h)))
        assert ranked[0].kf_id == 0, (w, ranked[:3])
        best[w] = (ranked[0].similarity, ranked[-1].similarity)
    top = [b[0] for b in best.values()]
    assert max(top) / min(top) < 1.5, best
    assert all(b[0] > 3 * b[1] for b in best.values()), best  # far from the places across the room


def test_a_scaled_session_lifts_keypoints_with_its_own_depth():
    """At --scale 0.25 a SLAM pixel's depth is one sample of a 4x4 block: keypoints lifted with the
    session's 640x480 depth keep more matches (fewer fall on a coarse depth edge) and more inliers,
    and the relocalized pose stays right."""
    import math

    import cv2

    from slam.loop.relocalize import RelocalizationParams, relocalize

    src = SyntheticSource(frames=150, width=640, height=480, trajectory_kind="tour", laps=1.25)
    K = src.intrinsics.scaled(0.25)
    (a, b), frames = (125, 6), {}
    for i in (a, b):
        color, depth = src.render(src.poses[i])[:2]
        depth = depth.astype(np.float32)
        small = (cv2.resize(color, (160, 120), interpolation=cv2.INTER_AREA),
                 cv2.resize(depth, (160, 120), interpolation=cv2.INTER_NEAREST_EXACT))
        frames[i] = (color, depth, small)
    truth = np.linalg.inv(src.poses[b]) @ src.poses[a]
    results = {}
    for lifted in (False, True):
        f = {i: loop_features(c, (160, 120), depth=d if lifted else None) for i, (c, d, _) in frames.items()}
        r = relocalize(*frames[a][2], K, *frames[b][2], K, RelocalizationParams(), f[a], f[b])
        assert r.accepted, (lifted, r.reason)
        E = np.linalg.inv(truth) @ r.T_candidate_current
        results[lifted] = (r.n_lifted, r.n_inliers, np.linalg.norm(E[:3, 3]),
                           math.degrees(math.acos(min(1.0, (np.trace(E[:3, :3]) - 1) / 2))))
    (lifted0, inl0, _, _), (lifted1, inl1, t1, r1) = results[False], results[True]
    assert lifted1 > lifted0 and inl1 > 1.1 * inl0, results
    assert t1 < 0.01 and r1 < 0.5, results


def test_an_unscaled_session_lifts_keypoints_as_relocalization_would():
    from slam.loop.features import lift_depth

    src = SyntheticSource(frames=10, width=160, height=120)
    color, depth = src.render(src.poses[0])[:2]
    depth = depth.astype(np.float32)
    with_depth, plain = loop_features(color, (160, 120), depth=depth), loop_features(color, (160, 120))
    np.testing.assert_array_equal(with_depth.keypoints, plain.keypoints)
    np.testing.assert_array_equal(with_depth.scales, plain.scales)  # one session pixel is one SLAM pixel
    np.testing.assert_array_equal(with_depth.depths, lift_depth(depth, plain.keypoints, 0.05))
    assert (with_depth.depths > 0).mean() > 0.5
