"""The portable reproducibility profile (slam/repro.py) simulated on this machine: the same tiny
session run with the renderer built for native, x86-64-v3 (AVX2) and x86-64 (portable), at 1 and 2
threads, gives byte-identical message payloads (every topic but timing) and `gslog diff` exit 0.

ATen, MKL and oneDNN run at their AVX2 paths under the profile (apply_env), so every run here is
also what an AVX2-only CPU computes. Each -march is its own kernel build, cached under $GSLOG_CACHE
(~40 s once); the runs are 10 frames at 64x48 with short optimisations and loop closure on.
"""
from __future__ import annotations

import ast
import json
import os
import platform
import subprocess
import sys

import pytest
from helpers import IN_PROCESS, REPO, TINY_QUICK, gslog_argv, gslog_env, run_gslog

from gslog import run_format as R
from gslog.diff import compare_streams, load_record
from slam import repro

# Adam's steps (the default "auto" takes Newton's on a frame this small; NEWTON below covers those)
FAST = ["tracking.optimizer=adam", "mapping.first_iterations=20", "mapping.iterations=3", "tracking.max_iterations=10",
        "keyframes.distance=0.02", "record.snapshot_every=2", "loop.enabled=true"]
X86 = platform.machine() in ("x86_64", "AMD64")
MACHINES = [("native", 2), ("x86-64-v3", 1), ("x86-64", 2)]  # every march and both thread counts


NEWTON = ["tracking.optimizer=newton", "tracking.coarse_levels=0"]


def _run(session, out, march, threads, extra=()):
    """`gslog run` as on a machine whose renderer was built for ``march``, at ``threads`` threads."""
    sets = [x for kv in FAST + [f"threads={threads}", *extra] for x in ("--set", kv)]
    r = subprocess.run(gslog_argv(["run", session, "-o", out, "--no-progress", *sets]), cwd=REPO,
                       env=gslog_env(GSLOG_RENDER_MARCH=march), capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture(scope="module")
def machine_runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("repro")
    session = d / "s.mcap"
    r = run_gslog("record", "synthetic", "--frames", 10, "--width", 64, "--height", 48, "-o", session)
    assert r.returncode == 0, r.stderr
    return {(m, t): _run(session, d / f"{m}-{t}.mcap", m, t) for m, t in MACHINES}


@pytest.mark.skipif(not X86, reason="x86-64 -march targets")
def test_newton_tracking_is_byte_identical_on_simulated_machines(machine_runs, tmp_path):
    """The Newton tracker's curvature kernel and damped solve give the same bits on every -march and thread
    count too, and the option takes effect (its poses are not Adam's)."""
    session = machine_runs[MACHINES[0]].parent / "s.mcap"
    runs = [_run(session, tmp_path / f"{m}-{t}.mcap", m, t, NEWTON) for m, t in MACHINES]
    streams = [load_record(p, with_streams=True).streams for p in runs]
    for other in streams[1:]:
        for topic, d in compare_streams(streams[0], other).items():
            assert d["first_difference"] is None, (topic, d)
    adam = load_record(machine_runs[MACHINES[0]], with_streams=True).streams
    assert compare_streams(adam, streams[0])[R.POSE_TOPIC]["first_difference"] is not None


@pytest.mark.skipif(not X86, reason="x86-64 -march targets")
@pytest.mark.parametrize("march,threads", MACHINES[1:])
def test_runs_on_simulated_machines_are_byte_identical(machine_runs, march, threads):
    a, b = machine_runs[MACHINES[0]], machine_runs[(march, threads)]
    sa, sb = (load_record(p, with_streams=True).streams for p in (a, b))
    assert R.TIMING_TOPIC not in sa and set(sa) == set(sb)
    assert {R.POSE_TOPIC, R.KEYFRAME_TOPIC, R.MAP_DELTA_TOPIC} <= set(sa)
    for topic, d in compare_streams(sa, sb).items():
        assert d["first_difference"] is None, (topic, d)
    r = run_gslog("diff", a, b, "--json")
    assert r.returncode == 0, r.stdout + r.stderr
    profile = json.loads(r.stdout)["profile"]
    assert profile["identity_expected"]
    assert "profile_kernel_march" in profile["differ"] and ("profile_kernel_threads" in profile["differ"]) == (threads != 2)


@pytest.mark.skipif(not X86, reason="x86-64 -march targets")
def test_the_profile_is_recorded(machine_runs):
    from gslog.run_reader import open_run

    meta = open_run(machine_runs[("x86-64", 2)]).metadata[R.RUN_METADATA]
    assert meta["profile"] == "portable" and meta["profile_kernel_arith"] == "exact"
    assert meta["profile_kernel_march"] == "x86-64" and meta["profile_kernel_simd"] == "portable"
    assert meta["profile_torch_threads"] == "1" and meta["profile_kernel_threads"] == "2"
    assert meta["profile_torch_capability"] == "AVX2"
    assert meta["profile_env_MKL_CBWR"] == repro.ENV["MKL_CBWR"]
    assert meta["profile_blas"] == "openblas Haswell x1"


def test_profiles_that_change_results_are_named():
    base = {"profile": "portable", "profile_kernel_march": "native", "profile_torch_threads": "1",
            "profile_torch_capability": "AVX2"}
    assert repro.compare(base, dict(base, profile_kernel_march="x86-64")) == (["profile_kernel_march"], True)
    assert repro.compare(base, dict(base, profile_torch_capability="AVX512")) == (["profile_torch_capability"], False)
    assert repro.compare(base, dict(base, profile="native"))[1] is False
    late = dict(base, profile_in_effect="numpy loaded before the profile was applied")
    assert repro.compare(base, late) == (["profile_in_effect"], False)
    assert repro.compare(base, dict(base, profile_in_effect="yes"))[1]  # runs before the key: as "yes"


def _python(code: str, **extra: str) -> str:
    """``code`` in a fresh interpreter whose environment holds none of the profile's settings, as a user's
    shell (plus ``extra``); its stdout."""
    env = {k: v for k, v in gslog_env().items() if k not in repro.ENV and k != "GSLOG_PROFILE"} | extra
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    return r.stdout


LIBRARY_RUN = """
import warnings
{first}
from gslog.replay import run
from gslog.run_reader import open_run
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    run({session!r}, {out!r}, overrides={overrides!r}, progress=False)
print([str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)])
print(open_run({out!r}).metadata["gslog.run"]["profile_in_effect"])
"""


def test_a_library_run_says_when_numpy_loaded_before_the_profile(tiny_session, tmp_path):
    """numpy reads its dispatch settings when it loads: a script that imports it before gslog runs
    numpy's own paths (AVX-512 ones where the CPU has them). The run still runs, warns, and records it, and
    diff no longer expects identity with a run under the profile."""
    def library_run(first: str, name: str) -> list[str]:
        code = LIBRARY_RUN.format(first=first, session=str(tiny_session), out=str(tmp_path / name),
                                  overrides=[*TINY_QUICK, IN_PROCESS])
        return _python(code).splitlines()

    warned, in_effect = library_run("import numpy\nimport gslog", "late.mcap")
    assert "numpy loaded before the profile was applied" in in_effect
    assert "import gslog before numpy and torch" in warned and in_effect in warned
    assert library_run("import gslog\nimport numpy", "first.mcap") == ["[]", "yes"]
    r = run_gslog("diff", tmp_path / "first.mcap", tmp_path / "late.mcap", "--json")
    profile = json.loads(r.stdout)["profile"]
    assert "profile_in_effect" in profile["differ"] and not profile["identity_expected"]


BLAS_PRODUCT = """
import gslog, hashlib, numpy as np
from slam import repro
rng = np.random.default_rng(0)
a, b = rng.standard_normal((300, 200)).astype(np.float32), rng.standard_normal((200, 100)).astype(np.float32)
print(repro.blas_in_use(), repro.not_in_effect(), hashlib.sha256((a @ b).tobytes()).hexdigest())
"""


@pytest.mark.skipif(not repro.X86, reason="OpenBLAS's x86 kernels")
def test_the_profile_pins_numpys_blas_kernels():
    """numpy's OpenBLAS picks its kernels by CPU (SkylakeX's where AVX-512 is, Haswell's on an AVX2 CPU),
    and they round a float32 product differently, as do its thread counts; under the profile every x86 CPU
    from AVX2 up runs Haswell's at one thread, whatever the user's shell holds."""
    pinned = _python(BLAS_PRODUCT).split()
    assert " ".join(pinned[:-1]) == "[('openblas', 'Haswell', 1)] []"
    assert _python(BLAS_PRODUCT, OPENBLAS_CORETYPE="Haswell", OPENBLAS_NUM_THREADS="1").split() == pinned
    own = _python(BLAS_PRODUCT, GSLOG_PROFILE="native").split()  # no pin: OpenBLAS's own choice
    if "SkylakeX" in " ".join(own):  # an AVX-512 CPU (the machines this was measured on)
        assert own[-1] != pinned[-1]
    if (os.cpu_count() or 1) > 1:  # its threads split this product's sums differently too
        assert _python(BLAS_PRODUCT, OPENBLAS_CORETYPE="Haswell", OPENBLAS_NUM_THREADS="2").split()[-1] != pinned[-1]
    chosen = _python(BLAS_PRODUCT, OPENBLAS_CORETYPE="Sandybridge").split()
    assert "openblas runs at Sandybridge" in " ".join(chosen) and chosen[-1] != pinned[-1]


def test_the_tests_run_under_the_profile():
    """conftest.py applies it before numpy and torch load, unless a pytest plugin loaded them first."""
    assert repro.not_in_effect() == []


def test_benchmarks_run_under_the_profile():
    """benchmarks/_checkout.py applies the profile before numpy loads, and every benchmark imports it before
    anything that loads numpy or torch (accuracy.py once imported numpy first: its runs were this CPU's)."""
    out = _python("import sys; sys.path.insert(0, 'benchmarks')\nimport _checkout\nimport numpy, torch\n"
                  "from slam import repro; print(repro.not_in_effect())")
    assert out.strip() == "[]"
    for script in sorted((REPO / "benchmarks").glob("*.py")):
        if script.name == "_checkout.py":
            continue
        imports = [n for n in ast.parse(script.read_text()).body if isinstance(n, (ast.Import, ast.ImportFrom))]
        first = next(i for i, n in enumerate(imports) if isinstance(n, ast.Import) and n.names[0].name == "_checkout")
        header = "\n".join(ast.unparse(n) for n in imports[:first] if not (isinstance(n, ast.ImportFrom)
                                                                             and n.module == "__future__"))
        loaded = _python(header + "\nimport sys; print(sorted({'numpy', 'torch'} & set(sys.modules)))")
        assert loaded.strip() == "[]", (script.name, loaded)


@pytest.mark.skipif(not X86, reason="x86-64 -march targets")
def test_diff_says_whether_the_profiles_explain_a_difference(machine_runs):
    from dataclasses import replace

    from gslog.diff import compare, format_report

    a = load_record(machine_runs[MACHINES[0]])
    meta = a.metadata[R.RUN_METADATA]
    changed = dict(a.config, seed=a.config["seed"] + 1)  # any real difference
    for key, value, expected in (("profile_kernel_march", "x86-64", True),
                                 ("profile_torch_capability", "AVX512", False)):
        b = replace(a, config=changed, metadata={**a.metadata, R.RUN_METADATA: dict(meta, **{key: value})})
        result = compare(a, b)
        assert result.violations and result.sections["profile"]["identity_expected"] is expected
        text = format_report(result)
        assert f"reproducibility profiles differ in: {key} — " in text
        assert ("the profiles alone give bit-identical results" in text) is expected


@pytest.mark.slow
@pytest.mark.skipif(not X86, reason="x86-64 -march targets")
def test_loop_closing_tour_is_byte_identical_on_simulated_machines(tmp_path):
    """The long variant: the drifting tour of test_loop_closure_run, whose loops are accepted and
    move the poses (7 accepted), on every simulated machine: 3 runs, 15 min on 2 busy cores."""
    from converters.record import record
    from converters.synthetic import SyntheticOptions
    from helpers import DRIFTING, FRAMES, LAPS

    session = tmp_path / "tour.mcap"
    record("synthetic", session, options=SyntheticOptions(frames=FRAMES, width=128, height=96, trajectory="tour",
                                                    laps=LAPS), progress=False)
    sets = [kv for kv in DRIFTING if not kv.startswith("threads=")]
    runs = []
    for march, threads in MACHINES:
        out = tmp_path / f"{march}-{threads}.mcap"
        args = [x for kv in sets + [f"threads={threads}"] for x in ("--set", kv)]
        r = subprocess.run(gslog_argv(["run", session, "-o", out, "--no-progress", *args]), cwd=REPO,
                           env=gslog_env(GSLOG_RENDER_MARCH=march), capture_output=True, text=True, timeout=3600)
        assert r.returncode == 0, r.stderr
        runs.append(out)
    assert load_record(runs[0]).loop_edges, "the tour closes no loop: the test would prove less than it says"
    for b in runs[1:]:
        r = run_gslog("diff", runs[0], b, timeout=600)
        assert r.returncode == 0, r.stdout + r.stderr
