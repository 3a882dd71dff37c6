"""Bad input and hostile outputs, one case per class (issue 16), with every input's sha256 checked
before and after; and a seeded fuzz of the session and run readers on truncations and bit flips.

Classes elsewhere: the back-end after a SIGKILL (test_parent_watch.py, test_run_kill.py), the
renderer cache's locks (test_render_build.py), `view --serve` on 127.0.0.1 (test_view.py).
"""
from __future__ import annotations

import hashlib
import os
import signal
from pathlib import Path

import numpy as np
import pytest

from helpers import IN_PROCESS, TINY_QUICK, set_flags, color_image, depth_image, write_color, write_depth
from gslog.errors import InputError

TINY = [*TINY_QUICK, IN_PROCESS]
W, H, N = 32, 24, 6
K = ("--intrinsics", "30,30,15.5,11.5")  # for the small TUM images


def _sets(*extra: str) -> list[str]:
    return set_flags([*TINY, *extra])


def _hashes(folder: Path) -> dict[str, str]:
    """sha256 of every file under ``folder`` (symlinks as their link text)."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_symlink():
            out[str(p)] = "link:" + os.readlink(p)
        elif p.is_file():
            out[str(p)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _one_line_exit_2(r, words: str) -> None:
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert words in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr


def _tum_folder(root: Path, frames: int = 4, bad_gt_line: str | None = None) -> Path:
    """A small TUM RGB-D folder: rgb.txt, depth.txt, groundtruth.txt and the images they list."""
    folder = root / "rgbd_dataset_freiburg1_xyz"
    rgb, depth, gt = ["# rgb"], ["# depth"], ["# timestamp tx ty tz qx qy qz qw"]
    for i in range(frames):
        t = 1305031102.0 + i / 30
        write_color(folder / "rgb" / f"{t:.6f}.png", color_image(i, W, H))
        write_depth(folder / "depth" / f"{t:.6f}.png", depth_image(i, W, H))
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth.append(f"{t:.6f} depth/{t:.6f}.png")
    for i in range(frames + 2):
        gt.append(f"{1305031102.0 + (i - 1) / 30:.4f} {0.01 * i} 0 0 0 0 0 1")
    if bad_gt_line is not None:
        gt[3] = bad_gt_line
    for name, lines in (("rgb.txt", rgb), ("depth.txt", depth), ("groundtruth.txt", gt)):
        (folder / name).write_text("\n".join(lines) + "\n")
    return folder


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Two tiny sessions of different trajectories and a run of each (module-wide, read-only)."""
    from converters.record import record
    from converters.synthetic import SyntheticOptions
    from gslog.replay import run

    d = tmp_path_factory.mktemp("bad_input")
    out = {}
    for name, trajectory in (("loop", "loop"), ("tour", "tour")):
        s = d / f"{name}.mcap"
        record("synthetic", s, options=SyntheticOptions(frames=N, width=W, height=H, trajectory=trajectory), progress=False)
        r = d / f"{name}-run.mcap"
        run(s, r, overrides=TINY, progress=False)
        out[name], out[f"{name}_run"] = s, r
    return out


# --- 1. no command writes over its inputs or its other outputs ------------------------------
def test_no_command_writes_over_an_input_or_another_output(files, tmp_path, gslog_cli):
    tum = _tum_folder(tmp_path)
    frame = sorted((tum / "rgb").iterdir())[0]
    s = tmp_path / "s.mcap"
    s.write_bytes(files["loop"].read_bytes())
    run = tmp_path / "run.mcap"
    run.write_bytes(files["loop_run"].read_bytes())
    (tmp_path / "c.yaml").write_text("seed: 3\n")
    os.link(s, tmp_path / "hard.mcap")
    (tmp_path / "link.mcap").symlink_to(s.name)
    os.link(tum / "rgb.txt", tmp_path / "rgb-link.mcap")
    cases = [
        (("record", tum, "-o", tum / "groundtruth.txt"), "a file of the input folder"),
        (("record", tum, "-o", frame), "a file of the input folder"),
        (("record", tum, "-o", tmp_path / "rgb-link.mcap"), "a hard link to a file of the input folder"),
        (("run", s, "--config", tmp_path / "c.yaml", "-o", tmp_path / "c.yaml", *_sets()), "would overwrite the input"),
        (("diff", s, s, "--rerun", s), "would overwrite the input"),
        (("view", s, "--save", s, "--no-progress"), "would overwrite the input"),
        (("export", run, "--ply", tmp_path / "x", "--tum", tmp_path / "x"), "given as two outputs"),
        (("recover", s, "-o", tmp_path / "hard.mcap"), "would overwrite the input"),  # a hard link
        (("recover", tmp_path / "link.mcap", "-o", s), "would overwrite the input"),  # through a symlink
    ]
    before = _hashes(tmp_path)
    for args, words in cases:
        _one_line_exit_2(gslog_cli(*args), words)
        assert _hashes(tmp_path) == before, args


# --- 1. a failed command leaves the old output as it was, and no partial file ---------------
def test_a_failed_record_keeps_the_old_output_and_leaves_no_partial(files, tmp_path, gslog_cli):
    tum = _tum_folder(tmp_path / "in")
    sorted((tum / "depth").iterdir())[2].write_bytes(b"\x89PNG broken")
    out = tmp_path / "out.mcap"
    out.write_bytes(files["tour"].read_bytes())
    before = _hashes(tmp_path)
    _one_line_exit_2(gslog_cli("record", tum, "-o", out, *K, "--no-progress"), "not a readable image")
    assert _hashes(tmp_path) == before and not list(tmp_path.glob("*.partial"))


# --- 2. NaN/inf never passes a gate; ground truth with NaN is rejected -------------------------
def test_non_finite_ground_truth_is_rejected_naming_file_and_line(tmp_path, gslog_cli):
    tum = _tum_folder(tmp_path, bad_gt_line="1305031102.0333 nan 0 0 0 0 0 1")
    before = _hashes(tmp_path)
    r = gslog_cli("record", tum, "-o", tmp_path / "s.mcap", *K, "--no-progress")
    _one_line_exit_2(r, "groundtruth.txt: line 4: non-finite value")
    assert _hashes(tmp_path) == before


def test_a_non_finite_quantity_fails_the_diff(files):
    from gslog.diff import RunRecord, Tolerances, compare, format_report
    from gslog.trajectory import Trajectory
    from gslog.session import open_session

    with open_session(files["loop"]) as s:
        gt = Trajectory(*s.ground_truth())
    poses = gt.poses.copy()
    poses[2, :3, 3] = np.nan  # a diverged estimate
    a = RunRecord("a.tum", "tum", gt)
    b = RunRecord("b.tum", "tum", Trajectory(gt.stamps_ns, poses))
    result = compare(a, b, Tolerances(max_trans=10.0, max_rot=10.0))  # NaN > 10 is False: passed before
    assert not result.within_tolerance
    assert result.violations[0].check == "finite"
    assert "poses.translation_m.rmse" in result.violations[0].detail["not_finite"]
    assert "not finite: poses.translation_m" in format_report(result)


def test_runs_of_different_sessions_say_so_and_use_their_own_ground_truth(files, gslog_cli):
    import json

    from gslog.run_reader import open_run

    r = gslog_cli("diff", files["loop_run"], files["tour_run"], "--max-ate-gt", "10", "--json")
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert set(report["different_sessions"]) == {"a", "b"}
    for name, run in (("a", files["loop_run"]), ("b", files["tour_run"])):
        with open_run(run) as rr:
            own = float(rr.metadata["gslog.run_summary"]["ate_rmse_m"])  # the run's ATE against its own session
        assert report["ground_truth"][f"ate_{name}"]["translation_m"]["rmse"] == pytest.approx(own, rel=1e-9)
    text = gslog_cli("diff", files["loop_run"], files["tour_run"], "--max-ate-gt", "10").stdout
    assert text.startswith("note: A and B are runs of different sessions")


# --- 3. CRCs on every read; recover says what it kept and dropped ------------------------------
def _multi_chunk_copy(src: Path, dst: Path) -> None:
    from gslog.mcap_io import McapReader, McapWriter

    with McapReader(src) as r, McapWriter(dst, r.metadata, chunk_size=8192, flush_interval_s=None) as w:
        for m in r.raw_messages():
            w.register_schema(m.schema.name, m.schema.data.decode())
            w.write_encoded(m.topic, m.schema.name, m.log_time_ns, m.data, m.publish_time_ns)


def test_a_bit_flip_in_a_chunk_is_found_and_recover_drops_that_chunk(files, tmp_path, gslog_cli):
    from gslog.mcap_io import McapReader, _records
    from mcap.records import Chunk

    good = tmp_path / "good.mcap"
    _multi_chunk_copy(files["loop"], good)
    chunks = [(off, end) for off, rec, end in _records(good) if isinstance(rec, Chunk)]
    assert len(chunks) >= 3
    data = bytearray(good.read_bytes())
    off, end = chunks[1]
    data[end - 40:end - 24] = bytes(b ^ 0x5A for b in data[end - 40:end - 24])  # 16 bytes inside a chunk
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    before = _hashes(tmp_path)
    for cmd in (("info", bad), ("run", bad, "-o", tmp_path / "r.mcap", *_sets())):
        _one_line_exit_2(gslog_cli(*cmd), "damaged")
    fixed = tmp_path / "fixed.mcap"
    r = gslog_cli("recover", bad, "-o", fixed)
    assert r.returncode == 0 and "dropped 1 damaged chunk(s)" in r.stdout, r.stdout + r.stderr
    with McapReader(good) as g, McapReader(fixed) as f:
        kept = sum(f.topic_counts().values())
        assert 0 < kept < sum(g.topic_counts().values()) and f"kept {kept} messages" in r.stdout
    assert {k: v for k, v in _hashes(tmp_path).items() if k != str(fixed)} == before


def test_recover_of_a_file_with_nothing_intact_is_exit_2_and_writes_nothing(files, tmp_path, gslog_cli):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(files["loop"].read_bytes()[:600])
    _one_line_exit_2(gslog_cli("recover", cut, "-o", tmp_path / "fixed.mcap"), "nothing to recover")
    assert not (tmp_path / "fixed.mcap").exists() and not list(tmp_path.glob("*.partial"))


# --- 4, 5. config values, usage errors, unwritable outputs ------------------------------------
def test_an_out_of_range_set_value_is_one_line_and_writes_nothing(files, tmp_path, gslog_cli):
    out = tmp_path / "r.mcap"
    _one_line_exit_2(gslog_cli("run", files["loop"], "-o", out, "--set", "mapping.first_iterations=-1"),
                     "mapping.first_iterations: must be in [0, 100000], got -1")
    assert not list(tmp_path.iterdir())


def test_a_usage_error_is_one_line(files, gslog_cli):
    _one_line_exit_2(gslog_cli("run", files["loop"]), "Missing option '-o' / '--output'")


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full")
def test_a_full_disk_is_one_line_exit_2(files, gslog_cli):
    _one_line_exit_2(gslog_cli("recover", files["loop"], "-o", "/dev/full"), "/dev/full: cannot write (No space left")


# --- 9. fuzz: truncations and bit flips of a session and a run ---------------------------------
class _Hang(Exception):
    pass


def _read_session(path: Path):
    from gslog.info import file_info
    from gslog.session import open_session

    file_info(path)
    with open_session(path) as s:
        frames = [(f.stamp_ns, f.color, f.depth, f.gt_pose) for f in s.frames()]
        if s.has_ground_truth:
            s.ground_truth()
    return frames


def _read_run(path: Path):
    from gslog.run_reader import open_run

    with open_run(path) as r:
        traj = r.trajectory()
        r.ground_truth()
        r.map_at(None)
        _ = r.config
    return traj


def _same_prefix(got, want) -> bool:
    if isinstance(want, list):  # session frames
        return len(got) <= len(want) and all(
            g[0] == w[0] and np.array_equal(g[1], w[1]) and np.array_equal(g[2], w[2]) for g, w in zip(got, want))
    n = len(got)
    return n <= len(want) and np.array_equal(got.stamps_ns, want.stamps_ns[:n]) and np.allclose(
        got.poses, want.poses[:n], rtol=0, atol=0)


def _mutations(data: bytes, rng: np.random.Generator, count: int):
    """Truncations (some very short), bit flips (at the start, the end, anywhere) and both at once
    (a killed file has no CRC over its records outside chunks)."""
    n = len(data)
    for i in range(count):
        kind = i % 4
        cut = n
        if kind in (0, 3):
            cut = int(rng.integers(0, 64)) if i % 12 == 0 else int(rng.integers(0, n))
        b = bytearray(data[:cut])
        what = f"cut at {cut}"
        if kind in (1, 2, 3) and b:
            zone = (0, min(len(b), 2048)) if kind == 1 else (max(0, len(b) - 2048), len(b)) if kind == 2 \
                else (0, len(b))
            for _ in range(int(rng.integers(1, 17))):
                pos = int(rng.integers(*zone))
                b[pos] ^= 1 << int(rng.integers(0, 8))
            what += f", flips in {zone}"
        yield what, bytes(b)


@pytest.mark.parametrize("kind", ["session", "run"])
def test_fuzzed_files_give_exit_2_or_the_right_data_never_a_traceback_or_a_hang(files, tmp_path, kind, gslog_cli):
    src = tmp_path / "src.mcap"  # small chunks: many record boundaries to cut and flip
    _multi_chunk_copy(files["loop"] if kind == "session" else files["loop_run"], src)
    read = _read_session if kind == "session" else _read_run
    want = read(src)
    data = src.read_bytes()
    rng = np.random.default_rng(16)
    previous = signal.signal(signal.SIGALRM, lambda *_: (_ for _ in ()).throw(_Hang()))
    try:
        for i, (what, mutated) in enumerate(_mutations(data, rng, 200)):
            p = tmp_path / f"m{i}.mcap"
            p.write_bytes(mutated)
            signal.setitimer(signal.ITIMER_REAL, 10.0)
            try:
                if i % 10 == 0:  # the command's own error mapping, in this process
                    assert gslog_cli("info", p).returncode in (0, 2)
                got = read(p)
            except InputError:
                continue
            except _Hang:
                pytest.fail(f"{kind} {what}: reading hung")
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
            assert _same_prefix(got, want), f"{kind} {what}: read without error but the data differ"
            p.unlink()
    finally:
        signal.signal(signal.SIGALRM, previous)


@pytest.mark.parametrize("size", range(1, 8))
def test_files_shorter_than_the_magic_are_one_line_exit_2(tmp_path, gslog_cli, size):
    """1-7 bytes (the start of the MCAP magic, or anything) once crashed the magic check (issue 12)."""
    for name, data in (("magic", b"\x89MCAP0\r\n"[:size]), ("other", bytes(range(7, 7 + size)))):
        p = tmp_path / f"{name}.mcap"
        p.write_bytes(data)
        for args in (("info", p), ("view", p, "--save", tmp_path / "v.rrd"), ("run", p, "-o", tmp_path / "r.mcap"),
                     ("export", p), ("diff", p, p), ("recover", p, "-o", tmp_path / "f.mcap")):
            r = gslog_cli(*args)
            assert r.returncode == 2, (args, r.stderr)
            assert len(r.stderr.strip().splitlines()) == 1 and str(p) in r.stderr, (args, r.stderr)
        assert p.read_bytes() == data
    assert not [q.name for q in tmp_path.iterdir() if q.suffix != ".mcap" or q.stem not in ("magic", "other")]
