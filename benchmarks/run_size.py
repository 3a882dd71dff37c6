"""Run file size on the sample session: run KiB/frame, its share of the session, recorder time, and
format 2 (gslog.map_codec) against format 1 (plain updated rows) for the same events.

    .venv/bin/python benchmarks/run_size.py                       # 160x120 and 320x240, 30 frames
    .venv/bin/python benchmarks/run_size.py --frames 90 --res 160x120
    .venv/bin/python benchmarks/run_size.py --file RUN.mcap         # re-record an existing run both ways

Each run is replayed once (recorded in format 2 by gslog run); its events are then read back and
recorded again both ways, so the two sizes and the two recorder times are for the same events.
Timings are wall-clock: read them with the load average printed.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

# keep this folder (benchmarks/slam.py shares its name with the slam package) off the import path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

from gslog import messages as M  # noqa: E402
from gslog import run_events as E  # noqa: E402
from gslog import run_format as R  # noqa: E402
from gslog.mcap_io import McapWriter  # noqa: E402
from gslog.recorder import RunRecorder, event_messages  # noqa: E402
from gslog.run_reader import open_run  # noqa: E402
from slam.events import MapDelta  # noqa: E402

SAMPLE = Path(__file__).resolve().parents[1] / "gslog" / "data" / "sample.mcap"


def record_both(run_path: Path, out_dir: Path) -> dict[str, tuple[int, float]]:
    """The run's events recorded in format 2 and in format 1: {format: (bytes, recorder seconds)}."""
    with open_run(run_path) as run:
        meta = {k: v for k, v in run.metadata.items() if k != R.SUMMARY_METADATA}
        gt = run.ground_truth()
        events = [e for _, _, e in run.iter_events()]
    sizes = {}
    v2 = out_dir / "v2.mcap"
    t0 = time.perf_counter()
    with RunRecorder(v2, meta) as rec:
        if gt is not None:
            for s, T in zip(gt.stamps_ns, gt.poses):
                rec.ground_truth(int(s), T)
        rec.record(events)
    sizes["2"] = (v2.stat().st_size, time.perf_counter() - t0)
    v1 = out_dir / "v1.mcap"
    schemas = {**E.SCHEMAS, E.Delta.schema: E.map_delta_v1_schema()}
    t0 = time.perf_counter()
    with McapWriter(v1, {**meta, R.RUN_METADATA: {**meta[R.RUN_METADATA], "format_version": "1"}}, schemas=schemas,
                    flush_interval_s=0.5) as w:
        if gt is not None:
            for s, T in zip(gt.stamps_ns, gt.poses):
                w.write(R.GROUND_TRUTH_TOPIC, M.POSE_STAMPED, int(s), M.pose_stamped(int(s), M.WORLD_FRAME, T))
        ctx = E.Context()
        for e in events:
            for topic, msg in event_messages(e, ctx):
                if isinstance(e, MapDelta):
                    msg = E.map_delta_v1_message(msg, E.splat_array(e.updated))
                schema = E.TOPIC_SCHEMAS[topic]
                w.write_encoded(topic, schema, e.stamp_ns, E.encode(schema, msg, schemas[schema]))
    sizes["1"] = (v1.stat().st_size, time.perf_counter() - t0)
    with open_run(v1) as a, open_run(v2) as b:  # both rebuild the same map at every delta
        assert all(x.equals(y) for (_, _, x), (_, _, y) in zip(a.map_states(), b.map_states()))
    return sizes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", type=Path, default=SAMPLE)
    ap.add_argument("--frames", type=int, default=30, help="frames of the session to run (default 30)")
    ap.add_argument("--res", default="160x120,320x240", help="comma-separated WxH (must divide the session's size)")
    ap.add_argument("--file", type=Path, help="re-record this run file both ways instead of running the SLAM")
    args = ap.parse_args()

    from gslog.replay import run
    from gslog.session import open_session

    with open_session(args.session) as s:
        k, session_frames = s.calibration.intrinsics, s.frame_count
    session_per_frame = args.session.stat().st_size / session_frames
    print(f"session {args.session.name}: {k.width}x{k.height}, {session_frames} frames, "
          f"{session_per_frame / 1024:.1f} KiB/frame; load average {os.getloadavg()[0]:.2f}")
    print(f"{'run':>12} {'frames':>6} {'v1 KiB/frame':>12} {'v2 KiB/frame':>12} {'v2/v1':>6} "
          f"{'v1 of session':>13} {'v2 of session':>13} {'v1 rec s':>8} {'v2 rec s':>8}")
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        jobs = []
        if args.file is not None:
            with open_run(args.file) as r:
                jobs.append((args.file.name, args.file, len(r.trajectory(corrected=False))))
        else:
            for res in args.res.split(","):
                w, h = (int(x) for x in res.lower().split("x"))
                scale = w / k.width
                if round(k.height * scale) != h:
                    raise SystemExit(f"{res} is not the session's aspect ratio ({k.width}x{k.height})")
                out = d / f"{res}.mcap"
                r = run(args.session, out, overrides=[f"input.scale={scale!r}"], frames=args.frames, progress=True)
                jobs.append((res, out, r.frames))
        for name, path, frames in jobs:
            sizes = record_both(path, d)
            (b1, t1), (b2, t2) = sizes["1"], sizes["2"]
            f1, f2 = b1 / frames, b2 / frames
            print(f"{name:>12} {frames:>6} {f1 / 1024:>12.1f} {f2 / 1024:>12.1f} {f2 / f1:>6.2f} "
                  f"{f1 / session_per_frame:>13.1%} {f2 / session_per_frame:>13.1%} {t1:>8.2f} {t2:>8.2f}", flush=True)
    print(f"load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
