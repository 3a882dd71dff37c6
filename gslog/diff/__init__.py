"""`gslog diff A B`: how B differs from A, and whether that is within tolerance.

load (every input as a RunRecord) → comparison (section by section, judged by tolerances) → a typed
DiffResult (``to_dict()``: the --json report) → report (the terminal text). Comparisons:

- poses: per-frame translation/rotation of B from A, raw (runs of one session share a world frame);
- ATE and RPE of B w.r.t. A, and of each w.r.t. ground truth (A's, else B's, else ``--ground-truth``);
- keyframe sets, loop verdicts and edges, map sizes, final-map chamfer distance;
- config and metadata keys that changed; per-topic message streams (map deltas by their decoded
  content), first differing message;
- the first frame (sensor time) at which B departs from A beyond tolerance, and on which topic.

The result holds both records and the alignments, which is what a Rerun overlay of the two runs
draws from (gslog/view_diff.py).
"""
from __future__ import annotations

import importlib

# the package's API, each name from its module; imported on first use, so that the CLI can build its
# flags from tolerances.py without loading the comparisons (torch, the run reader)
_HOME = {
    **dict.fromkeys(["add_eval", "chamfer_distance", "compare", "compare_streams", "diff_files", "dict_changes"],
                    "comparison"),
    **dict.fromkeys(["MapSizes", "RunRecord", "load_record"], "load"),
    **dict.fromkeys(["format_report", "to_json"], "report"),
    **dict.fromkeys(["DiffResult", "Divergence", "Settings", "Violation"], "result"),
    **dict.fromkeys(["EVAL_TOLERANCES", "IDENTICAL", "Tolerances"], "tolerances"),
}
__all__ = sorted(_HOME)


def __getattr__(name: str):
    if name not in _HOME:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_HOME[name]}"), name)
