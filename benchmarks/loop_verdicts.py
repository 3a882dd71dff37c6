"""Every loop candidate of run files against ground truth: is it a true revisit, and how good was its pose?

    .venv/bin/python benchmarks/loop_verdicts.py RUN.mcap [RUN.mcap ...]   # e.g. benchmarks/accuracy.py --keep DIR

One line per LoopCandidate: trigger, retrieval similarity, the ground-truth distance between the two
camera centres and angle between their optical axes, whether that is a true revisit (``REVISIT_*``:
the views overlap), inliers, e_t, the relocalized pose's error against ground truth, verdict and
reason. Then the similarity distributions of true revisits and of the rest, which is what the
retrieval threshold s_r (``loop.similarity_threshold``) has to separate.
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import _checkout  # noqa: E402,F401  (the checkout first on the import path, this folder last)

import numpy as np  # noqa: E402

from gslog import run_format as R  # noqa: E402
from gslog.evaluation import loop_truth  # noqa: E402
from gslog.run_reader import open_run  # noqa: E402

REVISIT_DISTANCE = 0.5  # metres between camera centres ...
REVISIT_ANGLE_DEG = 30.0  # ... and degrees between optical axes: the two views overlap


def candidates(run_file: Path) -> list[dict]:
    """The run's LoopCandidates with their ground-truth geometry."""
    with open_run(run_file) as r:
        keyframe_of = {k.keyframe_id: k.stamp_ns for _, k in r.events(R.KEYFRAME_TOPIC) if k.is_keyframe}
        truth = loop_truth([c for _, c in r.events(R.LOOP_CANDIDATE_TOPIC)], keyframe_of, r.ground_truth())
    return [dict(run=run_file.stem, c=x.candidate, dist=x.distance_m, angle=x.axes_deg, pose_t=x.pose_error_m,
                 pose_r=x.pose_error_deg, revisit=x.distance_m < REVISIT_DISTANCE and x.axes_deg < REVISIT_ANGLE_DEG)
            for x in truth]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--quiet", action="store_true", help="only the summary")
    args = ap.parse_args()
    rows = [x for f in args.runs for x in candidates(f)]
    if not args.quiet:
        print(f"{'run':<28} {'kf':>4} {'cand':>4} {'trigger':<17} {'sim':>6} {'gt m':>5} {'gt deg':>6} {'rev':>3} "
              f"{'inl':>4} {'e_t':>6} {'pose cm':>7} {'deg':>5}  verdict")
        for x in rows:
            c = x["c"]
            print(f"{x['run']:<28} {c.keyframe_id:4d} {c.candidate_keyframe_id:4d} {c.trigger:<17} {c.similarity:6.3f} "
                  f"{x['dist']:5.2f} {x['angle']:6.1f} {'yes' if x['revisit'] else 'no':>3} {c.inliers:4d} "
                  f"{c.tracking_error:6.3f} {100 * x['pose_t']:7.1f} {x['pose_r']:5.2f}  "
                  f"{'ACCEPTED' if c.accepted else c.reason}")
    for label, keep in (("true revisits", True), ("not revisits", False)):
        s = np.array([x["c"].similarity for x in rows if x["revisit"] == keep and not math.isnan(x["c"].similarity)])
        q = np.percentile(s, [0, 10, 50, 90, 100]) if len(s) else [math.nan] * 5
        print(f"{label:<14} n={len(s):4d}  similarity min {q[0]:.3f} p10 {q[1]:.3f} median {q[2]:.3f} "
              f"p90 {q[3]:.3f} max {q[4]:.3f}")


if __name__ == "__main__":
    main()
