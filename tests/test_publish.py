"""The published map (slam/publish.py): the optimiser's values on the stated grids, a row re-sent only
when it moved by the deadband, loop corrections moving the published rows; the front-end tracks it and
the run rebuilds it bit for bit; ``publish.enabled=false`` is the full-precision map of before."""
from __future__ import annotations

import numpy as np
import pytest

from gslog import map_codec as C
from gslog import run_events as E
from gslog import run_format as R
from gslog.recorder import RunRecorder
from gslog.replay import flatten_config
from gslog.run_reader import open_run
from slam.config import PublishConfig, load_config
from slam.events import MapDelta, MapSnapshot, PoseEstimate, PoseGraphResult, SplatArrays, apply_map_delta
from slam.pipeline import SlamPipeline
from slam.publish import Publisher, correction_of, follow, move_rows, rounded
from helpers import rigid, splats

RNG = np.random.default_rng(5)
CFG = PublishConfig(means_bits=11)  # the grid Config.for_camera gives a 320x240 camera


def _on_grid(x: np.ndarray, bits: int) -> bool:
    return bool(np.all(x.astype(np.float64) * 2.0 ** bits == np.rint(x.astype(np.float64) * 2.0 ** bits)))


def _copy(s: SplatArrays) -> SplatArrays:
    return s.take(np.arange(len(s)))


def test_published_values_lie_on_their_grids():
    s = splats(200)
    s.opacities[:3] = [1e-7, 0.99999, 0.5]
    s.quats[:5, 1] = -1e-4
    p = rounded(s, CFG)
    assert _on_grid(p.means, CFG.means_bits) and _on_grid(p.quats, CFG.quats_bits)
    assert _on_grid(p.colors, CFG.colors_bits) and _on_grid(p.opacities, CFG.opacities_bits)
    assert _on_grid(p.d_c, CFG.means_bits)
    m, _ = np.frexp(p.scales)  # 8 significant bits: the mantissa's low 15 bits are zero
    assert _on_grid(m, CFG.scales_bits) and (p.scales.view(np.uint32) & (2 ** 15 - 1) == 0).all()
    assert (p.opacities > 0).all() and (p.opacities < 1).all()  # the logit stays finite
    assert np.abs(p.means - s.means).max() <= 2.0 ** -(CFG.means_bits + 1)
    assert np.abs(p.scales / s.scales - 1).max() <= 2.0 ** -CFG.scales_bits
    assert np.array_equal(p.ids, s.ids) and np.array_equal(p.t_l, s.t_l) and np.array_equal(p.active, s.active)
    assert not np.signbit(p.quats[p.quats == 0]).any()  # small negatives round to +0.0, never -0.0


def test_a_row_is_re_published_only_past_the_deadband():
    pub = Publisher(CFG)
    full = splats(100, seed=11)  # its own values: with the shared generator they depended on which files were collected
    full.active[:] = True  # (an inactive row is held: the next test)
    first = _copy(pub.publish(full))
    q = 2.0 ** -CFG.means_bits
    later = _copy(full)
    past = CFG.deadband + 1
    later.means[:10, 0] += np.float32(0.6 * q)  # under the deadband: not re-sent
    later.means[10:20, 1] += np.float32(past * q)  # past it
    later.colors[20:30, 2] = np.clip(later.colors[20:30, 2] + np.float32(0.6 * 2.0 ** -CFG.colors_bits), 0, 1)
    later.scales[30:40] *= np.float32(2 ** (past * 2.0 ** -CFG.scales_bits))
    later.t_l[:] = 9  # t_l and d_c are the back-end's: not re-sent
    later.d_c[:] = 0.5
    later.t_c[50:60] = 8 + (later.t_c[50:60] == 8)  # a new anchor is (a loop correction follows it)
    later.active[90:] = False  # the active flag is always current
    added = splats(7, 100, seed=12)
    later = SplatArrays.concat([later.take(np.arange(5, 100)), added])  # 5 removed, 7 added
    second = pub.publish(later)
    old = first.take(np.arange(5, 100))
    values = ("means", "quats", "scales", "colors", "opacities")
    same = np.array([all(np.array_equal(getattr(old, n)[i], getattr(second, n)[i]) for n in values)
                     for i in range(95)])
    resent = np.flatnonzero(~same) + 5
    assert set(resent.tolist()) == set(range(10, 20)) | set(range(30, 40))
    anchored = np.flatnonzero(second.t_c[:95] != old.t_c) + 5
    assert set(anchored.tolist()) == set(range(50, 60))
    assert np.array_equal(second.ids, np.arange(5, 107)) and len(second) == 102
    assert np.array_equal(second.active, later.active) and not second.active[85:95].any()
    assert second.take(np.arange(95, 102)).equals(rounded(added, CFG))  # added rows at once
    assert np.array_equal(second.t_l[:95], old.t_l) and np.array_equal(second.d_c[:95], old.d_c)  # as added


def test_a_loop_correction_moves_the_published_rows_with_their_keyframes():
    pub = Publisher(CFG)
    full = splats(60)
    full.t_c[:] = np.arange(60) % 3
    before = pub.publish(full)
    ids = np.array([0, 1])
    poses = np.stack([rigid(RNG) for _ in ids])
    result = PoseGraphResult(0, 1.0, 0.1, 3, ids, poses, np.stack([rigid(RNG) @ T for T in poses]), True)
    pub.correct(result)
    moved = follow(before, correction_of(result), CFG.means_bits, CFG.quats_bits)
    assert pub.map.equals(moved)
    assert np.array_equal(moved.means[full.t_c == 2], before.means[full.t_c == 2])
    rigid_motion = move_rows(before, correction_of(result))  # the optimiser's rows move so, and the published
    assert not np.isclose(moved.means[full.t_c == 0], before.means[full.t_c == 0]).all()  # ones follow them
    assert np.abs(moved.means - rigid_motion.means).max() <= 2.0 ** -(CFG.means_bits + 1)  # back on the grid
    assert _on_grid(moved.means, CFG.means_bits) and _on_grid(moved.quats, CFG.quats_bits)
    pub.correct(PoseGraphResult(0, 1.0, 1.0, 3, ids, poses, poses @ poses, False))  # rejected: no motion
    assert pub.map.equals(moved)


def test_an_inactive_row_is_held_until_it_is_active_again_or_the_run_ends():
    pub = Publisher(CFG)
    full = splats(40, seed=13)
    full.active[:] = np.arange(40) < 20
    first = _copy(pub.publish(full))
    later = _copy(full)
    later.means[:, 0] += np.float32((CFG.deadband + 1) * 2.0 ** -CFG.means_bits)  # every row moved past the deadband
    later.active[10:15] = False  # deactivated now: published one last time
    later.active[30:35] = True  # reactivated: published anew
    second = _copy(pub.publish(later))
    resent = np.flatnonzero(second.means[:, 0] != first.means[:, 0])
    assert set(resent.tolist()) == set(range(20)) | set(range(30, 35))
    assert np.array_equal(second.active, later.active)  # the flag is current, held or not
    final = pub.publish(later, hold=False)  # the run's last delta: the held rows too
    assert np.array_equal(final.means, rounded(later, CFG).means)
    unheld = Publisher(PublishConfig(means_bits=CFG.means_bits, hold_inactive=False))
    unheld.publish(full)
    assert np.array_equal(unheld.publish(later).means, rounded(later, CFG).means)


def test_disabled_publishes_the_full_precision_map():
    pub = Publisher(PublishConfig(enabled=False))
    full = splats(30)
    assert pub.publish(full) is full


# --- the SLAM publishing, end to end --------------------------------------------------------
FAST = ["backend_process=false", "threads=1", "tracking.max_iterations=30", "mapping.first_iterations=30",
        "mapping.iterations=5", "splat_init.sample_fraction=0.2", "splat_init.first_sample_fraction=0.3"]
HOLDING = ["mapping.inactive_after=2"]  # splats turn inactive within the walk, so the publisher holds some


@pytest.fixture(scope="module")
def slam_runs():
    """The short synthetic walk with the published map (defaults) and with publish.enabled=false;
    for the former, the optimiser's export beside every published map."""
    from converters.synthetic import SyntheticSource
    from slam.types import Frame

    src = SyntheticSource(frames=60, width=48, height=36)
    frames = [Frame(i, sf.stamp_ns, sf.color, sf.depth, src.intrinsics) for i, sf in zip(range(20), src.frames())]
    runs = {}
    for name, extra in (("published", HOLDING), ("exact", ["publish.enabled=false"])):
        pairs = []
        original = Publisher.publish

        def spy(self, full, hold=True, pairs=pairs, original=original):
            out = original(self, full, hold)
            pairs.append((full, _copy(out)))
            return out

        Publisher.publish = spy
        try:
            events = []
            cfg = load_config("synthetic", overrides=FAST + extra)
            with SlamPipeline(cfg, src.intrinsics) as slam:
                for f in frames:
                    events += slam.process(f)
                events += slam.finish()
                frontend = slam.frontend_map  # every answer applied
        finally:
            Publisher.publish = original
        runs[name] = (events, pairs, slam.backend_map, frontend, cfg)
    return runs


def test_the_front_end_tracks_the_published_map_and_it_stays_near_the_optimiser(slam_runs):
    events, pairs, final, frontend, cfg = slam_runs["published"]
    grid = cfg.publish  # the centres' grid filled in for the walk's 48x36 camera (Config.for_camera)
    assert grid.means_bits == 8
    deltas = [e for e in events if isinstance(e, MapDelta)]
    assert len(deltas) == len(pairs) >= 4
    assert deltas[-1].reason == "final" and len(deltas[-1].updated)  # the rows held while inactive
    state = SplatArrays.empty()
    for d, (full, published) in zip(deltas, pairs):
        state = apply_map_delta(state, d)
        assert state.equals(published)  # the deltas carry exactly the published map
        assert np.array_equal(state.ids, full.ids) and np.array_equal(state.active, full.active)
        band = grid.deadband + 0.5  # a kept row is within the deadband of the optimiser, plus rounding
        rows = state.active | (d.reason == "final")  # inactive rows are held until the run's last delta
        assert np.abs(state.means - full.means)[rows].max() <= band * 2.0 ** -grid.means_bits
        assert np.abs(state.colors - full.colors)[rows].max() <= band * 2.0 ** -grid.colors_bits
        assert np.abs(np.log2(state.scales / full.scales))[rows].max() <= band * 2.0 ** -grid.scales_bits
        assert _on_grid(state.means, grid.means_bits)  # no loop in this walk: every value on its grid
    assert state.equals(final) and frontend.equals(final)  # the back-end's final map is the published one
    assert not [e for e in events if isinstance(e, MapSnapshot)]  # record.snapshot_every: 0 by default


def _record(path, events, cfg):
    meta = {R.RUN_METADATA: {"format_version": R.FORMAT_VERSION}, R.CONFIG_METADATA: flatten_config(cfg.to_dict())}
    with RunRecorder(path, meta) as rec:
        rec.record(events)
    return path


def test_the_published_map_costs_a_fraction_of_the_full_precision_map(slam_runs, tmp_path):
    exact_events, exact_pairs, exact_final, _, _ = slam_runs["exact"]
    assert all(full.equals(p) for full, p in exact_pairs)  # enabled=false: the optimiser's own values
    assert not _on_grid(exact_final.means, CFG.means_bits)
    size = {}
    for name, (events, _, final, _, cfg) in slam_runs.items():
        path = _record(tmp_path / f"{name}.mcap", [e for e in events if not isinstance(e, MapSnapshot)], cfg)
        size[name] = path.stat().st_size
        with open_run(path) as run:
            assert run.map_at().equals(final)
    assert size["published"] < 0.65 * size["exact"], size


def test_the_recorded_run_rebuilds_the_published_map_at_every_delta(slam_runs, tmp_path):
    events, pairs, final, _, cfg = slam_runs["published"]
    path = tmp_path / "run.mcap"
    config = flatten_config({**cfg.to_dict(), "record": {**cfg.to_dict()["record"], "final_points": True}})
    with RunRecorder(path, {R.RUN_METADATA: {"format_version": R.FORMAT_VERSION}, R.CONFIG_METADATA: config}) as rec:
        rec.record(events)
        poses = [e for e in events if isinstance(e, PoseEstimate)]
        rec.final_estimate(np.array([p.stamp_ns for p in poses]), np.stack([p.T_wc for p in poses]), np.eye(4))
    with open_run(path) as run:
        (cloud,) = list(run.raw_messages([R.MAP_POINTS_TOPIC]))  # the final map for PointCloud2 viewers
        assert cloud.log_time_ns == poses[-1].stamp_ns
        xyz = np.frombuffer(E.decode(cloud.schema.name, cloud.data, cloud.schema.data.decode()).data, np.float32)
        assert np.array_equal(xyz.reshape(len(final), -1)[:, :3], final.means)
        decoded = [E.decode(m.schema.name, m.data, m.schema.data.decode()) for m in run.raw_messages([R.MAP_DELTA_TOPIC])]
        grids = {tuple(d.grid_bits.tolist()) for d in decoded}
        # a map on its grids needs no fix-up bytes (no loop here): every update is whole quanta
        assert not any(len(getattr(d.updated, f + "_fix")) for d in decoded for f in C.GRIDS)
        g = cfg.publish
        assert grids == {(g.means_bits, g.quats_bits, g.scales_bits, g.colors_bits, g.opacities_bits, g.d_c_bits)}
        rebuilt = [s for _, _, s in run.map_states()]
        assert run.map_at().equals(final)
    assert len(rebuilt) == len(pairs) and all(a.equals(p) for a, (_, p) in zip(rebuilt, pairs))
