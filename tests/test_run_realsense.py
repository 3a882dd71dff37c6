"""Real sensor data: the D435 recording → session → run; splats only where the depth is valid, no NaN anywhere."""
from __future__ import annotations

import numpy as np
import pytest

from gslog import run_events as E
from gslog import run_format as R
from gslog.mcap_io import McapReader
from gslog.replay import FramePreparer
from gslog.run_reader import open_run
from gslog.session import open_session
from helpers import has_nan

BAG = "librealsense_bag/single_depth_color_640x480.bag"
SCALE = 0.25  # 160x120: the run stays a few seconds on CPU


@pytest.fixture(scope="module")
def d435_run(tmp_path_factory):
    from helpers import SHARED_REAL

    if not (SHARED_REAL / BAG).is_file():
        pytest.skip(f"real test data not present at {SHARED_REAL / BAG}")
    pytest.importorskip("converters.realsense")
    from converters.record import record
    from gslog.replay import run

    d = tmp_path_factory.mktemp("d435")
    record(str(SHARED_REAL / BAG), d / "session.mcap", progress=False)
    result = run(d / "session.mcap", d / "run.mcap", overrides=[f"input.scale={SCALE}", "mapping.first_iterations=40"],
                 progress=False)
    return d / "session.mcap", d / "run.mcap", result


def test_d435_session_runs_to_the_end(d435_run):
    session, run_path, result = d435_run
    with open_session(session) as s:
        frames = s.frame_count
    assert result.frames == frames >= 1 and not result.interrupted
    assert result.ate is None and "no ground truth" in result.ate_unavailable
    with open_run(run_path) as run:
        assert run.metadata[R.RUN_METADATA]["source_format"] == "realsense-bag"
        assert run.config["preset"] == "realsense" and run.config["tracking"]["depth_weight"] == 1.0
        assert len(run.trajectory()) == frames
        assert run.map_at().equals(result.final_map)


def test_splats_only_where_the_depth_is_valid(d435_run):
    session, run_path, result = d435_run
    with open_session(session) as s:
        prep = FramePreparer(s.calibration, SCALE)
        frame = prep(next(s.frames()))
    depth, k = frame.depth, prep.intrinsics
    holes = depth == 0
    assert 0.01 < holes.mean() < 0.9  # real holes to avoid
    with open_run(run_path) as run:
        (_, first), = run.events(R.MAP_DELTA_TOPIC)[:1]
        T_wc = run.trajectory().poses[0]
    splats = first.added
    assert first.reason == "init" and len(splats) > 50
    # into the first keyframe's camera
    p = (np.linalg.inv(T_wc) @ np.c_[splats.means, np.ones(len(splats))].T)[:3].T
    assert np.all(p[:, 2] > 0)
    u = np.rint(k.fx * p[:, 0] / p[:, 2] + k.cx).astype(int)
    v = np.rint(k.fy * p[:, 1] / p[:, 2] + k.cy).astype(int)
    inside = (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)
    assert inside.all()
    # mapping moves splats a little: each must still sit on (or next to) a pixel with valid depth
    valid_near = np.zeros_like(holes)
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            valid_near |= np.roll(~holes, (dv, du), axis=(0, 1))
    assert valid_near[v, u].all()
    measured = depth[v, u]
    close = (measured > 0) & (np.abs(p[:, 2] - measured) < 0.05)
    assert close.mean() > 0.9
    assert len(splats) <= (~holes).sum()


def test_no_nan_anywhere_in_the_run_file(d435_run):
    _, run_path, _ = d435_run
    with McapReader(run_path) as r:
        n = 0
        for m in r.raw_messages():
            msg = E.decode(m.schema.name, m.data, m.schema.data.decode())
            assert not has_nan(msg), m.topic
            n += 1
        assert n > 0
    with open_run(run_path) as run:
        for _, e in run.events(R.TRACKING_TOPIC)[1:]:
            assert np.isfinite(e.loss)  # every tracked frame reports its loss (absent only for the first)
