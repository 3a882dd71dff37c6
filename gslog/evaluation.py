"""`gslog eval`: the 2DGS-SLAM paper's evaluation of one run, computed one documented way.

For the map at the end of the run (or at ``time_ns``) and the run's final pose estimates up to
then (pose-graph corrections up to that time applied):

- trajectory: ATE RMSE (SE(3) Umeyama, evo association; all frames and keyframes) and RPE
  (1 frame, SE(3)) against the ground truth the run carries (gslog.metrics, as ``gslog diff``), and the
  ``worst`` frame-to-frame steps by translation error (``worst_steps``): where a tracker jumped, with
  what the run knows of each frame (keyframe, first frame tracked against a newly synced map, tracking
  steps and loss), since a jump's cause is often the map the frame met rather than the frame;
- rendering: the map rendered with slam.render at each evaluated frame's estimated pose, at the
  resolution the SLAM saw (the session's frames undistorted and scaled as ``gslog run`` did), against
  the input colour and depth: PSNR, SSIM and depth L1 (gslog.image_metrics), over two frame sets,
  every keyframe and every ``every``-th tracked frame (frame index divisible by it), each listed.
  Renders are compared as rendered: no per-frame exposure compensation (as MonoGS's evaluation).
  LPIPS is not computed: it needs learned network weights that no package installable here ships;
  the report says so instead of printing a number from something else;
- map: splats (active), the size of its PLY (``gslog export``) and of the arrays gslog holds it in;
- resources recorded by ``gslog run`` (``gslog.run_resources``): wall time, frames/s (frames /
  total time, the paper's FPS) and peak resident memory of the gslog process and the back-end;
- loops: candidates accepted / rejected, applied pose-graph optimisations and, with ground truth,
  false loops (an accepted loop whose relative pose is off the ground truth's by more than 5 cm or
  2°, issue 18's definition) and the worst accepted loop's error (``loop_truth``);
- mesh (with a reference mesh): the map's rendered depth at the keyframes, fused into a TSDF mesh
  (gslog.mesh, as the paper: "we render depth images at keyframe poses using the global Gaussian
  splat map, followed by TSDF fusion"), moved into the reference's frame with the ATE alignment,
  and compared with gslog.mesh.mesh_metrics.
"""
from __future__ import annotations

import math
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from gslog import image_metrics, metrics
from gslog import mesh as meshes
from gslog import run_format as R
from gslog.errors import InputError
from gslog.jsonout import dumps
from gslog.trajectory import Trajectory
from slam.events import KeyframeDecision, LoopCandidate, PoseEstimate, PoseGraphResult, SplatArrays, corrected_trajectory
from slam.types import Intrinsics

LPIPS_NOTE = "not computed: LPIPS needs learned network weights that no package installable here ships"
DEFAULT_EVERY = 5
DEFAULT_WORST = 5  # frame-to-frame steps listed by their error
FUSE_MIN_OPACITY = 0.5  # rendered depth is fused only where the map covers the pixel this much
END = np.iinfo(np.int64).max
FALSE_LOOP_M, FALSE_LOOP_DEG = 0.05, 2.0  # an accepted loop off the ground truth by more is a false loop
GT_MAX_DIFF_NS = 10_000_000  # a keyframe's ground truth: the nearest pose within 10 ms (evo's default)


@dataclass
class MapRender:
    """The map seen from one camera: colour (H,W,3) in [0,1], depth (m, 0 = nothing), opacity, normal (camera)."""

    color: np.ndarray
    depth: np.ndarray
    opacity: np.ndarray
    normal: np.ndarray


def render_splats(splats: SplatArrays, k: Intrinsics, T_wc: np.ndarray) -> MapRender:
    """``splats`` rendered with slam.render at camera-to-world ``T_wc`` (no gradients)."""
    import torch

    from slam.render import Camera, Splats, render

    device = "cuda" if torch.cuda.is_available() else "cpu"

    def t(a):
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)).to(device)

    with torch.no_grad():
        out = render(Splats(t(splats.means), t(splats.quats), t(splats.scales), t(splats.colors), t(splats.opacities)),
                     Camera.from_intrinsics(k, t(np.linalg.inv(T_wc))))
    return MapRender(out.color.clamp(0.0, 1.0).cpu().numpy(), out.depth.cpu().numpy().astype(np.float32),
                     out.opacity.cpu().numpy(), out.normal.cpu().numpy())


@dataclass
class FrameScore:
    """The render metrics of one evaluated frame."""

    frame_index: int
    stamp_ns: int
    keyframe: bool
    psnr_db: float
    ssim: float
    depth_l1_m: float
    coverage: float


def score_frame(r: MapRender, color: np.ndarray, depth: np.ndarray) -> tuple[float, float, float, float]:
    """(PSNR dB, SSIM, depth L1 m, coverage) of a render against an input frame."""
    l1, coverage = image_metrics.depth_l1(r.depth, depth)
    return image_metrics.psnr(r.color, color), image_metrics.ssim(r.color, color), l1, coverage


def _set_summary(scores: list[FrameScore]) -> dict:
    def mean(name):
        v = np.array([getattr(s, name) for s in scores], np.float64)
        v = v[np.isfinite(v)]
        return float(v.mean()) if len(v) else math.nan

    return {"count": len(scores), "frames": [s.frame_index for s in scores], "psnr_db": mean("psnr_db"),
            "ssim": mean("ssim"), "depth_l1_cm": 100 * mean("depth_l1_m"), "coverage": mean("coverage")}


@dataclass
class RunState:
    """What the evaluation reads from a run up to a time: poses, keyframes, loops, map, metadata."""

    path: Path
    trajectory: Trajectory  # corrected estimates up to the time
    frame_index: np.ndarray
    keyframe_stamps: set
    keyframe_of: dict  # keyframe id -> its stamp
    loop_candidates: list
    pose_graphs: list
    splats: SplatArrays
    ground_truth: Trajectory | None
    config: dict
    metadata: dict
    tracking: dict  # stamp -> PoseEstimate
    sync_stamps: np.ndarray  # per synced map delta, the last frame tracked before the front-end took it up


def read_run(run_path: Path, time_ns: int | None) -> RunState:
    from gslog.run_reader import open_run

    end = END if time_ns is None else int(time_ns)
    with open_run(run_path) as run:
        events = [e for _, t, e in run.iter_events([R.TRACKING_TOPIC, R.KEYFRAME_TOPIC, R.POSE_GRAPH_TOPIC,
                                                     R.LOOP_CANDIDATE_TOPIC], written_order=True) if t <= end]
        index, stamps, poses = corrected_trajectory(events)
        if not len(stamps):
            raise InputError(run_path, "the run has no tracked poses" + ("" if time_ns is None else " up to --time"))
        return RunState(
            run_path, Trajectory(stamps, poses), index,
            {e.stamp_ns for e in events if isinstance(e, KeyframeDecision) and e.is_keyframe},
            {e.keyframe_id: e.stamp_ns for e in events if isinstance(e, KeyframeDecision) and e.is_keyframe},
            [e for e in events if isinstance(e, LoopCandidate)], [e for e in events if isinstance(e, PoseGraphResult)],
            run.map_at(time_ns), run.ground_truth(), run.config, run.metadata,
            {e.stamp_ns: e for e in events if isinstance(e, PoseEstimate)}, _syncs_taken_up(run, end))


def _syncs_taken_up(run, end: int) -> np.ndarray:
    """For each synced map delta, the stamp of the last frame tracked before the front-end took it up (sorted): the
    frames after it are tracked against that map. A delta is stamped with the keyframe it answers, which with
    ``sync_lag`` L is applied L keyframes later, so this follows the order the run wrote its messages in (their
    MCAP sequence; older runs, unnumbered, keep log-time order and give each delta's own stamp)."""
    written = sorted(((m.sequence, m.topic, m.log_time_ns) for m in run.raw_messages([R.TRACKING_TOPIC, R.MAP_DELTA_TOPIC])),
                     key=lambda x: x[0])
    synced = iter([d.synced for _, d in run.map_deltas()])  # the deltas in the order the back-end made them
    last, out = None, []
    for _, topic, t in written:
        if topic == R.TRACKING_TOPIC:
            last = t
        elif next(synced):
            taken = t if last is None else last
            if taken <= end:
                out.append(taken)
    return np.sort(np.array(out, dtype=np.int64))


def _trajectory_metrics(st: RunState, worst: int) -> dict:
    out: dict = {"frames": len(st.trajectory), "keyframes": len(st.keyframe_stamps)}
    if st.ground_truth is None:
        return {**out, "unavailable": "the run carries no ground truth"}
    kf = st.trajectory.take(np.flatnonzero(np.isin(st.trajectory.stamps_ns, list(st.keyframe_stamps))))
    for name, fn in (("ate", lambda: metrics.ate(st.trajectory, st.ground_truth, "se3", "evo")),
                     ("ate_keyframes", lambda: metrics.ate(kf, st.ground_truth, "se3", "evo"))):
        try:
            out[name] = fn().to_dict()
        except ValueError as e:
            out[name] = {"unavailable": str(e)}
    try:
        rpe = metrics.rpe(st.trajectory, st.ground_truth, 1, "se3", "evo")
    except ValueError as e:
        out["rpe"] = {"unavailable": str(e)}
    else:
        out["rpe"] = rpe.to_dict()
        out["worst_steps"] = worst_steps(st, rpe, worst)
    return out


def worst_steps(st: RunState, rpe: metrics.RpeResult, n: int) -> dict:
    """The ``n`` frame-to-frame steps with the largest translation error (RPE, one frame), worst first, each with
    its later frame and what the run recorded of that frame; and how many of these and of all steps end on the
    first frame tracked against a newly synced map (one the front-end took up after the step's earlier frame)."""
    stamps = st.trajectory.stamps_ns
    starts, ends = rpe.pair_idx.T
    sync = np.searchsorted(st.sync_stamps, stamps[starts], "left") < np.searchsorted(st.sync_stamps, stamps[ends], "left")
    order = np.argsort(-rpe.errors, kind="stable")[:max(0, n)]
    steps = []
    for k in order.tolist():
        stamp = int(stamps[ends[k]])
        tracked = st.tracking.get(stamp)
        steps.append({"frame": int(st.frame_index[ends[k]]), "stamp_ns": stamp,
                      "translation_m": float(rpe.errors[k]), "rotation_deg": float(rpe.rotation_errors[k]),
                      "keyframe": stamp in st.keyframe_stamps, "after_sync": bool(sync[k]),
                      "tracking_iterations": None if tracked is None else int(tracked.iterations),
                      "tracking_loss": None if tracked is None else float(tracked.loss)})
    return {"by": "translation", "steps": steps, "after_sync": int(sum(s["after_sync"] for s in steps)),
            "all_steps": len(ends), "all_after_sync": int(sync.sum())}


def map_size(splats: SplatArrays) -> dict:
    """Splat counts, the PLY ``gslog export`` writes (MB) and the arrays gslog holds the map in (MB)."""
    from gslog.export import write_ply

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "map.ply"
        write_ply(p, splats)
        ply = p.stat().st_size
    memory = sum(getattr(splats, f.name).nbytes for f in splats.__dataclass_fields__.values())
    return {"splats": len(splats), "active": int(splats.active.sum()), "ply_mb": ply / 1e6, "memory_mb": memory / 1e6}


def _resources(metadata: dict) -> dict:
    rec = metadata.get(R.RESOURCES_METADATA)
    if not rec:
        return {"unavailable": "the run has no gslog.run_resources record (recorded by an older gslog)"}
    return {k: float(v) for k, v in rec.items()}


@dataclass(frozen=True)
class LoopTruth:
    """A loop candidate against the ground truth: how far apart its two views truly are, and how far
    off its relative pose is (NaN where relocalization gave none)."""

    candidate: LoopCandidate
    distance_m: float  # between the two cameras' true centres
    axes_deg: float  # between their true optical axes
    pose_error_m: float
    pose_error_deg: float

    @property
    def false(self) -> bool:
        return self.candidate.accepted and not (self.pose_error_m <= FALSE_LOOP_M and self.pose_error_deg <= FALSE_LOOP_DEG)


def loop_truth(candidates: list, keyframe_of: dict, ground_truth: Trajectory) -> list[LoopTruth]:
    """Each candidate whose two frames have a ground-truth pose within ``GT_MAX_DIFF_NS``."""
    stamps = np.asarray(ground_truth.stamps_ns, dtype=np.int64)
    out = []
    for c in candidates:
        want = np.array([keyframe_of.get(c.candidate_keyframe_id, -1), c.stamp_ns], dtype=np.int64)
        i, diff = metrics.nearest(stamps, want)
        if want[0] < 0 or (diff > GT_MAX_DIFF_NS).any():
            continue
        a, b = ground_truth.poses[i[0]], ground_truth.poses[i[1]]
        true = np.linalg.inv(a) @ b
        axes = math.degrees(math.acos(float(np.clip(a[:3, 2] @ b[:3, 2], -1.0, 1.0))))
        t = r = math.nan
        if np.all(np.isfinite(c.relative_pose)):
            err = np.linalg.inv(true) @ c.relative_pose
            t, r = float(np.linalg.norm(err[:3, 3])), math.degrees(float(metrics.rotation_angle(err[:3, :3])))
        out.append(LoopTruth(c, float(np.linalg.norm(true[:3, 3])), axes, t, r))
    return out


def _loops(st: RunState) -> dict:
    accepted = sum(1 for c in st.loop_candidates if c.accepted)
    out = {"candidates": len(st.loop_candidates), "accepted": accepted, "rejected": len(st.loop_candidates) - accepted,
           "pose_graph_applied": sum(1 for p in st.pose_graphs if p.applied)}
    if st.ground_truth is not None:
        truth = [x for x in loop_truth(st.loop_candidates, st.keyframe_of, st.ground_truth) if x.candidate.accepted]
        worst = max(truth, key=lambda x: (x.pose_error_m, x.pose_error_deg), default=None)
        out.update(false=sum(x.false for x in truth), checked_against_ground_truth=len(truth),
                   worst_m=worst.pose_error_m if worst else None, worst_deg=worst.pose_error_deg if worst else None)
    return out


@dataclass
class KeyframeViews:
    """Per keyframe: the fused (rendered) depth view and the input-depth view at the estimated pose."""

    rendered: list
    inputs: list
    gt_inputs: list  # the input depth at the ground-truth pose (None where there is none)


def _find_session(st: RunState, session) -> tuple[Path | None, str | None]:
    from gslog.run_reader import find_session

    return find_session(st.path, st.metadata[R.RUN_METADATA], session)


def _session_frames(st: RunState, session_path: Path, wanted: set):
    """(frame index, estimated T_wc, prepared slam Frame, gt pose or None) of the wanted stamps, and the SLAM's intrinsics."""
    from gslog.replay import FramePreparer
    from gslog.session import open_session

    pose_of = dict(zip(st.trajectory.stamps_ns.tolist(), st.trajectory.poses))
    index_of = dict(zip(st.trajectory.stamps_ns.tolist(), st.frame_index.tolist()))
    inp = st.config.get("input", {})
    with open_session(session_path) as s:
        prep = FramePreparer(s.calibration, float(inp.get("scale", 1.0)), bool(inp.get("undistort", True)),
                             str(session_path))
        for sf in s.frames():
            if sf.stamp_ns in wanted:
                yield index_of[sf.stamp_ns], pose_of[sf.stamp_ns], prep(sf), sf.gt_pose, prep.intrinsics


def render_scores(st: RunState, session_path: Path, every: int | None, progress: bool = False,
                  keep_views: bool = False) -> tuple[list[FrameScore], KeyframeViews]:
    """Render the map at every keyframe and every ``every``-th frame (None: keyframes only); score
    each against its input; ``keep_views``: also the keyframes' views for a mesh."""
    import sys

    from tqdm import tqdm

    stamps = st.trajectory.stamps_ns.tolist()
    nth = {t for t, i in zip(stamps, st.frame_index.tolist()) if every is not None and i % every == 0}
    wanted = nth | st.keyframe_stamps
    scores: list[FrameScore] = []
    views = KeyframeViews([], [], [])
    frames = _session_frames(st, session_path, wanted)
    for index, T_wc, f, gt_pose, k in tqdm(frames, total=len(wanted), disable=not progress, desc="eval",
                                           unit="frame", file=sys.stderr):
        r = render_splats(st.splats, k, T_wc)
        is_kf = f.stamp_ns in st.keyframe_stamps
        scores.append(FrameScore(index, f.stamp_ns, is_kf, *score_frame(r, f.color, f.depth)))
        if keep_views and is_kf:
            fused = np.where(r.opacity >= FUSE_MIN_OPACITY, r.depth, 0.0).astype(np.float32)
            color = (r.color * 255.0).round().astype(np.uint8)
            views.rendered.append(meshes.DepthView(T_wc, k, fused, color))
            views.inputs.append(meshes.DepthView(T_wc, k, f.depth, f.color))
            views.gt_inputs.append(None if gt_pose is None else meshes.DepthView(gt_pose, k, f.depth, f.color))
    if len(scores) < len(wanted):
        raise InputError(session_path, f"has {len(scores)} of the {len(wanted)} frames to evaluate: "
                                       "not the session this run was made from?")
    return scores, views


def fused_mesh(views: KeyframeViews, st: RunState, voxel: float):
    """The TSDF mesh of the rendered keyframe depth, in the run's world frame."""
    depth_max = float(st.config.get("splat_init", {}).get("depth_max", 5.0))
    return meshes.fuse_tsdf(views.rendered, voxel=voxel, depth_max=depth_max)


def _mesh_against_reference(mesh, views: KeyframeViews, st: RunState, reference_path, density: float) -> dict:
    """Mesh metrics in the reference's frame: the run's mesh moved by the ATE alignment when there is
    ground truth (the SLAM's world is its first camera), else compared as it is."""
    reference = meshes.read_mesh(reference_path)
    A, frame_note = np.eye(4), "run's own frame (no ground truth to align with)"
    if st.ground_truth is not None:
        try:
            A = metrics.ate(st.trajectory, st.ground_truth, "se3", "evo").alignment.matrix()
            frame_note = "run's mesh moved into the ground truth's frame by the ATE's SE(3) alignment"
        except ValueError:
            pass
    rec_views = [meshes.DepthView(A @ v.T_wc, v.intrinsics, v.depth) for v in views.inputs]
    ref_views = [g if g is not None else r for g, r in zip(views.gt_inputs, rec_views)]
    m = meshes.mesh_metrics(meshes.transformed(mesh, A), reference, rec_views, ref_views, density=density)
    return {"reference": str(reference_path), "frame": frame_note, **m}


def evaluate_run(run_path, *, session=None, time_ns: int | None = None, every: int = DEFAULT_EVERY,
                 reference_mesh=None, mesh_out=None, voxel: float = 0.01,
                 density: float = meshes.DEFAULT_DENSITY, progress: bool = False, render: bool = True,
                 worst: int = DEFAULT_WORST) -> dict:
    """The evaluation report of a run (see the module docstring), JSON-ready; ``render`` False leaves
    out what needs renders (rendering, mesh), so the session is not needed."""
    if every < 1:
        raise InputError("--every", "must be at least 1")
    run_path = Path(run_path)
    if reference_mesh is not None:
        meshes.read_mesh(reference_mesh)  # bad input fails before the renders
    st = read_run(run_path, time_ns)
    report: dict = {"run": str(run_path), "time_ns": time_ns, "trajectory": _trajectory_metrics(st, worst),
                    "map": map_size(st.splats), "resources": _resources(st.metadata), "loops": _loops(st)}
    session_path, why = _find_session(st, session) if render else (None, "not rendered")
    report["session"] = None if session_path is None else str(session_path)
    if session_path is None:
        report["rendering"] = {"unavailable": why, "lpips": LPIPS_NOTE}
        if reference_mesh is not None or mesh_out is not None:
            raise InputError(run_path, f"a mesh needs the session's cameras: {why}")
        return report
    want_mesh = reference_mesh is not None or mesh_out is not None
    scores, views = render_scores(st, session_path, every, progress, keep_views=want_mesh)
    report["rendering"] = {
        "keyframes": _set_summary([s for s in scores if s.keyframe]),
        f"every_{every}": _set_summary([s for s in scores if s.frame_index % every == 0]),
        "every": every, "lpips": LPIPS_NOTE,
        "per_frame": [asdict(s) for s in scores],
    }
    if want_mesh:
        mesh = fused_mesh(views, st, voxel)
        report["mesh"] = {"voxel_m": voxel, "fused": "rendered depth at the keyframes' estimated poses",
                          "vertices": len(mesh.vertices), "triangles": len(mesh.triangles)}
        if mesh_out is not None:
            meshes.write_mesh(mesh_out, mesh)
            report["mesh"]["path"] = str(mesh_out)
        if reference_mesh is not None:
            report["mesh"].update(_mesh_against_reference(mesh, views, st, reference_mesh, density))
    return report


def export_mesh(run_path, mesh_out, *, session=None, time_ns: int | None = None, voxel: float = 0.01) -> dict:
    """``gslog export --mesh``: the TSDF mesh of the map's rendered depth at the keyframes."""
    st = read_run(Path(run_path), time_ns)
    session_path, why = _find_session(st, session)
    if session_path is None:
        raise InputError(run_path, f"a mesh needs the session's cameras: {why}")
    _, views = render_scores(st, session_path, every=None, keep_views=True)
    mesh = fused_mesh(views, st, voxel)
    meshes.write_mesh(mesh_out, mesh)
    return {"mesh": str(mesh_out), "vertices": len(mesh.vertices), "triangles": len(mesh.triangles),
            "keyframes": len(views.rendered)}


# --- for diff and the terminal -----------------------------------------------------------------
def headline(report: dict) -> dict[str, float]:
    """The scalar metrics of a report by name (NaN where not computed): what gslog diff compares."""
    g = lambda d, *keys: _dig(d, keys)  # noqa: E731
    every = g(report, "rendering", "every")
    rss = g(report, "resources", "peak_rss_mb")
    out = {
        "ate_rmse_m": g(report, "trajectory", "ate", "translation_m", "rmse"),
        "psnr_keyframes_db": g(report, "rendering", "keyframes", "psnr_db"),
        "ssim_keyframes": g(report, "rendering", "keyframes", "ssim"),
        "depth_l1_keyframes_cm": g(report, "rendering", "keyframes", "depth_l1_cm"),
        "psnr_every_db": g(report, "rendering", f"every_{every}", "psnr_db"),
        "ssim_every": g(report, "rendering", f"every_{every}", "ssim"),
        "depth_l1_every_cm": g(report, "rendering", f"every_{every}", "depth_l1_cm"),
        "splats": g(report, "map", "splats"), "ply_mb": g(report, "map", "ply_mb"),
        "memory_mb": g(report, "map", "memory_mb"),
        "fps": g(report, "resources", "fps"), "peak_rss_mb": g(report, "resources", "peak_rss_mb"),
        "peak_rss_mb_backend": g(report, "resources", "peak_rss_mb_backend"),
        "peak_rss_mb_total": None if rss is None else rss + (g(report, "resources", "peak_rss_mb_backend") or 0),
        "loops_accepted": g(report, "loops", "accepted"), "loops_rejected": g(report, "loops", "rejected"),
        "loops_false": g(report, "loops", "false"),
    }
    if "mesh" in report and "f1" in report["mesh"]:
        out.update({"mesh_accuracy_cm": 100 * report["mesh"]["accuracy_m"],
                    "mesh_completion_cm": 100 * report["mesh"]["completion_m"],
                    "mesh_precision": report["mesh"]["precision"], "mesh_recall": report["mesh"]["recall"],
                    "mesh_f1": report["mesh"]["f1"]})
    return {k: (math.nan if v is None else float(v)) for k, v in out.items()}


def _dig(d, keys):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d if isinstance(d, (int, float)) else None


def _num(v: float, fmt: str) -> str:
    return "n/a" if v is None or not math.isfinite(v) else format(v, fmt)


def format_report(report: dict) -> str:
    """The evaluation as a table."""
    h = headline(report)
    tr = report["trajectory"]
    lines = [f"run         {report['run']}" + ("" if report["time_ns"] is None else f"  (map at {report['time_ns']} ns)"),
             f"session     {report['session'] or 'n/a'}",
             f"frames      {tr['frames']} tracked, {tr['keyframes']} keyframes"]
    if "unavailable" in tr:
        lines.append(f"ATE / RPE   n/a ({tr['unavailable']})")
    else:
        for name, label in (("ate", "ATE RMSE"), ("ate_keyframes", "ATE (KFs)")):
            d = tr[name]
            lines.append(f"{label:<11} " + (f"n/a ({d['unavailable']})" if "unavailable" in d else
                                            f"{100 * d['translation_m']['rmse']:.2f} cm  ({d['pairs']} poses, SE(3), evo)"))
        d = tr["rpe"]
        lines.append("RPE RMSE    " + (f"n/a ({d['unavailable']})" if "unavailable" in d else
                                      f"{100 * d['translation_m']['rmse']:.2f} cm, {d['rotation_deg']['rmse']:.3f} deg per frame"))
        if tr.get("worst_steps", {}).get("steps"):
            lines += _worst_lines(tr["worst_steps"])
    rd = report["rendering"]
    if "unavailable" in rd:
        lines.append(f"rendering   n/a ({rd['unavailable']})")
    else:
        for key, label in (("keyframes", "keyframes"), (f"every_{rd['every']}", f"every {rd['every']}th")):
            s = rd[key]
            lines.append(f"{label:<11} PSNR {_num(s['psnr_db'], '.2f')} dB  SSIM {_num(s['ssim'], '.3f')}  "
                         f"depth L1 {_num(s['depth_l1_cm'], '.2f')} cm  coverage {_num(100 * s['coverage'], '.1f')}%"
                         f"  ({s['count']} frames: {_frame_list(s['frames'])})")
    lines.append(f"LPIPS       {rd['lpips']}")
    mp = report["map"]
    lines.append(f"map         {mp['splats']} splats ({mp['active']} active), PLY {mp['ply_mb']:.2f} MB, "
                 f"in memory {mp['memory_mb']:.2f} MB")
    rs = report["resources"]
    lines.append("speed       " + (f"n/a ({rs['unavailable']})" if "unavailable" in rs else
                                  f"{rs['fps']:.2f} frames/s ({rs['wall_s']:.1f} s); peak memory "
                                  f"{rs['peak_rss_mb']:.0f} MB (gslog), " + (
                                      f"{rs['peak_rss_mb_backend']:.0f} MB (back-end)" if "peak_rss_mb_backend" in rs
                                      else "back-end in the same process")))
    lp = report["loops"]
    lines.append(f"loops       {lp['accepted']} accepted, {lp['rejected']} rejected; "
                 f"{lp['pose_graph_applied']} pose-graph corrections applied" + (
                     f"; {lp['false']} false (> 5 cm or 2° off the ground truth)" if "false" in lp else "") + (
                     f", worst {100 * lp['worst_m']:.1f} cm / {lp['worst_deg']:.2f}°" if lp.get("worst_m") is not None else ""))
    if "mesh" in report:
        m = report["mesh"]
        lines.append(f"mesh        TSDF of {m['fused']}, voxel {100 * m['voxel_m']:.1f} cm: "
                     f"{m['vertices']} vertices, {m['triangles']} triangles" + (f" -> {m['path']}" if "path" in m else ""))
        if "f1" in m:
            lines.append(f"vs {m['reference']}: accuracy {_num(h['mesh_accuracy_cm'], '.2f')} cm, completion "
                         f"{_num(h['mesh_completion_cm'], '.2f')} cm, completion ratio (5 cm) "
                         f"{_num(100 * m['completion_ratio'], '.1f')}%, precision {_num(100 * m['precision'], '.1f')}%, "
                         f"recall {_num(100 * m['recall'], '.1f')}%, F1 {_num(100 * m['f1'], '.1f')}% at "
                         f"{100 * m['threshold_m']:.0f} cm")
            lines.append(f"            ({m['reference_points']} reference / {m['reconstruction_points']} mesh points "
                         f"seen by a keyframe, sampled at {m['samples_per_m2']:.0f}/m²; {m['frame']})")
    return "\n".join(lines)


def _worst_lines(w: dict) -> list[str]:
    """The worst frame-to-frame steps, one per line: frame, its errors and what the run recorded of it."""
    out = [f"worst steps {len(w['steps'])} by translation error; {w['after_sync']} of them the first frame on a newly "
           f"synced map ({w['all_after_sync']} of all {w['all_steps']} steps are)"]
    for s in w["steps"]:
        notes = [n for n, on in (("keyframe", s["keyframe"]), ("first on a new map", s["after_sync"])) if on]
        if s["tracking_iterations"] is not None:
            notes.append(f"{s['tracking_iterations']} tracking steps, loss {_num(s['tracking_loss'], '.4f')}")
        out.append(f"  frame {s['frame']:<6} {100 * s['translation_m']:.2f} cm, {s['rotation_deg']:.3f} deg  "
                   f"({', '.join(notes)})")
    return out


def _frame_list(frames: list[int]) -> str:
    return ", ".join(map(str, frames)) if len(frames) <= 12 else \
        ", ".join(map(str, frames[:6])) + ", ..., " + ", ".join(map(str, frames[-3:]))


def to_json(report: dict) -> str:
    return dumps(report)
