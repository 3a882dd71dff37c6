"""`gslog run` speed, accuracy and record size on the sample session, today's defaults next to the old ones.

    .venv/bin/python benchmarks/slam.py                          # all 90 frames at 320x240, 160x120, 640x480
    .venv/bin/python benchmarks/slam.py --res 640x480 --baseline-res 640x480   # with the old defaults there too
    .venv/bin/python benchmarks/slam.py --frames 30 --res 160x120 --set tracking.coarse_levels=1 --no-baseline

640x480 is the 320x240 sample scaled up (``input.scale=2``, bilinear colour, nearest depth): the
issue's "scaled-up session". For every resolution it runs the defaults and, at those of ``--baseline-res``
(by default not 640x480, where the old defaults take a quarter of an hour), then the previous defaults (``BASELINE``: the values
the config had before the speed work, so a speed-up is a ratio measured side by side on the same
machine in the same minute) and prints per run: frames/s (wall clock), ATE RMSE, tracking ms and
iterations per frame, mapping ms per keyframe, each process's busy share of the wall clock (front-end:
tracking + recording; back-end: mapping + loop closure), and the run file's KiB per frame with its
share of the session's, and the CPU seconds each process used (less sensitive to a busy machine than
the wall clock; the back-end's as its process reports it at its end). Targets on 2 cores (issue 10): >= 2 frames/s
at 320x240, >= 4 at 160x120, >= 0.5 at 640x480.
Timings are wall-clock: on a shared machine read them with the load averages printed before and after.
"""
from __future__ import annotations

import argparse
import resource
import tempfile
from pathlib import Path

import _checkout  # noqa: E402,F401  (the checkout first on the import path, this folder last)

import numpy as np  # noqa: E402

from gslog import run_format as R  # noqa: E402
from gslog.replay import run  # noqa: E402
from gslog.run_reader import open_run  # noqa: E402
from gslog.session import open_session  # noqa: E402

SAMPLE = Path(__file__).resolve().parents[1] / "gslog" / "data" / "sample.mcap"

# the defaults before issue 10's speed work (tracking from the last pose at full resolution only,
# the front-end waiting for every keyframe's map, every pixel in every mapping iteration)
BASELINE = [
    "tracking.optimizer=adam", "tracking.max_iterations=120", "tracking.coarse_levels=0", "tracking.coarse_sparse=false",
    "tracking.motion_prior=false",
    "tracking.converge_window=1", "tracking.cull=false",
    "sync_lag=0", "mapping.pixel_fraction=1.0", "mapping.first_iterations=300", "mapping.iterations=15",
    # and before issue 11's published map: full-precision deltas, a snapshot every 10 syncs
    "publish.enabled=false", "record.snapshot_every=10",
    # and before issue 18's tracking mask (the paper's)
    "tracking.opacity_mask=0.95",
]


def loadavg() -> str:
    return Path("/proc/loadavg").read_text().strip()


def measure(session: Path, res: str, scale: float, frames: int | None, overrides: list[str]) -> dict:
    """One `gslog run` of the session and the figures read back from its run file."""
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "run.mcap"
        r = run(session, out, overrides=[f"input.scale={scale!r}", *overrides], frames=frames, progress=True)
        size = out.stat().st_size
        with open_run(out) as rr:
            iters = np.array([e.iterations for _, e in rr.events(R.TRACKING_TOPIC)][1:], dtype=float)
            timing: dict[str, list[float]] = {}
            for _, e in rr.events(R.TIMING_TOPIC):
                timing.setdefault(e.stage, []).append(e.wall_ms)
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    total = {k: sum(v) / 1e3 for k, v in timing.items()}
    return {
        "res": res, "frames": r.frames, "keyframes": r.keyframes, "fps": r.fps, "wall": r.wall_s,
        "ate": r.ate.rmse if r.ate is not None else float("nan"),
        "track_ms": float(np.mean(timing.get("tracking", [np.nan])[1:])),
        "iters": float(iters.mean()) if len(iters) else float("nan"),
        "map_ms": float(np.mean(timing.get("mapping", [np.nan]))),
        "front": (total.get("tracking", 0) + r.stage_s["recording"]) / r.wall_s,
        "back": (total.get("mapping", 0) + total.get("loop", 0)) / r.wall_s,
        "kib": size / max(r.frames, 1) / 1024,
        # CPU seconds: this process's (the front-end), and the back-end process's as it reported at its end
        "cpu_front": (cpu1.ru_utime + cpu1.ru_stime) - (cpu0.ru_utime + cpu0.ru_stime),
        "cpu_back": r.backend_cpu_s if r.backend_cpu_s is not None else float("nan"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", type=Path, default=SAMPLE)
    ap.add_argument("--frames", type=int, default=None, help="frames of the session to run (default: all)")
    ap.add_argument("--res", default="320x240,160x120,640x480",
                    help="comma-separated WxH (the session's aspect ratio; above its size the frames are scaled up)")
    ap.add_argument("--baseline-res", default="320x240,160x120",
                    help="the resolutions of --res that also run the previous defaults")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override of the new defaults (the baseline run does not get it)")
    ap.add_argument("--no-baseline", action="store_true", help="skip the previous defaults' run")
    args = ap.parse_args()

    from slam.render import cpu

    cpu.available()  # build (or load) the compiled renderer before anything is timed
    with open_session(args.session) as s:
        k = s.calibration.intrinsics
        session_frames = s.frame_count
    session_per_frame = args.session.stat().st_size / session_frames / 1024
    print(f"session {args.session.name}: {k.width}x{k.height}, {session_frames} frames, "
          f"{session_per_frame:.1f} KiB/frame; /proc/loadavg {loadavg()}", flush=True)
    print(f"{'res':>8} {'config':>8} {'frames':>6} {'kf':>3} {'fps':>6} {'ATE mm':>7} {'track ms/f':>10} "
          f"{'iters/f':>7} {'map ms/kf':>9} {'front busy':>10} {'back busy':>9} {'KiB/frame':>9} "
          f"{'of session':>10} {'CPU s front/back':>16}  load after", flush=True)
    rows = []
    for res in args.res.split(","):
        w, h = (int(x) for x in res.lower().split("x"))
        scale = w / k.width
        if round(k.height * scale) != h:
            raise SystemExit(f"{res} is not the session's aspect ratio ({k.width}x{k.height})")
        with_baseline = not args.no_baseline and res in args.baseline_res.split(",")
        runs = [("defaults", args.overrides)] + ([("baseline", BASELINE)] if with_baseline else [])
        for name, overrides in runs:
            m = measure(args.session, res, scale, args.frames, overrides)
            rows.append(m)
            print(f"{res:>8} {name:>8} {m['frames']:>6} {m['keyframes']:>3} {m['fps']:>6.2f} "
                  f"{m['ate'] * 1e3:>7.2f} {m['track_ms']:>10.1f} {m['iters']:>7.1f} {m['map_ms']:>9.0f} "
                  f"{m['front']:>10.0%} {m['back']:>9.0%} {m['kib']:>9.1f} {m['kib'] / session_per_frame:>10.1%} "
                  f"{m['cpu_front']:>8.0f}/{m['cpu_back']:<7.0f}  {loadavg()}", flush=True)
            m["config"] = name
    for res in dict.fromkeys(m["res"] for m in rows):
        if sum(m["res"] == res for m in rows) == 2:
            new, old = (next(m for m in rows if m["res"] == res and m["config"] == c) for c in ("defaults", "baseline"))
            cpu = (old["cpu_front"] + old["cpu_back"]) / (new["cpu_front"] + new["cpu_back"])
            print(f"{res}: {new['fps'] / old['fps']:.2f}x frames/s, {cpu:.2f}x less CPU time, "
                  f"ATE {new['ate'] / old['ate']:.2f}x the baseline's")


if __name__ == "__main__":
    main()
