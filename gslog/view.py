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
- ``world/map/active``, ``world/map/inactive``: GaussianSplats3D, the map rebuilt from the run's
  deltas, one entity per state (inactive splats greyed and fainter), each logged whole at every map
  sync that changed it, so latest-at shows the map of the last sync at any time on the timeline.
  Why this layout: the viewer's cost grows with the number of chunks (Rerun's "Optimize chunk
  count" guide), and a chunk holds one entity; mapping changes nearly every splat at every sync
  (docs/format.md, "Updated rows"), so re-logging per anchor keyframe saved little data and made
  many small chunks (the sample run: 372 map chunks in 39 entities, now 11 in 2).
  The 3D view's eye (:func:`map_eye`) is set from the final map and the cameras' up: Rerun's
  default eye, fitted to the scene's bounds, can sit inside a room-sized map and show none of it.
  (A run's recording that "did not load" was also the screenshot: ``rerun --screenshot-to`` paints
  before the lazily loaded chunks arrive; gslog/screenshot.py waits for them.)
- ``keyframe/render/color``, ``keyframe/render/depth``: the rebuilt map rendered at the keyframe's
  pose with slam.render at every map sync.
- ``plots/...``: Scalars (tracking loss and iterations, ATE so far, splat counts, mapping loss and
  iterations, fps and stage times; for a run file with its session, ``plots/eval/psnr_db``: gslog
  eval's PSNR of the final map at each keyframe); ``log/decisions``: TextLog of keyframe, loop, pose-graph and
  dropped-frame decisions.

Timelines: ``frame`` (sequence, the frame index) and ``sensor_time`` (timestamp, the frame's
sensor time). Wall-clock log time is turned off.

Sinks (:class:`Output`): an .rrd file, a spawned viewer, a served web viewer, a viewer already
running (its gRPC URL) — any of them together — or standard output alone. The layout goes as the
default blueprint of one application id per kind of recording (sessions, runs; diffs in
gslog/view_diff.py), so a viewer keeps what the user changed in it (README, "Layouts").
"""
from __future__ import annotations

import dataclasses
import os
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from gslog import metrics
from gslog.errors import InputError
from gslog.outputs import atomic_output, check_output_path, check_outputs
from gslog.trajectory import Trajectory
from slam.events import (
    DroppedFrame, KeyframeDecision, LoopCandidate, LoopEdge, MapDelta, PoseEstimate, PoseGraphResult,
    SplatArrays, Timing, apply_map_delta,
)
from slam.types import Intrinsics

# One application id per layout: the viewer keeps the blueprint (and the user's edits of it) per
# application id, so a session's layout and a run's never replace each other (docs: "Blueprints").
SESSION_APPLICATION_ID = "gslog_session"
RUN_APPLICATION_ID = "gslog_run"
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
    """Where a recording goes: an .rrd file, a spawned native viewer, a served web viewer, a viewer
    that is already open (``connect``: its gRPC URL), or standard output (an .rrd stream, alone)."""

    save: str | os.PathLike | None = None
    spawn: bool = False
    serve: bool = False
    grpc_port: int = 9876
    web_port: int = 9090
    bind: str = "127.0.0.1"  # --serve: the address the gRPC server and the web viewer listen on
    connect: str | None = None
    stdout: bool = False


def connect_url(text: str) -> str:
    """A viewer's gRPC URL from what ``--connect`` was given: a URL, or a port on this machine (as
    ``rerun --connect`` takes it)."""
    if text.isdigit() and 0 < int(text) < 65536:
        return f"rerun+http://127.0.0.1:{int(text)}/proxy"
    if not text.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        raise InputError(text, "not a Rerun gRPC URL (rerun+http://HOST:PORT/proxy, rerun+https://..., rerun://...) "
                               "or port")
    return text


def check_reachable(url: str) -> None:
    """Fail now, in one line, when nothing listens at ``url`` (rerun-sdk would only say so when flushing,
    after the whole file was logged into memory)."""
    import socket
    from urllib.parse import urlsplit

    parts = urlsplit(url)
    try:
        port = parts.port or (80 if parts.scheme == "rerun+http" else 443)
    except ValueError:
        raise InputError(url, "bad port") from None
    if not parts.hostname:
        raise InputError(url, "no host")
    try:
        socket.create_connection((parts.hostname, port), timeout=5).close()
    except OSError as e:
        raise InputError(url, f"no Rerun viewer answers ({e.strerror or e}); start one (`rerun`) or give its URL") \
            from None


def check_layout(path: str | os.PathLike) -> Path:
    """``path`` if it is a blueprint file (.rbl: the viewer's "Save blueprint…", or
    ``rerun.blueprint.Blueprint.save``) holding a layout and no recording."""
    import rerun.chunk as rc

    p = Path(path)
    if not p.is_file():
        raise InputError(p, "no such file")
    try:
        reader = rc.RrdReader(p)
        blueprints, recordings = reader.blueprints(), reader.recordings()
    except (RuntimeError, ValueError) as e:
        raise InputError(p, f"not a Rerun blueprint file ({str(e).splitlines()[0]})") from None
    if recordings or not blueprints:
        raise InputError(p, "holds no layout alone (a recording?): give an .rbl, as the viewer's Save blueprint… writes")
    return p


def _check_stdout() -> None:
    """rerun-sdk falls back to buffering in memory when standard output is a terminal; say so instead."""
    if os.isatty(1):
        raise InputError("--stdout", "standard output is a terminal; pipe it into a viewer, e.g. "
                                     "`gslog view FILE --stdout | rerun -`")


@contextmanager
def saving(output: Output) -> Iterator[Output]:
    """``output`` with its .rrd written under a partial name beside it, renamed when the block succeeds."""
    if output.save is None:
        yield output
        return
    with atomic_output(output.save) as partial:
        yield dataclasses.replace(output, save=partial)


def open_recording(output: Output, blueprint: rrb.Blueprint, name: str, application_id: str,
                   layout: Path | None = None) -> tuple[rr.RecordingStream, str | None]:
    """A recording stream writing to every sink ``output`` asks for; returns it and the served URL, if any.

    ``blueprint`` goes as the application's default blueprint (Rerun's ``default_blueprint``, not
    ``send_blueprint``'s active one): a viewer shows it unless the user has edited the layout of
    ``application_id``, in which case their layout stays and "Reset to default blueprint" brings it back.
    ``layout`` (an .rbl, :func:`check_layout`) replaces it: the user's own saved layout, made active.
    """
    others = output.save is not None or output.spawn or output.serve or output.connect is not None
    if not others and not output.stdout:
        raise ValueError("no output: give save, spawn, serve, connect or stdout")
    if output.stdout and others:
        raise ValueError("stdout is the only sink when given")
    rec = rr.RecordingStream(application_id)
    rec.set_log_time_enabled(False)
    default = blueprint if layout is None else None
    if output.stdout:
        _check_stdout()
        rec.stdout(default_blueprint=default)
        _send_layout(rec, name, layout)
        return rec, None
    sinks, url = [], None
    if output.save is not None:
        check_output_path(output.save)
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
    if output.connect is not None:
        check_reachable(output.connect)
        sinks.append(rr.GrpcSink(output.connect))
    if output.serve:
        server = rr.GrpcServerSink(bind_ip=output.bind, port=output.grpc_port + 1 if output.spawn else output.grpc_port)
        sinks.append(server)
        url = server.uri
    try:
        rec.set_sinks(*sinks, default_blueprint=default)
    except (RuntimeError, ValueError) as e:  # e.g. the .rrd cannot be created, a port is taken, the same viewer twice
        where = f"{output.bind}:{output.grpc_port}" if output.serve else output.connect or f"port {output.grpc_port}"
        raise InputError(output.save or where, str(e).splitlines()[0]) from None
    _send_layout(rec, name, layout)
    if output.serve:
        serve_web_viewer(output, local_url(url))
    return rec, url


def _send_layout(rec: rr.RecordingStream, name: str, layout: Path | None) -> None:
    rec.send_recording_name(name)
    if layout is not None:  # rerun's loader re-tags the file's blueprint with the recording's application id
        rec.log_file_from_path(layout)


_WEB_VIEWERS: list = []  # the served web viewer processes, stopped by serve_until_interrupted


def local_host(bind: str) -> str:
    """The address this machine reaches a server bound to ``bind`` on (every interface: the loopback)."""
    return {"0.0.0.0": "127.0.0.1", "::": "::1"}.get(bind, bind)


def local_url(url: str) -> str:
    """A server URL as this machine reaches it."""
    return url.replace("://0.0.0.0:", "://127.0.0.1:").replace("://[::]:", "://[::1]:")


def rerun_executable() -> str:
    """The ``rerun`` executable that ships with the installed rerun-sdk (the viewer and its tools)."""
    try:
        import rerun_cli

        return str(Path(rerun_cli.__file__).parent / "rerun")
    except ImportError:
        return str(Path(sys.executable).parent / "rerun")


def serve_web_viewer(output: Output, grpc_url: str) -> None:
    """Host the web viewer on ``output.bind``:``output.web_port``, pointed at ``grpc_url``.

    rerun-sdk's ``serve_web_viewer`` always listens on every interface; the ``rerun`` executable
    that ships with it takes ``--bind``, so it serves the page (and dies with this process).
    """
    import socket
    import subprocess
    import tempfile

    from slam.parent_watch import set_pdeathsig

    exe = rerun_executable()
    host = local_host(output.bind)
    try:  # a port held by another program would answer the readiness check below
        with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as probe:
            probe.bind((output.bind, output.web_port))
    except OSError as e:
        raise InputError(f"{output.bind}:{output.web_port}", f"cannot serve the web viewer ({e.strerror})") from None
    log = tempfile.TemporaryFile()
    try:
        proc = subprocess.Popen([exe, "--serve-web", "--bind", output.bind, "--web-viewer-port", str(output.web_port),
                                 grpc_url], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=log,
                                preexec_fn=set_pdeathsig)
    except OSError as e:
        raise InputError(exe, f"cannot start the web viewer ({e.strerror})") from None
    deadline = time.monotonic() + 30
    while True:
        try:
            socket.create_connection((host, output.web_port), timeout=0.5).close()
            _WEB_VIEWERS.append(proc)
            return
        except OSError:
            pass
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            log.seek(0)
            why = [ln for ln in log.read().decode(errors="replace").splitlines() if "rror" in ln][-1:] or ["no answer"]
            raise InputError(f"{output.bind}:{output.web_port}", f"the web viewer did not start ({why[0].strip()})")
        time.sleep(0.1)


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


def map_eye(points: np.ndarray, poses: np.ndarray) -> rrb.EyeControls3D | None:
    """A 3D-view eye that sees the whole map: above it (the cameras' mean up) and behind the first
    camera, looking at the map's centre. Rerun's own default eye, fitted to the scene's bounding
    box, can end up inside a room-sized map, where nothing of it is drawn."""
    if len(points) == 0 or len(poses) == 0:
        return None
    lo, hi = np.percentile(points, 2, axis=0), np.percentile(points, 98, axis=0)
    centre, size = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    up = -np.asarray(poses)[:, :3, 1].mean(axis=0)
    forward = np.asarray(poses)[0, :3, 2]
    if not (np.linalg.norm(up) > 1e-6 and size > 0):
        return None
    up /= np.linalg.norm(up)
    back = forward - (forward @ up) * up
    back = -back / np.linalg.norm(back) if np.linalg.norm(back) > 1e-6 else np.zeros(3)
    return rrb.EyeControls3D(position=centre + 0.8 * size * (up + back), look_target=centre, eye_up=up)


def run_blueprint(eye: rrb.EyeControls3D | None = None) -> rrb.Blueprint:
    """``eye``: where the 3D view looks from (:func:`map_eye`); None: Rerun's default."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                # the input depth as a point cloud would hide the map; it stays one click away
                rrb.Spatial3DView(origin=WORLD, name="3D: map, trajectories, loops", eye_controls=eye,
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


def map_entity(active: bool) -> str:
    """The entity of the active or the inactive map (one GaussianSplats3D each)."""
    return f"{MAP}/{'active' if active else 'inactive'}"


def touched_states(old: SplatArrays, new: SplatArrays, delta: MapDelta) -> set[bool]:
    """The states (True: active, False: inactive) whose splats ``delta`` changed, before or after it."""
    before = np.concatenate([delta.removed_ids, delta.updated.ids, delta.activated_ids, delta.deactivated_ids])
    after = np.concatenate([delta.added.ids, delta.updated.ids, delta.activated_ids, delta.deactivated_ids])
    return {bool(a) for splats, ids in ((old, before), (new, after)) for a in np.unique(splats.active[np.isin(splats.ids, ids)])}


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
        self._dirty: set[bool] = set()  # map states (active: True) changed since the last sync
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
        self._dirty |= touched_states(old, self.map, e)
        self._at(e.stamp_ns, e.frame_index)
        self._scalar("mapping/iterations", e.iterations)
        self._scalar("mapping/loss", e.loss)
        if not e.synced:
            return
        for active in sorted(self._dirty, reverse=True):  # the whole state: latest-at shows the last sync's map
            rows = self.map.active if active else ~self.map.active
            self.rec.log(map_entity(active), splats_archetype(self.map.take(rows), inactive=not active))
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

    host = local_host(output.bind)
    host = f"[{host}]" if ":" in host else host
    return f"http://{host}:{output.web_port}/?url={quote(local_url(grpc_url), safe='')}"


def serve_until_interrupted(url: str, on_serve: Callable[[str], None] | None) -> None:
    """Keep the process (and with it the served recording) alive until Ctrl-C."""
    if on_serve is not None:
        on_serve(url)
    try:
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        while _WEB_VIEWERS:
            _WEB_VIEWERS.pop().terminate()


def _file_kind(path: Path) -> str:
    from gslog.file_kind import mcap_kind

    kind = mcap_kind(path)
    if kind is None:
        raise InputError(path, "MCAP file without gslog session or run metadata: gslog view shows gslog sessions "
                               "and runs")
    return kind


def _view_run(path: Path, output: Output, session, render_keyframes: bool, progress: bool, layout: Path | None):
    from tqdm import tqdm

    from gslog.run_format import RUN_METADATA
    from gslog.run_reader import EVENT_TOPICS, find_session, open_run
    from gslog.session import open_session

    with open_run(path) as run:
        session_path, note = find_session(path, run.metadata[RUN_METADATA], session)
        if note is not None:
            note += " for images and renders"
        gt = run.ground_truth()
        total = sum(run.topic_counts.get(t, 0) for t in EVENT_TOPICS)
        events = tqdm((e for _, _, e in run.iter_events()), total=total, disable=not progress, desc="view",
                      unit="event")
        final_map = run.map_at()
        eye = map_eye(final_map.means, run.trajectory(corrected=False).poses)
        rec, grpc_url = open_recording(output, run_blueprint(eye), path.name, RUN_APPLICATION_ID, layout)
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
         on_serve: Callable[[str], None] | None = None, layout=None) -> dict:
    """Log a session or run MCAP to the sinks of ``output``; returns counts of what was logged.

    ``session`` overrides the session a run names (runs only). With ``output.serve`` this returns
    after Ctrl-C, having called ``on_serve(web viewer URL)`` once everything was logged. ``layout``:
    an .rbl to show the recording with instead of gslog's layout.
    """
    from gslog.session import open_session

    path = Path(path)
    check_outputs([output.save], [path, session, layout])
    layout = None if layout is None else check_layout(layout)
    with saving(output) as out:
        if _file_kind(path) == "run":
            rec, grpc_url, summary = _view_run(path, out, session, render_keyframes, progress, layout)
            check_outputs([output.save], [summary["session"]])  # the session the run names
        else:
            if session is not None:
                raise InputError(session, "--session applies to run files; this is a session")
            with open_session(path) as s:
                rec, grpc_url = open_recording(out, session_blueprint(), path.name, SESSION_APPLICATION_ID, layout)
                summary = log_session(rec, s, progress=progress)
        try:
            rec.flush()
        except RuntimeError as e:  # the spawned viewer never came up (e.g. no display), or the connected one went
            where = output.connect or f"rerun viewer on port {output.grpc_port}"
            raise InputError(where, f"not reachable ({str(e).splitlines()[0]}); use --save or --serve") from None
        if output.serve:
            serve_until_interrupted(web_viewer_url(output, grpc_url), on_serve)
        rec.disconnect()  # finishes the .rrd (footer) and stops a served recording
    return {"path": str(path), **summary}
