"""Builds, or finds in the cache, the compiled CPU renderer (csrc/render.cpp).

The build is JIT through torch.utils.cpp_extension, cached under $GSLOG_CACHE or ~/.cache/gslog,
keyed by the source, flags, torch/Python versions and the CPU (it is compiled for this CPU with
-march=native, so a shared home directory on another machine gets its own build).
GSLOG_RENDER_MARCH overrides "native" (e.g. x86-64 for the portable path, x86-64-v3 for AVX2), for
a build shared by different machines.
``python -m slam.render.build`` pre-builds it (scripts/setup runs it) and exits non-zero on failure.
"""
from __future__ import annotations

import hashlib
import logging
import os
import platform
import sys
from pathlib import Path

import torch

SOURCE = Path(__file__).parent / "csrc" / "render.cpp"
_log = logging.getLogger("slam.render")
_module = None
_failure: str | None = None


def cache_dir() -> Path:
    root = Path(os.environ.get("GSLOG_CACHE") or Path.home() / ".cache" / "gslog")
    return root / "torch_extensions"


def _arch_flags() -> list[str]:
    target = os.environ.get("GSLOG_RENDER_MARCH") or "native"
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


def _flags() -> list[str]:
    # no FMA contraction: forward and backward must re-derive bit-identical α masks
    return ["-O3", "-ffp-contract=off"] + _arch_flags()


def build(verbose: bool = False):
    """Compile (or load the cached build of) the extension module; raises on failure."""
    from torch.utils.cpp_extension import load

    flags = _flags()
    key = hashlib.sha256("\0".join([SOURCE.read_text(), " ".join(flags), torch.__version__, sys.version,
                                    _cpu_signature()]).encode()).hexdigest()[:16]
    name = f"gslog_render_{key}"
    directory = cache_dir() / name
    directory.mkdir(parents=True, exist_ok=True)
    return load(name=name, sources=[str(SOURCE)], extra_cflags=flags, build_directory=str(directory), verbose=verbose)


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
