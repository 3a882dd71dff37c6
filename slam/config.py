"""The SLAM configuration: one typed object with the paper's defaults and per-dataset presets.

Resolution order: defaults → preset of the session's source format (a commented YAML file in
slam/presets/, read like a ``--config`` file) → YAML file → dotted
``key=value`` overrides. ``Config.to_dict()`` is the fully resolved form that a run records.
"""
from __future__ import annotations

import dataclasses
import math
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import yaml


@dataclass
class InputConfig:
    """How the replayer prepares frames before the SLAM sees them."""

    scale: float = 1.0  # resolution scale; intrinsics are scaled to match
    undistort: bool = True  # undistort inputs whose calibration has distortion (TUM fr1/fr2)


@dataclass
class TrackingConfig:
    """Frame-to-map tracking (paper Sec. Tracking; lrs from the authors' code)."""

    max_iterations: int = 120  # n_iter: most steps in all
    coarse_levels: int = 1  # coarse-to-fine: this many halved resolutions first (0: full resolution only)
    coarse_iterations: int = 30  # most steps at each coarse level (sample at 320x240: 30 -> ATE 2.97 mm, 25 -> 3.63)
    fine_iterations: int = 12  # most steps at full resolution after coarse levels (sample at 320x240, side by side:
    # 8 -> 3.31 mm, 10 -> 3.13, 12 -> 2.87, 16 -> 2.61; front-end CPU s 43-46, 47, 48-54, 57; back-end ~40 each)
    coarse_sparse: bool = True  # coarse steps render half the pixels (alternate halves of a checkerboard of 8x2
    # blocks: half the raster work); an image without a coarser level (160x120) takes them at its own resolution
    converge_threshold: float = 1e-4  # a level stops when ||mean tau of its last converge_window steps|| < this
    # (2e-4 with the exposure also in the test: 320x240 37.9 steps as 1e-4, 160x120 40.4 -> 27.2 but ATE 2.68 -> 3.97
    # mm; 2e-4 on the pose alone: 320x240 37.9 -> 34.3, 2.99 mm, but a darker frame keeps gain -0.07 of -0.22)
    converge_window: int = 5  # steps averaged by that test
    coarse_converge_threshold: float = 3e-4  # the same test's bound in the coarse stages, whose pose the fine steps
    # refine anyway (sample, ATE mm over seeds 0-3 at 160x120 / seeds 0-1 at 320x240, steps a frame: 1e-4 2.61 / 2.22,
    # 40.2 / 41.9; 3e-4 2.47 / 2.31, 28.5 / 32.7; 4e-4 2.90 / 2.35, 23.9 / 28.4)
    fine_lr_scale: float = 2.0  # the full-resolution stage after a coarser level takes the lrs times this: at 1 the frames
    # at 320x240 ended their fine steps short of converging (noise-free tour: frame-to-frame error 2.4 mm, growing with
    # the camera's speed). benchmarks/accuracy.py 320x240 noise-free ATE cm, loops on / off: loop 0.13 / 0.12 -> 0.10 / 0.12,
    # tour1.25 0.56 / 0.70 -> 0.34 / 0.43; Kinect tour1.25 1.74 / 2.11 -> 1.92 / 2.37 (docs/accuracy.md); sample
    # 320x240 ATE 1.46 -> 1.04 mm, steps a frame the same. 3 gave loop 0.14, tour1.25 0.56 (loops on); annealing 2 -> 0.25 over
    # the fine steps, or fresh Adam moments there, was worse than 1. A frame with no coarser level (160x120) keeps
    # its rates: there 2 was mixed (Kinect loop 0.65 -> 0.58 cm, Kinect tour1.25 2.04 -> 2.16, noise-free 0.95 -> 1.01)
    lr_decay: float = 1.0  # a step whose loss is not below its level's lowest so far scales the lrs by this
    # (1: off; sample at 320x240: 0.9 with converge_lr_scale 0.3 gave 27.6 steps but ATE 4.74 mm, 0.8/0.1 7.64 mm)
    converge_lr_scale: float = 0.0  # a level stops once that decay has brought its lrs below this share
    coarse_alpha_min: float = 0.05  # coarse levels skip splat-pixel pairs below this alpha (compiled kernel; 1/255 off)
    cull: bool = True  # steps render only the splats whose support meets the image grown by cull_margin
    cull_margin: float = 16.0  # pixels at full resolution; culled again when the pose moves enough to need it
    motion_prior: bool = True  # start from the constant-velocity prediction instead of the last pose
    lr_translation: float = 0.001
    lr_rotation: float = 0.0025
    lr_exposure: float = 0.01  # per-frame gain/offset
    weight_decay: float = 0.01  # AdamW
    depth_weight: float = 5.0  # lambda_d, per dataset
    depth_noise_exponent: int = 0  # the depth term weighs a pixel (z_median / z)^this, at most 4 (slam.losses
    # depth_noise_weights): an L1 residual over its noise's scale for a sensor whose noise grows as z^this (Kinect: 2).
    # 2 on benchmarks/accuracy.py's tour1.25, seed 0 (ATE cm, loops on / off): 160x120 Kinect 2.51 / 3.54 -> 2.17 / 3.12,
    # 320x240 Kinect 1.92 / 2.37 -> 1.83 / 2.94, 320x240 noise-free 0.34 / 0.43 -> 0.45 / 0.57: off (docs/accuracy.md;
    # 160x120 Kinect over seeds 0-2: 2.28 / 3.58 -> 1.86 / 3.33, on/off 0.65 -> 0.57)
    opacity_mask: float = 0.5  # M_o = [O > this] of the depth term (and of loop closing's e_t). The paper's
    # single mask, 0.95, drops the partly covered pixels of a map of one splat per ten pixels, whose rendered depth
    # (normalised by opacity) is sound and fixes much of the pose: benchmarks/accuracy.py, loop at 320x240 without
    # loop closure, noise-free ATE 0.27 -> 0.12 cm (docs/accuracy.md)
    color_opacity_mask: float = 0.95  # M_c = [O > this] of the colour term, the paper's: the rendered colour is not
    # normalised, a partly covered pixel renders darker (at 0.5 for both the drifting test walk drifted 10 -> 25 cm)
    exposure: bool = True  # optimise per-frame exposure gain/offset
    optimizer: str = "auto"  # "auto": "newton" where the frame has no coarser level (its shorter side under 240 px,
    # or coarse_levels 0) and the depth term takes no noise weights, else "adam" (optimizer_for; the run records the
    # choice; benchmarks/accuracy.py tour1.25 at 160x120 over seeds 0-2, ATE cm loops on / off: noise-free Adam
    # 0.99 / 1.40, Newton 0.96 / 1.17; Kinect 2.28 / 3.58 and 2.34 / 3.72: docs/accuracy.md).
    # "adam": the paper's AdamW (lr_*, weight_decay, converge_*, fine_*, lr_decay, coarse_sparse);
    # "newton": damped Newton steps on the same loss's exact gradient with its Gauss-Newton curvature (slam/tracking.py),
    # best with coarse_levels=0. Sample, 90 frames, one call after the other (docs/architecture.md): 160x120 3.88 frames/s
    # against 3.29, ATE 2.58 mm against 2.55, 10.4 steps a frame against 28.5; 320x240 1.57 against 1.55, ATE 1.18 against 1.04
    newton_damping: float = 1e-3  # mu of -(H + mu diag H)^-1 g at a level's first step; x8 after a step that raised
    # the loss (undone), /2 after one that lowered it, never below this
    newton_max_step: float = 0.01  # a step moves the pose by at most this (m and rad): a 40x30 test session's poses
    # ran metres away without a bound (a loss over the few pixels left in view is low)
    newton_converge: float = 1e-4  # full resolution ends when a step moves the pose less than this (|tau|, m and rad)
    newton_coarse_converge: float = 2e-4  # the same at the coarse levels

    def optimizer_for(self, coarse_levels: int) -> str:
        """The optimizer of a frame with ``coarse_levels`` coarser levels: ``optimizer`` unless it is "auto"."""
        if self.optimizer != "auto":
            return self.optimizer
        return "newton" if coarse_levels == 0 and not self.depth_noise_exponent else "adam"


@dataclass
class KeyframeConfig:
    """Keyframe selection by covisibility and distance (paper Sec. Tracking)."""

    covisibility: float = 0.9  # c_k: new keyframe when S(current, last keyframe) < c_k
    distance: float = 0.15  # d_k metres: or when the camera centre moved more than this
    visibility: float = 0.5  # a splat is visible when its contribution C_k > this


@dataclass
class SplatInitConfig:
    """New splats from a keyframe (paper Sec. Mapping; sampling and depth range from the authors' code)."""

    sample_fraction: float = 0.1  # share of valid pixels that become splats
    first_sample_fraction: float = 0.1  # the same for the first keyframe
    depth_min: float = 0.1
    depth_max: float = 5.0
    opacity: float = 0.99
    max_depth_jump: float = 0.05  # no splat where a neighbour's depth differs by more (relative): an edge
    scale_factor: float = 0.6  # s_u = s_v = this · nearest-neighbour distance (σ = d overlaps past silhouettes)
    min_scale: float = 1e-3  # floor of that scale (metres)
    max_scale_ratio: float = 10.0  # and its ceiling: this times the keyframe's median angular size (scale / depth).
    # A sample isolated by depth holes gets a large nearest-neighbour distance; capped at 10x the median in metres,
    # a near one became a disk 24 px wide at 160x120, and the next frames tracked it 7.6 cm off (benchmarks/accuracy.py
    # tour1.25 Kinect 160x120 seed 2, loops off: 6.16 -> 1.29 cm; docs/accuracy.md, "Isolated samples")
    smooth_scale: float = 4.0  # a noisy frame's depth is lifted after a 5x5 bilateral filter of its inverse depth
    # whose range sigma is this times the frame's own inverse-depth noise (slam.splat_init.lift_depth; 0: raw depth).
    # With a Kinect's noise and disparity steps, raw normals tilt ~20 deg at 160x120, the map renders surfaces nearer
    # and tracking shortens every step (benchmarks/accuracy.py tour1.25 Kinect: forward steps 2.8 % short; ATE cm loops
    # on / off 160x120 2.25 / 3.67 -> 1.02 / 1.48, 320x240 1.92 / 2.37 -> 0.46 / 1.14; docs/accuracy.md)
    smooth_min_noise: float = 0.001  # metres at the frame's median depth: a frame less noisy (exact or a noise-free
    # sensor's millimetres) is lifted as it is: a fixed 3 cm filter on exact depth took tour1.25 320x240 0.34 -> 0.55 cm


@dataclass
class MappingConfig:
    """Back-end optimisation, pruning and the active/inactive state update."""

    first_iterations: int = 150  # on the first keyframe
    # per keyframe message; 0 (the default): from the frame the SLAM sees (Config.for_camera, iterations_for):
    # SMALL_FRAME_ITERATIONS where it is too small for a coarser tracking level (160x120), else FRAME_ITERATIONS
    iterations: int = 0
    pixel_fraction: float = 0.5  # share of a view's pixels (a seeded random window) each iteration's loss uses
    ssim_weight: float = 0.125  # colour loss (1-w)·L1 + w·(1-SSIM)
    depth_weight: float = 0.5  # w_d
    normal_weight: float = 0.02  # w_n
    n_active: int = 3  # N_a keyframes per iteration for M_A
    n_inactive: int = 2  # N_i keyframes per iteration for M_I
    voxel_size: float = 0.05  # r_h
    lr_means: float = 1.92e-4
    lr_colors: float = 0.0025
    lr_opacities: float = 0.05
    lr_scales: float = 0.0005
    lr_quats: float = 0.001
    inactive_after: int = 12  # keyframes without observation before a splat turns inactive
    prune_contribution: float = 0.5  # splats of a sampled keyframe with contribution below are removed
    prune_max_scale: float = 0.5  # metres
    prune_min_opacity: float = 0.1
    prune_keyframes: int = 1  # historical keyframes sampled for pruning per keyframe message

    def iterations_for(self, width: int, height: int) -> int:
        """The iterations per keyframe for ``width`` × ``height`` frames: ``iterations`` unless it is 0; else more
        where a frame is too small for a coarser tracking level (whatever ``tracking.coarse_levels`` says)."""
        if self.iterations:
            return self.iterations
        return SMALL_FRAME_ITERATIONS if coarse_levels_of(width, height, 1) == 0 else FRAME_ITERATIONS


@dataclass
class LoopConfig:
    """Loop detection, relocalization, pose graph and map correction (paper Sec. Loop, Correction)."""

    enabled: bool = True
    retrieval: bool = True  # appearance retrieval proposes candidates (False: the revisit trigger alone)
    # s_r on the normalised ORB kernel score (1 = the same image; slam.loop.retrieval), not the paper's ASMK
    # 0.025: on benchmarks/accuracy.py's tour1.25 and loop at 160x120 true revisits scored >= 0.128, the
    # candidates below 0.1 (20 of 80, 21 of 87) were all views 1.5 m and > 130 deg apart that relocalization rejected
    similarity_threshold: float = 0.1
    revisit_area: float = 0.5  # a_v: share of the image the inactive map covers ...
    revisit_opacity: float = 0.5  # ... counting pixels whose inactive-map opacity exceeds this
    overlap_depth: float = 0.05  # tau_d metres
    overlap_ratio: float = 0.5  # delta_o
    tracking_error: float = 0.045  # epsilon_t metres, per dataset: depth error of a render at the relocalized pose
    min_inliers: int = 30  # inliers needed for a relocalization (of the guided matches, when guided_rounds > 0)
    # ... and the share of the ratio-test matches lifted to 3D that the final pose keeps: guided matching finds
    # the inliers, this only keeps out a pose that few appearance matches support (true revisits of the
    # benchmark's loop at 160x120: 0.14-0.24; wrong RANSAC poses: 0.03-0.11)
    min_inlier_ratio: float = 0.1
    guided_rounds: int = 2  # search-by-projection rounds after RANSAC (slam.loop.relocalize, step 5; 0: none)
    icp: bool = True  # refine a relocalized pose by point-to-plane ICP of the two depth images (slam.loop.icp):
    # keypoints leave a loop edge 1-3 cm off at 160x120, the surfaces about 1 mm (benchmark's loop, noise-free)
    icp_max_move: float = 0.05  # metres (and degrees / 100 m): a refinement moving the pose further keeps the keypoints' pose
    # ICP's covariance over its own Gauss-Newton estimate per pair of one filter window, when it is combined with the
    # keypoints' pose (slam.loop.icp): ICP alone left the Kinect tour's loop edges at 160x120 up to 2.1 cm off, along
    # the one direction its surfaces leave open
    icp_variance_scale: float = 1.0
    max_sigma_translation: float = 0.0075  # metres: relocalized poses less certain than this are rejected ...
    max_sigma_rotation_deg: float = 1.0  # ... and degrees (1-sigma along the worst direction)
    orb_fast_threshold: int = 20  # ORB corner threshold to start from; halved (to 1) until ...
    orb_min_keypoints: int = 1000  # ... this many corners are found (slam.loop.features.loop_features)
    orb_working_width: int = 640  # loop features are computed on the session's colour resized to this width
    candidate_distance: float = 1.0  # metres between camera centres a candidate may be, plus the pose graph's drift bound
    min_keyframe_gap: int = 5  # candidates must be at least this many keyframes older ...
    min_loop_path: float = 1.0  # ... and this many metres of keyframe path back (nearer is odometry's neighbourhood)
    reactivation_keyframes: int = 5  # T
    pgo_max_iterations: int = 50
    # wrong-loop guard (slam.pose_graph): a loop may disagree with the estimate by as much as odometry
    # drifts over the path between its keyframes, and must agree with the rest of its cycle
    pgo_drift_translation: float = 0.3  # metres, plus ...
    pgo_drift_translation_per_m: float = 0.1  # ... this share of the path
    pgo_drift_rotation_deg: float = 10.0  # degrees, plus ...
    pgo_drift_rotation_deg_per_m: float = 5.0  # ... this many per metre of path
    pgo_consistency_ratio: float = 10.0  # loop chi2 over the mean odometry chi2 of its cycle
    odometry_sigma_rotation_deg: float = 0.03
    odometry_sigma_translation: float = 0.01
    loop_sigma_rotation_deg: float = 0.03
    loop_sigma_translation: float = 0.01


@dataclass
class RealtimeConfig:
    """The free-running mode: frames paced by stamps, dropped when tracking lags."""

    max_lag_s: float = 0.1  # drop a frame when it is this much later than its due time


@dataclass
class PublishConfig:
    """The map the back-end publishes at each sync (slam/publish.py): the front-end tracks exactly it
    and the run records exactly it. Each parameter on a power-of-two grid; a published row is re-sent
    only when a parameter moved by ``deadband`` quanta. ``enabled: false`` publishes the optimiser's
    full-precision map at every change (the behaviour before issue 11, bit for bit)."""

    enabled: bool = True
    # centres on a 2^-means_bits m grid; 0: from the camera, the power of two nearest an eighth of a pixel at 1 m
    # (Config.for_camera: 11 at 320x240, 0.49 mm; 10 at 160x120; 12 at 640x480)
    means_bits: int = 0
    quats_bits: int = 7  # unit-quaternion components on a 2^-7 grid (not renormalised; renderers normalise)
    scales_bits: int = 6  # extents to 6 significant bits: 2^-6 = 1.6 % relative
    colors_bits: int = 7  # RGB on a 2^-7 grid (two of the camera's 8-bit levels)
    opacities_bits: int = 7  # opacities on a 2^-7 grid, inside [2^-7, 1 - 2^-7]
    d_c_bits: int = 4  # the bookkeeping distance d_c on a 2^-4 m grid (the back-end keeps its own)
    deadband: float = 2.0  # a parameter is re-sent when it moved this many quanta (<= 1: any change)
    hold_inactive: bool = True  # an inactive row keeps its published values until it is active again or the run ends


@dataclass
class RecordConfig:
    """What the SLAM emits beyond the required events."""

    map_every_iteration: bool = False  # debug: a map delta after every mapping iteration
    snapshot_every: int = 0  # a full map snapshot (and its PointCloud2) every this many map syncs (0: never)
    final_points: bool = False  # the final map's splat centres as a PointCloud2 at the end (for viewers without gslog_msgs)


@dataclass
class Config:
    """Everything a run needs; ``to_dict()`` is what the run records."""

    seed: int = 0
    threads: int = 2  # torch intra-op threads in each process
    device: str = "auto"  # "auto" (CUDA when available), "cpu", "cuda", "cuda:N"
    render_backend: str = "auto"  # slam.render backend
    mode: str = "deterministic"  # or "realtime"
    backend_process: bool = True  # back-end in a spawned process; False: same process (tests)
    # deterministic mode: frames after keyframe k are tracked against the map synced after keyframe
    # k - sync_lag, so the back-end maps keyframe k while the front-end tracks on (0: wait for k's own map)
    sync_lag: int = 1
    preset: str = "default"
    input: InputConfig = field(default_factory=InputConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    splat_init: SplatInitConfig = field(default_factory=SplatInitConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    publish: PublishConfig = field(default_factory=PublishConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "Config":
        """The inverse of ``to_dict`` (e.g. a config recorded in a run)."""
        return cls().update(values)

    def for_camera(self, intrinsics) -> "Config":
        """Fill in, in place, what follows from the camera the SLAM sees (``intrinsics``, after
        ``input.scale``): ``publish.means_bits`` 0 becomes the grid of :func:`camera_means_bits`,
        ``tracking.optimizer`` "auto" the optimizer of the frame's coarse levels and ``mapping.iterations`` 0 the
        iterations of its size. The run records, and its back-end publishes on, the values filled in."""
        if self.publish.means_bits == 0:
            self.publish.means_bits = camera_means_bits(intrinsics.fx, intrinsics.fy)
        t = self.tracking
        t.optimizer = t.optimizer_for(coarse_levels_of(intrinsics.width, intrinsics.height, t.coarse_levels))
        self.mapping.iterations = self.mapping.iterations_for(intrinsics.width, intrinsics.height)
        return self

    def torch_device(self) -> str:
        """The compute device: "auto" is CUDA when available, else the CPU."""
        if self.device == "auto":
            import torch

            return "cuda" if torch.cuda.is_available() else "cpu"
        return self.device

    def override(self, assignments: Iterable[str]) -> "Config":
        """Apply dotted ``key=value`` strings (values parsed as YAML scalars, types checked)."""
        for a in assignments:
            key, sep, raw = a.partition("=")
            if not sep:
                raise ValueError(f"config override {a!r} is not key=value")
            _set(self, key.strip(), yaml.safe_load(raw))
        self.validate()
        return self

    def update(self, values: dict[str, Any]) -> "Config":
        """Apply a nested mapping (as read from YAML)."""
        for key, value in dotted(values).items():
            _set(self, key, value)
        self.validate()
        return self

    def validate(self) -> None:
        """Every value against :data:`LIMITS` (numbers finite, in range; strings one of their choices)."""
        for key, value in dotted(self.to_dict()).items():
            if isinstance(value, float) and not math.isfinite(value):
                raise ValueError(f"config {key}: must be a finite number, got {value!r}")
            limit = LIMITS.get(key)
            if limit is not None:
                limit.check(key, value)
        for low, high in ORDERED:
            if not self._get(low) < self._get(high):
                raise ValueError(f"config {low} ({self._get(low)!r}) must be below {high} ({self._get(high)!r})")
        if not _DEVICE.fullmatch(self.device):
            raise ValueError(f"config device: {self.device!r} is not auto, cpu, cuda or cuda:N")
        if self.tracking.optimizer == "newton" and self.tracking.depth_noise_exponent:
            # the curvature's residual scale does not model the weights: steps too short, stopping 1.7 mm off
            raise ValueError("config tracking.depth_noise_exponent: the Newton tracker does not take depth noise weights "
                             "(set it to 0 or tracking.optimizer=adam)")

    def check_device(self) -> None:
        """A ``cuda`` device must exist here (checked when a run is resolved, not when a recorded config is read)."""
        if not self.device.startswith("cuda"):
            return
        import torch

        if not torch.cuda.is_available():
            raise ValueError(f"config device: {self.device!r} but this torch ({torch.__version__}) has no CUDA "
                             "device; use device=cpu or device=auto")
        index = int(self.device.partition(":")[2] or 0)
        if index >= torch.cuda.device_count():
            raise ValueError(f"config device: {self.device!r} but only {torch.cuda.device_count()} CUDA device(s)")

    def _get(self, key: str) -> Any:
        obj: Any = self
        for part in key.split("."):
            obj = getattr(obj, part)
        return obj


def camera_means_bits(fx: float, fy: float) -> int:
    """Bits of the centres' grid for a camera of focal lengths ``fx``, ``fy`` (pixels): a pixel at 1 m
    is 1/f m, and the grid is the power of two nearest an eighth of it. The eighth was measured at
    320x240 (docs/format.md): the tracker and the renders need the same share of a pixel at any
    resolution, so a coarser camera gets a coarser grid and a smaller run."""
    return max(1, round(math.log2(8.0 * (fx + fy) / 2.0)))


# mapping iterations per keyframe where mapping.iterations is 0. 12 with a coarser tracking level (15 before: ATE over
# seeds 0-3 of the sample at 320x240 2.34 -> 2.37 mm, 10 gave 2.40; a fifth of the mapping work less). 20 without one
# (160x120; 12 before: benchmarks/accuracy.py tour1.25 over seeds 0-2, ATE cm loops on / off, noise-free 0.97 / 1.24
# -> 0.82 / 1.03, Kinect 0.90 / 1.69 -> 0.73 / 1.28; the sample 0.82x the frames/s; docs/accuracy.md)
FRAME_ITERATIONS = 12
SMALL_FRAME_ITERATIONS = 20

# pixels: the smallest side of a coarse tracking level (160x120 for a 320x240 input; a 160x120 input
# has none: tracking from 80x60 cost 1.2-1.5x the ATE on the sample session)
MIN_LEVEL_SIDE = 120


def coarse_levels_of(width: int, height: int, levels: int) -> int:
    """How many of ``levels`` halved copies a ``width`` × ``height`` frame has (``slam.tracking.pyramid``):
    halving stops at an odd side (so every level's pixels tile the frame) or before a side would drop
    below :data:`MIN_LEVEL_SIDE`."""
    n = 0
    while n < levels and not (width % 2 or height % 2) and min(width, height) >= 2 * MIN_LEVEL_SIDE:
        width, height, n = width // 2, height // 2, n + 1
    return n


@dataclass(frozen=True)
class Range:
    """Allowed numbers: ``low <= v <= high`` (``low < v`` / ``v < high`` when open); None = unbounded."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False

    def check(self, key: str, value) -> None:
        ok = (self.low is None or (value > self.low if self.low_open else value >= self.low)) and \
             (self.high is None or (value < self.high if self.high_open else value <= self.high))
        if not ok:
            lo = "" if self.low is None else ("(" if self.low_open else "[") + f"{self.low:g}"
            hi = "" if self.high is None else f"{self.high:g}" + (")" if self.high_open else "]")
            text = f"in {lo}, {hi}" if lo and hi else f"{'>' if self.low_open else '>='} {self.low:g}" if lo \
                else f"{'<' if self.high_open else '<='} {self.high:g}"
            raise ValueError(f"config {key}: must be {text}, got {value!r}")


@dataclass(frozen=True)
class Choice:
    """Allowed strings."""

    values: tuple[str, ...]

    def check(self, key: str, value) -> None:
        if value not in self.values:
            raise ValueError(f"config {key}: {value!r} is not one of {', '.join(self.values)}")


_DEVICE = re.compile(r"auto|cpu|cuda(:\d+)?")
POSITIVE = Range(0, low_open=True)
NON_NEGATIVE = Range(0)
FRACTION = Range(0, 1)  # a share or a probability
SHARE = Range(0, 1, low_open=True)  # a share that must keep something
RATE = Range(0, 1)  # an optimiser learning rate
STEPS = Range(0, 100_000)  # iteration counts: bounded so a typo cannot run for days or overflow
COUNT = Range(0, 1_000_000)

# The allowed values of every config key, beside the defaults above; Config.validate checks them
# when a config is resolved. Numbers are also always finite. A key missing here is type-checked only.
LIMITS: dict[str, Range | Choice] = {
    "seed": Range(0, 2**63 - 1), "threads": Range(1, 1024),
    "render_backend": Choice(("auto", "reference", "cpu")),  # slam.render.BACKENDS
    "mode": Choice(("deterministic", "realtime")),  # "preset": the names of PRESETS, added below them
    "tracking.optimizer": Choice(("auto", "newton", "adam")), "tracking.newton_damping": NON_NEGATIVE,
    "tracking.newton_max_step": Range(0, low_open=True),
    "tracking.newton_converge": NON_NEGATIVE, "tracking.newton_coarse_converge": NON_NEGATIVE,
    "input.scale": Range(0, 4, low_open=True),  # past 4x the source resolution only allocates memory
    "sync_lag": Range(0, 1000),
    "tracking.max_iterations": STEPS, "tracking.converge_threshold": NON_NEGATIVE, "tracking.coarse_converge_threshold": NON_NEGATIVE,
    "tracking.coarse_levels": Range(0, 8), "tracking.coarse_iterations": STEPS, "tracking.fine_iterations": STEPS,
    "tracking.converge_window": Range(1, 1000),
    "tracking.lr_decay": Range(0.0, 1.0), "tracking.cull_margin": NON_NEGATIVE,
    "tracking.coarse_alpha_min": Range(1.0 / 255.0, 0.99), "tracking.converge_lr_scale": Range(0.0, 1.0), "tracking.fine_lr_scale": Range(0.0, 10.0),
    "tracking.lr_translation": RATE, "tracking.lr_rotation": RATE, "tracking.lr_exposure": RATE,
    "tracking.weight_decay": FRACTION, "tracking.depth_weight": NON_NEGATIVE, "tracking.depth_noise_exponent": Range(0, 2), "tracking.opacity_mask": FRACTION, "tracking.color_opacity_mask": FRACTION,
    "keyframes.covisibility": FRACTION, "keyframes.distance": NON_NEGATIVE, "keyframes.visibility": NON_NEGATIVE,
    "splat_init.sample_fraction": SHARE, "splat_init.first_sample_fraction": SHARE,
    "splat_init.depth_min": NON_NEGATIVE, "splat_init.depth_max": POSITIVE,
    "splat_init.opacity": Range(0, 1, low_open=True, high_open=True),  # its logit is optimised
    "splat_init.max_depth_jump": POSITIVE, "splat_init.scale_factor": POSITIVE, "splat_init.min_scale": POSITIVE,
    "splat_init.max_scale_ratio": POSITIVE,
    "splat_init.smooth_scale": NON_NEGATIVE, "splat_init.smooth_min_noise": NON_NEGATIVE,
    "mapping.first_iterations": STEPS, "mapping.iterations": STEPS, "mapping.pixel_fraction": SHARE, "mapping.ssim_weight": FRACTION,
    "mapping.depth_weight": NON_NEGATIVE, "mapping.normal_weight": NON_NEGATIVE,
    "mapping.n_active": Range(0, 1000), "mapping.n_inactive": Range(0, 1000), "mapping.voxel_size": POSITIVE,
    "mapping.lr_means": RATE, "mapping.lr_colors": RATE, "mapping.lr_opacities": RATE, "mapping.lr_scales": RATE,
    "mapping.lr_quats": RATE, "mapping.inactive_after": Range(1, 1_000_000),
    "mapping.prune_contribution": NON_NEGATIVE, "mapping.prune_max_scale": POSITIVE,
    "mapping.prune_min_opacity": FRACTION, "mapping.prune_keyframes": Range(0, 1000),
    "loop.similarity_threshold": FRACTION, "loop.revisit_area": FRACTION, "loop.revisit_opacity": FRACTION,
    "loop.overlap_depth": POSITIVE, "loop.overlap_ratio": FRACTION, "loop.tracking_error": POSITIVE,
    "loop.min_inliers": Range(3, 1_000_000), "loop.min_inlier_ratio": Range(0.0, 1.0), "loop.guided_rounds": Range(0, 100), "loop.icp_max_move": POSITIVE, "loop.icp_variance_scale": POSITIVE, "loop.max_sigma_translation": POSITIVE,
    "loop.max_sigma_rotation_deg": POSITIVE, "loop.orb_fast_threshold": Range(1, 255),
    "loop.orb_min_keypoints": Range(0, 100_000), "loop.orb_working_width": Range(32, 4096),
    "loop.candidate_distance": NON_NEGATIVE, "loop.min_loop_path": NON_NEGATIVE,
    "loop.min_keyframe_gap": COUNT, "loop.reactivation_keyframes": COUNT, "loop.pgo_max_iterations": STEPS,
    "loop.pgo_drift_translation": NON_NEGATIVE, "loop.pgo_drift_translation_per_m": NON_NEGATIVE,
    "loop.pgo_drift_rotation_deg": NON_NEGATIVE, "loop.pgo_drift_rotation_deg_per_m": NON_NEGATIVE,
    "loop.pgo_consistency_ratio": POSITIVE,
    "loop.odometry_sigma_rotation_deg": POSITIVE, "loop.odometry_sigma_translation": POSITIVE,
    "loop.loop_sigma_rotation_deg": POSITIVE, "loop.loop_sigma_translation": POSITIVE,
    "realtime.max_lag_s": NON_NEGATIVE, "record.snapshot_every": COUNT,
    "publish.means_bits": Range(0, 40), "publish.quats_bits": Range(1, 40), "publish.scales_bits": Range(1, 23),
    "publish.colors_bits": Range(1, 40), "publish.opacities_bits": Range(1, 40), "publish.d_c_bits": Range(1, 40), "publish.deadband": Range(0, 1e6),
}
ORDERED = (("splat_init.depth_min", "splat_init.depth_max"),)  # pairs (a, b) with a < b


# Per-dataset presets: one commented YAML file each in slam/presets/ (a user can read why every value
# is what it is), named after the source format whose sessions they apply to; "default" changes nothing.
PRESET_DIR = Path(__file__).resolve().parent / "presets"
PRESETS: tuple[str, ...] = ("default",) + tuple(sorted(p.stem for p in PRESET_DIR.glob("*.yaml") if p.stem != "default"))


def preset_path(name: str) -> Path:
    """The file of preset ``name``."""
    return PRESET_DIR / f"{name}.yaml"


class PresetError(ValueError):
    """A preset file that cannot be applied: ``path`` and ``problem`` (the message names the file)."""

    def __init__(self, path: Path, problem: str):
        self.path, self.problem = path, problem
        super().__init__(f"preset file {path}: {problem}")


def apply_preset(cfg: Config, name: str) -> Config:
    """``cfg.update`` with the values of preset file ``name``; a bad file, key or value is a PresetError."""
    path = preset_path(name)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise PresetError(path, f"cannot read it as YAML ({type(e).__name__})") from None
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise PresetError(path, "top level must be a mapping")
    try:
        return cfg.update(data)
    except ValueError as e:
        raise PresetError(path, str(e)) from None


LIMITS["preset"] = Choice(tuple(PRESETS))


def load_config(
    source_format: str | None = None,
    yaml_path: str | Path | None = None,
    overrides: Iterable[str] = (),
) -> Config:
    """Defaults → preset for ``source_format`` (its file in slam/presets/) → YAML file → overrides."""
    cfg = Config()
    preset = (source_format or "default").lower()
    if preset not in PRESETS:
        raise ValueError(f"no config preset for source format {source_format!r} (known: {', '.join(PRESETS)})")
    cfg.preset = preset
    apply_preset(cfg, preset)
    if yaml_path is not None:
        data = yaml.safe_load(Path(yaml_path).read_text()) or {}
        if not isinstance(data, dict):
            raise ValueError(f"config file {yaml_path}: top level must be a mapping")
        cfg.update(data)
    cfg.override(overrides)
    cfg.check_device()
    return cfg


def dotted(values: dict[str, Any], keep_empty: bool = False, prefix: str = "") -> dict[str, Any]:
    """Nested mappings → {"a.b.c": leaf}, in order; an empty mapping is a leaf only with ``keep_empty``.
    The one flattening of config keys (``--set`` keys, the run's ``gslog.config`` record, diffs)."""
    out: dict[str, Any] = {}
    for k, v in values.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and (v or not keep_empty):
            out.update(dotted(v, keep_empty, key + "."))
        else:
            out[key] = v
    return out


def _set(cfg: Config, key: str, value: Any) -> None:
    obj: Any = cfg
    parts = key.split(".")
    for i, part in enumerate(parts):
        if not dataclasses.is_dataclass(obj):
            raise ValueError(f"unknown config key {key!r}")
        hints = typing.get_type_hints(type(obj))
        if part not in hints:
            raise ValueError(f"unknown config key {key!r}")
        if i < len(parts) - 1:
            obj = getattr(obj, part)
            continue
        expected = hints[part]
        if dataclasses.is_dataclass(expected):
            raise ValueError(f"config key {key!r} is a section, not a value")
        setattr(obj, part, _coerce(key, value, expected))


def _coerce(key: str, value: Any, expected: type) -> Any:
    if expected is bool:
        if isinstance(value, bool):
            return value
    elif expected is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif expected is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # YAML 1.1 reads "1e-3" as a string
            try:
                return float(value)
            except ValueError:
                pass
    elif expected is str:
        if isinstance(value, str):
            return value
    raise ValueError(f"config key {key!r}: expected {expected.__name__}, got {value!r}")
