"""Loop closure end to end: a drifting synthetic walk round the room, run with and without loop closure.

The session is the synthetic "tour" (a 0.8 m circle looking ahead, 1.25 laps, 128x96). The odometry
drifts honestly, through the tracker alone: started from the last pose (no motion prior), fewer
tracking iterations (40 instead of 120, the one-step convergence test) with a slower rotation step
leave every frame's rotation a little short of converged, so the heading drifts
by tens of degrees over a lap (translation steps are large enough to keep up). Nothing edits poses.
Three runs go side by side: loop closure on in this process (for the back-end's final map), the same
through the CLI (determinism), and ``--set loop.enabled=false`` through the CLI (the baseline).
About 5-6.5 minutes on 2 cores.
"""
from __future__ import annotations

import subprocess

import numpy as np
import pytest
from helpers import start_gslog

from gslog import metrics
from gslog import run_format as R
from gslog.diff import compare_streams, load_record
from gslog.run_reader import open_run
from helpers import DRIFTING, FRAMES, LAPS



def _gslog(*args) -> subprocess.Popen:
    return start_gslog(*args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.fixture(scope="module")
def tour_runs(tmp_path_factory):
    from converters.record import record
    from converters.synthetic import SyntheticOptions
    from gslog.replay import run

    d = tmp_path_factory.mktemp("tour")
    session = d / "tour.mcap"
    record("synthetic", session, options=SyntheticOptions(frames=FRAMES, width=128, height=96, trajectory="tour",
                                                    laps=LAPS), progress=False)
    sets = [x for kv in DRIFTING for x in ("--set", kv)]
    cli_on = _gslog("run", session, "-o", d / "on_cli.mcap", "--no-progress", *sets)
    cli_off = _gslog("run", session, "-o", d / "off.mcap", "--no-progress", *sets, "--set", "loop.enabled=false")
    result = run(session, d / "on.mcap", overrides=DRIFTING, progress=False)
    for p in (cli_on, cli_off):
        _, err = p.communicate(timeout=3600)
        assert p.returncode == 0, err
    return result, d / "on.mcap", d / "on_cli.mcap", d / "off.mcap"


def _keyframe_frames(run) -> dict[int, int]:
    return {k.keyframe_id: k.frame_index for _, k in run.events(R.KEYFRAME_TOPIC) if k.is_keyframe}


def test_the_loop_is_closed_at_the_revisit_and_halves_the_error(tour_runs):
    _, on, _, off = tour_runs
    per_lap = FRAMES / LAPS
    with open_run(on) as run:
        kf_frame = _keyframe_frames(run)
        accepted = [c for _, c in run.events(R.LOOP_CANDIDATE_TOPIC) if c.accepted]
        assert accepted, "no loop was accepted"
        first = accepted[0]
        # detected where the walk comes back: late in the first lap, to a keyframe of its beginning
        assert kf_frame[first.keyframe_id] >= 0.8 * per_lap
        assert kf_frame[first.candidate_keyframe_id] <= 0.2 * per_lap
        edges = [e for _, e in run.events(R.LOOP_EDGE_TOPIC)]
        assert (edges[0].from_keyframe, edges[0].to_keyframe) == (first.candidate_keyframe_id, first.keyframe_id)
        applied = [g for _, g in run.events(R.POSE_GRAPH_TOPIC) if g.applied]
        assert applied and applied[0].error_after < applied[0].error_before
        ate_on = metrics.ate(run.trajectory(), run.ground_truth()).rmse
    with open_run(off) as run:
        assert not run.events(R.LOOP_CANDIDATE_TOPIC) and not run.events(R.POSE_GRAPH_TOPIC)
        ate_off = metrics.ate(run.trajectory(), run.ground_truth()).rmse
    print(f"ATE with loop closure {ate_on:.4f} m, without {ate_off:.4f} m ({ate_on / ate_off:.2f})")
    assert ate_off > 0.05, "the odometry was meant to drift"
    assert ate_on <= 0.5 * ate_off


def test_the_map_rebuilt_after_the_loop_is_the_back_ends_corrected_map(tour_runs):
    result, on, _, _ = tour_runs
    with open_run(on) as run:
        assert run.map_at().equals(result.final_map)
        loop_syncs = [(t, d) for t, d in run.map_deltas() if d.reason == "loop"]
        assert loop_syncs, "a loop correction is recorded as a map sync"
        graph = [g for _, g in run.events(R.POSE_GRAPH_TOPIC) if g.applied][0]
        t_loop, d_loop = loop_syncs[0]
        states = {d.sequence: s for _, d, s in run.map_states()}
        before, after = states[d_loop.sequence - 1], states[d_loop.sequence]
    # every splat moved rigidly with its anchor keyframe: p' = dT[t_c] p
    dT = {int(k): a @ np.linalg.inv(b) for k, b, a in zip(graph.keyframe_ids, graph.poses_before, graph.poses_after)}
    assert np.array_equal(before.ids, after.ids)
    moved = np.stack([dT[int(k)] for k in before.t_c])
    expect = np.einsum("nij,nj->ni", moved[:, :3, :3], before.means) + moved[:, :3, 3]
    np.testing.assert_allclose(after.means, expect, atol=1e-4)
    assert np.abs(after.means - before.means).max() > 0.01, "the correction moved the map"


def test_runs_with_loop_closure_are_deterministic(tour_runs):
    _, on, on_cli, _ = tour_runs
    sa, sb = (load_record(p, with_streams=True).streams for p in (on, on_cli))
    assert R.LOOP_CANDIDATE_TOPIC in sa and R.POSE_GRAPH_TOPIC in sa
    for topic, d in compare_streams(sa, sb).items():
        assert d["first_difference"] is None, (topic, d)
