"""Loop retrieval's cost as keyframes accumulate: the vocabulary's trainings and a query's time.

    .venv/bin/python benchmarks/retrieval.py                      # the sample's 90 frames, each a keyframe
    .venv/bin/python benchmarks/retrieval.py --laps 4             # the frames four times over: 360 keyframes

Every frame of the session becomes a keyframe of an ``OrbBowDetector`` set up as the SLAM sets it up
(slam.loop_closing: the default loop features on the session's colour, ``loop.min_keyframe_gap``
recent keyframes excluded); before each is added, the detector is queried with it, as the back-end
queries with each new keyframe. With ``--laps`` above 1 the frames come round again, so the later
queries find their own earlier copies: that changes the scores, not the work. Printed: each training
(keyframes, descriptors, seconds), then a query's milliseconds at points of the keyframe count, and
the totals. Timings are wall-clock: read them with the load average printed.
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import _checkout  # noqa: E402,F401  (the checkout first on the import path, this folder last)

from gslog.session import open_session  # noqa: E402
from slam.config import Config  # noqa: E402
from slam.loop import OrbBowDetector, RetrievalParams  # noqa: E402
from slam.loop.features import LoopFeatureParams, OrbParams, loop_features  # noqa: E402

SAMPLE = Path(__file__).resolve().parents[1] / "gslog" / "data" / "sample.mcap"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--session", type=Path, default=SAMPLE)
    ap.add_argument("--laps", type=int, default=1, help="times the frames are added (keyframes = frames x laps)")
    args = ap.parse_args()
    lc = Config().loop
    orb = OrbParams(fast_threshold=lc.orb_fast_threshold)
    params = LoopFeatureParams(orb, working_width=lc.orb_working_width, min_keypoints=lc.orb_min_keypoints)
    with open_session(args.session) as session:
        frames = [f.color for f in session.frames()]
    feats = [loop_features(c, (c.shape[1], c.shape[0]), params) for c in frames]
    print(f"session {args.session.name}: {len(frames)} frames x {args.laps} laps, "
          f"{sum(len(f.descriptors) for f in feats) / len(feats):.0f} descriptors a frame; "
          f"load average {os.getloadavg()[0]:.2f}")
    detector = OrbBowDetector(RetrievalParams(orb=orb, exclude_recent=lc.min_keyframe_gap))
    query_ms, train_s = [], 0.0
    for k in range(len(feats) * args.laps):
        f = feats[k % len(feats)]
        if len(detector):
            t0 = time.perf_counter()
            detector.query_features(f)
            query_ms.append((time.perf_counter() - t0) * 1e3)
        trained = detector.trained_at
        t0 = time.perf_counter()
        detector.add_features(k, f)
        if detector.trained_at != trained:
            dt = time.perf_counter() - t0
            train_s += dt
            print(f"training at {k + 1:4d} keyframes: {dt:6.2f} s")
    points = [n for n in (8, 16, 32, 64, 128, 256, 512, 1024) if n <= len(query_ms)]
    print("query ms at " + ", ".join(f"{n} keyframes {query_ms[n - 1]:.1f}" for n in points))
    print(f"in all: trainings {train_s:.2f} s, queries {sum(query_ms) / 1e3:.2f} s; "
          f"load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
