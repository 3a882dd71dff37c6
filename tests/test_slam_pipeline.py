"""The SLAM pipeline end to end: determinism, the two-process path, map syncs, accuracy."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from converters.synthetic import SyntheticSource
from slam.config import load_config
from slam.events import (DroppedFrame, KeyframeDecision, MapDelta, MapSnapshot, PoseEstimate, SplatArrays, Timing,
                         apply_map_delta)
from slam.pipeline import SlamPipeline
from slam.types import Frame


def _frames(n, total=60, width=48, height=36, **kw):
    src = SyntheticSource(frames=total, width=width, height=height, **kw)
    out = []
    for i, sf in zip(range(n), src.frames()):
        out.append((Frame(i, sf.stamp_ns, sf.color, sf.depth, src.intrinsics), sf.gt_pose))
    return src.intrinsics, out


# small, fast settings: few splats, few iterations
FAST = ["threads=1", "tracking.max_iterations=30", "mapping.first_iterations=30", "mapping.iterations=5",
        "splat_init.sample_fraction=0.2", "splat_init.first_sample_fraction=0.3", "record.snapshot_every=2"]


def _run(K, frames, overrides):
    cfg = load_config("synthetic", overrides=FAST + overrides)
    events = []
    with SlamPipeline(cfg, K) as slam:
        for f, _ in frames:
            events += slam.process(f)
        events += slam.finish()
    return events, slam


def _same(a, b) -> bool:
    """Field-by-field equality of two events (arrays exactly, NaN equal to NaN)."""
    if type(a) is not type(b):
        return False
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, SplatArrays):
            if not x.equals(y):
                return False
        elif isinstance(x, np.ndarray):
            if not np.array_equal(x, y, equal_nan=x.dtype.kind == "f"):
                return False
        elif isinstance(x, float):
            if not (x == y or (np.isnan(x) and np.isnan(y))):
                return False
        elif x != y:
            return False
    return True


def _payload(events):
    return [e for e in events if not isinstance(e, Timing)]


@pytest.fixture(scope="module")
def short():
    return _frames(6)


@pytest.fixture(scope="module")
def two_process_run(short):
    K, frames = short
    return _run(K, frames, ["backend_process=true"])


def test_two_process_equals_in_process_and_is_deterministic(short, two_process_run):
    K, frames = short
    a = _payload(two_process_run[0])
    b = _payload(_run(K, frames, ["backend_process=false"])[0])
    c = _payload(_run(K, frames, ["backend_process=false"])[0])
    assert len(a) == len(b) == len(c)
    assert all(_same(x, y) for x, y in zip(a, b))
    assert all(_same(x, y) for x, y in zip(b, c))
    d = _payload(_run(K, frames, ["backend_process=false", "seed=1"])[0])
    assert not (len(d) == len(b) and all(_same(x, y) for x, y in zip(d, b)))


_KILLED_BACK_END = """
import os, signal, sys
sys.path[:0] = [{root!r}, {tests!r}]
from test_slam_pipeline import FAST, _frames
from slam.config import load_config
from slam.pipeline import SlamPipeline
K, frames = _frames(3, width=160, height=120)  # a keyframe message larger than a pipe holds
with SlamPipeline(load_config("synthetic", overrides=FAST + ["backend_process=true"]), K) as slam:
    os.kill(slam._link._proc.pid, signal.SIGKILL)
    slam._link._proc.join(5)
    try:
        slam.process(frames[0][0])
    except RuntimeError as e:
        print(e)
"""


def test_a_back_end_that_dies_is_reported_and_the_process_exits():
    """A back-end process that exits (killed, out of memory) makes the front-end raise within seconds,
    and the front-end's process then exits: it does not wait forever to flush the keyframe message
    nobody will read."""
    import subprocess
    import sys
    from pathlib import Path

    here = Path(__file__).resolve().parent
    script = _KILLED_BACK_END.format(root=str(here.parent), tests=str(here))
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "SLAM back-end process exited with code -9" in out.stdout


def test_events_and_map_syncs(short, two_process_run):
    K, frames = short
    events, slam = two_process_run
    poses = [e for e in events if isinstance(e, PoseEstimate)]
    decisions = [e for e in events if isinstance(e, KeyframeDecision)]
    deltas = [e for e in events if isinstance(e, MapDelta)]
    assert [p.frame_index for p in poses] == list(range(len(frames)))
    assert [p.stamp_ns for p in poses] == [f.stamp_ns for f, _ in frames]
    assert decisions[0].is_keyframe and decisions[0].reason == "first"
    kfs = [d for d in decisions if d.is_keyframe]
    assert [d.keyframe_id for d in kfs] == list(range(len(kfs)))
    assert all(p.iterations >= 1 for p in poses[1:])
    # one synced delta per keyframe, caused by (and stamped with) that keyframe
    assert [d.keyframe_id for d in deltas if d.synced] == [d.keyframe_id for d in kfs]
    assert [d.stamp_ns for d in deltas] == [frames[d.frame_index][0].stamp_ns for d in deltas]
    assert [d.sequence for d in deltas] == list(range(len(deltas)))
    # rebuilding from the deltas gives exactly the back-end's final map, and each snapshot matches
    state = SplatArrays.empty()
    snaps = {s.sequence: s for s in events if isinstance(s, MapSnapshot)}
    for d in deltas:
        state = apply_map_delta(state, d)
        assert (len(state), int(state.active.sum())) == (d.n_splats, d.n_active)
        if d.sequence in snaps:
            assert snaps[d.sequence].splats.equals(state)
    assert snaps and state.equals(slam.backend_map)
    assert len(state) > 100 and np.isfinite(state.means).all()
    assert (np.diff(state.ids) > 0).all()


def test_debug_map_every_iteration(short):
    K, frames = short
    events, slam = _run(K, frames[:2], ["backend_process=false", "record.map_every_iteration=true"])
    deltas = [e for e in events if isinstance(e, MapDelta)]
    assert sum(not d.synced for d in deltas) == 30  # the first keyframe's iterations
    state = SplatArrays.empty()
    for d in deltas:
        state = apply_map_delta(state, d)
    assert state.equals(slam.backend_map)


def _ate(est, gt):
    P, Q = np.array([e[:3, 3] for e in est]), np.array([g[:3, 3] for g in gt])
    mp, mq = P.mean(0), Q.mean(0)
    U, _, Vt = np.linalg.svd((Q - mq).T @ (P - mp))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    return float(np.sqrt(((P @ R.T + mq - R @ mp - Q) ** 2).sum(1).mean()))


def test_short_sequence_is_tracked_accurately():
    K, frames = _frames(12, width=96, height=72)
    events, _ = _run(K, frames, ["backend_process=false", "tracking.max_iterations=60"])
    est = [e.T_wc for e in events if isinstance(e, PoseEstimate)]
    ate = _ate(est, [g for _, g in frames])
    assert ate < 0.01, ate


def test_realtime_drops_frames_when_tracking_lags(short):
    K, frames = short
    # frames 1 ms apart: tracking cannot keep up, so late frames are dropped and recorded
    fast = [(dataclasses.replace(f, stamp_ns=1_000_000 * i), g) for i, (f, g) in enumerate(frames)]
    events, slam = _run(K, fast, ["mode=realtime", "backend_process=true", "realtime.max_lag_s=0.0"])
    dropped = [e for e in events if isinstance(e, DroppedFrame)]
    tracked = [e for e in events if isinstance(e, PoseEstimate)]
    assert dropped and tracked[0].frame_index == 0
    assert sorted([e.frame_index for e in dropped + tracked]) == list(range(len(frames)))
    assert all(e.stamp_ns == 1_000_000 * e.frame_index for e in dropped)
    state = SplatArrays.empty()
    for d in (e for e in events if isinstance(e, MapDelta)):
        state = apply_map_delta(state, d)
    assert state.equals(slam.backend_map)


@pytest.mark.parametrize("lag", [0, 2])
def test_overlapped_mode_syncs_by_keyframe_count_and_is_deterministic(lag):
    """sync_lag = L: the answer to keyframe j is applied when keyframe j + L is decided (keyframe 0's at
    once), whatever the clock did; one process = two processes, run to run."""
    K, frames = _frames(12)
    more = ["keyframes.distance=0.03"]  # a keyframe every few frames
    a, _ = _run(K, frames, more + ["backend_process=true", f"sync_lag={lag}"])
    b, _ = _run(K, frames, more + ["backend_process=false", f"sync_lag={lag}"])
    a, b = _payload(a), _payload(b)
    assert len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    kfs = [e.keyframe_id for e in a if isinstance(e, KeyframeDecision) and e.is_keyframe]
    assert len(kfs) >= 4
    decided = 0
    applied = []  # (keyframe answered, keyframes decided when its sync was handed to the front-end)
    for e in a:
        if isinstance(e, KeyframeDecision) and e.is_keyframe:
            decided += 1
        elif isinstance(e, MapDelta) and e.synced:
            applied.append((e.keyframe_id, decided))
    for j, n in applied:
        assert n == (1 if j == 0 else min(j + lag + 1, len(kfs))), applied
    if lag:
        c = _payload(_run(K, frames, more + ["backend_process=false", "sync_lag=0"])[0])
        assert not (len(c) == len(b) and all(_same(x, y) for x, y in zip(c, b)))


def test_the_back_end_process_reports_its_cpu_time_and_memory(short, two_process_run):
    """The back-end's CPU seconds come in its last answer (its process is not this one's child when it
    forks from the fork server, so RUSAGE_CHILDREN would not count it); its peak memory is read from
    its own /proc entry while it lives."""
    from gslog.replay import BackendPeakMemory

    _, slam = two_process_run
    assert slam.backend_cpu_s is not None and slam.backend_cpu_s > 0.1
    K, frames = short
    cfg = load_config("synthetic", overrides=FAST + ["backend_process=true"])
    with SlamPipeline(cfg, K) as live:
        memory = BackendPeakMemory(live.backend_pid)
        live.process(frames[0][0])
        memory.update()
        live.finish()
    assert memory.peak_mb is not None and memory.peak_mb > 50  # torch alone is more
    in_process = _run(K, frames[:2], ["backend_process=false"])[1]
    assert in_process.backend_pid is None and in_process.backend_cpu_s is None
    nothing = BackendPeakMemory(None)
    nothing.update()
    assert nothing.peak_mb is None
