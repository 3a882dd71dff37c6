"""A run records where its session is and its content hash; view and diff find it, check it, or refuse it."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from converters.synthetic import SyntheticSource
from gslog.errors import InputError
from gslog.recorder import RunRecorder
from gslog.replay import run_metadata
from gslog.run_format import RUN_METADATA
from gslog.run_reader import find_session, open_run
from gslog.session import open_session, write_session
from slam.config import Config
from slam.events import KeyframeDecision, PoseEstimate


def _make(folder, frames=4, seed=0):
    """A session in folder/data/ and a run of it in folder/runs/ (tracked poses = ground truth + 1 cm, no
    ground truth copied into the run, so diff needs the session for it)."""
    (folder / "data").mkdir(parents=True)
    (folder / "runs").mkdir()
    session = folder / "data" / "s.mcap"
    write_session(SyntheticSource(frames=frames, width=32, height=24, seed=seed), session)
    run = folder / "runs" / "r.mcap"
    with open_session(session) as s:
        meta, frames_ = s.metadata, list(s.frames())
    with RunRecorder(run, {RUN_METADATA: run_metadata(session, meta, Config(), None, run)}) as rec:
        for f in frames_:
            T = f.gt_pose.copy()
            T[:3, 3] += 0.01
            rec.record([PoseEstimate(f.stamp_ns, f.index, T, 5, 0.1, True, np.zeros(2)),
                        KeyframeDecision(f.stamp_ns, f.index, f.index == 0, 0 if f.index == 0 else -1, 0.9, 0.0,
                                         "first" if f.index == 0 else "")])
    return session, run


def test_the_run_records_where_its_session_is(tmp_path):
    session, run = _make(tmp_path)
    with open_run(run) as r:
        meta = r.metadata[RUN_METADATA]
    assert meta["session_path"] == "../data/s.mcap" and meta["session_abspath"] == str(session.resolve())
    assert find_session(run, meta) == (tmp_path / "runs" / "../data/s.mcap", None)
    # the folder moved as a whole: found by the relative location
    moved = tmp_path / "moved"
    shutil.copytree(tmp_path / "data", moved / "data")
    shutil.copytree(tmp_path / "runs", moved / "runs")
    session.unlink()
    found, note = find_session(moved / "runs" / "r.mcap", meta)
    assert found.resolve() == (moved / "data" / "s.mcap").resolve() and note is None
    # only the run moved: found by the absolute location (here: gone, so not found, and said so)
    found, note = find_session(tmp_path / "runs" / "r.mcap", meta)
    assert found is None and str(session.resolve()) in note and "give --session" in note


def test_a_session_with_another_hash_is_refused(tmp_path, gslog_cli):
    session, run = _make(tmp_path / "a")
    other, _ = _make(tmp_path / "b", seed=3)
    with open_run(run) as r:
        meta = r.metadata[RUN_METADATA]
    with pytest.raises(InputError, match="not the session run r.mcap was made from"):
        find_session(run, meta, other)
    shutil.copy(other, session)  # another recording where the run's session was
    r = gslog_cli("view", run, "--save", tmp_path / "v.rrd", "--no-progress")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "content hash differs" in r.stderr


def test_diff_takes_ground_truth_from_the_runs_session(tmp_path, gslog_cli):
    session, run = _make(tmp_path)
    r = gslog_cli("diff", run, run, "--json")
    assert r.returncode == 0, r.stderr
    assert '"from": "' + str(tmp_path / "runs" / "../data/s.mcap") in r.stdout  # found where the run recorded it
    other, _ = _make(tmp_path / "b", seed=3)
    r = gslog_cli("diff", run, run, "--session", other)
    assert r.returncode == 2 and "not the session run r.mcap was made from" in r.stderr
