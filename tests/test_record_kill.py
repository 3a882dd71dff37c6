"""A recording killed with SIGKILL keeps every frame older than one second; Ctrl-C finishes the file."""
from __future__ import annotations

import re
import signal
import subprocess
import threading
import time

import numpy as np

from helpers import partial_of, start_gslog
from converters.synthetic import SyntheticSource
from gslog.mcap_io import McapReader
from gslog.session import open_session

ARGS = ["record", "synthetic", "--frames", "100000", "--width", "40", "--height", "30"]


def _start(out):
    return start_gslog(*ARGS, "-o", out, env={"PYTHONUNBUFFERED": "1"},
                       stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _progress_reader(proc, reports):
    """Collect (arrival time, frames done) from tqdm's bar on stderr; frames are written before the bar counts them."""
    buf = b""
    while chunk := proc.stderr.read1(4096):
        buf += chunk
        *parts, buf = re.split(rb"[\r\n]", buf)
        now = time.monotonic()
        for p in parts:
            m = re.search(rb"\| *(\d+)/100000 \[", p)
            if m:
                reports.append((now, int(m.group(1))))


def _run_until(out, seconds):
    proc = _start(out)
    reports = []
    t = threading.Thread(target=_progress_reader, args=(proc, reports), daemon=True)
    t.start()
    deadline = time.monotonic() + 60
    while not (reports and reports[-1][0] - reports[0][0] > seconds) and time.monotonic() < deadline:
        assert proc.poll() is None, proc.stderr.read()
        time.sleep(0.05)
    assert reports, "no progress reported"
    return proc, reports, t


def _check_frames(session_path, n):
    src = SyntheticSource(100000, 40, 30)
    with open_session(session_path) as s:
        assert s.frame_count >= n
        frames = list(s.frames())
    assert len(frames) == s.frame_count
    for f in (frames[0], frames[n // 2], frames[-1]):
        color, depth = src.render(src.poses[f.index])
        assert f.stamp_ns == src.stamp_ns(f.index)
        np.testing.assert_array_equal(f.color, color)
        np.testing.assert_array_equal(f.depth, depth)
    return len(frames)


def test_sigkill_keeps_everything_older_than_one_second(tmp_path, gslog_cli):
    out = tmp_path / "killed.mcap"
    proc, reports, reader = _run_until(out, 3.0)
    kill_time = time.monotonic()
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    reader.join(timeout=10)
    safe = max(n for t, n in reports if t <= kill_time - 1.0)
    assert safe > 0
    assert not out.exists()  # the killed recording stays under its partial name
    partial = partial_of(out)
    with McapReader(partial) as r:
        assert r.truncated
    kept = _check_frames(partial, safe)
    fixed = tmp_path / "fixed.mcap"
    res = gslog_cli("recover", partial, "-o", fixed)
    assert res.returncode == 0, res.stderr
    with McapReader(fixed) as r:
        assert not r.truncated
        assert r.metadata["gslog.session"]["source_format"] == "synthetic"
    assert _check_frames(fixed, safe) == kept


def test_ctrl_c_leaves_a_finished_file(tmp_path):
    out = tmp_path / "interrupted.mcap"
    proc, reports, reader = _run_until(out, 1.0)
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=30)
    reader.join(timeout=10)
    assert proc.returncode == 130
    assert not list(tmp_path.glob("*.partial"))  # finished and renamed
    done = reports[-1][1]
    with McapReader(out) as r:
        assert not r.truncated
        assert r.metadata["gslog.session_summary"]["interrupted"] == "true"
    assert _check_frames(out, done) >= done
