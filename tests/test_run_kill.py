"""Interrupting `gslog run`: SIGKILL leaves every message older than one second readable; Ctrl-C a finished file."""
from __future__ import annotations

import re
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest
from helpers import IN_PROCESS, QUICK_ITERATIONS, partial_of, set_flags, start_gslog

from gslog import run_format as R
from gslog.run_reader import open_run

TINY = [*QUICK_ITERATIONS, IN_PROCESS, "record.snapshot_every=2"]
PROGRESS = re.compile(r"(\d+)/(\d+) \[")


def _start_run(tmp_path, frames: int = 400):
    """A `gslog run` subprocess and the (monotonic time, frames done) pairs its progress bar shows."""
    from converters.record import record

    from converters.synthetic import SyntheticOptions

    session = tmp_path / "s.mcap"
    record("synthetic", session, options=SyntheticOptions(frames=frames, width=32, height=24), progress=False)
    out = tmp_path / "run.mcap"
    sets = set_flags(TINY)
    proc = start_gslog("run", session, "-o", out, *sets, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL)
    seen: list[tuple[float, int]] = []
    tail: list[bytes] = [b""]

    def watch():
        while True:
            chunk = proc.stderr.read1(256)
            if not chunk:
                return
            tail[0] = (tail[0] + chunk)[-2048:]
            for m in PROGRESS.finditer(tail[0][-512:].decode(errors="replace")):
                n = int(m.group(1))
                if not seen or n > seen[-1][1]:
                    seen.append((time.monotonic(), n))

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    return proc, out, seen, watcher, tail


def _wait_mid_run(proc, seen, min_frames=20, min_s=3.0):
    """Until a few frames are done and well over a second of recording lies behind."""
    deadline = time.monotonic() + 240
    while not (seen and seen[-1][1] >= min_frames and time.monotonic() - seen[0][0] > min_s):
        assert proc.poll() is None, "run ended before it could be interrupted"
        assert time.monotonic() < deadline, f"run made too little progress: {seen[-1:]}"
        time.sleep(0.05)


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return "X"


def _descendants(pid: int) -> dict[int, int]:
    """Processes below ``pid`` (Linux /proc), each with its depth: 1 for children, 2 for theirs."""
    parents = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                parents[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                pass
    out, frontier, depth = {}, {pid}, 0
    while frontier:
        depth += 1
        frontier = {c for c, p in parents.items() if p in frontier}
        out.update(dict.fromkeys(frontier, depth))
    return out


def test_sigkill_keeps_everything_older_than_one_second(tmp_path):
    proc, out, seen, watcher, _ = _start_run(tmp_path)
    try:
        _wait_mid_run(proc, seen)
        children = list(_descendants(proc.pid))
        killed_at = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    watcher.join(timeout=5)
    deadline = time.monotonic() + 2  # the back-end dies with its front-end (slam.parent_watch)
    while any(Path(f"/proc/{c}").exists() and _state(c) != "Z" for c in children) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not [c for c in children if Path(f"/proc/{c}").exists() and _state(c) != "Z"], "back-end outlived the run"
    done_before = max(n for t, n in seen if t <= killed_at - 1.0)
    assert done_before >= 1 and seen[-1][1] < 400

    assert not out.exists()
    with open_run(partial_of(out)) as run:
        assert run.truncated
        assert run.config["tracking"]["max_iterations"] == 5  # metadata written at the start survives
        traj = run.trajectory()
        assert len(traj) >= done_before
        assert run.topic_counts[R.TRACKING_TOPIC] >= done_before
        assert run.topic_counts[R.GROUND_TRUTH_TOPIC] >= done_before
        # every frame up to then is there, in order, and the map can be rebuilt from what survived
        assert list(traj.stamps_ns[:done_before]) == sorted(traj.stamps_ns[:done_before])
        assert len(run.map_at()) > 0


def test_ctrl_c_finishes_the_file_with_what_was_recorded(tmp_path):
    proc, out, seen, watcher, tail = _start_run(tmp_path)
    try:
        _wait_mid_run(proc, seen, min_frames=10, min_s=1.0)
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    watcher.join(timeout=5)
    assert code == 130, tail[0].decode(errors="replace")[-1500:]
    assert b"interrupted; what was recorded so far is in" in tail[0]
    assert not list(tmp_path.glob("*.partial"))
    with open_run(out) as run:
        assert not run.truncated  # a finished file: summary and footer written
        summary = run.metadata[R.SUMMARY_METADATA]
        assert summary["interrupted"] == "true"
        assert int(summary["frames"]) == run.topic_counts[R.POSE_TOPIC] >= seen[-1][1]
        assert run.topic_counts[R.POSE_TOPIC] < 400


def _sigkill_run_with_back_end(tmp_path, delay_s: float) -> float:
    """SIGKILL a `gslog run` whose back-end process is up ``delay_s`` s; seconds until every child was gone."""
    from converters.record import record

    from converters.synthetic import SyntheticOptions

    session = tmp_path / "s.mcap"
    if not session.exists():
        record("synthetic", session, options=SyntheticOptions(frames=200, width=32, height=24), progress=False)
    sets = set_flags(QUICK_ITERATIONS)  # the back-end in its own process (the default)
    proc = start_gslog("run", session, "-o", tmp_path / f"run{delay_s}.mcap", *sets, "--no-progress",
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while not _has_backend(proc.pid):
            assert proc.poll() is None and time.monotonic() < deadline, "no back-end process started"
            time.sleep(0.05)
        time.sleep(delay_s)
        kids = list(_descendants(proc.pid))  # the back-end, the fork server it came from, the resource tracker
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    t0 = time.monotonic()
    while any(Path(f"/proc/{c}").exists() and _state(c) != "Z" for c in kids) and time.monotonic() - t0 < 10:
        time.sleep(0.05)
    left = [c for c in kids if Path(f"/proc/{c}").exists() and _state(c) != "Z"]
    assert not left, f"processes {left} outlived the killed run"
    return time.monotonic() - t0


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _has_backend(pid: int) -> bool:
    """Whether the back-end runs below ``pid``: forked by the fork server (depth 2) or spawned (depth 1)."""
    return any(depth == 2 or "spawn_main" in _cmdline(c) for c, depth in _descendants(pid).items())


def test_sigkill_leaves_no_back_end_within_two_seconds(tmp_path):
    assert _sigkill_run_with_back_end(tmp_path, 2.0) < 2.0


@pytest.mark.slow
def test_repeated_sigkills_leave_no_back_end(tmp_path):
    """Five kills at different moments (start-up, first keyframe's mapping, later keyframes)."""
    for delay in (0.0, 0.5, 1.5, 3.0, 5.0):
        assert _sigkill_run_with_back_end(tmp_path, delay) < 2.0, f"kill {delay} s after the back-end started"
