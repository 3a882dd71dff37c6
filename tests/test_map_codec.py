"""Run formats 2 and 3: map deltas coded against the map before them (in grid quanta when the map is
published on grids) rebuild it bit-exactly, a loop correction costs little, version 1 and 2 files
still read and unknown versions fail in one line."""
from __future__ import annotations

import numpy as np
import pytest

from gslog import map_codec as C
from gslog import run_events as E
from gslog import run_format as R
from gslog.errors import InputError
from gslog.mcap_io import McapWriter
from gslog.recorder import RunRecorder, event_messages
from gslog.run_events import map_delta_v1_message, map_delta_v1_schema, splat_array
from gslog.run_reader import open_run
from slam.events import MapDelta, PoseGraphResult, SplatArrays, apply_map_delta, diff_maps
from helpers import rigid, splats

RNG = np.random.default_rng(11)


def _nudged(s: SplatArrays) -> SplatArrays:
    """Every float a little changed, as an Adam step leaves it; one value made -0.0, one NaN bit pattern kept."""
    out = s.take(np.arange(len(s)))
    for name in ("means", "quats", "scales", "colors", "opacities", "d_c"):
        a = getattr(out, name)
        a *= (1 + RNG.normal(scale=1e-4, size=a.shape)).astype(np.float32)
    out.means[0, 0] = -0.0
    return out


def _delta(seq: int, reason: str, old: SplatArrays, new: SplatArrays) -> MapDelta:
    added, removed, updated, activated, deactivated = diff_maps(old, new)
    return MapDelta(seq * 10, seq, seq, seq, True, reason, added, removed, updated, activated, deactivated,
                    len(new), int(new.active.sum()), 5, 0.1)


def test_residuals_are_exact_and_empty_when_nothing_changed():
    a = RNG.normal(size=(50, 3)).astype(np.float32)
    b = a.copy()
    assert len(C.residual(a, b)) == 0
    b[3, 1] = np.nextafter(b[3, 1], np.float32(9))
    b[7, 0] = np.float32(np.nan)
    planes = C.residual(b, a)
    assert planes.dtype == np.uint8 and len(planes) == a.size * 4
    assert np.count_nonzero(planes[:a.size]) <= 2  # the low bytes' plane holds the one-ulp change
    back = C.apply_residual(planes, a)
    assert back.tobytes() == b.tobytes()
    t = np.array([3, -1, 2**40], np.int64)
    assert C.apply_residual(C.residual(t + 1, t), t).tolist() == (t + 1).tolist()


def test_a_recorded_run_rebuilds_every_state_bit_exactly_and_loops_cost_little(tmp_path):
    states = [splats(400)]
    states.append(SplatArrays.concat([_nudged(states[-1]), splats(100, 400)]))
    states[-1].active[:50] = False
    third = _nudged(states[-1]).take(np.arange(30, 500))  # 30 removed
    states.append(third)
    ids = np.arange(10)
    before = np.stack([rigid(RNG) for _ in ids])
    after = np.stack([rigid(RNG) @ T for T in before])
    pgo = PoseGraphResult(35, 1.0, 0.1, 4, ids, before, after, True)
    moved = C.predict(states[-1], C.correction_of(pgo))
    moved.active[:] = True
    states.append(moved)
    events = [_delta(0, "init", SplatArrays.empty(), states[0])]
    events += [_delta(i, "keyframe", states[i - 1], states[i]) for i in (1, 2)]
    events += [pgo, _delta(3, "loop", states[2], states[3])]
    path = tmp_path / "run.mcap"
    with RunRecorder(path, {R.RUN_METADATA: {"format_version": R.FORMAT_VERSION}}) as rec:
        rec.record(events)
    with open_run(path) as run:
        rebuilt = [s for _, _, s in run.map_states()]
        raw = {m.log_time_ns: len(m.data) for m in run.raw_messages([R.MAP_DELTA_TOPIC])}
        loop = [d for _, d in run.map_deltas() if d.reason == "loop"][0]
    assert len(rebuilt) == 4 and all(a.equals(b) for a, b in zip(rebuilt, states))
    assert rebuilt[1].means.tobytes() == states[1].means.tobytes()  # -0.0 kept, not +0.0
    assert len(loop.updated) == len(states[3])
    # the loop moved every splat, yet its delta is a fraction of the keyframe delta before it
    assert raw[30] < 0.5 * raw[20], raw


def test_a_delta_that_does_not_fit_the_map_is_bad_input(tmp_path):
    first = splats(20)
    later = _nudged(first)
    path = tmp_path / "run.mcap"
    with RunRecorder(path, {R.RUN_METADATA: {"format_version": R.FORMAT_VERSION}}) as rec:
        rec._ctx.coder.state = first  # coded against a map whose delta is not in the file (a lost message)
        rec.record([_delta(1, "keyframe", first, later)])
    with open_run(path) as run, pytest.raises(InputError, match="updates ids that are not in the map"):
        run.map_deltas()


def test_version_1_run_files_still_read(tmp_path):
    old, new = splats(30), None
    new = _nudged(old)
    deltas = [_delta(0, "init", SplatArrays.empty(), old), _delta(1, "keyframe", old, new)]
    path = tmp_path / "v1.mcap"
    with McapWriter(path, {R.RUN_METADATA: {"format_version": "1"}},
                    schemas={E.Delta.schema: map_delta_v1_schema()}) as w:
        ctx = E.Context()
        for d in deltas:
            (topic, msg), = event_messages(d, ctx)
            w.write(topic, E.Delta.schema, d.stamp_ns, map_delta_v1_message(msg, splat_array(d.updated)))
    with open_run(path) as run:
        assert run.map_at().equals(apply_map_delta(old, deltas[1]))


def test_version_2_run_files_still_read(tmp_path):
    """Format 2: no grid_bits in MapDelta, no _fix fields in SplatUpdate, plain int64 id steps; every
    residual is XOR planes."""
    old = splats(40)
    deltas = [_delta(0, "init", SplatArrays.empty(), old), _delta(1, "keyframe", old, _nudged(old))]
    v2 = "\n".join(line.replace("uint8[] id_steps", "int64[] id_steps") for line in E.SCHEMAS[E.Delta.schema].splitlines()
                   if not line.startswith("uint8[] grid_bits") and "_fix" not in line.split("#")[0])
    path = tmp_path / "v2.mcap"
    with McapWriter(path, {R.RUN_METADATA: {"format_version": "2"}}, schemas={E.Delta.schema: v2}) as w:
        ctx = E.Context()  # no grids: the coding version 2 wrote
        for d in deltas:
            (topic, msg), = event_messages(d, ctx)
            msg = {k: v for k, v in msg.items() if k != "grid_bits"}
            msg["updated"] = {k: v for k, v in msg["updated"].items() if not k.endswith("_fix")}
            msg["updated"]["id_steps"] = np.diff(d.updated.ids, prepend=np.int64(0))  # plain int64 steps
            w.write_encoded(topic, E.Delta.schema, d.stamp_ns, E.encode(E.Delta.schema, msg, v2))
    states = [apply_map_delta(SplatArrays.empty(), deltas[0])]
    states.append(apply_map_delta(states[0], deltas[1]))
    with open_run(path) as run:
        rebuilt = [s for _, _, s in run.map_states()]
    assert len(rebuilt) == 2 and all(a.equals(b) for a, b in zip(rebuilt, states))


def test_grid_quanta_are_exact_for_any_value_and_cheap_on_the_grid():
    q = 2.0 ** -12
    before = SplatArrays.concat([splats(300)])
    for name in ("means", "quats", "colors", "opacities", "d_c"):
        getattr(before, name)[:] = np.rint(getattr(before, name) / q) * q
    before.scales[:] = np.ldexp(np.rint(np.frexp(before.scales)[0] * 64) / 64, np.frexp(before.scales)[1])
    grids = dict(zip(C.GRIDS, (12, 12, 6, 12, 12, 12)))
    after = before.take(np.arange(len(before)))
    after.means += (RNG.integers(-5, 6, after.means.shape) * q).astype(np.float32)  # a few quanta each
    after.scales[:] = np.ldexp(np.frexp(after.scales)[0] + np.float32(1 / 64), np.frexp(after.scales)[1])
    msg = C.encode_update(before, after, None, 1, grids)
    assert all(len(msg[f + "_fix"]) == 0 for f in C.GRIDS)  # on the grid: no fix-up bytes
    assert len(msg["means"]) == after.means.size * 8 and not msg["means"][after.means.size:].any()  # one byte plane
    off = after.take(np.arange(len(after)))
    off.means[0, 0] = np.float32(0.1234567)  # off the grid
    off.colors[1, 2] = np.float32(np.nan)
    off.scales[2, 0] = np.float32(1e-30)
    m2 = C.encode_update(before, off, None, 1, grids)
    decoded = C.decode_update(before, type("M", (), m2), None, 1, grids)
    assert all(getattr(decoded, f).tobytes() == getattr(off, f).tobytes() for f in C.RESIDUAL_FIELDS)
    assert len(m2["means_fix"]) > 0


def test_a_newer_format_version_is_a_one_line_error(tmp_path, gslog_cli):
    path = tmp_path / "future.mcap"
    with RunRecorder(path, {R.RUN_METADATA: {"format_version": "4"}}) as rec:
        rec.record([_delta(0, "init", SplatArrays.empty(), splats(3))])
    with pytest.raises(InputError, match="run format version 4; this gslog reads versions 1, 2, 3"):
        open_run(path)
    r = gslog_cli("export", path, "--ply", tmp_path / "m.ply")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "format version 4" in r.stderr
