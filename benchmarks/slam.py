"""`gslog run` speed and record size on the sample session, at 160x120 and 320x240.

    .venv/bin/python benchmarks/slam.py                      # both resolutions, the first 30 frames
    .venv/bin/python benchmarks/slam.py --frames 90 --res 320x240 --set tracking.max_iterations=60

Prints frames per second (whole run, wall clock), the time split between tracking, mapping and
recording (summed from the run's /slam/timing messages and the recorder's own cost), the run file's
size per frame next to the session's, and the ATE RMSE. Target on 2 cores: >= 1 frame/s at 320x240.
Timings are wall-clock: on a shared machine, read them together with the load average printed.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

# this script shares its name with the slam package: keep its own folder off the import path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

from gslog.replay import run  # noqa: E402
from gslog.session import open_session  # noqa: E402

SAMPLE = Path(__file__).resolve().parents[1] / "gslog" / "data" / "sample.mcap"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", type=Path, default=SAMPLE)
    ap.add_argument("--frames", type=int, default=30, help="frames of the session to run (default 30)")
    ap.add_argument("--res", default="160x120,320x240", help="comma-separated WxH (must divide the session's size)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()

    from slam.render import cpu

    cpu.available()  # build (or load) the compiled renderer before anything is timed
    with open_session(args.session) as s:
        k = s.calibration.intrinsics
        session_frames = s.frame_count
    session_per_frame = args.session.stat().st_size / session_frames
    print(f"session {args.session.name}: {k.width}x{k.height}, {session_frames} frames, "
          f"{session_per_frame / 1024:.1f} KiB/frame; load average {os.getloadavg()[0]:.2f}")
    header = (f"{'res':>9} {'frames':>6} {'fps':>6} {'wall s':>7} {'track s':>8} {'map s':>7} {'rec s':>6} "
              f"{'run KiB/frame':>13} {'of session':>10} {'ATE m':>9}")
    print(header)
    for res in args.res.split(","):
        w, h = (int(x) for x in res.lower().split("x"))
        scale = w / k.width
        if round(k.height * scale) != h:
            raise SystemExit(f"{res} is not the session's aspect ratio ({k.width}x{k.height})")
        with tempfile.TemporaryDirectory() as d:
            out = Path(d) / "run.mcap"
            r = run(args.session, out, overrides=[f"input.scale={scale!r}", *args.overrides], frames=args.frames,
                    progress=True)
            per_frame = out.stat().st_size / max(r.frames, 1)
        st = r.stage_s
        ate = f"{r.ate.rmse:.5f}" if r.ate is not None else "n/a"
        print(f"{res:>9} {r.frames:>6} {r.fps:>6.2f} {r.wall_s:>7.1f} {st['tracking']:>8.1f} {st['mapping']:>7.1f} "
              f"{st['recording']:>6.2f} {per_frame / 1024:>13.1f} {per_frame / session_per_frame:>9.1%} {ate:>9}",
              flush=True)
    print(f"load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
