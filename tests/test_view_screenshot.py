"""The real viewer (bundled in rerun-sdk, headless) opens what `gslog view` writes for a run of
realistic size and draws its map: thousands of splats, dozens of syncs that each update every
splat, deactivations and a loop correction that moves the whole map.

The run's events are made here (a SLAM run would take minutes), recorded with gslog's recorder
into a run file beside its session, and the .rrd comes from `gslog view` itself. One viewer
process paints the 3D view at the last frame and at a mid-run frame; a second paints the same
run logged without its map, so the map's share of the picture is measured, not assumed. About
30 s on 2 cores. Needs a Vulkan driver (mesa lavapipe; scripts/setup installs it).
"""
from __future__ import annotations

import subprocess

import numpy as np
import pytest

from converters.synthetic import SyntheticSource
from gslog import view as V
from gslog.recorder import RunRecorder
from gslog.replay import run_metadata
from gslog.run_format import RUN_METADATA
from gslog.screenshot import HeadlessViewer, colourful_fraction
from gslog.session import open_session, write_session
from gslog.trajectory import matrix_to_quat_xyzw
from slam.config import Config
from slam.events import (
    KeyframeDecision, LoopCandidate, LoopEdge, MapDelta, PoseEstimate, PoseGraphResult, SplatArrays, Timing,
    apply_map_delta, diff_maps,
)
from helpers import REPO, SCREENSHOT_ENV

FRAMES, W, H, KEYFRAME_EVERY, STRIDE, WINDOW = 36, 96, 72, 1, 6, 20
VIEW_3D = "3D: map, trajectories, loops"


def _splats(f, k, T, first_id: int, keyframe_id: int) -> SplatArrays:
    """Camera-facing splats on the frame's depth (one per STRIDE pixels), placed with pose T."""
    v, u = np.mgrid[STRIDE // 2:k.height:STRIDE, STRIDE // 2:k.width:STRIDE]
    z = f.depth[v, u].reshape(-1)
    cam = np.stack([(u.reshape(-1) - k.cx) / k.fx * z, (v.reshape(-1) - k.cy) / k.fy * z, z], -1)
    n = len(cam)
    q = matrix_to_quat_xyzw(np.repeat(T[None, :3, :3], n, 0))[:, [3, 0, 1, 2]]
    return SplatArrays(ids=np.arange(first_id, first_id + n), means=cam @ T[:3, :3].T + T[:3, 3], quats=q,
                       scales=np.repeat((z * STRIDE / k.fx * 0.6)[:, None], 2, 1),
                       colors=f.color[v, u].reshape(-1, 3) / 255.0, opacities=np.full(n, 0.95),
                       active=np.ones(n, bool), t_c=np.full(n, keyframe_id), d_c=z, t_l=np.full(n, keyframe_id))


def _run_events(frames, k) -> list:
    """Tracking that drifts, a keyframe every KEYFRAME_EVERY frames whose sync adds its splats, nudges
    every splat's colour (as mapping's Adam does) and keeps the last WINDOW keyframes active, then an
    accepted loop whose pose-graph correction removes the drift and moves every splat with its anchor."""
    events, state, seq, next_id, kf_pose = [], SplatArrays.empty(), 0, 0, {}
    drift = lambda i: np.array([0.003 * i, 0.0, 0.001 * i])  # noqa: E731
    for f in frames:
        T = f.gt_pose.copy()
        T[:3, 3] += drift(f.index)
        events += [PoseEstimate(f.stamp_ns, f.index, T, 20, 0.01, True, np.zeros(2)),
                   Timing(f.stamp_ns, f.index, "tracking", 30.0)]
        is_kf = f.index % KEYFRAME_EVERY == 0
        kf = len(kf_pose) if is_kf else -1
        events.append(KeyframeDecision(f.stamp_ns, f.index, is_kf, kf, float("nan") if f.index == 0 else 0.8,
                                       float("nan") if f.index == 0 else 0.02, "first" if f.index == 0 else
                                       ("distance" if is_kf else "")))
        if not is_kf:
            continue
        kf_pose[kf] = T
        new = SplatArrays.concat([state, _splats(f, k, T, next_id, kf)])
        new.colors = np.clip(new.colors * np.float32(0.999) + np.float32(0.0005), 0, 1).astype(np.float32)
        new.active = new.t_c > kf - WINDOW
        next_id += len(new) - len(state)
        events.append(_delta(f, kf, seq, "init" if kf == 0 else "keyframe", state, new))
        state, seq = new, seq + 1
    last = frames[-1]
    ids = np.array(sorted(kf_pose))
    before = np.stack([kf_pose[i] for i in ids])
    after = before.copy()
    after[:, :3, 3] -= np.stack([drift(frames[i * KEYFRAME_EVERY].index) for i in ids])
    dT = after @ np.linalg.inv(before)
    events += [LoopCandidate(last.stamp_ns, last.index, int(ids[-1]), 0, "retrieval", 0.9, 200, 0.8, 0.01, True,
                             "", np.eye(4)),
               LoopEdge(last.stamp_ns, 0, int(ids[-1]), np.eye(4), np.eye(6)),
               PoseGraphResult(last.stamp_ns, 2.0, 0.1, 5, ids, before, after, True)]
    moved = dT[state.t_c]
    new = SplatArrays.concat([state])
    new.means = (np.einsum("nij,nj->ni", moved[:, :3, :3], state.means) + moved[:, :3, 3]).astype(np.float32)
    new.active[:] = True  # the loop reactivates the old map
    events.append(_delta(last, int(ids[-1]), seq, "loop", state, new))
    return events


def _delta(f, kf, seq, reason, old, new) -> MapDelta:
    added, removed, updated, activated, deactivated = diff_maps(old, new)
    return MapDelta(f.stamp_ns, f.index, kf, seq, True, reason, added, removed, updated, activated, deactivated,
                    len(new), int(new.active.sum()), 10, 0.01)


@pytest.fixture(scope="module")
def realistic_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("shot")
    session = d / "room.mcap"
    write_session(SyntheticSource(frames=FRAMES, width=W, height=H), session)
    with open_session(session) as s:
        frames, k, meta = list(s.frames()), s.calibration.intrinsics, s.metadata
    events = _run_events(frames, k)
    run = d / "room-run.mcap"
    with RunRecorder(run, {RUN_METADATA: run_metadata(session, meta, Config(), None, run)}) as rec:
        for f in frames:
            rec.ground_truth(f.stamp_ns, f.gt_pose)
        rec.record(events)
    return d, session, run, frames, k, events


def test_the_viewer_draws_the_map_of_a_realistic_run(realistic_run, gslog_cli):
    d, session, run, frames, k, events = realistic_run
    deltas = [e for e in events if isinstance(e, MapDelta)]
    final = SplatArrays.empty()
    for e in deltas:
        final = apply_map_delta(final, e)
    assert len(final) >= 3000 and len(deltas) >= 30 and deltas[-1].reason == "loop", (len(final), len(deltas))  # what "realistic" means here
    rrd = d / "room.rrd"
    r = gslog_cli("view", run, "--save", rrd, "--no-progress", "--no-render")  # renders: tests/test_view.py
    assert r.returncode == 0 and "give --session" not in r.stderr, r.stderr  # found where the run recorded it
    mid = deltas[len(deltas) // 2].frame_index
    with HeadlessViewer(rrd) as v:
        end = colourful_fraction(v.shot(d / "end.png", view=VIEW_3D))
        half = colourful_fraction(v.shot(d / "mid.png", frame=mid, view=VIEW_3D))
    # the same run without its map, from the same eye: trajectories, keyframes and loop edge only
    bare = d / "bare.rrd"
    with open_session(session) as s:
        with_map = [e for e in events if isinstance(e, MapDelta)]
        eye = V.map_eye(final.means, np.array([e.T_wc for e in events if isinstance(e, PoseEstimate)]))
        rec, _ = V.open_recording(V.Output(save=bare), V.run_blueprint(eye), "bare", V.RUN_APPLICATION_ID)
        V.log_run(rec, [e for e in events if e not in with_map], frames=s.frames(), intrinsics=k)
        rec.flush()
        rec.disconnect()
    with HeadlessViewer(bare) as v:
        without = colourful_fraction(v.shot(d / "bare.png", view=VIEW_3D))
    print(f"colourful share of the 3D view: map at the end {end:.3f}, mid-run {half:.3f}, no map {without:.3f}")
    assert without < 0.05
    assert end > without + 0.10, "the map is not drawn at the last frame"
    assert half > without + 0.05, "the map is not drawn at a mid-run sync"


def test_a_recording_the_viewer_cannot_load_fails_the_screenshot(tmp_path):
    """A cut-off .rrd: the viewer loads no recording, and scripts/screenshot says so and fails."""
    whole = tmp_path / "whole.rrd"
    rec, _ = V.open_recording(V.Output(save=whole), V.run_blueprint(), "whole", V.RUN_APPLICATION_ID)
    rec.log("world/points", V.rr.Points3D(np.zeros((10, 3))))
    rec.disconnect()
    broken = tmp_path / "broken.rrd"
    broken.write_bytes(whole.read_bytes()[:100])
    r = subprocess.run([REPO / "scripts" / "screenshot", broken, tmp_path / "x.png"], capture_output=True, text=True,
                       timeout=120, env=SCREENSHOT_ENV)
    assert r.returncode != 0 and "loaded no recording" in r.stderr


def test_a_screenshot_the_viewer_is_slow_to_paint_is_asked_for_again(tmp_path):
    """The viewer's control call gives up after 15 s (on a loaded machine lavapipe took longer); the
    shot asks again until its own deadline, then says so in one line. A stand-in viewer, since the
    real one's timing cannot be provoked on demand."""
    import cv2

    from gslog.screenshot import ScreenshotError, _settled_shot

    class SlowViewer:
        def __init__(self, timeouts):
            self.timeouts, self.calls = timeouts, 0

        def save_screenshot(self, path, view_id=None):
            self.calls += 1
            if self.calls <= self.timeouts:
                raise TimeoutError("Deadline expired before operation could complete")
            cv2.imwrite(path, np.full((8, 8, 3), 90, np.uint8))

    slow = SlowViewer(timeouts=2)
    image = _settled_shot(slow, tmp_path / "a.png", None, timeout_s=60.0, pause_s=0.0)
    assert image.shape == (8, 8, 3) and slow.calls == 2 + 2  # two timeouts, then two equal pictures
    with pytest.raises(ScreenshotError, match="painted no screenshot within 0 s"):
        _settled_shot(SlowViewer(timeouts=10**9), tmp_path / "b.png", None, timeout_s=0.0, pause_s=0.0)
