"""Builds, or finds in the cache, the compiled CPU renderer (csrc/render.cpp).

The build is JIT through torch.utils.cpp_extension, cached under $GSLOG_CACHE or ~/.cache/gslog,
keyed by the source, flags, torch/Python versions, the C++ compiler and the CPU (it is compiled
for this CPU with -march=native, so a shared home directory on another machine gets its own build).
GSLOG_RENDER_MARCH overrides "native" (e.g. x86-64 for the portable path, x86-64-v3 for AVX2), for
a build shared by different machines. GSLOG_PROFILE=native builds the fused arithmetic (see arith()).

One build per key, shared by any number of checkouts and venvs: the source is copied into the
keyed folder and built from there (torch's build files hold the source path, so building from each
checkout's own path would rebuild whenever two checkouts alternate), and a finished build is
marked (``built``) and then loaded directly, without torch's build step. The build runs under an
``fcntl.flock`` on ``gslog.lock``, which the kernel releases when its holder dies; torch's own
``lock`` file, which a process killed mid-build leaves behind (and torch then waits on forever),
is removed under that lock before building. A build says so on stderr, in one line.
``python -m slam.render.build`` pre-builds it (scripts/setup runs it) and exits non-zero on failure.
"""
from __future__ import annotations

import fcntl
import hashlib
import importlib.util
import logging
import os
import platform
import shutil
import sys
from contextlib import contextmanager
from pathlib import Path

import torch

SOURCE = Path(__file__).parent / "csrc" / "render.cpp"
BUILT_MARKER = "built"  # written once the module in a keyed folder is complete
BUILDING_NOTE = "gslog: building the renderer (one time, ~40 s)"
_log = logging.getLogger("slam.render")
_module = None
_failure: str | None = None


def cache_dir() -> Path:
    root = Path(os.environ.get("GSLOG_CACHE") or Path.home() / ".cache" / "gslog")
    return root / "torch_extensions"


def _arch_flags() -> list[str]:
    target = march()
    machine = platform.machine().lower()
    if machine in ("x86_64", "amd64"):
        return [f"-march={target}"]
    if machine in ("aarch64", "arm64"):
        return [f"-mcpu={target}"]
    return []


def _cpu_signature() -> str:
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor() + platform.machine()
    keep = [ln for ln in lines if ln.split(":")[0].strip() in ("model name", "flags", "Features", "CPU part")]
    return "\n".join(sorted(set(keep)))


def _compiler_signature() -> str:
    """The C++ compiler torch will call (its resolved path, size and mtime): a new toolchain, a new build."""
    found = shutil.which(os.environ.get("CXX") or "c++")
    if found is None:
        return "no compiler"
    real = Path(found).resolve()
    st = real.stat()
    return f"{real} {st.st_size} {st.st_mtime_ns}"


def arith() -> str:
    """"exact" (unfused multiply-adds and true divisions: the same bits from every -march) in the
    portable profile, "fused" (FMA, reciprocal estimates: faster, each ISA its own bits) with
    GSLOG_PROFILE=native (slam/repro.py)."""
    return "fused" if os.environ.get("GSLOG_PROFILE") == "native" else "exact"


def march() -> str:
    return os.environ.get("GSLOG_RENDER_MARCH") or "native"


def _flags() -> list[str]:
    # No FMA contraction and no fast-math anywhere: forward and backward must re-derive bit-identical
    # α masks, and in the exact profile every -march must evaluate the same IEEE operations.
    fused = ["-DGSLOG_FUSED"] if arith() == "fused" else []
    return ["-O3", "-ffp-contract=off", "-fno-fast-math"] + fused + _arch_flags()


def build_key(source_text: str, flags: list[str]) -> str:
    return hashlib.sha256("\0".join([source_text, " ".join(flags), torch.__version__, sys.version,
                                     _cpu_signature(), _compiler_signature()]).encode()).hexdigest()[:16]


@contextmanager
def _locked(directory: Path):
    """An exclusive flock on ``directory/gslog.lock`` (released by the kernel if this process dies)."""
    with open(directory / "gslog.lock", "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print("gslog: waiting for another process building the renderer", file=sys.stderr, flush=True)
            fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _load_built(name: str, directory: Path):
    spec = importlib.util.spec_from_file_location(name, directory / f"{name}.so")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def module_name(text: str | None = None) -> str:
    """The keyed name of this checkout's build here (what a suite job's key records as the renderer), or of
    the build of source ``text``."""
    return f"gslog_render_{build_key(SOURCE.read_text() if text is None else text, _flags())}"


def build(verbose: bool = False, text: str | None = None):
    """Compile (or load the cached build of) the extension module; raises on failure. ``text``: another
    version of csrc/render.cpp to build instead of this checkout's (benchmarks/render.py --against)."""
    flags = _flags()
    text = SOURCE.read_text() if text is None else text
    name = module_name(text)
    directory = cache_dir() / name
    if (directory / BUILT_MARKER).is_file():
        return _load_built(name, directory)
    directory.mkdir(parents=True, exist_ok=True)
    with _locked(directory):
        if (directory / BUILT_MARKER).is_file():  # built by another process while we waited
            return _load_built(name, directory)
        from torch.utils.cpp_extension import load

        source = directory / SOURCE.name
        if not source.is_file() or source.read_text() != text:  # rewritten, ninja would rebuild
            source.write_text(text)  # the path torch's build files hold is the same for every checkout
        (directory / "lock").unlink(missing_ok=True)  # torch's baton, left by a process killed mid-build
        print(BUILDING_NOTE, file=sys.stderr, flush=True)
        module = load(name=name, sources=[str(source)], extra_cflags=flags, build_directory=str(directory),
                      verbose=verbose)
        (directory / BUILT_MARKER).write_text(f"{name}\n")
        return module


def get():
    """The compiled module, or None when it cannot be built (said once, on one line)."""
    global _module, _failure
    if _module is None and _failure is None:
        try:
            _module = build()
        except Exception as exc:  # any compiler/toolchain failure means: use the reference
            _failure = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
            _log.warning("gslog: compiled CPU renderer unavailable (%s); using the PyTorch reference", _failure)
    return _module


def main() -> int:
    try:
        module = build()
    except Exception as exc:
        print(f"slam.render.build: compiling {SOURCE} failed: {exc}", file=sys.stderr)
        return 1
    print(f"compiled CPU renderer ready ({module.simd()} path) in {cache_dir()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
