"""The compiled renderer's cache: one build shared by every checkout, and no lock a dead process can leave held."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys

import pytest

from helpers import REPO
from slam.render import build

pytestmark = pytest.mark.skipif(build.get() is None, reason="no C++ toolchain: the compiled renderer cannot be built")

LOAD = "from slam.render import build; m = build.build(); print(m.simd())"


def _load_from(root, timeout=120) -> subprocess.CompletedProcess:
    """Load (or build) the renderer as a process started in checkout ``root`` does."""
    env = dict(os.environ, PYTHONPATH=str(root))
    return subprocess.run([sys.executable, "-c", LOAD], cwd=root, env=env, capture_output=True, text=True,
                          timeout=timeout)


def _keyed_dir():
    return build.cache_dir() / f"gslog_render_{build.build_key(build.SOURCE.read_text(), build._flags())}"


def test_two_checkouts_alternating_share_one_build(tmp_path):
    other = tmp_path / "second-checkout"
    shutil.copytree(REPO / "slam", other / "slam", ignore=shutil.ignore_patterns("__pycache__"))
    so = next(_keyed_dir().glob("gslog_render_*.so"))
    built_at = so.stat().st_mtime_ns
    for root in (other, REPO, other):
        r = _load_from(root)
        assert r.returncode == 0, r.stderr
        assert build.BUILDING_NOTE not in r.stderr, f"rebuilt for {root}"
    assert so.stat().st_mtime_ns == built_at


def test_a_dead_builders_locks_do_not_hang_the_next_build():
    d = _keyed_dir()
    # a process that held gslog's lock and was killed mid-build ...
    holder = subprocess.Popen([sys.executable, "-c", (
        "import fcntl, sys, time; f = open(sys.argv[1], 'a'); fcntl.flock(f, fcntl.LOCK_EX); "
        "print('held', flush=True); time.sleep(600)"), str(d / "gslog.lock")], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    holder.send_signal(signal.SIGKILL)
    holder.wait(timeout=10)
    # ... and left torch's own lock file and no finished-build marker behind
    (d / "lock").write_text("")
    marker = d / build.BUILT_MARKER
    saved = marker.read_text()
    marker.unlink()
    try:
        r = _load_from(REPO, timeout=300)  # a hang is a timeout
        assert r.returncode == 0, r.stderr
        assert [ln for ln in r.stderr.splitlines() if "renderer" in ln] == [build.BUILDING_NOTE]
        assert marker.is_file() and not (d / "lock").exists()
    finally:
        if not marker.exists():
            marker.write_text(saved)


@pytest.mark.skipif(not (REPO / ".git").exists(), reason="--against reads a git revision")
def test_the_benchmark_times_this_kernel_against_a_revisions():
    """benchmarks/render.py --against REV: both kernels timed in one process, a paired ratio per phase and a
    same-bytes check (HEAD's kernel here, the checkout's own source or a committed one); a revision git does
    not know is one line and a non-zero exit."""
    argv = [sys.executable, "benchmarks/render.py", "--res", "64x48", "--n", "300", "--pairs", "2"]
    r = subprocess.run(argv + ["--against", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    rows = [line for line in r.stdout.splitlines() if line.startswith("| 64x48 | 300 |")]
    assert [row.split(" | ")[2] for row in rows] == ["projection", "binning", "raster fwd", "raster bwd",
                                                      "splat bwd", "total", "outputs and gradients"]
    if build.module_name() == build.module_name(subprocess.run(
            ["git", "show", "HEAD:slam/render/csrc/render.cpp"], cwd=REPO, capture_output=True, text=True).stdout):
        assert "the same bytes" in rows[-1]
    bad = subprocess.run(argv + ["--against", "no-such-revision"], cwd=REPO, capture_output=True, text=True,
                         timeout=600)
    assert bad.returncode != 0 and "no-such-revision" in bad.stderr and "Traceback" not in bad.stderr
