"""A child that calls slam.parent_watch.exit_with_parent is gone within 2 s of its parent's SIGKILL,
whatever it is doing: busy computing, blocked at exit on a queue nobody reads, or waiting for work."""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from helpers import REPO

PARENT = f"""
import multiprocessing as mp, sys, time
sys.path.insert(0, {str(REPO)!r})
from slam.parent_watch import exit_with_parent

def child(q, mode, watch):
    if watch != "none":
        exit_with_parent(pdeathsig=watch == "pdeathsig")
    print("ready", flush=True)
    if mode == "busy":
        while True:
            sum(range(10000))
    elif mode == "blocked_put":  # the reply the killed run never reads: the feeder blocks at exit
        q.put(b"x" * 4_000_000)
    else:
        q.get()

if __name__ == "__main__":
    ctx = mp.get_context(sys.argv[3])
    q = ctx.Queue()
    p = ctx.Process(target=child, args=(q, sys.argv[1], sys.argv[2]))
    p.start()
    print(p.pid, flush=True)
    time.sleep(600)
"""


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def _kill_parent(script: Path, mode: str, watch: str, start: str) -> tuple[int, float | None]:
    """SIGKILL the parent once its child is running; (child pid, seconds until the child was gone or None)."""
    parent = subprocess.Popen([sys.executable, str(script), mode, watch, start], stdout=subprocess.PIPE, text=True)
    try:
        lines = {parent.stdout.readline().strip(), parent.stdout.readline().strip()}
        assert "ready" in lines, lines
        child = int(next(x for x in lines if x.isdigit()))
        time.sleep(0.3)  # into its busy loop / blocked put / wait
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=10)
        t0 = time.monotonic()
        while _alive(child) and time.monotonic() - t0 < 2.5:
            time.sleep(0.02)
        return child, None if _alive(child) else time.monotonic() - t0
    finally:
        if parent.poll() is None:
            parent.kill()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc")
@pytest.mark.parametrize("start", ["spawn", "forkserver"])  # forkserver: the child's parent process is the server
def test_child_is_gone_within_two_seconds_of_every_parent_kill(tmp_path, start):
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    for mode, watch in [("busy", "pdeathsig"), ("blocked_put", "pdeathsig"), ("get", "pdeathsig"),
                        ("busy", "watchdog"), ("blocked_put", "watchdog")]:
        child, gone_after = _kill_parent(script, mode, watch, start)
        assert gone_after is not None and gone_after < 2.0, f"{mode}/{watch}: child {child} outlived its parent"
    # without the watch the same child outlives its parent (the orphan this guards against)
    child, gone_after = _kill_parent(script, "blocked_put", "none", start)
    try:
        assert gone_after is None
    finally:
        if _alive(child):
            import os
            os.kill(child, signal.SIGKILL)
