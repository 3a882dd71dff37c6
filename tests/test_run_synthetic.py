"""`gslog run` on synthetic sessions: accuracy, determinism, and the map rebuilt from the run file.

The issue's check is a noise-free 60-frame 160x120 session with the default config: its accuracy and
rebuilt map run by default (one run, ~1.5 min); two-run determinism on it is marked slow and is checked
on a tiny session with fast settings by default.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import TINY, run_gslog

from gslog import run_format as R
from gslog.diff import compare_streams, load_record
from gslog.run_reader import open_run

def _record(path, frames, width, height):
    from converters.record import record

    from converters.synthetic import SyntheticOptions

    record("synthetic", path, options=SyntheticOptions(frames=frames, width=width, height=height), progress=False)
    return path


def _two_runs(d, session, overrides, timeout):
    """Run A through the library (to get the back-end's final map), run B through the CLI."""
    from gslog.replay import run

    a = run(session, d / "a.mcap", overrides=overrides, progress=False)
    sets = [x for kv in overrides for x in ("--set", kv)]
    r = run_gslog("run", session, "-o", d / "b.mcap", "--json", "--no-progress", *sets, timeout=timeout)
    assert r.returncode == 0, r.stderr
    return a, d / "a.mcap", d / "b.mcap", json.loads(r.stdout)


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory, tiny_session):
    return _two_runs(tmp_path_factory.mktemp("tiny_runs"), tiny_session, TINY, timeout=600)


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """One run of the issue's session through the CLI's code path (about 1.5 min on 2 cores)."""
    from gslog.replay import run

    d = tmp_path_factory.mktemp("full_run")
    session = _record(d / "s.mcap", 60, 160, 120)
    return run(session, d / "a.mcap", progress=False), d / "a.mcap"


@pytest.fixture(scope="module")
def full_runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("full_runs")
    session = _record(d / "s.mcap", 60, 160, 120)
    return (*_two_runs(d, session, [], timeout=7200), session)


# --- checks shared by both sizes --------------------------------------------------------------
def check_identical_but_timing(a_path, b_path):
    sa, sb = (load_record(p, with_streams=True).streams for p in (a_path, b_path))
    assert R.TIMING_TOPIC not in sa and set(sa) == set(sb)
    assert {R.POSE_TOPIC, R.TRACKING_TOPIC, R.KEYFRAME_TOPIC, R.MAP_DELTA_TOPIC} <= set(sa)
    for topic, d in compare_streams(sa, sb).items():
        assert d["first_difference"] is None, (topic, d)
    r = run_gslog("diff", a_path, b_path)  # no tolerance given: B must reproduce A
    assert r.returncode == 0, r.stdout + r.stderr


def check_rebuilt_map(result, path):
    with open_run(path) as run:
        rebuilt = run.map_at()
        assert len(rebuilt) == result.splats > 0
        assert rebuilt.equals(result.final_map)  # ids and every parameter, exactly
        states = {d.sequence: (t, s) for t, d, s in run.map_states()}
        assert states[max(states)][1].equals(result.final_map)
        snapshots = run.events(R.MAP_SNAPSHOT_TOPIC)  # with record.snapshot_every (the tiny runs' 2; default 0)
        for t, snap in snapshots:  # every snapshot is the map its deltas give
            assert snap.splats.equals(states[snap.sequence][1])
            assert run.map_at(t).equals(states[max(s for s, (ts, _) in states.items() if ts <= t)][1])


def check_summary(result, cli_json):
    assert cli_json["frames"] == result.frames and cli_json["splats"] == result.splats
    assert cli_json["keyframes"] == result.keyframes >= 1
    assert cli_json["ate"]["translation_m"]["rmse"] == result.ate.rmse


# --- tiny session, fast settings ----------------------------------------------------------------
def test_tiny_two_runs_identical_but_timing(tiny_runs):
    _, a, b, _ = tiny_runs
    check_identical_but_timing(a, b)


def test_tiny_rebuilt_map_equals_the_back_ends(tiny_runs):
    result, a, _, _ = tiny_runs
    check_rebuilt_map(result, a)


def test_tiny_summary_from_the_cli_matches_the_library(tiny_runs):
    result, _, _, cli = tiny_runs
    check_summary(result, cli)


# --- the session: 60 frames at 160x120, noise-free, default config ---------------------
def test_synthetic_run_is_accurate_to_a_centimetre(full_run):
    result, a = full_run
    assert result.frames == 60
    assert result.ate is not None and result.ate.rmse <= 0.01, f"ATE RMSE {result.ate.rmse:.4f} m"
    from gslog import metrics

    with open_run(a) as run:  # the same number from the run file alone
        assert metrics.ate(run.trajectory(), run.ground_truth()).rmse == pytest.approx(result.ate.rmse, abs=1e-12)


@pytest.mark.slow
def test_synthetic_two_runs_identical_but_timing(full_runs):
    _, a, b, _, _ = full_runs
    check_identical_but_timing(a, b)


def test_synthetic_rebuilt_map_equals_the_back_ends(full_run):
    result, a = full_run
    check_rebuilt_map(result, a)


@pytest.mark.slow
def test_synthetic_summary_from_the_cli_matches_the_library(full_runs):
    result, _, _, cli, _ = full_runs
    check_summary(result, cli)


@pytest.mark.slow
def test_synthetic_other_seed_differs(full_runs, tmp_path):
    _, a, _, _, session = full_runs
    r = run_gslog("run", session, "-o", tmp_path / "seed1.mcap", "--seed", "1", "--frames", "2", "--no-progress",
                  timeout=3600)
    assert r.returncode == 0, r.stderr
    sa, sb = (load_record(p, with_streams=True).streams for p in (a, tmp_path / "seed1.mcap"))
    first = compare_streams(sa, sb)[R.MAP_DELTA_TOPIC]["first_difference"]
    assert first is not None and first["index"] == 0
    assert np.array_equal([t for t, _ in sa[R.GROUND_TRUTH_TOPIC][:2]], [t for t, _ in sb[R.GROUND_TRUTH_TOPIC]])
