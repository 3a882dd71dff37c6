"""`gslog view`: a session or run MCAP as a Rerun recording with a default blueprint.

Entities (the world frame is the file's world; the camera uses OpenCV axes, x right, y down, z forward):

- ``world/camera``: Transform3D per frame (a run: the tracked pose; a session: ground truth) and a
  static Pinhole; ``world/camera/color`` (Image) and ``world/camera/depth`` (DepthImage, metres)
  are the session's input frames.
- ``world/trajectory/ground_truth``: LineStrips3D (static); ``world/ground_truth/camera``:
  Transform3D per frame (runs). In a run view the world is the SLAM's own; ground truth is moved
  into it so that both trajectories start at the first tracked frame.
- ``world/trajectory/estimated``: LineStrips3D, one segment per tracked frame (runs); the blueprint
  shows every segment up to the time cursor, so the line is the trajectory tracked so far.
- ``world/keyframes``: Points3D of the keyframe centres, after each keyframe and each pose-graph
  correction; ``world/loops``: LineStrips3D, the accepted loop edges between those centres.
- ``world/map/active/kf<K>``, ``world/map/inactive/kf<K>``: GaussianSplats3D, the map rebuilt
  from the run's deltas, one entity per anchor keyframe K (t_c) and state, re-logged at a map sync
  when the sync changed it, so the latest value of every group is the map at that sync (inactive
  splats greyed and fainter).
- ``keyframe/render/color``, ``keyframe/render/depth``: the rebuilt map rendered at the keyframe's
  pose with slam.render at every map sync.
- ``plots/...``: Scalars (tracking loss and iterations, ATE so far, splat counts, mapping loss and
  iterations, fps and stage times; for a run file with its session, ``plots/eval/psnr_db``: gslog
  eval's PSNR of the final map at each keyframe); ``log/decisions``: TextLog of keyframe, loop, pose-graph and
  dropped-frame decisions.

Timelines: ``frame`` (sequence, the frame index) and ``sensor_time`` (timestamp, the frame's
sensor time). Wall-clock log time is turned off.
"""
from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from gslog import metrics
from gslog.errors import InputError
from gslog.trajectory import Trajectory
from slam.events import (
    DroppedFrame, KeyframeDecision, LoopCandidate, LoopEdge, MapDelta, PoseEstimate, PoseGraphResult,
    SplatArrays, Timing, apply_map_delta,
)
from slam.types import Intrinsics

APPLICATION_ID = "gslog"
FRAME_TIMELINE = "frame"
TIME_TIMELINE = "sensor_time"

WORLD = "world"
CAMERA = "world/camera"
COLOR = "world/camera/color"
DEPTH = "world/camera/depth"
GT_CAMERA = "world/ground_truth/camera"
GT_TRAJECTORY = "world/trajectory/ground_truth"
EST_TRAJECTORY = "world/trajectory/estimated"
KEYFRAMES = "world/keyframes"
LOOPS = "world/loops"
MAP = "world/map"
RENDER = "keyframe/render"
RENDER_COLOR = "keyframe/render/color"
RENDER_DEPTH = "keyframe/render/depth"
PLOTS = "plots"
PSNR_PLOT = f"{PLOTS}/eval/psnr_db"  # gslog eval's PSNR of the final map at each keyframe
DECISIONS = "log/decisions"

EST_COLOR = (255, 140, 0)
GT_COLOR = (60, 200, 90)
KEYFRAME_COLOR = (255, 220, 60)
LOOP_COLOR = (230, 50, 230)
INACTIVE_TINT = np.array([120, 120, 140], np.float32)  # inactive splats are pulled towards this grey
SPLAT_THICKNESS = 0.02  # normal-axis std of a 2D splat drawn as a 3D Gaussian, relative to its smaller scale


# --- sinks and blueprint --------------------------------------------------------------------
@dataclass(frozen=True)
class Output:
    """Where a recording goes: an .rrd file, a spawned native viewer, and/or a served web viewer."""

    save: str | os.PathLike | None = None
    spawn: bool = False
    serve: bool = False
    grpc_port: int = 9876
    web_port: int = 9090


def open_recording(output: Output, blueprint: rrb.Blueprint, name: str) -> tuple[rr.RecordingStream, str | None]:
    """A recording stream writing to every sink ``output`` asks for; returns it and the served URL, if any."""
    if output.save is None and not output.spawn and not output.serve:
        raise ValueError("no output: give save, spawn or serve")
    rec = rr.RecordingStream(APPLICATION_ID)
    rec.set_log_time_enabled(False)
    sinks, url = [], None
    if output.save is not None:
        if not Path(output.save).parent.is_dir():
            raise InputError(output.save, "output folder does not exist")
        sinks.append(rr.FileSink(str(output.save)))
    if output.spawn:
        if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise InputError("--spawn", "no display to open the Rerun viewer on (DISPLAY and WAYLAND_DISPLAY "
                                        "are unset); use --save FILE.rrd or --serve")
        # the viewer that ships with rerun-sdk sits beside this Python, on PATH or not
        bundled = Path(sys.executable).parent / "rerun"
        rr.spawn(port=output.grpc_port, connect=False, executable_path=str(bundled) if bundled.is_file() else None,
                 recording=rec)
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{output.grpc_port}/proxy"))
    if output.serve:
        server = rr.GrpcServerSink(port=output.grpc_port + 1 if output.spawn else output.grpc_port)
        sinks.append(server)
        url = server.uri
    try:
        rec.set_sinks(*sinks, default_blueprint=blueprint)
    except RuntimeError as e:  # e.g. the .rrd cannot be created, a port is taken
        raise InputError(output.save or f"port {output.grpc_port}", str(e).splitlines()[0]) from None
    rec.send_recording_name(name)
    if output.serve:
        rr.serve_web_viewer(web_port=output.web_port, open_browser=False, connect_to=url)
    return rec, url


def _panels() -> list:
    # Panels start collapsed to leave room for the views; the collapsed time panel still scrubs.
    return [rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
            rrb.TimePanel(state="collapsed", timeline=FRAME_TIMELINE)]


def _up_to_cursor() -> rrb.VisibleTimeRanges:
    """Everything logged up to the time cursor, on either timeline (the trajectory drawn so far)."""
    return rrb.VisibleTimeRanges([
        rrb.VisibleTimeRange(t, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative())
        for t in (FRAME_TIMELINE, TIME_TIMELINE)])


def session_blueprint() -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin=WORLD, name="3D"),
            rrb.Vertical(
                rrb.Spatial2DView(origin=CAMERA, contents="$origin/color", name="colour"),
                rrb.Spatial2DView(origin=CAMERA, contents="$origin/depth", name="depth"),
            ),
            column_shares=[3, 2],
        ),
        *_panels(),
    )


def run_blueprint() -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                # the input depth as a point cloud would hide the map; it stays one click away
                rrb.Spatial3DView(origin=WORLD, name="3D: map, trajectories, loops",
                                  overrides={DEPTH: rrb.EntityBehavior(visible=False),
                                             EST_TRAJECTORY: [_up_to_cursor()]}),
                rrb.TextLogView(origin=DECISIONS, name="decisions"),
                row_shares=[3, 1],
            ),
            rrb.Vertical(
                rrb.Grid(
                    rrb.Spatial2DView(origin=CAMERA, contents="$origin/color", name="input colour"),
                    rrb.Spatial2DView(origin=CAMERA, contents="$origin/depth", name="input depth"),
                    rrb.Spatial2DView(origin=RENDER, contents="$origin/color", name="rendered colour (keyframes)"),
                    rrb.Spatial2DView(origin=RENDER, contents="$origin/depth", name="rendered depth (keyframes)"),
                    grid_columns=2,
                ),
                rrb.Grid(
                    rrb.TimeSeriesView(origin=f"{PLOTS}/tracking", name="tracking"),
                    rrb.TimeSeriesView(origin=f"{PLOTS}/ate", name="ATE so far (m)"),
                    rrb.TimeSeriesView(origin=f"{PLOTS}/map", name="splats"),
                    rrb.TimeSeriesView(origin=f"{PLOTS}/timing", name="fps and stage times"),
                    rrb.TimeSeriesView(origin=PSNR_PLOT, name="PSNR at keyframes, final map (dB)"),
                    grid_columns=2,
                ),
                row_shares=[1, 1],
            ),
            column_shares=[3, 2],
        ),
        *_panels(),
    )


# --- shared logging helpers -----------------------------------------------------------------
def set_frame_time(rec: rr.RecordingStream, stamp_ns: int, frame: int | None) -> None:
    """Put the next log calls at this sensor time (and frame index, when known)."""
    rec.reset_time()
    rec.set_time(TIME_TIMELINE, timestamp=np.datetime64(int(stamp_ns), "ns"))
    if frame is not None:
        rec.set_time(FRAME_TIMELINE, sequence=int(frame))


def transform(T_wc: np.ndarray) -> rr.Transform3D:
    T = np.asarray(T_wc, dtype=np.float64)
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])


def pinhole(k: Intrinsics) -> rr.Pinhole:
    # Rerun puts pixel centres at +0.5 (a pixel covers [i, i+1]); gslog (OpenCV) at integers.
    return rr.Pinhole(focal_length=[k.fx, k.fy], principal_point=[k.cx + 0.5, k.cy + 0.5],
                      resolution=[k.width, k.height], camera_xyz=rr.ViewCoordinates.RDF,
                      image_plane_distance=0.25)


def world_coordinates(poses: np.ndarray) -> rr.ViewCoordinates | None:
    """The world axis closest to the cameras' mean "up" (-y of the optical frame), as Rerun view coordinates."""
    if len(poses) == 0:
        return None
    up = -np.asarray(poses)[:, :3, 1].mean(axis=0)
    if not np.linalg.norm(up) > 1e-6:
        return None
    axis = int(np.argmax(np.abs(up)))
    name = "XYZ"[axis] + ("_UP" if up[axis] > 0 else "_DOWN")
    return getattr(rr.ViewCoordinates, f"RIGHT_HAND_{name}")


def log_world(rec: rr.RecordingStream, poses: np.ndarray) -> None:
    coords = world_coordinates(poses)
    if coords is not None:
        rec.log(WORLD, coords, static=True)


def log_ground_truth(rec: rr.RecordingStream, gt: Trajectory | None) -> None:
    if gt is not None and len(gt):
        rec.log(GT_TRAJECTORY, rr.LineStrips3D([gt.positions], colors=[GT_COLOR], radii=[0.004]), static=True)


def log_frame_images(rec: rr.RecordingStream, color: np.ndarray, depth: np.ndarray) -> None:
    rec.log(COLOR, rr.Image(color, color_model="RGB"))
    rec.log(DEPTH, rr.DepthImage(depth, meter=1.0))


def splats_archetype(splats: SplatArrays, inactive: bool) -> rr.GaussianSplats3D:
    """Flat 3D Gaussians for 2D splats: scales (s_u, s_v, thin), rotation wxyz -> xyzw, RGBA with opacity."""
    s = splats.scales
    scales = np.concatenate([s, SPLAT_THICKNESS * s.min(axis=1, keepdims=True)], axis=1)
    rgb = np.clip(splats.colors, 0.0, 1.0) * 255.0
    alpha = splats.opacities
    if inactive:
        rgb = 0.4 * rgb + 0.6 * INACTIVE_TINT
        alpha = 0.5 * alpha
    rgba = np.concatenate([rgb, 255.0 * alpha[:, None]], axis=1).round().astype(np.uint8)
    return rr.GaussianSplats3D(centers=splats.means, scales=scales, quaternions=splats.quats[:, [1, 2, 3, 0]],
                               colors=rgba)


# --- session view ---------------------------------------------------------------------------
def log_session(rec: rr.RecordingStream, session, progress: bool = False) -> dict:
    """Every frame of an open SessionReader: camera at ground truth, colour, depth; returns counts."""
    from tqdm import tqdm

    k = session.calibration.intrinsics
    gt = Trajectory(*session.ground_truth()) if session.has_ground_truth else None
    if gt is not None:
        log_world(rec, gt.poses)
    log_ground_truth(rec, gt)
    rec.log(CAMERA, pinhole(k), static=True)
    n = 0
    for f in tqdm(session.frames(), total=session.frame_count, disable=not progress, desc="view", unit="frame"):
        set_frame_time(rec, f.stamp_ns, f.index)
        if f.gt_pose is not None:
            rec.log(CAMERA, transform(f.gt_pose))
        log_frame_images(rec, f.color, f.depth)
        n += 1
    return {"kind": "session", "frames": n, "ground_truth": 0 if gt is None else len(gt)}


# --- run view -------------------------------------------------------------------------------
def render_map(splats: SplatArrays, k: Intrinsics, T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The map rendered at camera pose ``T_wc``: (colour HxWx3 uint8, depth HxW float32 metres, 0 = nothing)."""
    from gslog.evaluation import render_splats

    r = render_splats(splats, k, T_wc)
    return (r.color * 255.0).round().astype(np.uint8), r.depth


def map_entity(active: bool, keyframe: int) -> str:
    """The entity of one map group: the active or inactive splats anchored to one keyframe (t_c)."""
    return f"{MAP}/{'active' if active else 'inactive'}/kf{keyframe}"


def group_mask(splats: SplatArrays, active: bool, keyframe: int) -> np.ndarray:
    return (splats.active == active) & (splats.t_c == keyframe)


def touched_groups(old: SplatArrays, new: SplatArrays, delta: MapDelta) -> set[tuple[bool, int]]:
    """(active, anchor keyframe) groups whose splats ``delta`` changed, before or after it.

    Mapping touches the splats of a few recent keyframes, so re-logging only these groups at a
    sync keeps a recording of a long run small while every sync still shows the whole map.
    """
    before = np.concatenate([delta.removed_ids, delta.updated.ids, delta.activated_ids, delta.deactivated_ids])
    after = np.concatenate([delta.added.ids, delta.updated.ids, delta.activated_ids, delta.deactivated_ids])
    groups = set()
    for splats, ids in ((old, before), (new, after)):
        rows = np.isin(splats.ids, ids)
        groups |= set(zip(splats.active[rows].tolist(), splats.t_c[rows].tolist()))
    return groups


def _num(x: float, digits: int = 3) -> str:
    """A score for the text log; "n/a" for a stage that was not reached (NaN)."""
    return "n/a" if not np.isfinite(x) else f"{x:.{digits}f}"


class RunLogger:
    """Logs SLAM events in recorded order, rebuilding the map from the deltas as it goes.

    ``ground_truth`` enables the ATE-so-far plot; ``intrinsics`` (with ``render_keyframes``) the
    rendered colour and depth at each map sync.
    """

    def __init__(self, rec: rr.RecordingStream, ground_truth: Trajectory | None = None,
                 intrinsics: Intrinsics | None = None, render_keyframes: bool = True):
        self.rec, self.k = rec, intrinsics
        self.render_keyframes = render_keyframes and intrinsics is not None
        self.map = SplatArrays.empty()
        self.frame_of_stamp: dict[int, int] = {}
        self.pose_of_frame: dict[int, np.ndarray] = {}
        self._last_frame: int | None = None
        self._ate_est: list[np.ndarray] = []  # positions with ground truth at the same stamp, and that truth
        self._ate_gt: list[np.ndarray] = []
        self.keyframe_poses: dict[int, np.ndarray] = {}
        self.edges: list[tuple[int, int]] = []
        self._dirty: set[tuple[bool, int]] = set()  # map groups changed since the last sync
        self._keyframe_waiting: dict[int, int] = {}  # frame index -> keyframe id decided before its pose
        # The SLAM's world is its own (often the first camera's); ground truth is drawn in it, anchored
        # so that both trajectories start at the first tracked frame.
        self.world_from_gt = np.eye(4)
        self._gt_of_stamp = {} if ground_truth is None else dict(zip(ground_truth.stamps_ns.tolist(), ground_truth.poses))
        self.counts = {"poses": 0, "keyframes": 0, "map_syncs": 0, "renders": 0, "loop_candidates": 0,
                       "loop_edges": 0, "pose_graph": 0, "dropped": 0}
        self._handlers = {PoseEstimate: self._pose, KeyframeDecision: self._keyframe, MapDelta: self._map_delta,
                          LoopCandidate: self._loop_candidate, LoopEdge: self._loop_edge,
                          PoseGraphResult: self._pose_graph, DroppedFrame: self._dropped, Timing: self._timing}

    def log(self, event) -> None:
        handler = self._handlers.get(type(event))
        if handler is not None:  # MapSnapshot only speeds up rebuilds; the deltas carry the same map
            handler(event)

    def _at(self, stamp_ns: int, frame: int | None = None) -> None:
        set_frame_time(self.rec, stamp_ns, self.frame_of_stamp.get(int(stamp_ns)) if frame is None else frame)

    def _text(self, text: str, level: str) -> None:
        self.rec.log(DECISIONS, rr.TextLog(text, level=level))

    def _scalar(self, name: str, value: float) -> None:
        if np.isfinite(value):
            self.rec.log(f"{PLOTS}/{name}", rr.Scalars(float(value)))

    def _pose(self, e: PoseEstimate) -> None:
        stamp, frame, T = int(e.stamp_ns), int(e.frame_index), np.asarray(e.T_wc, np.float64)
        gt_pose = self._gt_of_stamp.get(stamp)
        if self.counts["poses"] == 0 and gt_pose is not None:
            self.world_from_gt = T @ np.linalg.inv(gt_pose)
        self.frame_of_stamp[stamp] = frame
        previous = self.pose_of_frame.get(self._last_frame) if self._last_frame is not None else None
        self.pose_of_frame[frame], self._last_frame = T, frame
        self._at(stamp, frame)
        self.rec.log(CAMERA, transform(T))
        if previous is not None:  # one segment per frame; the blueprint shows all up to the cursor
            self.rec.log(EST_TRAJECTORY, rr.LineStrips3D([[previous[:3, 3], T[:3, 3]]], colors=[EST_COLOR],
                                                         radii=[0.004]))
        if frame in self._keyframe_waiting:
            self.keyframe_poses[self._keyframe_waiting.pop(frame)] = T
            self._log_keyframes()
        self._scalar("tracking/loss", e.loss)
        self._scalar("tracking/iterations", e.iterations)
        if gt_pose is not None:
            self._ate_est.append(T[:3, 3])
            self._ate_gt.append(gt_pose[:3, 3])
            self._scalar("ate/rmse", self._ate_so_far())
        self.counts["poses"] += 1

    def _ate_so_far(self) -> float:
        """ATE RMSE (SE(3) Umeyama, as gslog diff and evo) of the poses so far against ground truth at
        the same stamps; NaN while too few or collinear poses make the alignment undefined."""
        est, gt = np.array(self._ate_est), np.array(self._ate_gt)
        try:
            al = metrics.fit_alignment(est, gt, "se3")
        except ValueError:
            return float("nan")
        return float(np.sqrt(np.mean(np.sum((al.scale * est @ al.rotation.T + al.translation - gt) ** 2, axis=1))))

    def _log_keyframes(self) -> None:
        ids = sorted(self.keyframe_poses)
        centres = np.array([self.keyframe_poses[i][:3, 3] for i in ids]).reshape(-1, 3)
        self.rec.log(KEYFRAMES, rr.Points3D(centres, colors=[KEYFRAME_COLOR], radii=[0.015],
                                            labels=[f"KF{i}" for i in ids], show_labels=False))
        strips = [[self.keyframe_poses[a][:3, 3], self.keyframe_poses[b][:3, 3]] for a, b in self.edges
                  if a in self.keyframe_poses and b in self.keyframe_poses]
        if self.edges:
            self.rec.log(LOOPS, rr.LineStrips3D(strips, colors=[LOOP_COLOR], radii=[0.006],
                                                labels=[f"KF{a}-KF{b}" for a, b in self.edges]))

    def _keyframe(self, e: KeyframeDecision) -> None:
        self.frame_of_stamp.setdefault(int(e.stamp_ns), int(e.frame_index))
        self._at(e.stamp_ns, e.frame_index)
        scores = f"covisibility {_num(e.covisibility)}, distance {_num(e.distance)} m"
        if not e.is_keyframe:
            self._text(f"frame {e.frame_index}: not a keyframe ({scores})", "DEBUG")
            return
        self._text(f"frame {e.frame_index}: keyframe {e.keyframe_id} ({e.reason}; {scores})", "INFO")
        pose = self.pose_of_frame.get(int(e.frame_index))
        if pose is None:
            self._keyframe_waiting[int(e.frame_index)] = int(e.keyframe_id)
        else:
            self.keyframe_poses[int(e.keyframe_id)] = pose
            self._log_keyframes()
        self.counts["keyframes"] += 1

    def _map_delta(self, e: MapDelta) -> None:
        old = self.map
        self.map = apply_map_delta(old, e)
        self._dirty |= touched_groups(old, self.map, e)
        self._at(e.stamp_ns, e.frame_index)
        self._scalar("mapping/iterations", e.iterations)
        self._scalar("mapping/loss", e.loss)
        if not e.synced:
            return
        for active, keyframe in sorted(self._dirty):
            rows = np.flatnonzero(group_mask(self.map, active, keyframe))  # indices: a small take of a big map
            self.rec.log(map_entity(active, keyframe), splats_archetype(self.map.take(rows), inactive=not active))
        self._dirty.clear()
        n_active = int(self.map.active.sum())
        self._scalar("map/total", len(self.map))
        self._scalar("map/active", n_active)
        self._scalar("map/inactive", len(self.map) - n_active)
        self.counts["map_syncs"] += 1
        pose = self.keyframe_poses.get(int(e.keyframe_id), self.pose_of_frame.get(int(e.frame_index)))
        if self.render_keyframes and pose is not None and len(self.map):
            color, depth = render_map(self.map, self.k, pose)
            self.rec.log(RENDER_COLOR, rr.Image(color, color_model="RGB"))
            self.rec.log(RENDER_DEPTH, rr.DepthImage(depth, meter=1.0))
            self.counts["renders"] += 1

    def _loop_candidate(self, e: LoopCandidate) -> None:
        self._at(e.stamp_ns, e.frame_index)
        verdict = "accepted" if e.accepted else "rejected"
        self._text(f"loop KF{e.keyframe_id} -> KF{e.candidate_keyframe_id} ({e.trigger}) {verdict}: {e.reason}; "
                   f"similarity {_num(e.similarity)}, inliers {e.inliers if e.inliers >= 0 else 'n/a'}, "
                   f"overlap {_num(e.overlap)}, tracking error {_num(e.tracking_error, 4)}",
                   "INFO" if e.accepted else "WARN")
        self.counts["loop_candidates"] += 1

    def _loop_edge(self, e: LoopEdge) -> None:
        self._at(e.stamp_ns)
        self.edges.append((int(e.from_keyframe), int(e.to_keyframe)))
        self._text(f"loop edge KF{e.from_keyframe} - KF{e.to_keyframe} added", "INFO")
        self._log_keyframes()
        self.counts["loop_edges"] += 1

    def _pose_graph(self, e: PoseGraphResult) -> None:
        self._at(e.stamp_ns)
        moved = np.linalg.norm(e.poses_after[:, :3, 3] - e.poses_before[:, :3, 3], axis=1) if len(e.keyframe_ids) else [0.0]
        for kf, pose in zip(e.keyframe_ids.tolist(), e.poses_after):
            self.keyframe_poses[int(kf)] = np.asarray(pose, np.float64)
        self._text(f"pose graph: error {e.error_before:.6g} -> {e.error_after:.6g} in {e.iterations} iterations; "
                   f"{len(e.keyframe_ids)} keyframes moved up to {float(np.max(moved)):.4f} m", "INFO")
        self._log_keyframes()
        self.counts["pose_graph"] += 1

    def _dropped(self, e: DroppedFrame) -> None:
        self.frame_of_stamp.setdefault(int(e.stamp_ns), int(e.frame_index))
        self._at(e.stamp_ns, e.frame_index)
        self._text(f"frame {e.frame_index} dropped: tracking behind the sensor clock", "WARN")
        self.counts["dropped"] += 1

    def _timing(self, e: Timing) -> None:
        self._at(e.stamp_ns, e.frame_index)
        self._scalar(f"timing/{e.stage}_ms", e.wall_ms)
        if e.stage == "tracking" and e.wall_ms > 0:
            self._scalar("timing/fps", 1000.0 / e.wall_ms)

    def log_session_frames(self, frames: Iterable) -> int:
        """The input colour, depth and ground-truth camera of the session frames this run tracked."""
        n = 0
        for f in frames:
            frame = self.frame_of_stamp.get(int(f.stamp_ns))
            if frame is None:
                continue
            set_frame_time(self.rec, f.stamp_ns, frame)
            log_frame_images(self.rec, f.color, f.depth)
            if f.gt_pose is not None:
                self.rec.log(GT_CAMERA, transform(self.world_from_gt @ f.gt_pose))
            n += 1
        return n


def log_run(rec: rr.RecordingStream, events: Iterable, *, frames: Iterable | None = None,
            intrinsics: Intrinsics | None = None, ground_truth: Trajectory | None = None,
            render_intrinsics: Intrinsics | None = None, render_keyframes: bool = True) -> dict:
    """A run's events (in recorded order) and, when given, the session frames it tracked; returns counts.

    ``intrinsics``: the session camera (images); ``render_intrinsics``: the camera the SLAM saw
    (the session's, scaled by input.scale), default ``intrinsics``.
    """
    if intrinsics is not None:
        rec.log(CAMERA, pinhole(intrinsics), static=True)
    logger = RunLogger(rec, ground_truth, render_intrinsics or intrinsics, render_keyframes)
    for e in events:
        logger.log(e)
    if ground_truth is not None:
        log_ground_truth(rec, Trajectory(ground_truth.stamps_ns, logger.world_from_gt @ ground_truth.poses))
    log_world(rec, np.array(list(logger.pose_of_frame.values())))
    images = logger.log_session_frames(frames) if frames is not None else 0
    return {"kind": "run", "frames": logger.counts["poses"], **logger.counts, "images": images}


# --- the command ----------------------------------------------------------------------------
def web_viewer_url(output: Output, grpc_url: str) -> str:
    from urllib.parse import quote

    local = grpc_url.replace("://0.0.0.0:", "://127.0.0.1:")  # the server listens on every interface
    return f"http://127.0.0.1:{output.web_port}/?url={quote(local, safe='')}"


def serve_until_interrupted(url: str, on_serve: Callable[[str], None] | None) -> None:
    """Keep the process (and with it the served recording) alive until Ctrl-C."""
    if on_serve is not None:
        on_serve(url)
    try:
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass


# The run metadata (gslog.run, written by gslog.replay) names its session by file name and hash.
RUN_SESSION_NAME_KEY = "session"
RUN_SESSION_HASH_KEY = "session_hash"


def _file_kind(path: Path) -> str:
    from gslog.mcap_io import McapReader
    from gslog.run_format import RUN_METADATA
    from gslog.session import SESSION_METADATA

    with McapReader(path) as r:
        names = set(r.metadata)
    if SESSION_METADATA in names:
        return "session"
    if RUN_METADATA in names:
        return "run"
    raise InputError(path, "MCAP file without gslog session or run metadata: gslog view shows gslog sessions and runs")


def run_session_path(run_path: Path, run_meta: dict[str, str], override) -> tuple[Path | None, str | None]:
    """The session to take a run's images from, or None and why.

    The session must be the file the run was made from (same SHA-256, when the run records it): an
    override that is not is bad input; the session the run names is looked up beside the run file,
    then in the working directory.
    """
    from gslog.replay import file_sha256

    expected = run_meta.get(RUN_SESSION_HASH_KEY) or None
    if override is not None:
        path = Path(override)
        if not path.is_file():
            raise InputError(path, "no such file")
        if expected is not None and file_sha256(path) != expected:
            raise InputError(path, f"not the session run {run_path.name} was made from (its SHA-256 differs)")
        return path, None
    name = run_meta.get(RUN_SESSION_NAME_KEY)
    if not name:
        return None, "the run names no session; give --session for images and renders"
    for candidate in (run_path.parent / name, Path(name)):
        if candidate.is_file():
            if expected is not None and file_sha256(candidate) != expected:
                return None, f"{candidate} is not the session this run was made from; give --session"
            return candidate, None
    return None, f"session {name} not found beside the run; give --session for images and renders"


def _view_run(path: Path, output: Output, session, render_keyframes: bool, progress: bool):
    from tqdm import tqdm

    from gslog.run_format import RUN_METADATA
    from gslog.run_reader import EVENT_TOPICS, open_run
    from gslog.session import open_session

    with open_run(path) as run:
        session_path, note = run_session_path(path, run.metadata[RUN_METADATA], session)
        gt = run.ground_truth()
        total = sum(run.topic_counts.get(t, 0) for t in EVENT_TOPICS)
        events = tqdm((e for _, _, e in run.iter_events()), total=total, disable=not progress, desc="view",
                      unit="event")
        rec, grpc_url = open_recording(output, run_blueprint(), path.name)
        if session_path is None:
            summary = log_run(rec, events, ground_truth=gt, render_keyframes=render_keyframes)
        else:
            with open_session(session_path) as s:
                if gt is None and s.has_ground_truth:
                    gt = Trajectory(*s.ground_truth())
                k = s.calibration.intrinsics
                scale = float(run.config.get("input", {}).get("scale", 1.0))
                summary = log_run(rec, events, frames=s.frames(), intrinsics=k, ground_truth=gt,
                                  render_intrinsics=k.scaled(scale) if scale != 1.0 else k,
                                  render_keyframes=render_keyframes)
            if render_keyframes:
                summary["psnr_keyframes"] = log_keyframe_psnr(rec, path, session_path)
    return rec, grpc_url, {**summary, "session": None if session_path is None else str(session_path), "note": note}


def log_keyframe_psnr(rec: rr.RecordingStream, run_path: Path, session_path: Path) -> int:
    """The PSNR (gslog eval's) of the run's final map rendered at each keyframe, at the keyframe's time."""
    from gslog.evaluation import read_run, render_scores

    scores, _ = render_scores(read_run(run_path, None), session_path, every=None)
    for s in scores:
        set_frame_time(rec, s.stamp_ns, s.frame_index)
        if np.isfinite(s.psnr_db):
            rec.log(PSNR_PLOT, rr.Scalars(s.psnr_db))
    return len(scores)


def view(path, output: Output, *, session=None, render_keyframes: bool = True, progress: bool = True,
         on_serve: Callable[[str], None] | None = None) -> dict:
    """Log a session or run MCAP to the sinks of ``output``; returns counts of what was logged.

    ``session`` overrides the session a run names (runs only). With ``output.serve`` this returns
    after Ctrl-C, having called ``on_serve(web viewer URL)`` once everything was logged.
    """
    from gslog.session import open_session

    path = Path(path)
    if _file_kind(path) == "run":
        rec, grpc_url, summary = _view_run(path, output, session, render_keyframes, progress)
    else:
        if session is not None:
            raise InputError(session, "--session applies to run files; this is a session")
        with open_session(path) as s:
            rec, grpc_url = open_recording(output, session_blueprint(), path.name)
            summary = log_session(rec, s, progress=progress)
    try:
        rec.flush()
    except RuntimeError as e:  # the spawned viewer never came up (e.g. no display)
        raise InputError(f"rerun viewer on port {output.grpc_port}",
                         f"not reachable ({str(e).splitlines()[0]}); use --save or --serve") from None
    if output.serve:
        serve_until_interrupted(web_viewer_url(output, grpc_url), on_serve)
    rec.disconnect()  # finishes the .rrd (footer) and stops a served recording
    return {"path": str(path), **summary}
