"""`gslog suite` overhead over the sum of its runs, on the local process pool.

    .venv/bin/python benchmarks/suite.py                      # 4 synthetic sessions x 2 configs, --jobs 1
    .venv/bin/python benchmarks/suite.py --sessions 6 --frames 12 --jobs 2

Records small synthetic sessions, then times, in the same process and on the same machine state:
(1) each job as a plain ``gslog.replay.run`` call in this process, one after the other (the sum of
the runs); (2) ``gslog suite`` of the same sessions and configs on a pool of ``--jobs`` workers,
from planning (session hashes, config resolution) to the written tables and HTML report; (3) the
same suite again into the same folder, where every job is finished (the pure bookkeeping cost).
With ``--jobs 1`` the suite's wall time over the sum of the runs is its overhead (worker start-up,
torch import per worker, hashing, measuring, the diff-free tables). Wall-clock timings on a shared
machine: read them with the load average printed beside them.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import yaml

# keep this script's folder off the import path (benchmarks/slam.py shares its name with a package)
import _checkout  # noqa: E402,F401  (the checkout first on the import path, this folder last)

from converters.record import record  # noqa: E402
from converters.synthetic import SyntheticOptions  # noqa: E402
from gslog.replay import run  # noqa: E402
from gslog.suite import PoolExecutor, run_suite  # noqa: E402
from gslog.suite_file import load_suite  # noqa: E402

TINY = {"mapping.first_iterations": 20, "mapping.iterations": 3, "tracking.max_iterations": 10,
        "keyframes.distance": 0.02, "backend_process": False, "threads": 1}
CONFIGS = {"base": TINY, "fewer": {**TINY, "tracking.max_iterations": 4}}


def loadavg() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "n/a"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=4)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--size", default="64x48", help="synthetic WxH")
    ap.add_argument("--jobs", type=int, default=1)
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.split("x"))

    from slam.render import cpu

    cpu.available()  # build (or load) the compiled renderer before anything is timed
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "sessions").mkdir()
        for i in range(args.sessions):
            record("synthetic", root / "sessions" / f"s{i}.mcap", progress=False,
                   options=SyntheticOptions(frames=args.frames, width=w, height=h, seed=i))
        suite_path = root / "suite.yaml"
        suite_path.write_text(yaml.safe_dump({"sessions": ["sessions/*.mcap"],
                                              "configs": {n: {"set": c} for n, c in CONFIGS.items()}}))
        print(f"{args.sessions} sessions x {len(CONFIGS)} configs, {args.frames} frames at {w}x{h}, "
              f"--jobs {args.jobs}; load average before: {loadavg()}")

        t0 = time.perf_counter()
        for s in sorted((root / "sessions").glob("*.mcap")):
            for name, c in CONFIGS.items():
                run(s, root / f"{s.stem}.{name}.mcap", overrides=[f"{k}={v}" for k, v in c.items()], progress=False)
        runs_s = time.perf_counter() - t0
        print(f"sum of the runs (in-process, one after another): {runs_s:7.2f} s   load {loadavg()}")

        suite = load_suite(suite_path)
        t0 = time.perf_counter()
        result = run_suite(suite, root / "results", PoolExecutor(args.jobs), progress=False)
        suite_s = time.perf_counter() - t0
        jobs_s = sum(r["job_s"] for r in result.rows)
        print(f"gslog suite, {result.ran} jobs run:                 {suite_s:7.2f} s   load {loadavg()}"
              f"   (the jobs' own time in the workers: {jobs_s:.2f} s)")
        t0 = time.perf_counter()
        again = run_suite(suite, root / "results", PoolExecutor(args.jobs), progress=False)
        again_s = time.perf_counter() - t0
        print(f"gslog suite again, {again.skipped} jobs finished:        {again_s:7.2f} s   load {loadavg()}")
        print(f"suite / sum of runs: {suite_s / runs_s:.2f}x  (overhead {suite_s - runs_s:+.2f} s, "
              f"{(suite_s - runs_s) / max(1, result.ran):+.2f} s per job)")


if __name__ == "__main__":
    main()
