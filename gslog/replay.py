"""`gslog run`: replay a session through the SLAM and record everything it did into a run .mcap.

The session is read in time order; each frame is undistorted (when its calibration has distortion,
e.g. TUM fr1/fr2: colour bilinear, depth nearest-neighbour so no depth is invented), resized by
``input.scale`` with the intrinsics scaled to match, and handed to ``slam.pipeline.SlamPipeline``.
The config is the preset of the session's source format, then ``--config`` YAML, then ``--set``
overrides; the fully resolved config, the input session's hash, versions, platform and seed go
into the run's metadata. Deterministic mode (default) gives the same messages on every topic but
/slam/timing for the same session and config; ``mode=realtime`` paces frames by their stamps.

At the end: a summary (frames, keyframes, splats, fps, ATE RMSE against the session's ground truth
with SE(3) Umeyama alignment and evo's association) as a table or JSON. Ctrl-C keeps a finished
run file of the frames so far.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np
import yaml

from gslog.jsonout import dumps
from slam.repro import describe as describe_profile
from gslog import __version__, metrics
from gslog import run_format as R
from gslog.errors import InputError
from gslog.hashing import file_sha256
from gslog.mcap_io import sigint_held
from gslog.outputs import check_outputs
from gslog.recorder import RunRecorder
from gslog.session import SESSION_METADATA, SessionFrame, open_session
from gslog.trajectory import Trajectory
from slam.config import PRESETS, Config, PresetError, dotted, load_config
from slam.events import (
    DroppedFrame, KeyframeDecision, MapDelta, PoseEstimate, PoseGraphResult, SplatArrays, Timing, corrected_trajectory,
)
from slam.types import Frame, Intrinsics

UNDISTORT_MODELS = ("plumb_bob", "rational_polynomial", "brown_conrady")
TRAJECTORY_EVENTS = (PoseEstimate, KeyframeDecision, PoseGraphResult)


# --- config ---------------------------------------------------------------------------------
def resolve_config(source_format: str | None, config_path: str | os.PathLike | None = None,
                   overrides: Iterable[str] = (), preset: str | None = None) -> Config:
    """Preset → YAML → ``key=value``.

    The preset is ``preset`` when given (``gslog run --preset``), else the source format's own
    ("tum"), else its family's ("scannet-sens" → "scannet", "realsense-bag" → "realsense"), else
    the default; each is a file in slam/presets/.
    """
    if preset is None:
        family = (source_format or "").split("-")[0]
        preset = source_format if source_format in PRESETS else family if family in PRESETS else None
    elif preset not in PRESETS:
        raise InputError("--preset", f"no preset {preset!r} (known: {', '.join(PRESETS)})")
    try:
        if config_path is not None:
            path = Path(config_path)
            if not path.is_file():
                raise InputError(path, "no such config file")
            try:
                cfg = load_config(preset, path)
            except PresetError:
                raise
            except yaml.YAMLError as e:
                raise InputError(path, f"not a YAML file ({type(e).__name__})") from None
            except ValueError as e:
                raise InputError(path, str(e)) from None
        else:
            cfg = load_config(preset)
    except PresetError as e:
        raise InputError(e.path, e.problem) from None
    try:
        cfg.override(overrides)
        cfg.check_device()
    except ValueError as e:
        raise InputError("--set", str(e)) from None
    return cfg


def session_config(session_path: str | os.PathLike | None, config_path=None, overrides: Iterable[str] = (),
                   preset: str | None = None) -> Config:
    """The config `gslog run` would use on ``session_path`` (None: a session without a source format)."""
    if session_path is None:
        return resolve_config(None, config_path, overrides, preset)
    with open_session(Path(session_path)) as session:
        return _prepared_config(session, session_path, config_path, overrides, preset)[0]


def _prepared_config(session, session_path, config_path, overrides: Iterable[str], preset: str | None):
    """(config, FramePreparer) of a run of the open ``session``: the config resolved for its source format
    and filled in for the camera the SLAM sees (`gslog run` and `gslog config show` alike)."""
    if "format_version" not in session.metadata:
        raise InputError(session_path, f"not a gslog session (no {SESSION_METADATA} metadata)")
    cfg = resolve_config(session.metadata.get("source_format"), config_path, overrides, preset)
    prep = FramePreparer(session.calibration, cfg.input.scale, cfg.input.undistort, str(session_path))
    return cfg.for_camera(prep.intrinsics), prep


def flatten_config(values: dict) -> dict[str, str]:
    """Dotted keys → JSON values: the ``gslog.config`` metadata record."""
    return {k: json.dumps(v) for k, v in dotted(values).items()}


# --- frames ---------------------------------------------------------------------------------
class FramePreparer:
    """Session frames → slam.types.Frame: undistorted, then scaled; ``intrinsics`` is what the SLAM sees."""

    def __init__(self, calibration, scale: float = 1.0, undistort: bool = True, where: str = "session"):
        k = calibration.intrinsics
        self._maps = None
        dist = np.asarray(calibration.distortion, dtype=np.float64)
        if undistort and dist.size and np.any(dist != 0):
            if calibration.distortion_model not in UNDISTORT_MODELS:
                raise InputError(where, f"cannot undistort the {calibration.distortion_model!r} camera model "
                                        f"(known: {', '.join(UNDISTORT_MODELS)}); set input.undistort=false")
            K = k.matrix()
            # the undistorted image keeps the same pinhole intrinsics
            self._maps = cv2.initUndistortRectifyMap(K, dist, None, K, (k.width, k.height), cv2.CV_32FC1)
        self.scale = scale
        self.intrinsics: Intrinsics = k.scaled(scale) if scale != 1.0 else k

    def __call__(self, f: SessionFrame) -> Frame:
        color, depth = f.color, f.depth
        if self._maps is not None:
            mx, my = self._maps
            color = cv2.remap(color, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            depth = cv2.remap(depth, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        full = full_depth = None
        if self.scale != 1.0:  # loop features are computed and lifted to 3D at the session's own resolution
            full, full_depth = np.ascontiguousarray(color), np.ascontiguousarray(depth, dtype=np.float32)
            size = (self.intrinsics.width, self.intrinsics.height)
            color = cv2.resize(color, size, interpolation=cv2.INTER_AREA if self.scale < 1 else cv2.INTER_LINEAR)
            depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST_EXACT)
        return Frame(f.index, f.stamp_ns, np.ascontiguousarray(color), np.ascontiguousarray(depth, dtype=np.float32),
                     self.intrinsics, full, full_depth)


# --- provenance -----------------------------------------------------------------------------
def session_content_hash(path: Path) -> str:
    """sha256 of a session's messages (topic, log time, payload) in log-time order.

    Unlike the file hash it does not depend on chunk boundaries, which depend on timing: two
    recordings of the same frames have the same content hash.
    """
    from gslog.mcap_io import McapReader

    h = hashlib.sha256()
    with McapReader(path) as r:
        for m in r.raw_messages():
            h.update(m.topic.encode() + b"\0" + m.log_time_ns.to_bytes(8, "little", signed=True)
                     + len(m.data).to_bytes(8, "little") + m.data)
    return "sha256:" + h.hexdigest()


def run_metadata(session_path: Path, session_meta: dict[str, str], cfg: Config, frames: int | None,
                 run_path: Path | None = None) -> dict[str, str]:
    """The ``gslog.run`` record: what the run was made from and with, and where that session is
    (relative to the run's folder and absolute, so view and diff find it after the run moved)."""
    import torch

    absolute = Path(os.path.abspath(session_path))
    relative = os.path.relpath(absolute, os.path.abspath(run_path.parent)) if run_path is not None else ""
    return {
        "format_version": R.FORMAT_VERSION,
        "session": session_path.name,
        "session_path": Path(relative).as_posix() if relative else "",
        "session_abspath": str(absolute),
        "session_hash": file_sha256(session_path),
        "session_content_hash": session_content_hash(session_path),
        "session_input_hash": session_meta.get("input_hash", ""),
        "source_format": session_meta.get("source_format", ""),
        "sequence": session_meta.get("sequence", ""),
        "frame_limit": "" if frames is None else str(frames),
        "gslog_version": __version__,
        "torch_version": torch.__version__,
        "numpy_version": np.__version__,
        "python_version": platform.python_version(),
        "platform": platform.platform(),
        "seed": str(cfg.seed),
        "mode": cfg.mode,
        "device": cfg.torch_device(),
        "render_backend": _render_backend(cfg),
        **describe_profile(cfg.threads, kernel=_render_backend(cfg) == "cpu"),
    }


def _warn_if_unpinned(in_effect: str) -> None:
    """A library run in a process where the portable profile does not hold still runs, recorded as such
    (``profile_in_effect``), but its user hears why its bits are this CPU's."""
    if in_effect != "yes":
        warnings.warn(f"gslog: the portable reproducibility profile is not in effect ({in_effect}), so this run's "
                      "results are this CPU's; import gslog before numpy and torch, or use the gslog command",
                      RuntimeWarning, stacklevel=3)


def _render_backend(cfg: Config) -> str:
    """The renderer "auto" stands for here: the compiled CPU kernel when it is built, else the reference."""
    if cfg.render_backend != "auto":
        return cfg.render_backend
    from slam.render import cpu

    return "cpu" if cfg.torch_device() == "cpu" and cpu.available() else "reference"


# --- the run --------------------------------------------------------------------------------
@dataclass
class RunResult:
    """What ``gslog run`` reports; ``final_map`` is the back-end's final map (None if interrupted)."""

    path: str
    frames: int = 0
    keyframes: int = 0
    splats: int = 0
    active_splats: int = 0
    dropped_frames: int = 0
    wall_s: float = 0.0
    stage_s: dict[str, float] = field(default_factory=lambda: {"tracking": 0.0, "mapping": 0.0, "recording": 0.0})
    ate: metrics.AteResult | None = None
    ate_unavailable: str | None = None
    interrupted: bool = False
    error: str | None = None  # why the run stopped early, other than Ctrl-C
    final_map: SplatArrays | None = None
    backend_peak_rss_mb: float | None = None
    backend_cpu_s: float | None = None  # CPU seconds of the back-end's process, when it ran in one and finished

    @property
    def fps(self) -> float:
        return self.frames / self.wall_s if self.wall_s > 0 else math.nan

    def summary_metadata(self) -> dict[str, str]:
        """The ``gslog.run_summary`` record: outcomes only, no wall-clock values (runs stay comparable)."""
        d = {"frames": self.frames, "keyframes": self.keyframes, "splats": self.splats,
             "active_splats": self.active_splats, "dropped_frames": self.dropped_frames,
             "interrupted": str(self.interrupted).lower()}
        if self.error is not None:
            d["error"] = self.error
        if self.ate is not None:
            d["ate_rmse_m"] = repr(self.ate.rmse)
        # what the /tf_static map->world transform is
        d["map_to_world"] = ("the ATE's SE(3) Umeyama alignment of the corrected trajectory to the ground truth"
                             if self.ate is not None else f"identity ({self.ate_unavailable or 'no ATE'})")
        return {k: str(v) for k, v in d.items()}

    def resources_metadata(self) -> dict[str, str]:
        """The ``gslog.run_resources`` record: wall time, frames/s and peak resident memory (MB) of the
        gslog process and, when the back-end is a process, of the back-end (for ``gslog eval``)."""
        import resource

        d = {"wall_s": self.wall_s, "fps": self.fps,
             "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}  # Linux: KiB
        if self.backend_peak_rss_mb is not None:
            d["peak_rss_mb_backend"] = self.backend_peak_rss_mb
        return {k: repr(v) for k, v in d.items()}

    def to_dict(self) -> dict:
        return {
            "path": self.path, "frames": self.frames, "keyframes": self.keyframes, "splats": self.splats,
            "active_splats": self.active_splats, "dropped_frames": self.dropped_frames,
            "wall_s": self.wall_s, "fps": self.fps, "stage_s": dict(self.stage_s),
            "ate": self.ate.to_dict() if self.ate is not None else {"unavailable": self.ate_unavailable},
            "interrupted": self.interrupted, "error": self.error,
        }

    def _tally(self, events: list) -> None:
        for e in events:
            if isinstance(e, KeyframeDecision) and e.is_keyframe:
                self.keyframes += 1
            elif isinstance(e, MapDelta):
                self.splats, self.active_splats = e.n_splats, e.n_active
            elif isinstance(e, Timing) and e.stage in self.stage_s:
                self.stage_s[e.stage] += e.wall_ms / 1e3
            elif isinstance(e, DroppedFrame):
                self.dropped_frames += 1


def run(session_path: str | os.PathLike, output: str | os.PathLike, *, config_path=None,
        overrides: Iterable[str] = (), frames: int | None = None, progress: bool = True,
        preset: str | None = None) -> RunResult:
    """Replay ``session_path`` through the SLAM into the run file ``output`` (see the module docstring).

    ``frames``: stop after this many session frames; ``preset``: instead of the session's source format's.
    """
    from tqdm import tqdm

    from slam.pipeline import SlamPipeline

    session_path, out = Path(session_path), Path(output)
    check_outputs([out], [session_path, config_path])
    with open_session(session_path) as session:
        cfg, prep = _prepared_config(session, session_path, config_path, overrides, preset)
        meta = {R.RUN_METADATA: run_metadata(session_path, session.metadata, cfg, frames, Path(out)),
                R.CONFIG_METADATA: flatten_config(cfg.to_dict())}
        _warn_if_unpinned(meta[R.RUN_METADATA]["profile_in_effect"])
        total = session.frame_count if frames is None else min(frames, session.frame_count)
        result = RunResult(str(out))
        estimates: list = []  # what the final trajectory is made of
        gt: list[tuple[int, np.ndarray]] = []
        t0 = time.perf_counter()
        with RunRecorder(out, meta) as rec, \
                tqdm(total=total, unit="frame", desc=f"run {out.name}", disable=not progress, file=sys.stderr) as bar:
            try:
                with SlamPipeline(cfg, prep.intrinsics) as slam:
                    backend_memory = BackendPeakMemory(slam.backend_pid)
                    for sf in session.frames():
                        if sf.index >= total:
                            break
                        if sf.gt_pose is not None:
                            rec.ground_truth(sf.stamp_ns, sf.gt_pose)
                            gt.append((sf.stamp_ns, sf.gt_pose))
                        events = slam.process(prep(sf))
                        with sigint_held():  # a Ctrl-C lands between frames: file, tally and trajectory agree
                            rec.record_frame(sf.index, sf.stamp_ns, events)
                            result._tally(events)
                            estimates += [e for e in events if isinstance(e, TRAJECTORY_EVENTS)]
                        backend_memory.update()
                        result.backend_peak_rss_mb = backend_memory.peak_mb
                        bar.update(1)
                        bar.set_postfix(keyframes=result.keyframes, splats=result.splats, refresh=False)
                    events = slam.finish()
                    with sigint_held():
                        rec.record(events)
                        result._tally(events)
                        estimates += [e for e in events if isinstance(e, TRAJECTORY_EVENTS)]
                    result.final_map, result.backend_cpu_s = slam.backend_map, slam.backend_cpu_s
            except KeyboardInterrupt:
                result.interrupted = True
                raise
            except Exception as e:
                lines = [ln.strip() for ln in f"{type(e).__name__}: {e}".splitlines() if ln.strip()]
                result.error = lines[0] if len(lines) == 1 else f"{lines[0]} {lines[-1]}"  # with a traceback's cause
                raise
            finally:
                result.wall_s = time.perf_counter() - t0
                result.frames = rec.poses
                result.stage_s["recording"] = rec.seconds
                _, stamps, poses = corrected_trajectory(estimates)
                result.ate, result.ate_unavailable = _ate(stamps, poses, gt)
                rec.final_estimate(stamps, poses, np.eye(4) if result.ate is None else result.ate.alignment.matrix())
                rec.add_metadata(R.SUMMARY_METADATA, result.summary_metadata())
                rec.add_metadata(R.RESOURCES_METADATA, result.resources_metadata())
    result.wall_s += rec.finish_seconds  # the file's rewrite: the summary inside it was written before
    result.stage_s["recording"] += rec.finish_seconds
    return result


class BackendPeakMemory:
    """The peak resident memory (VmHWM, MB) of the back-end process, read from /proc while it lives:
    call :meth:`update` after each frame; ``peak_mb`` is None where there is none (back-end in this
    process) or /proc cannot tell."""

    def __init__(self, pid: int | None) -> None:
        self._status = Path(f"/proc/{pid}/status") if pid is not None else None
        self.peak_mb: float | None = None

    def update(self) -> None:
        if self._status is None:
            return
        try:
            status = self._status.read_text()
        except OSError:
            return
        for line in status.splitlines():
            if line.startswith("VmHWM:"):
                self.peak_mb = max(self.peak_mb or 0.0, int(line.split()[1]) / 1024.0)


def _ate(stamps: np.ndarray, poses: np.ndarray, gt: list) -> tuple[metrics.AteResult | None, str | None]:
    """ATE of the final estimate (pose-graph corrections applied) against the ground truth."""
    if not gt:
        return None, "the session has no ground truth"
    if not len(stamps):
        return None, "no frames were tracked"
    est = Trajectory(stamps, poses)
    ref = Trajectory(np.array([t for t, _ in gt], dtype=np.int64), np.array([T for _, T in gt]))
    try:
        return metrics.ate(est, ref, align="se3", assoc="evo"), None
    except ValueError as e:
        return None, str(e)


# --- reporting ------------------------------------------------------------------------------
def format_summary(r: RunResult) -> str:
    """The end-of-run table."""
    if r.ate is not None:
        ate = f"{r.ate.rmse:.6f} m  ({len(r.ate.association)} poses, SE(3) Umeyama, evo association)"
    else:
        ate = f"n/a ({r.ate_unavailable})"
    # each stage's busy time and its share of the wall clock: tracking and recording run in this process,
    # mapping in the back-end's at the same time, so the shares add up to more than 100 % when both work
    split = ", ".join(f"{k} {v:.1f} s ({100 * v / r.wall_s:.0f}%)" if r.wall_s > 0 else f"{k} {v:.1f} s"
                      for k, v in r.stage_s.items())
    rows = [
        ("run", r.path + ("  (interrupted)" if r.interrupted else "")),
        ("frames", f"{r.frames}" + (f" ({r.dropped_frames} dropped)" if r.dropped_frames else "")),
        ("keyframes", str(r.keyframes)),
        ("splats", f"{r.splats} ({r.active_splats} active)"),
        ("fps", f"{r.fps:.2f}  ({r.wall_s:.1f} s)"),
        ("time split", split + " of the wall clock"),
        ("ATE RMSE", ate),
    ]
    return "\n".join(f"{k:<11} {v}" for k, v in rows)


def to_json(r: RunResult) -> str:
    return dumps(r.to_dict())
