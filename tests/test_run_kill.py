"""SIGKILL during `gslog run` leaves a run file whose messages up to one second before the kill are readable."""
from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
import time

from conftest import REPO

from gslog import run_format as R
from gslog.run_reader import open_run

TINY = ["mapping.first_iterations=10", "mapping.iterations=2", "tracking.max_iterations=5",
        "backend_process=false", "record.snapshot_every=2"]
PROGRESS = re.compile(r"(\d+)/(\d+) \[")


def test_sigkill_keeps_everything_older_than_one_second(tmp_path):
    from gslog.record import SourceOptions, record

    session = tmp_path / "s.mcap"
    record("synthetic", session, opts=SourceOptions(frames=400, width=32, height=24), progress=False)
    out = tmp_path / "run.mcap"
    args = [sys.executable, "-m", "cli", "run", str(session), "-o", str(out)]
    for kv in TINY:
        args += ["--set", kv]
    proc = subprocess.Popen(args, cwd=REPO, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL)
    seen: list[tuple[float, int]] = []  # (monotonic time, frames done) from the progress bar

    def watch():
        buf = b""
        while True:
            chunk = proc.stderr.read1(256)
            if not chunk:
                return
            buf = (buf + chunk)[-512:]
            for m in PROGRESS.finditer(buf.decode(errors="replace")):
                n = int(m.group(1))
                if not seen or n > seen[-1][1]:
                    seen.append((time.monotonic(), n))

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    deadline = time.monotonic() + 240
    try:
        # kill mid-run: a few frames done, and well over a second of recording behind us
        while not (seen and seen[-1][1] >= 20 and time.monotonic() - seen[0][0] > 3.0):
            assert proc.poll() is None, "run ended before it could be killed"
            assert time.monotonic() < deadline, f"run made too little progress: {seen[-1:]}"
            time.sleep(0.05)
        killed_at = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    watcher.join(timeout=5)
    done_before = max(n for t, n in seen if t <= killed_at - 1.0)
    assert done_before >= 1 and seen[-1][1] < 400

    with open_run(out) as run:
        assert run.truncated
        assert run.config["tracking"]["max_iterations"] == 5  # metadata written at the start survives
        traj = run.trajectory()
        assert len(traj) >= done_before
        assert run.topic_counts[R.TRACKING_TOPIC] >= done_before
        assert run.topic_counts[R.GROUND_TRUTH_TOPIC] >= done_before
        # every frame up to then is there, in order, and the map can be rebuilt from what survived
        assert list(traj.stamps_ns[:done_before]) == sorted(traj.stamps_ns[:done_before])
        assert len(run.map_at()) > 0
