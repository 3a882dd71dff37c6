"""Loop closure end to end, with the default loop settings: a drifting synthetic walk round the room.

The session is the synthetic "tour" (a 0.8 m circle looking ahead, 1.25 laps, 128x96). The odometry
drifts honestly, through the tracker alone: started from the last pose (no motion prior), fewer
tracking iterations (40 instead of 120, every one on every pixel, the one-step convergence test) with a slower rotation step
leave every frame's rotation a little short of converged, so the heading drifts
by tens of degrees over a lap (translation steps are large enough to keep up). Nothing edits poses,
and nothing in ``loop.*`` is changed: the loop has to be found and verified by the defaults.
Runs side by side: loop closure on in this process (for the back-end's final map), the same
through the CLI (determinism), ``--set loop.enabled=false`` through the CLI (the baseline); with
``-m slow`` also the revisit trigger alone (``loop.retrieval=false``; tests/test_slam_loop.py has the
default suite's revisit test). Measured with the published map's default grids (issue 11; the centres on
2^-10 m, the grid of this 128x96 camera): ATE 0.101 m with loop closure, 0.213 m without (0.474; on 2^-11 m
0.105 / 0.214, 0.491; on 2^-9 m 0.505; on the coarser grids first proposed 0.51, on full precision before the
merge 0.103 / 0.238 m); the three runs take ~5 minutes on a quiet 2-core machine.
And with the default config throughout, the accuracy benchmark's closed "loop" at 160x120 (40 s): its
revisits are views 10-28 deg apart, which relocalization closes through guided matching and makes
exact through ICP.
"""
from __future__ import annotations

import json
import math
import subprocess

import numpy as np
import pytest

from gslog import metrics
from gslog import run_format as R
from gslog.diff import compare_streams, load_record
from gslog.evaluation import loop_truth
from gslog.run_reader import open_run
from helpers import DRIFTING, FRAMES, LAPS, start_gslog

REVISIT_ONLY = ["loop.retrieval=false"]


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
    cli = {name: _gslog("run", session, "-o", d / f"{name}.mcap", "--no-progress", *sets,
                        *[x for kv in extra for x in ("--set", kv)])
           for name, extra in (("on_cli", []), ("off", ["loop.enabled=false"]))}
    result = run(session, d / "on.mcap", overrides=DRIFTING, progress=False)
    for p in cli.values():
        _, err = p.communicate(timeout=3600)
        assert p.returncode == 0, err
    return result, d


@pytest.fixture(scope="module")
def revisit_run(tour_runs):
    """The same walk with retrieval off: the revisit trigger is the only source of candidates."""
    from gslog.replay import run

    d = tour_runs[1]
    run(d / "tour.mcap", d / "revisit.mcap", overrides=DRIFTING + REVISIT_ONLY, progress=False)
    return d / "revisit.mcap"


def _keyframes(run) -> dict[int, tuple[int, int]]:
    """keyframe id -> (frame index, stamp)."""
    return {k.keyframe_id: (k.frame_index, k.stamp_ns) for _, k in run.events(R.KEYFRAME_TOPIC) if k.is_keyframe}


def _accepted_at_the_revisit(run) -> list:
    """Accepted loops, each asserted to be a true one: late in the first lap back to its beginning,
    with a relative pose within 5 cm / 2 deg of the ground truth's."""
    per_lap = FRAMES / LAPS
    kf = _keyframes(run)
    accepted = [c for _, c in run.events(R.LOOP_CANDIDATE_TOPIC) if c.accepted]
    assert accepted, "no loop was accepted"
    first = accepted[0]
    assert kf[first.keyframe_id][0] >= 0.8 * per_lap
    assert kf[first.candidate_keyframe_id][0] <= 0.2 * per_lap
    truth = loop_truth(accepted, {k: stamp for k, (_, stamp) in kf.items()}, run.ground_truth())
    assert len(truth) == len(accepted)
    for x in truth:
        c = x.candidate
        assert not x.false, f"false loop {c.candidate_keyframe_id}->{c.keyframe_id}: {x.pose_error_m:.3f} m {x.pose_error_deg:.2f} deg"
    return accepted


def test_the_loop_is_closed_at_the_revisit_and_halves_the_error(tour_runs):
    _, d = tour_runs
    with open_run(d / "on.mcap") as run:
        first = _accepted_at_the_revisit(run)[0]
        edges = [e for _, e in run.events(R.LOOP_EDGE_TOPIC)]
        assert (edges[0].from_keyframe, edges[0].to_keyframe) == (first.candidate_keyframe_id, first.keyframe_id)
        applied = [g for _, g in run.events(R.POSE_GRAPH_TOPIC) if g.applied]
        assert applied and applied[0].error_after < applied[0].error_before
        ate_on = metrics.ate(run.trajectory(), run.ground_truth()).rmse
    with open_run(d / "off.mcap") as run:
        assert not run.events(R.LOOP_CANDIDATE_TOPIC) and not run.events(R.POSE_GRAPH_TOPIC)
        ate_off = metrics.ate(run.trajectory(), run.ground_truth()).rmse
    print(f"ATE with loop closure {ate_on:.4f} m, without {ate_off:.4f} m ({ate_on / ate_off:.2f})")
    assert ate_off > 0.05, "the odometry was meant to drift"
    assert ate_on <= 0.5 * ate_off


@pytest.mark.slow
def test_the_revisit_trigger_alone_closes_the_loop(revisit_run):
    with open_run(revisit_run) as run:
        candidates = [c for _, c in run.events(R.LOOP_CANDIDATE_TOPIC)]
        assert candidates and all(c.trigger == "revisit" for c in candidates)
        accepted = _accepted_at_the_revisit(run)
        assert all(math.isnan(c.similarity) for c in accepted)
        # the revisited place's splats were inactive: the trigger renders the inactive map only
        assert [g for _, g in run.events(R.POSE_GRAPH_TOPIC) if g.applied]


def test_the_map_rebuilt_after_the_loop_is_the_back_ends_corrected_map(tour_runs):
    result, d = tour_runs
    with open_run(d / "on.mcap") as run:
        assert run.map_at().equals(result.final_map)
        loop_syncs = [(t, s) for t, s in run.map_deltas() if s.reason == "loop"]
        assert loop_syncs, "a loop correction is recorded as a map sync"
        graph = [g for _, g in run.events(R.POSE_GRAPH_TOPIC) if g.applied][0]
        t_loop, d_loop = loop_syncs[0]
        states = {s.sequence: m for _, s, m in run.map_states()}
        before, after = states[d_loop.sequence - 1], states[d_loop.sequence]
        config = run.metadata[R.CONFIG_METADATA]
    # every published splat moved rigidly with its anchor keyframe, p' = dT[t_c] p, back on the means
    # grid (slam.publish.follow); a splat the optimiser moved past the deadband meanwhile is re-published,
    # within the deadband of the optimiser's, whose own splat moved rigidly from within the deadband of p
    dT = {int(k): a @ np.linalg.inv(b) for k, b, a in zip(graph.keyframe_ids, graph.poses_before, graph.poses_after)}
    assert np.array_equal(before.ids, after.ids)
    moved = np.stack([dT[int(k)] for k in before.t_c])
    expect = np.einsum("nij,nj->ni", moved[:, :3, :3], before.means) + moved[:, :3, 3]
    q, band = 2.0 ** -json.loads(config["publish.means_bits"]), json.loads(config["publish.deadband"])
    error = np.abs(after.means - expect).max(axis=1)
    # a row held while inactive (slam.publish) and active again at this sync is published anew, at the
    # optimiser's value, which mapping may have moved far while the row was held
    kept = before.active | ~after.active
    assert error[kept].max() <= (2 * band + 1) * q + 1e-4
    assert error[~before.active & ~after.active].max(initial=0) <= 0.5 * q + 1e-5  # held rows only follow
    followed = error <= 0.5 * q + 1e-5  # moved and rounded, not re-published
    assert followed.mean() > 0.5, followed.mean()
    assert np.abs(after.means - before.means).max() > 0.01, "the correction moved the map"


def test_runs_with_loop_closure_are_deterministic(tour_runs):
    _, d = tour_runs
    sa, sb = (load_record(p, with_streams=True).streams for p in (d / "on.mcap", d / "on_cli.mcap"))
    assert R.LOOP_CANDIDATE_TOPIC in sa and R.POSE_GRAPH_TOPIC in sa
    for topic, diff in compare_streams(sa, sb).items():
        assert diff["first_difference"] is None, (topic, diff)


@pytest.fixture(scope="module")
def closed_loop_run(tmp_path_factory):
    """benchmarks/accuracy.py's "loop" at 160x120, noise-free, the default config: the camera comes back
    0.2-0.6 m and 10-28 deg from where it started, views the ratio test alone matched too thinly."""
    from converters.record import record
    from converters.synthetic import SyntheticOptions
    from gslog.replay import run

    d = tmp_path_factory.mktemp("closed_loop")
    session = d / "loop.mcap"
    record("synthetic", session, options=SyntheticOptions(frames=120, width=160, height=120, trajectory="loop"),
           progress=False)
    run(session, d / "on.mcap", progress=False)
    return d / "on.mcap"


def test_a_closed_loop_closes_with_the_default_config_and_exact_edges(closed_loop_run):
    with open_run(closed_loop_run) as run:
        kf = _keyframes(run)
        verdicts = [c for _, c in run.events(R.LOOP_CANDIDATE_TOPIC)]
        truth = loop_truth([c for c in verdicts if c.accepted], {k: s for k, (_, s) in kf.items()}, run.ground_truth())
    print("\n".join(f"{c.candidate_keyframe_id}->{c.keyframe_id} {c.trigger} sim {c.similarity:.3f}: {c.reason}"
                    for c in verdicts))
    assert truth, "no loop was accepted"
    for x in truth:  # guided matching finds the pose, ICP makes it exact (ratio-test matches alone: none accepted)
        assert x.pose_error_m < 0.005 and x.pose_error_deg < 0.1, (x.candidate.keyframe_id, x.pose_error_m, x.pose_error_deg)
