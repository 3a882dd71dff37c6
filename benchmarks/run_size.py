"""Run file size on the sample session: run KiB/frame, its share of the session, recorder time,
format 6 (gslog.map_codec: row and field bits grouped by what the reader knows of each row, a row's
steps in one byte) against format 5 (ids, a mask per field, added rows in grid quanta), format 4 (added
rows plain), format 3 (every updated row in grid quanta) and format 1 (plain updated rows) for the same
events, and where format 6's bytes go.

    .venv/bin/python benchmarks/run_size.py                       # 160x120 and 320x240, 30 frames
    .venv/bin/python benchmarks/run_size.py --frames 90 --res 160x120
    .venv/bin/python benchmarks/run_size.py --file RUN.mcap         # re-record an existing run in each format
    .venv/bin/python benchmarks/run_size.py --frames 90 --res 320x240 --set publish.enabled=false \
        --set record.snapshot_every=10 --set record.final_snapshot=false   # the defaults before issue 11's item 4

Each run is replayed once (recorded in format 6 by gslog run: "file", with the final trajectory and
point cloud); its events are then read back and recorded again in each format, each file finished as
gslog run finishes its own (rewritten in size-bound chunks at zstd level 19, so the sizes do not depend
on the machine's load), so the sizes and the recorder times are for the same events.
Timings are wall-clock: read them with the load average printed.

"where" splits the format-6 file by what it carries, each part zstd-compressed on its own (so the
shares are close to, not exactly, the file's): the updated rows of map deltas (bytes per updated
row), the added rows (bytes per added row; every splat is added once, so this part alone is a
floor for any lossless run of this map), snapshots with their point clouds, and everything else;
then the updated rows' fields, each compressed on its own.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import _checkout  # noqa: E402,F401  (the checkout first on the import path, this folder last)

import numpy as np  # noqa: E402
import zstandard  # noqa: E402

from gslog import messages as M  # noqa: E402
from gslog import run_events as E  # noqa: E402
from gslog import run_format as R  # noqa: E402
from gslog.map_codec import GRIDS, JOINT, RESIDUAL_FIELDS, grids_of_config  # noqa: E402
from gslog.mcap_io import McapWriter  # noqa: E402
from gslog.recorder import COMPACT_LEVEL, event_messages  # noqa: E402
from gslog.run_reader import open_run  # noqa: E402
from slam.events import MapDelta  # noqa: E402

FORMATS = ("6", "5", "4", "3", "1")
UPDATE_FIELDS = ("rows", "id_steps", "changed", *RESIDUAL_FIELDS, *(f"{g}_more" for g in JOINT), "escapes",
                 *(f"{g}_fix" for g in GRIDS))  # of any version
SAMPLE = Path(__file__).resolve().parents[1] / "gslog" / "data" / "sample.mcap"


def _record_as(version: str, events, meta: dict, gt, path: Path) -> float:
    """``events`` recorded as format ``version`` ("6": the recorder; "5", "4", "3", "1": the older MapDelta
    schemas and codings), returning the recorder's seconds."""
    schemas = {**E.SCHEMAS, E.Delta.schema: {"6": E.SCHEMAS[E.Delta.schema], "5": E.map_delta_v5_schema(), "4": E.map_delta_v4_schema(),
                                             "3": E.map_delta_v3_schema(), "1": E.map_delta_v1_schema()}[version]}
    run_meta = {**meta, R.RUN_METADATA: {**meta[R.RUN_METADATA], "format_version": version}}
    t0 = time.perf_counter()
    with McapWriter(path, run_meta, schemas=schemas, flush_interval_s=None, compact_level=COMPACT_LEVEL) as w:
        if gt is not None:
            for s, T in zip(gt.stamps_ns, gt.poses):
                w.write(R.GROUND_TRUTH_TOPIC, M.POSE_STAMPED, int(s), M.pose_stamped(int(s), M.WORLD_FRAME, T))
        coding = {"6": "6", "5": "5", "4": "4", "3": "3", "1": "4"}[version]  # format 1: plain added rows, plain updated rows below
        ctx = E.Context(grids_of_config(meta.get(R.CONFIG_METADATA)), coding)
        for e in events:
            for topic, msg in event_messages(e, ctx):
                if isinstance(e, MapDelta) and version == "1":
                    msg = E.map_delta_v1_message(msg, E.splat_array(e.updated))
                schema = E.TOPIC_SCHEMAS[topic]
                w.write_encoded(topic, schema, e.stamp_ns, E.encode(schema, msg, schemas[schema]))
    return time.perf_counter() - t0


def record_all(run_path: Path, out_dir: Path) -> dict[str, tuple[int, float]]:
    """The run's events recorded in formats 6, 5, 4, 3 and 1: {format: (bytes, recorder seconds)}; all
    rebuild the same map, bit for bit, at every delta."""
    with open_run(run_path) as run:
        meta = {k: v for k, v in run.metadata.items() if k != R.SUMMARY_METADATA}
        gt = run.ground_truth()
        events = [e for _, _, e in run.iter_events()]
    sizes = {}
    for version in FORMATS:
        path = out_dir / f"v{version}.mcap"
        seconds = _record_as(version, events, meta, gt, path)
        sizes[version] = (path.stat().st_size, seconds)
    runs = [open_run(out_dir / f"v{v}.mcap") for v in FORMATS]
    try:
        for states in zip(*(r.map_states() for r in runs)):
            a = states[0][2]
            assert all(all(getattr(a, f).tobytes() == getattr(b, f).tobytes() for f in E.SPLAT_FIELDS)
                       for _, _, b in states[1:])
    finally:
        for r in runs:
            r.close()
    return sizes


def breakdown(path: Path, frames: int, session_per_frame: float) -> str:
    """What the run's bytes carry (module docstring, "where")."""
    z = zstandard.ZstdCompressor()
    parts = {"updated": [], "added": [], "snapshots": [], "rest": []}
    fields: dict[str, list[bytes]] = {}
    rows = {"updated": 0, "added": 0}
    with open_run(path) as run:
        for m in run.raw_messages():
            if m.topic == R.MAP_DELTA_TOPIC:
                d = E.decode(m.schema.name, m.data, m.schema.data.decode())
                arrays = {f: getattr(d.updated, f).tobytes() for f in UPDATE_FIELDS if hasattr(d.updated, f)}
                for f, b in arrays.items():
                    fields.setdefault(f, []).append(b)
                parts["updated"] += arrays.values()
                coded = getattr(d, "added_rows", None)  # formats 5 and 6 on grids: the added rows in quanta
                if coded is not None and len(coded.id_steps):
                    parts["added"] += [np.asarray(getattr(coded, f)).tobytes() for f in coded.__dataclass_fields__]
                    rows["added"] += len(coded.id_steps) // 8
                else:
                    parts["added"] += [getattr(d.added, f).tobytes() for f in E.SPLAT_FIELDS]
                    rows["added"] += len(d.added.ids)
            elif m.topic in (R.MAP_SNAPSHOT_TOPIC, R.MAP_POINTS_TOPIC):
                parts["snapshots"].append(bytes(m.data))
            else:
                parts["rest"].append(bytes(m.data))
        rows["updated"] = sum(len(d.updated) for _, d in run.map_deltas())
    size = {k: len(z.compress(b"".join(v))) for k, v in parts.items()}
    total = sum(size.values())
    per_row = {k: size[k] / max(n, 1) for k, n in rows.items()}
    by_field = {f: len(z.compress(b"".join(v))) for f, v in fields.items()}
    by_field = ", ".join(f"{f} {n / 1e3:.1f}" for f, n in by_field.items() if n > 64)
    return (f"{'':>12} where: updated rows {size['updated'] / total:.0%} ({rows['updated']} rows, "
            f"{per_row['updated']:.1f} B/row), added rows {size['added'] / total:.0%} ({rows['added']} rows, "
            f"{per_row['added']:.1f} B/row; alone {size['added'] / frames / session_per_frame:.1%} of the session), "
            f"snapshots {size['snapshots'] / total:.0%}, the rest {size['rest'] / total:.0%}\n"
            f"{'':>12} updated rows' fields (KB): {by_field}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", type=Path, default=SAMPLE)
    ap.add_argument("--frames", type=int, default=30, help="frames of the session to run (default 30)")
    ap.add_argument("--res", default="160x120,320x240", help="comma-separated WxH (must divide the session's size)")
    ap.add_argument("--file", type=Path, help="re-record this run file in each format instead of running the SLAM")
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
    print(f"{'run':>12} {'frames':>6} " + " ".join(f"{'v' + v + ' KiB/frame':>12}" for v in FORMATS) + " "
          + " ".join(f"{'v' + v + ' of session':>13}" for v in FORMATS) + " " + " ".join(f"{'v' + v + ' rec s':>8}" for v in FORMATS)
          + f" {'ATE mm':>7} {'file MB':>8} {'file of session':>15}")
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
            sizes = record_all(path, d)
            per_frame = {v: b / frames for v, (b, _) in sizes.items()}
            print(f"{name:>12} {frames:>6} " + " ".join(f"{per_frame[v] / 1024:>12.1f}" for v in FORMATS) + " "
                  + " ".join(f"{per_frame[v] / session_per_frame:>13.1%}" for v in FORMATS) + " "
                  + " ".join(f"{sizes[v][1]:>8.2f}" for v in FORMATS)
                  + f" {ate * 1e3:>7.2f} {path.stat().st_size / 1e6:>8.3f} "
                  f"{path.stat().st_size / frames / session_per_frame:>15.1%}", flush=True)
            print(breakdown(d / "v6.mcap", frames, session_per_frame), flush=True)
            print(breakdown(d / "v3.mcap", frames, session_per_frame).replace("where:", "v3 where:"), flush=True)
    print(f"load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
