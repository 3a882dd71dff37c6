"""`gslog info`: what an .mcap holds — for a session its frames, duration, resolution, intrinsics and
ground truth; for any file (as ``ros2 bag info`` shows a bag) its storage, compression, message
encoding, total messages, start and end as UTC dates, topics with schemas and counts, and metadata."""
from __future__ import annotations

import json
import os
from datetime import datetime, timezone
from pathlib import Path

from gslog.errors import InputError
from gslog.mcap_io import McapReader
from gslog.messages import GROUND_TRUTH_TOPIC


def file_info(path: str | os.PathLike) -> dict:
    """A JSON-ready description of the file (session fields only when it is a session)."""
    from gslog.session import open_session

    path = Path(path)
    with McapReader(path) as r:
        r.verify()  # every chunk's CRC: a damaged file is reported, not described
        counts, schemas = r.topic_counts(), r.topic_schemas()
        rng = r.time_range()
        out = {
            "path": str(path),
            "size_bytes": path.stat().st_size,
            "profile": r.profile,
            "truncated": r.truncated,
            "storage": "mcap",
            **r.storage(),
            "messages": sum(counts.values()),
            "start_ns": rng[0] if rng else None,
            "end_ns": rng[1] if rng else None,
            "start": utc_date(rng[0]) if rng else None,
            "end": utc_date(rng[1]) if rng else None,
            "topics": {t: {"schema": schemas.get(t, ""), "count": counts[t]} for t in sorted(counts)},
            "metadata": r.metadata,
        }
    try:
        s = open_session(path)
    except InputError:
        out["session"] = None
        return out
    with s:
        k = s.calibration.intrinsics
        out["session"] = {
            "frames": s.frame_count,
            "duration_s": (rng[1] - rng[0]) / 1e9 if rng else 0.0,
            "width": k.width,
            "height": k.height,
            "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
            "distortion_model": s.calibration.distortion_model,
            "distortion": list(s.calibration.distortion),
            "color_topic": s.color_topic,
            "ground_truth": s.has_ground_truth,
            "ground_truth_poses": s.topic_counts.get(GROUND_TRUTH_TOPIC, 0),
        }
    return out


def utc_date(stamp_ns: int) -> str:
    """ISO 8601 UTC date of a stamp, to the nanosecond."""
    whole, frac = divmod(int(stamp_ns), 1_000_000_000)
    return datetime.fromtimestamp(whole, timezone.utc).strftime("%Y-%m-%dT%H:%M:%S") + f".{frac:09d}Z"


def format_info(info: dict) -> str:
    """The human-readable form of ``file_info``."""
    lines = [f"{info['path']}  ({info['size_bytes'] / 1e6:.1f} MB, profile {info['profile'] or '-'}"
             + (", TRUNCATED: run `gslog recover`" if info["truncated"] else "") + ")"]
    s = info["session"]
    if s is not None:
        k = s["intrinsics"]
        lines += [
            f"frames:       {s['frames']}",
            f"duration:     {s['duration_s']:.3f} s",
            f"resolution:   {s['width']}x{s['height']}",
            f"intrinsics:   fx {k['fx']:.4f}  fy {k['fy']:.4f}  cx {k['cx']:.4f}  cy {k['cy']:.4f}",
            f"distortion:   {s['distortion_model']} {', '.join(f'{d:g}' for d in s['distortion'])}",
            f"ground truth: {'yes' if s['ground_truth'] else 'no'}"
            + (f" ({s['ground_truth_poses']} poses)" if s["ground_truth"] else ""),
        ]
    elif info["start_ns"] is not None:
        lines.append(f"time:         {info['start_ns']} .. {info['end_ns']} ns "
                     f"({(info['end_ns'] - info['start_ns']) / 1e9:.3f} s)")
    compression = "unknown (truncated)" if info["compression"] is None else ", ".join(info["compression"]) or "-"
    lines += [f"storage:      {info['storage']}, compression {compression}, "
              f"encoding {', '.join(info['message_encodings']) or '-'}",
              f"messages:     {info['messages']}"]
    if info["start"] is not None:
        lines += [f"start:        {info['start']}", f"end:          {info['end']}"]
    lines.append("topics:")
    width = max((len(t) for t in info["topics"]), default=0)
    for t, d in info["topics"].items():
        lines.append(f"  {t:<{width}}  {d['count']:>7}  {d['schema']}")
    for name, data in info["metadata"].items():
        lines.append(f"metadata {name}:")
        for key, value in data.items():
            lines.append(f"  {key}: {value}")
    return "\n".join(lines)


def to_json(info: dict) -> str:
    return json.dumps(info, indent=2, sort_keys=False)
