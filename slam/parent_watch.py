"""A child process that must not outlive its parent: the back-end dies within a second of a killed run.

Two mechanisms, because each alone has a gap:

- Linux ``prctl(PR_SET_PDEATHSIG, SIGKILL)``: the kernel kills this process the moment the parent
  thread that started it exits, whatever this process is doing (deep in a mapping step, or blocked
  at exit flushing a queue nobody reads). It is tied to the starting *thread*, and is Linux-only.
- A watchdog thread that waits on the parent's sentinel (a pipe multiprocessing closes when the
  parent dies) and polls ``os.getppid()``, then ``os._exit``: no queue feeder or atexit hook is
  waited for, since nobody is left to read what they would write.
"""
from __future__ import annotations

import ctypes
import multiprocessing
import multiprocessing.connection
import os
import signal
import sys
import threading

PR_SET_PDEATHSIG = 1
POLL_S = 0.2
EXIT_CODE = 3  # the process ended because its parent was gone


def set_pdeathsig() -> bool:
    """Ask the kernel for SIGKILL at the parent's death; False where prctl is not available."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _watch(parent_pid: int, sentinel: int | None) -> None:
    while os.getppid() == parent_pid:
        if sentinel is not None:
            if multiprocessing.connection.wait([sentinel], timeout=POLL_S):
                break
        else:
            threading.Event().wait(POLL_S)
    os._exit(EXIT_CODE)


def exit_with_parent(pdeathsig: bool = True) -> None:
    """Call first thing in a child process: it ends when its parent process ends (see the module docstring)."""
    if pdeathsig:
        set_pdeathsig()
    parent = multiprocessing.parent_process()  # None when not started by multiprocessing: watch the pid only
    # the process that forked this one: the parent, or a fork server (its parent's death ends the server, and
    # the parent's sentinel says so at once); a parent already gone shows as a closed sentinel
    parent_pid = os.getppid()
    sentinel = parent.sentinel if parent is not None else None
    # a parent that died before prctl took effect is caught by the first getppid() check of the watch
    threading.Thread(target=_watch, args=(parent_pid, sentinel), name="parent-watch", daemon=True).start()
