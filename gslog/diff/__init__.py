"""`gslog diff A B`: how B differs from A, and whether that is within tolerance.

load (every input as a RunRecord) → compare (section by section, judged by tolerances) → a typed
DiffResult (``to_dict()``: the --json report) → report (the terminal text). Comparisons:

- poses: per-frame translation/rotation of B from A, raw (runs of one session share a world frame);
- ATE and RPE of B w.r.t. A, and of each w.r.t. ground truth (A's, else B's, else ``--ground-truth``);
- keyframe sets, loop verdicts and edges, map sizes, final-map chamfer distance;
- config and metadata keys that changed; per-topic message streams, first differing message;
- the first frame (sensor time) at which B departs from A beyond tolerance, and on which topic.

The result holds both records and the alignments, which is what a Rerun overlay of the two runs
draws from (gslog/view_diff.py).
"""
from gslog.diff.compare import (add_eval, chamfer_distance, compare, compare_streams, diff_files,
                                    dict_changes)
from gslog.diff.load import MapSizes, RunRecord, load_record
from gslog.diff.report import format_report, to_json
from gslog.diff.result import DiffResult, Divergence, Settings, Violation
from gslog.diff.tolerances import EVAL_TOLERANCES, IDENTICAL, Tolerances

__all__ = ["EVAL_TOLERANCES", "IDENTICAL", "DiffResult", "Divergence", "MapSizes", "RunRecord", "Settings",
           "Tolerances", "Violation", "add_eval", "chamfer_distance", "compare", "compare_streams", "diff_files",
           "dict_changes", "format_report", "load_record", "to_json"]
