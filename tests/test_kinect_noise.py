"""The Kinect-like sensor model of the synthetic source (converters.kinect_noise, --noise kinect)."""
from __future__ import annotations

import numpy as np
import pytest

from converters import kinect_noise as kn
from converters.record import record
from converters.synthetic import SyntheticOptions, SyntheticSource
from gslog.errors import InputError
from gslog.session import open_session


def _flat(z: float, shape=(120, 160), cos=1.0, seed=0):
    color = np.full(shape + (3,), 128, np.uint8)
    return kn.kinect_frame(color, np.full(shape, z, np.float32), np.full(shape, cos), np.random.default_rng(seed))


@pytest.mark.parametrize("z", [1.0, 2.0, 3.0, 4.0])
def test_depth_noise_grows_with_the_square_of_depth_and_is_quantised(z):
    _, d = _flat(z, shape=(240, 320))
    err = d[d > 0].astype(np.float64) - z
    # disparity noise 0.5 units -> 1.425e-3 z^2 m; rounding to whole disparity units adds a
    # uniform error of one step k z^2 (variance step^2 / 12)
    expected = np.hypot(kn.DISPARITY_SIGMA * kn.DISPARITY_K * z**2, kn.DISPARITY_K * z**2 / np.sqrt(12))
    assert abs(err.std() / expected - 1) < 0.1, (err.std(), expected)
    assert abs(err.mean()) < kn.DISPARITY_K * z**2 / 2  # no bias beyond half a quantisation step
    levels = np.unique(d[d > 0])
    assert len(levels) < 20  # a few quantisation levels, not a continuum
    np.testing.assert_allclose(levels * 1000.0, np.rint(levels * 1000.0), atol=1e-3)  # whole millimetres


def test_depth_is_missing_out_of_range_at_grazing_angles_and_behind_silhouettes():
    assert not _flat(0.3)[1].any() and not _flat(5.5)[1].any()
    assert not _flat(2.0, cos=np.cos(np.radians(80)))[1].any()
    assert _flat(2.0, cos=np.cos(np.radians(60)))[1].all()
    depth = np.full((120, 160), 3.0, np.float32)
    depth[:, :80] = 1.0  # a near surface on the left: its shadow falls on the far surface beside it
    _, d = kn.kinect_frame(np.zeros((120, 160, 3), np.uint8), depth, np.ones((120, 160)), np.random.default_rng(0))
    assert (d[:, :80] > 0).all()
    assert not d[:, 80].any() and (d[:, 82:] > 0).all()


def test_exposure_changes_between_frames_and_frames_are_reproducible():
    means = np.array([_flat(2.0, seed=i)[0].mean() for i in range(20)])
    assert means.std() > 1 and np.all(np.abs(means / 128 - 1) < 0.1)  # small changes, frame to frame
    src = SyntheticSource(frames=3, width=64, height=48, trajectory_kind="tour", noise="kinect")
    exact = SyntheticSource(frames=3, width=64, height=48, trajectory_kind="tour")
    first = [(f.color, f.depth) for f in src.frames()]
    again = [(f.color, f.depth) for f in SyntheticSource(frames=3, width=64, height=48, trajectory_kind="tour",
                                                        noise="kinect").frames()]
    for (c1, d1), (c2, d2), f in zip(first, again, exact.frames()):
        assert np.array_equal(c1, c2) and np.array_equal(d1, d2)
        assert not np.array_equal(d1, f.depth)
    assert src.info.input_hash != exact.info.input_hash


def test_record_synthetic_with_the_kinect_model(tmp_path):
    out = tmp_path / "k.mcap"
    record("synthetic", out, options=SyntheticOptions(frames=2, width=64, height=48, noise="kinect"), progress=False)
    exact = tmp_path / "exact.mcap"
    record("synthetic", exact, options=SyntheticOptions(frames=2, width=64, height=48), progress=False)
    with open_session(out) as s, open_session(exact) as e:
        assert s.metadata["input_hash"] != e.metadata["input_hash"]
        depth, exact_depth = next(iter(s.frames())).depth, next(iter(e.frames())).depth
    assert not np.array_equal(depth, exact_depth)
    np.testing.assert_allclose(depth * 1000, np.rint(depth * 1000), atol=1e-3)  # whole millimetres


def test_unknown_noise_model_is_refused():
    with pytest.raises(InputError, match="noise must be one of"):
        SyntheticSource(frames=1, noise="tof")
