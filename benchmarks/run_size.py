"""Run file size on the sample session: run KiB/frame, its share of the session, recorder time,
format 3 (gslog.map_codec) against format 1 (plain updated rows) for the same events, and where
format 3's bytes go.

    .venv/bin/python benchmarks/run_size.py                       # 160x120 and 320x240, 30 frames
    .venv/bin/python benchmarks/run_size.py --frames 90 --res 160x120
    .venv/bin/python benchmarks/run_size.py --file RUN.mcap         # re-record an existing run both ways
    .venv/bin/python benchmarks/run_size.py --frames 90 --res 320x240 --set publish.enabled=false \
        --set record.snapshot_every=10 --set record.final_snapshot=false   # the defaults before issue 11's item 4

Each run is replayed once (recorded in format 3 by gslog run: "file", with the final trajectory and
point cloud); its events are then read back and recorded again both ways, so the two sizes and the
two recorder times are for the same events.
Timings are wall-clock: read them with the load average printed.

"where" splits the format-2 file by what it carries, each part zstd-compressed on its own (so the
shares are close to, not exactly, the file's): the updated rows of map deltas (bytes per updated
row), the added rows (bytes per added row; every splat is added once, so this part alone is a
floor for any lossless run of this map), snapshots with their point clouds, and everything else.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import zstandard

# keep this folder (benchmarks/slam.py shares its name with the slam package) off the import path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

from gslog import messages as M  # noqa: E402
from gslog import run_events as E  # noqa: E402
from gslog import run_format as R  # noqa: E402
from gslog.map_codec import GRIDS, RESIDUAL_FIELDS  # noqa: E402
from gslog.mcap_io import McapWriter  # noqa: E402
from gslog.recorder import RunRecorder, event_messages  # noqa: E402
from gslog.run_reader import open_run  # noqa: E402
from slam.events import MapDelta  # noqa: E402

FIX_FIELDS = tuple(f"{g}_fix" for g in GRIDS)
SAMPLE = Path(__file__).resolve().parents[1] / "gslog" / "data" / "sample.mcap"


def record_both(run_path: Path, out_dir: Path) -> dict[str, tuple[int, float]]:
    """The run's events recorded in format 3 and in format 1: {format: (bytes, recorder seconds)}."""
    with open_run(run_path) as run:
        meta = {k: v for k, v in run.metadata.items() if k != R.SUMMARY_METADATA}
        gt = run.ground_truth()
        events = [e for _, _, e in run.iter_events()]
    sizes = {}
    v3 = out_dir / "v3.mcap"
    t0 = time.perf_counter()
    with RunRecorder(v3, meta) as rec:
        if gt is not None:
            for s, T in zip(gt.stamps_ns, gt.poses):
                rec.ground_truth(int(s), T)
        rec.record(events)
    sizes["3"] = (v3.stat().st_size, time.perf_counter() - t0)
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
    with open_run(v1) as a, open_run(v3) as b:  # both rebuild the same map at every delta
        assert all(x.equals(y) for (_, _, x), (_, _, y) in zip(a.map_states(), b.map_states()))
    return sizes


def breakdown(path: Path, frames: int, session_per_frame: float) -> str:
    """What the run's bytes carry (module docstring, "where")."""
    z = zstandard.ZstdCompressor()
    parts = {"updated": [], "added": [], "snapshots": [], "rest": []}
    rows = {"updated": 0, "added": 0}
    with open_run(path) as run:
        for m in run.raw_messages():
            if m.topic == R.MAP_DELTA_TOPIC:
                d = E.decode(m.schema.name, m.data, m.schema.data.decode())
                parts["updated"] += [getattr(d.updated, f).tobytes() for f in ("id_steps", *RESIDUAL_FIELDS, *FIX_FIELDS)
                                     if hasattr(d.updated, f)]
                parts["added"] += [getattr(d.added, f).tobytes() for f in E.SPLAT_FIELDS]
                rows["updated"] += len(d.updated.id_steps) // (8 if d.updated.id_steps.dtype == "uint8" else 1)
                rows["added"] += len(d.added.ids)
            elif m.topic in (R.MAP_SNAPSHOT_TOPIC, R.MAP_POINTS_TOPIC):
                parts["snapshots"].append(bytes(m.data))
            else:
                parts["rest"].append(bytes(m.data))
    size = {k: len(z.compress(b"".join(v))) for k, v in parts.items()}
    total = sum(size.values())
    per_row = {k: size[k] / max(n, 1) for k, n in rows.items()}
    return (f"{'':>12} where: updated rows {size['updated'] / total:.0%} ({rows['updated']} rows, "
            f"{per_row['updated']:.1f} B/row), added rows {size['added'] / total:.0%} ({rows['added']} rows, "
            f"{per_row['added']:.1f} B/row; alone {size['added'] / frames / session_per_frame:.1%} of the session), "
            f"snapshots {size['snapshots'] / total:.0%}, the rest {size['rest'] / total:.0%}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", type=Path, default=SAMPLE)
    ap.add_argument("--frames", type=int, default=30, help="frames of the session to run (default 30)")
    ap.add_argument("--res", default="160x120,320x240", help="comma-separated WxH (must divide the session's size)")
    ap.add_argument("--file", type=Path, help="re-record this run file both ways instead of running the SLAM")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="config override for the runs (repeatable)")
    args = ap.parse_args()

    from gslog.replay import run
    from gslog.session import open_session

    with open_session(args.session) as s:
        k, session_frames = s.calibration.intrinsics, s.frame_count
    session_per_frame = args.session.stat().st_size / session_frames
    print(f"session {args.session.name}: {k.width}x{k.height}, {session_frames} frames, "
          f"{session_per_frame / 1024:.1f} KiB/frame; load average {os.getloadavg()[0]:.2f}")
    print(f"{'run':>12} {'frames':>6} {'v1 KiB/frame':>12} {'v3 KiB/frame':>12} {'v3/v1':>6} "
          f"{'v1 of session':>13} {'v3 of session':>13} {'v1 rec s':>8} {'v3 rec s':>8} {'ATE mm':>7} "
          f"{'file MB':>8} {'file of session':>15}")
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        jobs = []
        if args.file is not None:
            with open_run(args.file) as r:
                jobs.append((args.file.name, args.file, len(r.trajectory(corrected=False)), float("nan")))
        else:
            for res in args.res.split(","):
                w, h = (int(x) for x in res.lower().split("x"))
                scale = w / k.width
                if round(k.height * scale) != h:
                    raise SystemExit(f"{res} is not the session's aspect ratio ({k.width}x{k.height})")
                out = d / f"{res}.mcap"
                r = run(args.session, out, overrides=[f"input.scale={scale!r}", *args.overrides], frames=args.frames, progress=True)
                jobs.append((res, out, r.frames, r.ate.rmse if r.ate is not None else float("nan")))
        for name, path, frames, ate in jobs:
            sizes = record_both(path, d)
            (b1, t1), (b2, t2) = sizes["1"], sizes["3"]
            f1, f2 = b1 / frames, b2 / frames
            print(f"{name:>12} {frames:>6} {f1 / 1024:>12.1f} {f2 / 1024:>12.1f} {f2 / f1:>6.2f} "
                  f"{f1 / session_per_frame:>13.1%} {f2 / session_per_frame:>13.1%} {t1:>8.2f} {t2:>8.2f} "
                  f"{ate * 1e3:>7.2f} {path.stat().st_size / 1e6:>8.3f} "
                  f"{path.stat().st_size / frames / session_per_frame:>15.1%}", flush=True)
            print(breakdown(d / "v3.mcap", frames, session_per_frame), flush=True)
    print(f"load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
