"""What the back-end's fork server imports (``process_start.PRELOAD``): the back-end, and a prompt exit.

The server only forks; when its parent dies it has nothing to flush or clean, yet a normal interpreter
exit with torch, GTSAM and OpenCV loaded takes 0.5-2 s on two cores. So after the imports it registers
an exit hook that ends the process at once. Hooks run last-registered first, and forked back-ends leave
through ``os._exit``, so the hook runs in the server only and skips nothing that anyone waits for.
"""
from __future__ import annotations

import atexit
import os

import slam.backend  # noqa: F401  (the point of the module: imported once, shared by every fork)

atexit.register(os._exit, 0)
