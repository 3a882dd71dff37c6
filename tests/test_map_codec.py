"""Run formats 2 to 4: map deltas coded against the map before them (in grid quanta when the map is
published on grids; in format 4 only the rows that differ from their prediction) rebuild it
bit-exactly, a loop correction costs little, version 1, 2 and 3 files still read and unknown versions
fail in one line."""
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
from slam.config import PublishConfig
from slam.events import MapDelta, PoseGraphResult, SplatArrays, apply_map_delta, diff_maps
from slam.publish import rounded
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
    with open_run(path) as run, pytest.raises(InputError, match="map delta 1 does not fit the map before it"):
        run.map_deltas()


def test_version_1_run_files_still_read(tmp_path):
    old, new = splats(30), None
    new = _nudged(old)
    deltas = [_delta(0, "init", SplatArrays.empty(), old), _delta(1, "keyframe", old, new)]
    path = tmp_path / "v1.mcap"
    with McapWriter(path, {R.RUN_METADATA: {"format_version": "1"}},
                    schemas={E.Delta.schema: map_delta_v1_schema()}) as w:
        ctx = E.Context(version="4")  # format 4's coding: version 1 files took its message with plain rows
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
    v2 = "\n".join(line.replace("uint8[] id_steps", "int64[] id_steps") for line in E.map_delta_v3_schema().splitlines()
                   if not line.startswith("uint8[] grid_bits") and "_fix" not in line.split("#")[0])
    path = tmp_path / "v2.mcap"
    with McapWriter(path, {R.RUN_METADATA: {"format_version": "2"}}, schemas={E.Delta.schema: v2}) as w:
        ctx = E.Context(version="3")  # format 3's coding without grids: the coding version 2 wrote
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


def test_version_3_grid_quanta_are_exact_for_any_value_and_cheap_on_the_grid():
    q = 2.0 ** -12
    before = SplatArrays.concat([splats(300)])
    for name in ("means", "quats", "colors", "opacities", "d_c"):
        getattr(before, name)[:] = np.rint(getattr(before, name) / q) * q
    before.scales[:] = np.ldexp(np.rint(np.frexp(before.scales)[0] * 64) / 64, np.frexp(before.scales)[1])
    grids = dict(zip(C.GRIDS, (12, 12, 6, 12, 12, 12)))
    after = before.take(np.arange(len(before)))
    after.means += (RNG.integers(-5, 6, after.means.shape) * q).astype(np.float32)  # a few quanta each
    after.scales[:] = np.ldexp(np.frexp(after.scales)[0] + np.float32(1 / 64), np.frexp(after.scales)[1])
    msg = C.encode_update_v3(before, after, None, 1, grids)
    assert all(len(msg[f + "_fix"]) == 0 for f in C.GRIDS)  # on the grid: no fix-up bytes
    assert len(msg["means"]) == after.means.size * 8 and not msg["means"][after.means.size:].any()  # one byte plane
    off = after.take(np.arange(len(after)))
    off.means[0, 0] = np.float32(0.1234567)  # off the grid
    off.colors[1, 2] = np.float32(np.nan)
    off.scales[2, 0] = np.float32(1e-30)
    m2 = C.encode_update_v3(before, off, None, 1, grids)
    decoded = C.decode_update(before, type("M", (), m2), None, 1, grids)
    assert all(getattr(decoded, f).tobytes() == getattr(off, f).tobytes() for f in C.RESIDUAL_FIELDS)
    assert len(m2["means_fix"]) > 0


def test_a_newer_format_version_is_a_one_line_error(tmp_path, gslog_cli):
    path = tmp_path / "future.mcap"
    with RunRecorder(path, {R.RUN_METADATA: {"format_version": "7"}}) as rec:
        rec.record([_delta(0, "init", SplatArrays.empty(), splats(3))])
    with pytest.raises(InputError, match="run format version 7; this gslog reads versions 1, 2, 3, 4, 5, 6"):
        open_run(path)
    r = gslog_cli("export", path, "--ply", tmp_path / "m.ply")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "format version 7" in r.stderr


# --- format 4 -----------------------------------------------------------------------------------
CFG = PublishConfig(means_bits=11)  # the grid Config.for_camera gives a 320x240 camera
GRIDS = {g: getattr(CFG, f"{g}_bits") for g in C.GRIDS}


def _same_bits(a: SplatArrays, b: SplatArrays) -> bool:
    return all(getattr(a, f).tobytes() == getattr(b, f).tobytes() for f in E.SPLAT_FIELDS)


def _round_trip(state: SplatArrays, updated: SplatArrays, correction=None, grids=GRIDS) -> dict:
    msg = C.encode_update(state, updated, correction, 1, grids)
    data = E.encode(R.SPLAT_UPDATE, msg, R.SPLAT_UPDATE_V5_DEFINITION)  # through CDR, as the file holds it
    decoded = C.decode_update(state, E.decode(R.SPLAT_UPDATE, data, R.SPLAT_UPDATE_V5_DEFINITION), correction, 1, grids)
    assert _same_bits(decoded, updated)
    return msg


def _masks(msg: dict, n: int) -> dict[str, np.ndarray]:
    size = (n + 7) // 8
    return {f: np.unpackbits(msg["changed"][i * size:(i + 1) * size], count=n).astype(bool)
            for i, f in enumerate(C.RESIDUAL_FIELDS)}


def test_format_4_writes_only_the_rows_that_differ_from_their_prediction():
    before = rounded(splats(200), CFG)
    after = before.take(np.arange(len(before)))
    q = 2.0 ** -CFG.means_bits
    after.means[10:20] += np.float32(3 * q)  # three quanta: one four-bit step each
    after.colors[15:25, 1] -= np.float32(2.0 ** -CFG.colors_bits)
    m, e = np.frexp(after.scales[30, 0])
    after.scales[30, 0] = np.ldexp(m + np.float32(2.0 ** -CFG.scales_bits), e)  # one quantum of significant bits
    after.active[40:43] = ~after.active[40:43]
    after.t_c[50] += 1
    msg = _round_trip(before, after)
    rows = _masks(msg, len(after))
    assert np.flatnonzero(rows["means"]).tolist() == list(range(10, 20))
    assert np.flatnonzero(rows["colors"]).tolist() == list(range(15, 25))
    assert np.flatnonzero(rows["scales"]).tolist() == [30] and np.flatnonzero(rows["t_c"]).tolist() == [50]
    assert np.flatnonzero(rows["active"]).tolist() == [40, 41, 42]
    assert not rows["quats"].any() and not rows["opacities"].any()
    # 10 rows x 3 steps of +3 quanta (zigzag 6), two to a byte; one scale step of one quantum (the last of
    # 6 significant bits: zigzag 2); nothing escaped, nothing to fix, fields nothing changed in empty
    assert msg["means"].tolist() == [0x66] * 15
    assert msg["scales"].tolist() == [0x20] and msg["t_c"].tolist() == [0x20]
    assert len(msg["escapes"]) == 0 and all(len(msg[f + "_fix"]) == 0 for f in C.GRIDS)
    assert len(msg["quats"]) == len(msg["opacities"]) == len(msg["d_c"]) == 0


def test_format_4_escapes_large_steps_and_fixes_values_off_the_grid():
    before = rounded(splats(64), CFG)
    after = before.take(np.arange(len(before)))
    after.means[0] += np.float32(1000 * 2.0 ** -CFG.means_bits)  # zigzag 2000: escaped
    after.means[1, 2] = np.float32(0.1234567)  # off the grid
    after.means[2, 0] = -0.0  # differs from +0.0 only in its bits
    after.colors[3] = [np.nan, np.inf, -np.inf]
    after.quats[4] = [2.0 ** 60, -(2.0 ** 60), 1e-40, 0.5]  # a step past int64 range of quanta is clipped, then fixed
    after.scales[5] = [1e-30, 3e38]
    after.opacities[6] = np.array([0x7FC00005], np.uint32).view(np.float32)[0]  # a NaN with a payload
    after.t_c[7], after.t_l[7] = np.iinfo(np.int64).max, np.iinfo(np.int64).min  # differences mod 2^64
    msg = _round_trip(before, after)
    assert len(msg["escapes"]) > 0 and len(msg["escapes"]) % 8 == 0
    assert len(msg["means_fix"]) > 0 and len(msg["colors_fix"]) > 0
    assert len(msg["means_fix"]) == 4 * 3 * _masks(msg, len(after))["means"].sum()  # planes of the changed rows only


def test_format_4_of_rows_equal_to_their_prediction_and_of_no_rows_is_empty():
    state = rounded(splats(50), CFG)
    ids = np.arange(5)
    before = np.stack([rigid(RNG) for _ in ids])
    correction = C.correction_of(PoseGraphResult(1, 1.0, 0.1, 3, ids, before, np.stack([rigid(RNG) @ T for T in before]), True))
    moved = C.predict(state, correction, GRIDS)  # a loop sync: every row moved, exactly as predicted
    assert not moved.means.tobytes() == state.means.tobytes()
    msg = _round_trip(state, moved, correction)
    assert all(len(v) == 0 for k, v in msg.items() if k != "id_steps")
    nothing = _round_trip(state, SplatArrays.empty())
    assert all(len(v) == 0 for v in nothing.values())
    _round_trip(SplatArrays.empty(), SplatArrays.empty(), grids=None)


@pytest.mark.parametrize("seed", range(4))
def test_format_4_round_trips_random_values_with_and_without_grids_and_loops(seed):
    rng = np.random.default_rng(seed)
    state = splats(300)
    if seed % 2:
        state = rounded(state, CFG)
    updated = state.take(np.flatnonzero(rng.uniform(size=len(state)) < 0.7))
    for name in ("means", "quats", "scales", "colors", "opacities", "d_c"):
        a = getattr(updated, name)
        rows = rng.uniform(size=len(a)) < 0.5
        steps = rng.integers(-40, 41, a.shape).astype(np.float32) * np.float32(2.0 ** -7)
        a[rows] += steps[rows] * a.dtype.type(rng.choice([1.0, 1.001]))  # on the grid and off it
        bits = a.view(np.uint32)
        wild = rng.uniform(size=a.shape) < 0.01
        bits[wild] = rng.integers(0, 2 ** 32, wild.sum(), dtype=np.uint64).astype(np.uint32)  # any bits, NaNs included
    updated.active[rng.uniform(size=len(updated)) < 0.2] ^= True
    updated.t_c[:] = rng.integers(np.iinfo(np.int64).min, np.iinfo(np.int64).max, len(updated))
    updated.t_l[rng.uniform(size=len(updated)) < 0.3] += 3
    correction = None
    if seed >= 2:
        ids = np.unique(state.t_c)
        before = np.stack([rigid(rng) for _ in ids])
        correction = C.correction_of(PoseGraphResult(1, 1.0, 0.1, 3, ids, before, np.stack([rigid(rng) @ T for T in before]), True))
    _round_trip(state, updated, correction)
    _round_trip(state, updated, correction, grids=None)


def test_version_3_run_files_still_read(tmp_path):
    """Format 3: every updated row of every field, k as int64 zigzag planes (scales in half quanta)."""
    states = [rounded(splats(60), CFG)]
    states.append(rounded(_nudged(states[0]), CFG))
    ids = np.unique(states[1].t_c)
    before = np.stack([rigid(RNG) for _ in ids])
    pgo = PoseGraphResult(25, 1.0, 0.1, 4, ids, before, np.stack([rigid(RNG) @ T for T in before]), True)
    states.append(C.predict(states[1], C.correction_of(pgo), GRIDS))
    events = [_delta(0, "init", SplatArrays.empty(), states[0]), _delta(1, "keyframe", states[0], states[1]),
              pgo, _delta(2, "loop", states[1], states[2])]
    path = tmp_path / "v3.mcap"
    with McapWriter(path, {R.RUN_METADATA: {"format_version": "3"}},
                    schemas={**E.SCHEMAS, E.Delta.schema: E.map_delta_v3_schema()}) as w:
        ctx = E.Context(GRIDS, version="3")
        for e in events:
            for topic, msg in event_messages(e, ctx):
                if topic == R.MAP_DELTA_TOPIC:
                    assert "changed" not in msg["updated"] and len(msg["updated"]["means"]) % 8 == 0
                w.write(topic, E.TOPIC_SCHEMAS[topic], e.stamp_ns, msg)
    with open_run(path) as run:
        rebuilt = [s for _, _, s in run.map_states()]
    assert len(rebuilt) == 3 and all(_same_bits(a, b) for a, b in zip(rebuilt, states))


def test_format_4_codes_steps_along_each_values_last_move_and_a_recorded_run_rebuilds_bit_exactly(tmp_path):
    q = np.float32(2.0 ** -CFG.means_bits)
    states = [rounded(splats(100), CFG)]
    for i in range(3):  # the same rows keep moving down; rows removed and added between
        s = states[-1].take(np.arange(len(states[-1])))
        s.means[(s.ids >= 5) & (s.ids < 25)] -= 3 * q
        s.colors[30:40] = rounded(_nudged(s), CFG).colors[30:40]  # and some move any way
        states.append(SplatArrays.concat([s.take(np.arange(1 if i else 0, len(s))), rounded(splats(5, 100 + 5 * i), CFG)]))
    events = [_delta(0, "init", SplatArrays.empty(), states[0])]
    events += [_delta(i, "keyframe", states[i - 1], states[i]) for i in range(1, len(states))]
    path = tmp_path / "run.mcap"
    config = {"publish.enabled": "true", **{f"publish.{g}_bits": str(b) for g, b in GRIDS.items()}}
    with RunRecorder(path, {R.RUN_METADATA: {"format_version": R.FORMAT_VERSION}, R.CONFIG_METADATA: config}) as rec:
        rec.record(events)
    with open_run(path) as run:
        rebuilt = [s for _, _, s in run.map_states()]
        updates = [E.decode(m.schema.name, m.data, m.schema.data.decode()).updated
                   for m in run.raw_messages([R.MAP_DELTA_TOPIC])]
    assert len(rebuilt) == len(states) and all(_same_bits(a, b) for a, b in zip(rebuilt, states))
    # -3 quanta is zigzag 5 the first time; then the values' trend is down, and the same move is coded as +3 (6).
    # Format 6 writes a row's three steps in one byte, each capped at 5 (5 + 6·5 + 36·5 = 215), and z - 5 of
    # the capped ones four bits each (all zero the first time: empty)
    means = [(u.means.tolist(), u.means_more.tolist()) for u in updates[1:]]
    assert means[0] == ([215] * 20, []) and means[1] == means[2] == ([215] * 20, [0x11] * 30)


def _added_round_trip(added: SplatArrays, grids=GRIDS) -> dict:
    msg = C.encode_added(added, grids)
    text = R.SPLAT_ROWS_DEFINITION
    decoded = C.decode_added(E.decode("gslog_msgs/msg/SplatRows", E.encode("gslog_msgs/msg/SplatRows", msg, text), text),
                             grids)
    assert _same_bits(decoded, added)
    return msg


def test_format_5_codes_added_rows_in_quanta_exactly_and_small_on_the_grid():
    on_grid = rounded(splats(300, seed=5), CFG)
    msg = _added_round_trip(on_grid)
    assert all(len(msg[g + "_fix"]) == 0 for g in C.GRIDS)  # on the grids: no fix-up bytes
    plain = sum(np.asarray(v).nbytes for v in splat_array(on_grid).values())
    import zstandard
    z = zstandard.ZstdCompressor(level=19)
    coded = b"".join(np.asarray(v).tobytes() for v in msg.values())
    assert len(z.compress(coded)) < 0.9 * len(z.compress(b"".join(np.asarray(v).tobytes()
                                                                   for v in splat_array(on_grid).values()))), plain
    off = on_grid.take(np.arange(len(on_grid)))  # off the grids, -0.0, NaN, infinities: still exact
    off.means[0] = [-0.0, np.nan, np.inf]
    off.scales[1, 0] = np.float32(3.3e-5)
    off.colors[2] = [-np.inf, 1e-30, 0.123456]
    off.d_c[3] = np.nan
    off.t_c[4] = np.iinfo(np.int64).min
    msg = _added_round_trip(off)
    assert len(msg["means_fix"]) and len(msg["scales_fix"])
    assert all(len(v) == 0 for v in _added_round_trip(SplatArrays.empty()).values())


def test_version_4_run_files_still_read_and_format_5_rebuilds_the_same_maps(tmp_path):
    """Format 4 wrote added rows as plain arrays; format 5 on grids codes them in quanta (the plain
    field left empty). Both files rebuild every state bit for bit."""
    states = [rounded(splats(80, seed=7), CFG)]
    states.append(SplatArrays.concat([rounded(_nudged(states[0]), CFG), rounded(splats(40, 1000, seed=8), CFG)]))
    events = [_delta(0, "init", SplatArrays.empty(), states[0]), _delta(1, "keyframe", states[0], states[1])]
    rebuilt = {}
    for version, text in (("4", E.map_delta_v4_schema()), ("5", E.map_delta_v5_schema()), ("6", E.SCHEMAS[E.Delta.schema])):
        path = tmp_path / f"v{version}.mcap"
        with McapWriter(path, {R.RUN_METADATA: {"format_version": version}},
                        schemas={**E.SCHEMAS, E.Delta.schema: text}) as w:
            ctx = E.Context(GRIDS, version=version)
            for e in events:
                for topic, msg in event_messages(e, ctx):
                    if version != "4":
                        assert len(msg["added"]["ids"]) == 0 and len(msg["added_rows"]["id_steps"]) > 0
                    w.write(topic, E.TOPIC_SCHEMAS[topic], e.stamp_ns, msg)
        with open_run(path) as run:
            rebuilt[version] = [s for _, _, s in run.map_states()]
    for version in ("4", "5", "6"):
        assert len(rebuilt[version]) == 2 and all(_same_bits(a, b) for a, b in zip(rebuilt[version], states))


# --- format 6 -----------------------------------------------------------------------------------
def _record_and_rebuild(path, events, grids=GRIDS) -> list[SplatArrays]:
    config = {"publish.enabled": "true", **{f"publish.{g}_bits": str(b) for g, b in grids.items()}} if grids else {}
    with RunRecorder(path, {R.RUN_METADATA: {"format_version": R.FORMAT_VERSION}, R.CONFIG_METADATA: config}) as rec:
        rec.record(events)
    with open_run(path) as run:
        return [s for _, _, s in run.map_states()]


def _moved(rng, s: SplatArrays, grids) -> SplatArrays:
    """``s`` with random rows changed as mapping changes them: some fields by a few quanta, some far
    (escaped), some off the grids or to NaN, flags flipped, anchors moved."""
    out = s.take(np.arange(len(s)))
    for name in ("means", "quats", "scales", "colors", "opacities", "d_c"):
        a = getattr(out, name)
        rows = rng.uniform(size=len(a)) < 0.4
        steps = rng.choice([-2, -1, 1, 1, 2, 3, 40, -300], size=a.shape).astype(np.float32) * np.float32(2.0 ** -7)
        a[rows] += steps[rows]
        a[rng.uniform(size=a.shape) < 0.01] = np.float32(0.1234567)  # off any grid
    out.colors[rng.uniform(size=len(out)) < 0.01, 0] = np.nan
    out.active[rng.uniform(size=len(out)) < 0.1] ^= True
    out.t_c[rng.uniform(size=len(out)) < 0.3] += 1
    return rounded(out, PublishConfig(**{f"{g}_bits": b for g, b in grids.items()})) if grids else out


@pytest.mark.parametrize("seed", range(4))
def test_format_6_rebuilds_every_state_of_a_run_of_random_deltas_bit_exactly(tmp_path, seed):
    """Rows updated, removed, added, activated and moved by loop corrections over several deltas, with
    and without grids: the reader groups each delta's row bits by the same history as the writer."""
    rng = np.random.default_rng(seed)
    grids = GRIDS if seed % 2 == 0 else None
    first = splats(300, seed=seed)
    states = [rounded(first, CFG) if grids else first]
    events: list = [_delta(0, "init", SplatArrays.empty(), states[0])]
    for i in range(1, 7):
        s = _moved(rng, states[-1], grids)
        s = s.take(np.flatnonzero(rng.uniform(size=len(s)) > 0.05))  # some rows removed
        new = splats(40, 1000 * i, seed=seed + i)
        s = SplatArrays.concat([s, rounded(new, CFG) if grids else new])
        if i in (3, 5):  # a loop: every splat moves with its anchor keyframe, then some more
            ids = np.unique(states[-1].t_c)
            before = np.stack([rigid(rng) for _ in ids])
            pgo = PoseGraphResult(10 * i, 1.0, 0.1, 4, ids, before, np.stack([rigid(rng) @ T for T in before]), True)
            moved = C.predict(states[-1], C.correction_of(pgo), grids)
            s = SplatArrays.concat([_moved(rng, moved, grids), rounded(new, CFG) if grids else new])
            events.append(pgo)
        events.append(_delta(i, "loop" if i in (3, 5) else "keyframe", states[-1], s))
        states.append(s)
    rebuilt = _record_and_rebuild(tmp_path / "run.mcap", events, grids)
    assert len(rebuilt) == len(states) and all(_same_bits(a, b) for a, b in zip(rebuilt, states))


def test_format_6_groups_the_row_bits_by_each_rows_history_and_codes_a_rows_steps_in_one_byte(tmp_path):
    """The same 100 rows of 1000 move every delta: from the second delta on, the "updated" bits of the
    rows whose last update moved their centres come last, all set, so they cost almost nothing; a row's
    three centre steps are one byte."""
    q = np.float32(2.0 ** -CFG.means_bits)
    states = [rounded(splats(1000, seed=3), CFG)]
    states[0].active[:] = True
    for _ in range(4):
        s = states[-1].take(np.arange(len(states[-1])))
        s.means[100:200] += np.array([1, 0, -1], np.float32) * q
        states.append(s)
    events = [_delta(0, "init", SplatArrays.empty(), states[0])]
    events += [_delta(i, "keyframe", states[i - 1], states[i]) for i in range(1, len(states))]
    ctx = E.Context(GRIDS)
    coded = [msg["updated"] for e in events for topic, msg in event_messages(e, ctx)]
    rows = [np.unpackbits(u["rows"]) for u in coded[1:]]
    assert all(len(r) == (1000 + 9 * 100 + 7) // 8 * 8 for r in rows)
    assert rows[0][:1000].sum() == 100  # first move: no history, the rows in id order (all never updated)
    assert np.flatnonzero(rows[0][:1000]).tolist() == list(range(100, 200))
    for r in rows[1:]:  # then: the 900 untouched rows first, the 100 that moved their centres last
        assert r[:900].sum() == 0 and r[900:1000].all()
        assert r[1000:1100].all() and not r[1100:1000 + 9 * 100].any()  # centres changed, no other field
    # steps +1, 0, -1 along the values' trend: zigzag 2, 0, 2 once the trend is known (first: 2, 0, 1)
    assert coded[1]["means"].tolist() == [2 + 0 * 6 + 1 * 36] * 100 and len(coded[1]["means_more"]) == 0
    assert all(u["means"].tolist() == [2 + 0 * 6 + 2 * 36] * 100 for u in coded[2:])
    rebuilt = _record_and_rebuild(tmp_path / "run.mcap", events)
    assert all(_same_bits(a, b) for a, b in zip(rebuilt, states))


def test_format_6_codes_an_added_splats_second_extent_against_its_first():
    iso = rounded(splats(200, seed=9), CFG)
    iso.scales[:, 1] = iso.scales[:, 0]
    iso.scales[:3, 1] *= np.float32(1.5)  # three anisotropic splats
    msg = _added_round_trip(iso)
    k = C._zigzag_values(msg["scales"], (200, 2))
    assert np.flatnonzero(k[:, 1]).tolist() == [0, 1, 2]
    old = C.encode_added(iso, GRIDS, version="5")
    assert not np.array_equal(C._zigzag_values(old["scales"], (200, 2))[:, 1], k[:, 1])
    text = R.SPLAT_ROWS_DEFINITION
    back = C.decode_added(E.decode("gslog_msgs/msg/SplatRows", E.encode("gslog_msgs/msg/SplatRows", old, text), text),
                          GRIDS, version="5")
    assert _same_bits(back, iso)
