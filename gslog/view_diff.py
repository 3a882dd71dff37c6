"""`gslog diff A B --rerun out.rrd`: both runs overlaid in one Rerun recording.

Entities: ``world/a`` and ``world/b`` each hold ``trajectory`` (LineStrips3D, static), ``camera``
(Transform3D at every matched frame, at A's stamp), ``keyframes`` (Points3D) and ``loops``
(LineStrips3D between keyframe centres) where the input records them; ``world/b_aligned/trajectory``
is B after the ATE alignment onto A (when alignment moved it); ``world/ground_truth/trajectory``
the ground truth, when it is neither input, moved into A's world (anchored at A's first pose). ``plots/diff/translation_m`` and
``plots/diff/rotation_deg`` are B's per-frame departure from A; ``log/diff`` has the first
divergence and every tolerance violation. Timelines ``frame`` (index of A's pose) and
``sensor_time``.
"""
from __future__ import annotations

import os

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from gslog import metrics
from gslog.diff import DiffResult, RunRecord
from gslog.view import (
    FRAME_TIMELINE, GT_COLOR, LOOP_COLOR, Output, log_world, open_recording, saving, set_frame_time, transform,
)

A_COLOR = (255, 140, 0)
B_COLOR = (40, 150, 255)
B_ALIGNED_COLOR = (150, 200, 255)
DIFF_APPLICATION_ID = "gslog_diff"  # its own layout in the viewer (gslog.view: one application id per layout)
DIFF_LOG = "log/diff"
DIFF_PLOTS = "plots/diff"


def overlay_blueprint() -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="A (orange) and B (blue)"),
            rrb.Vertical(rrb.TimeSeriesView(origin=DIFF_PLOTS, name="B - A per frame"),
                         rrb.TextLogView(origin=DIFF_LOG, name="divergence and violations")),
            column_shares=[3, 2],
        ),
        rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=FRAME_TIMELINE),
    )


def _keyframe_centres(rec_: RunRecord) -> dict[int, np.ndarray]:
    """Keyframe id -> camera centre, from the record's keyframe decisions and its trajectory."""
    traj = rec_.trajectory
    row = {int(t): i for i, t in enumerate(traj.stamps_ns.tolist())}
    return {int(k.keyframe_id): traj.poses[row[int(k.stamp_ns)], :3, 3]
            for k in rec_.keyframes or [] if k.is_keyframe and int(k.stamp_ns) in row}


def _log_record(rec: rr.RecordingStream, name: str, r: RunRecord, color) -> None:
    base = f"world/{name}"
    rec.log(f"{base}/trajectory", rr.LineStrips3D([r.trajectory.positions], colors=[color], radii=[0.004],
                                                   labels=[name.upper()]), static=True)
    centres = _keyframe_centres(r)
    if centres:
        ids = sorted(centres)
        rec.log(f"{base}/keyframes", rr.Points3D([centres[i] for i in ids], colors=[color], radii=[0.012],
                                                 labels=[f"{name.upper()} KF{i}" for i in ids], show_labels=False),
                static=True)
    edges = [(e.from_keyframe, e.to_keyframe) for e in r.loop_edges or []
             if e.from_keyframe in centres and e.to_keyframe in centres]
    if edges:
        rec.log(f"{base}/loops", rr.LineStrips3D([[centres[a], centres[b]] for a, b in edges], colors=[LOOP_COLOR],
                                                 radii=[0.005], labels=[f"{name.upper()} KF{a}-KF{b}" for a, b in edges]),
                static=True)


def gt_in_world_of(gt, traj) -> np.ndarray:
    """Ground-truth poses moved into ``traj``'s world, anchored at ``traj``'s first pose (a SLAM run's
    world is its own, e.g. its first camera's); unmoved when ``traj``'s first stamp has no ground truth."""
    first = np.nonzero(gt.stamps_ns == traj.stamps_ns[0])[0]
    if not len(first):
        return gt.poses
    return traj.poses[0] @ np.linalg.inv(gt.poses[first[0]]) @ gt.poses


def log_overlay(rec: rr.RecordingStream, result: DiffResult) -> dict:
    """Log both records of ``result``; returns the counts of what was drawn."""
    a, b = result.a, result.b
    s = result.settings
    log_world(rec, a.trajectory.poses)
    _log_record(rec, "a", a, A_COLOR)
    _log_record(rec, "b", b, B_COLOR)
    ate = result.ate_b_wrt_a
    aligned = ate is not None and not np.allclose(ate.alignment.matrix(), np.eye(4))
    if aligned:
        rec.log("world/b_aligned/trajectory",
                rr.LineStrips3D([ate.alignment.apply(b.trajectory.poses)[:, :3, 3]], colors=[B_ALIGNED_COLOR],
                                radii=[0.003], labels=[f"B aligned ({ate.alignment.method})"]), static=True)
    gt = result.ground_truth
    if gt is not None and gt is not a.trajectory and gt is not b.trajectory:
        rec.log("world/ground_truth/trajectory", rr.LineStrips3D([gt_in_world_of(gt, a.trajectory)[:, :3, 3]],
                                                                 colors=[GT_COLOR], radii=[0.003],
                                                                 labels=["ground truth"]), static=True)
    pd = metrics.pose_differences(a.trajectory, b.trajectory, s.assoc, s.max_diff_s)
    for k, (ia, ib) in enumerate(zip(pd.association.ref_idx.tolist(), pd.association.est_idx.tolist())):
        set_frame_time(rec, a.trajectory.stamps_ns[ia], ia)
        rec.log("world/a/camera", transform(a.trajectory.poses[ia]))
        rec.log("world/b/camera", transform(b.trajectory.poses[ib]))
        rec.log(f"{DIFF_PLOTS}/translation_m", rr.Scalars(float(pd.translation_m[k])))
        rec.log(f"{DIFF_PLOTS}/rotation_deg", rr.Scalars(float(pd.rotation_deg[k])))
    frame_of = {int(t): i for i, t in enumerate(a.trajectory.stamps_ns.tolist())}
    dv = result.divergence
    if dv is not None:
        set_frame_time(rec, dv.stamp_ns, frame_of.get(dv.stamp_ns))
        rec.log(DIFF_LOG, rr.TextLog(f"first divergence at t={dv.time} s on {dv.topic}", level="WARN"))
    if result.violations:
        t_end = int(a.trajectory.stamps_ns[-1])
        set_frame_time(rec, t_end, len(a.trajectory) - 1)
        for v in result.violations:
            rec.log(DIFF_LOG, rr.TextLog(f"beyond tolerance: {v.text()}", level="ERROR"))
    return {"matched": len(pd.association), "aligned": aligned, "violations": len(result.violations)}


def write_overlay(result: DiffResult, path: str | os.PathLike) -> dict:
    """Write the overlay of A and B to the .rrd ``path``."""
    with saving(Output(save=path)) as out:
        rec, _ = open_recording(out, overlay_blueprint(), f"diff {result.a.path} {result.b.path}", DIFF_APPLICATION_ID)
        counts = log_overlay(rec, result)
        rec.flush()
        rec.disconnect()
    return {"path": str(path), **counts}
