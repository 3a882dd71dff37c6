"""How the back-end's process starts: forked from a fork server that has imported the back-end once.

A spawned interpreter re-imports torch, GTSAM and OpenCV for every run (about 2.5 s on two cores) while
the front-end waits for the first keyframe's map. On Linux the back-end forks instead from
multiprocessing's fork server: a clean, single-threaded process that imports ``slam.backend`` once
(``slam.fork_server``, which also lets the server exit at once when its parent is gone).
``gslog run`` starts it before its own imports (``start_early``), so both import at once on the two
cores, and each back-end then starts in milliseconds. Forking the caller itself would be quicker still,
but the child would inherit whatever the caller holds: threads, locks, objects such as librealsense's
whose destructors wait for threads that do not exist in the child (a deadlock seen in the tests).
This module imports nothing heavy: ``cli.py`` calls it first.
"""
from __future__ import annotations

import multiprocessing
import sys

PRELOAD = ["slam.fork_server"]


def method() -> str:
    """The start method of the back-end's process: "forkserver" on Linux, "spawn" elsewhere."""
    return "forkserver" if sys.platform.startswith("linux") else "spawn"


def context() -> multiprocessing.context.BaseContext:
    """The multiprocessing context the back-end starts from (the fork server preloading ``PRELOAD``)."""
    ctx = multiprocessing.get_context(method())
    if method() == "forkserver":
        ctx.set_forkserver_preload(PRELOAD)
    return ctx


def start_early() -> None:
    """Start the fork server now, where there is one; it imports in the background while the caller goes on."""
    if method() == "forkserver":
        from multiprocessing import forkserver

        context()  # the server's preload list, which must be set before it starts
        forkserver.ensure_running()
