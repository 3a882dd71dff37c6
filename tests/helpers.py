"""What tests share besides fixtures (those are in conftest.py): where things are, how to run the CLI,
the tiny SLAM config, test images in dataset layouts, and small readers of what gslog wrote."""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]

# A SLAM config that runs a few synthetic frames in seconds (over the source's preset), and the line
# that keeps the back-end in the test's process. TINY_QUICK: fewer iterations, for runs that only
# need to exist.
TINY = ("mapping.first_iterations=20", "mapping.iterations=3", "tracking.max_iterations=10",
        "keyframes.distance=0.02", "record.snapshot_every=2", "record.final_points=true")
QUICK_ITERATIONS = ("mapping.first_iterations=10", "mapping.iterations=2", "tracking.max_iterations=5")
TINY_QUICK = (*QUICK_ITERATIONS, "keyframes.distance=0.02", "record.snapshot_every=2")
IN_PROCESS = "backend_process=false"
SCREENSHOT_ENV = {**os.environ, "GSLOG_PYTHON": sys.executable}  # the viewer of the rerun-sdk under test
TINY_FRAMES, TINY_WIDTH, TINY_HEIGHT = 8, 40, 30  # the shared tiny session (conftest.tiny_session)


# The drifting tour of test_loop_closure_run (its loops are accepted and move the poses), also run by
# test_repro's slow variant.
FRAMES, LAPS = 150, 1.25
DRIFTING = ["threads=1", "tracking.optimizer=adam", "tracking.motion_prior=false", "tracking.converge_window=1", "tracking.max_iterations=40",
            # every step on every pixel (the sparse coarse steps converge further: 0.185 m drift, loop 0.55x)
            "tracking.coarse_sparse=false",
            "tracking.lr_translation=0.003", "tracking.lr_rotation=0.0018", "mapping.first_iterations=30",
            "mapping.iterations=5", "mapping.pixel_fraction=1.0",
            # lock-step syncs: tracked against the one-keyframe-older map (sync_lag=1) the walk drifts less
            "sync_lag=0",
            "splat_init.sample_fraction=0.2", "splat_init.first_sample_fraction=0.3"]  # nothing in loop.*


def set_flags(overrides) -> list[str]:
    """Config overrides as `gslog run` flags: --set k=v --set ..."""
    return [a for kv in overrides for a in ("--set", kv)]


def _shared_real() -> Path:
    """The real third-party test data: $GSLOG_SHARED_DATA, else ../shared beside the checkout, else /work/shared."""
    for root in (os.environ.get("GSLOG_SHARED_DATA"), REPO.parent / "shared" / "data" / "real",
                 "/work/shared/data/real"):
        if root and Path(root).is_dir():
            return Path(root)
    return REPO.parent / "shared" / "data" / "real"


SHARED_REAL = _shared_real()


# --- the CLI as a child process ---------------------------------------------------------------
def gslog_argv(args) -> list[str]:
    return [sys.executable, "-m", "cli", *map(str, args)]


def gslog_env(**extra: str) -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""), **extra)


def _default_sigint() -> None:
    """A shell that starts the tests in the background (nohup, ``&``) hands SIG_IGN down, and Python
    keeps an ignored SIGINT ignored: children a test interrupts get the default back."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def run_gslog(*args, timeout=120, **kw) -> subprocess.CompletedProcess:
    """Run the `gslog` command (this checkout's cli.py) and capture its output."""
    return subprocess.run(gslog_argv(args), cwd=kw.pop("cwd", REPO), env=gslog_env(),
                          capture_output=True, text=True, timeout=timeout, **kw)


def start_gslog(*args, env: dict[str, str] | None = None, **popen_kw) -> subprocess.Popen:
    """Start the `gslog` command as a child the test can Ctrl-C (SIGINT) or kill."""
    return subprocess.Popen(gslog_argv(args), cwd=REPO, env=gslog_env(**(env or {})),
                            preexec_fn=_default_sigint, **popen_kw)


def partial_of(out: Path) -> Path:
    """The one ``NAME.<random>.partial`` file a SIGKILLed command left beside its output ``out``."""
    found = sorted(out.parent.glob(out.name + ".*.partial"))
    assert len(found) == 1, f"expected one partial file of {out.name}, found {found}"
    return found[0]


# --- test images in dataset layouts -----------------------------------------------------------
def color_image(i: int, width: int, height: int) -> np.ndarray:
    """HxWx3 uint8 RGB, different for every ``i``."""
    rng = np.random.default_rng(1000 + i)
    return rng.integers(0, 256, (height, width, 3), dtype=np.uint8)


def depth_image(i: int, width: int, height: int, high: int = 20000) -> np.ndarray:
    """HxW uint16 raw depth with some zeros (invalid), different for every ``i``."""
    rng = np.random.default_rng(5000 + i)
    d = rng.integers(500, high, (height, width), dtype=np.uint16)
    d[rng.random((height, width)) < 0.05] = 0
    return d


def write_color(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def write_depth(path: Path, depth: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), depth)


def read_back_color(path: Path) -> np.ndarray:
    """What a decoder gives for the file (JPEG is lossy: compare against this, not the array written)."""
    return cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


# --- reading back what gslog wrote ------------------------------------------------------------
_SPLAT_RNG = np.random.default_rng(7)


def rigid(rng) -> np.ndarray:
    """A random rigid 4x4 transform."""
    from gslog.trajectory import quat_xyzw_to_matrix

    T = np.eye(4)
    T[:3, :3] = quat_xyzw_to_matrix(rng.normal(size=4))
    T[:3, 3] = rng.normal(size=3)
    return T


def splats(n: int, first_id: int = 0, seed: int | None = None):
    """``n`` random splats (slam.events.SplatArrays) with ids from ``first_id``; from the shared generator
    unless ``seed`` is given (a test whose values must not depend on which tests ran before it)."""
    from slam.events import SplatArrays

    r = _SPLAT_RNG if seed is None else np.random.default_rng(seed)
    q = r.normal(size=(n, 4))
    return SplatArrays(ids=np.arange(first_id, first_id + n), means=r.normal(size=(n, 3)),
                       quats=q / np.linalg.norm(q, axis=1, keepdims=True), scales=r.uniform(0.001, 0.05, (n, 2)),
                       colors=r.uniform(size=(n, 3)), opacities=r.uniform(0.01, 0.99, n),
                       active=r.uniform(size=n) > 0.3, t_c=r.integers(0, 9, n), d_c=r.uniform(0, 3, n),
                       t_l=r.integers(0, 9, n))


def has_nan(value) -> bool:
    """A NaN anywhere in a decoded event (arrays, floats, lists, dataclass fields)."""
    if isinstance(value, np.ndarray):
        return value.dtype.kind == "f" and bool(np.isnan(value).any())
    if isinstance(value, float):
        return math.isnan(value)
    if isinstance(value, list):
        return any(has_nan(v) for v in value)
    if hasattr(value, "__dict__"):
        return any(has_nan(v) for v in vars(value).values())
    return False


def rerun_exe() -> Path:
    """The rerun CLI that ships with rerun-sdk (a test fails, not skips, without it)."""
    exe = Path(sys.executable).parent / "rerun"
    if not exe.exists():
        pytest.fail(f"the rerun CLI that ships with rerun-sdk is missing at {exe}")
    return exe


def rrd_archetype_rows(rrd: Path) -> dict[tuple[str, str], list]:
    """(entity, archetype field) -> list of rows, over every chunk of the recording."""
    import rerun.chunk as rc

    rows: dict[tuple[str, str], list] = {}
    for chunk in rc.RrdReader(str(rrd)).stream():
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if ":" in name and not name.startswith(("Mcap", "rerun.")):
                rows.setdefault((chunk.entity_path, name), []).extend(batch.column(name).to_pylist())
    return rows
