"""The reproducibility profile: what makes a run bit-identical on every x86-64 CPU from AVX2 upward
and at any thread count, and the record of it that a run carries (``profile_*`` in its metadata).

Three parts (docs/architecture.md, "Reproducibility profile"):
- the libraries' code paths, fixed before torch or numpy load (``apply_env``; a value already in the
  environment wins): ATen's kernels at AVX2, MKL's conditional numerical reproducibility at AVX2
  (strict), oneDNN at most AVX2, numpy's dispatch without its AVX-512 groups, numpy's and scipy's OpenBLAS
  at its Haswell kernels and one thread;
- torch's intra-op threads at 1 (its reductions and the scalar tails of its vector loops split by
  thread count), the compiled renderer's own pool at ``threads`` (its reductions run in fixed blocks);
- the renderer's "exact" arithmetic (slam/render/build.py): no FMA, true divisions, one exp.

This module must not import torch or numpy at top level: cli.py, tests/conftest.py,
benchmarks/_checkout.py and ``import gslog`` call ``apply_env`` before either loads; a run records
whether the profile holds in its process (``not_in_effect``: a script may have loaded numpy first).
"""
from __future__ import annotations

import os
import platform
import sys

ENV = {
    "ATEN_CPU_CAPABILITY": "avx2",
    "MKL_CBWR": "AVX2,STRICT",
    "ONEDNN_MAX_CPU_ISA": "AVX2",
    "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR",
    # OpenBLAS's threaded reductions split by thread count, and its idle threads spin on the core the
    # other process needs
    "OPENBLAS_NUM_THREADS": "1",
}
# numpy's and scipy's OpenBLAS pick their kernels by CPU (SkylakeX's on an AVX-512 CPU, AMD Zen 5 included,
# Haswell's on an AVX2 one), and those round differently: a run's alignment transform (/tf_static), a keyframe
# decision and the summary's ATE came out different in their last bits (the poses and map did not).
X86 = platform.machine().lower() in ("x86_64", "amd64")
if X86:
    ENV["OPENBLAS_CORETYPE"] = "Haswell"


PROFILES = ("portable", "native")


def profile() -> str:
    """GSLOG_PROFILE: "portable" (default) or "native" (each CPU its fastest paths and its own bits)."""
    return os.environ.get("GSLOG_PROFILE") or "portable"


# Libraries that read ENV when they load: set after one of them loaded, the profile is not in effect for it.
READERS = ("numpy", "torch")
_late: set[str] = set()  # those of READERS that had loaded when apply_env set ENV


def apply_env() -> None:
    """Fix the libraries' code paths (the portable profile); a bad GSLOG_PROFILE is one line, exit 2."""
    if profile() not in PROFILES:
        print(f"gslog: GSLOG_PROFILE must be portable or native, not {profile()!r}", file=sys.stderr)
        sys.exit(2)
    if profile() == "native":
        return
    missing = [key for key in ENV if key not in os.environ]
    for key in missing:
        os.environ[key] = ENV[key]
    if missing:
        _late.update(m for m in READERS if m in sys.modules)


def not_in_effect() -> list[str]:
    """Why the portable profile does not hold in this process (empty: it does, or the profile is native):
    an ENV value changed or unset, or set only after numpy or torch had loaded with their own paths
    (a script that imports numpy before gslog); torch's capability is checked as it runs."""
    if profile() == "native":
        return []
    why = [f"{key}={os.environ.get(key, '')!r} (the profile's: {value!r})"
           for key, value in ENV.items() if os.environ.get(key) != value]
    why += [f"{m} loaded before the profile was applied" for m in sorted(_late)]
    why += [f"{lib} runs at {arch}, {n} thread(s)" for lib, arch, n in blas_in_use()
            if lib == "openblas" and (arch.lower() != ENV.get("OPENBLAS_CORETYPE", arch).lower() or n != 1)]
    torch = sys.modules.get("torch")
    if torch is not None and torch.backends.cpu.get_cpu_capability() == "AVX512":  # above the profile's AVX2
        why.append("torch runs at AVX512")
    return why


def torch_threads(threads: int) -> int:
    """torch's intra-op threads in a run of ``threads``: 1 in the portable profile."""
    return threads if profile() == "native" else 1


def configure_threads(threads: int) -> None:
    """torch at 1 intra-op thread (thread-count-independent results), the renderer's pool at ``threads``.
    GSLOG_PROFILE=native gives torch ``threads`` too."""
    import torch

    torch.set_num_threads(torch_threads(threads))
    from slam.render import build

    module = build.get()
    if module is not None:
        module.set_threads(threads)


def blas_in_use() -> list[tuple[str, str, int]]:
    """(library, kernel architecture, threads) of each BLAS loaded in this process (threadpoolctl)."""
    from threadpoolctl import threadpool_info

    return sorted({(i["internal_api"], str(i.get("architecture")), int(i["num_threads"]))
                   for i in threadpool_info() if i.get("user_api") == "blas"})


def describe(threads: int, kernel: bool = True) -> dict[str, str]:
    """The profile as run metadata: what decides whether two runs can be bit-identical
    (``kernel``: the run renders with the compiled kernel)."""
    import numpy as np
    import torch

    from slam.render import build

    module = build.get() if kernel else None
    out = {
        "profile": profile(),
        "profile_kernel_simd": module.simd() if module is not None else "none",
        "profile_kernel_arith": module.arith() if module is not None else "none",
        "profile_kernel_march": build.march(),
        "profile_torch_capability": torch.backends.cpu.get_cpu_capability(),
        "profile_torch_threads": str(torch_threads(threads)),
        "profile_kernel_threads": str(threads),
        "profile_torch_version": torch.__version__,
        "profile_numpy_version": np.__version__,
        "profile_blas": "; ".join(f"{lib} {arch} x{n}" for lib, arch, n in blas_in_use()) or "none",
    }
    for key in ENV:
        out[f"profile_env_{key}"] = os.environ.get(key, "")
    out["profile_in_effect"] = "; ".join(not_in_effect()) or "yes"
    return out


# Profile keys whose difference does not change a portable run's results (the point of the profile).
NEUTRAL = ("profile_kernel_simd", "profile_kernel_march", "profile_kernel_threads")


def compare(a: dict[str, str], b: dict[str, str]) -> tuple[list[str], bool]:
    """(profile keys that differ, whether the two runs are still expected to be bit-identical)."""
    a, b = ({"profile_in_effect": "yes", **r} for r in (a, b))  # a run made before it was recorded: "yes"
    keys = sorted(k for k in set(a) | set(b) if k == "profile" or k.startswith("profile_"))
    differ = [k for k in keys if a.get(k) != b.get(k)]
    portable = a.get("profile") == b.get("profile") == "portable"
    held = a["profile_in_effect"] == b["profile_in_effect"] == "yes"
    return differ, portable and held and all(k in NEUTRAL for k in differ)
