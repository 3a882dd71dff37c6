"""Keyframe pose graph with GTSAM: odometry and loop edges, Levenberg–Marquardt, a wrong-loop guard.

Vertices are keyframe poses T_wc (camera-to-world, gtsam.Pose3), keyed by keyframe id; the first
vertex carries a prior with sigma 1e-9 (fixed, as in the authors' code). Edges are
BetweenFactorPose3 with measurement T_ij = T_wi⁻¹ · T_wj (pose of j in i's camera frame) and
diagonal sigmas from ``PoseGraphParams`` (authors: 0.03° per rotation axis, 0.01 m per axis, the
same for odometry and loops). LM runs at most ``max_iterations`` (50) iterations.

Guard against wrong loops — a consistency check, not a robust kernel. With the authors' tight
sigmas a *correct* loop after real drift has a residual of tens of sigmas before optimisation, the
region where a Cauchy or Huber kernel already ignores an edge: a kernel cannot tell a correct loop
after large drift from a wrong one, and would keep the drift. What can tell them apart:

1. Plausibility (when a loop is first seen): the loop may disagree with the current estimate only
   by as much as odometry can drift over the path between its two keyframes —
   ``drift_translation + drift_translation_per_m · path`` metres and ``drift_rotation_deg +
   drift_rotation_deg_per_m · path`` degrees. A loop to the wrong place is usually metres off.
2. Consistency (after optimising with all plausible loops): when a loop agrees with odometry and
   the other loops, least squares spreads the disagreement evenly over the cycle it closes, so the
   loop edge ends with about the error of an odometry edge of that cycle. A loop that the rest
   contradicts keeps a large share: its χ² exceeds ``consistency_ratio`` × the mean odometry χ² of
   its cycle (and the floor ``consistency_floor_chi2``). The worst such loop is rejected and the
   graph re-optimised, until every kept loop is consistent.
3. Sanity (after each optimisation): a non-finite or non-rigid optimised pose, or a keyframe moved farther
   than ``drift_translation`` + the whole keyframe path, rejects the newest kept loop and re-optimises.
A rejected loop stays rejected; the result reports every loop's verdict and residuals.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields

import gtsam
import numpy as np

from slam.config import LoopConfig


def _loop_config(name: str):
    """A field that is LoopConfig's ``name`` (its default, and its value in ``from_config``)."""
    return field(default=getattr(LoopConfig, name), metadata={"loop_config": name})


@dataclass(frozen=True)
class PoseGraphParams:
    """Noise, optimiser and guard settings; those set in the config are LoopConfig's (defaults there)."""

    prior_sigma: float = 1e-9  # on every axis of the first vertex
    odometry_sigma_rotation_deg: float = _loop_config("odometry_sigma_rotation_deg")
    odometry_sigma_translation: float = _loop_config("odometry_sigma_translation")
    loop_sigma_rotation_deg: float = _loop_config("loop_sigma_rotation_deg")
    loop_sigma_translation: float = _loop_config("loop_sigma_translation")
    max_iterations: int = _loop_config("pgo_max_iterations")
    # metres a loop may disagree with the estimate, plus a share of the path length between its keyframes
    drift_translation: float = _loop_config("pgo_drift_translation")
    drift_translation_per_m: float = _loop_config("pgo_drift_translation_per_m")
    drift_rotation_deg: float = _loop_config("pgo_drift_rotation_deg")
    drift_rotation_deg_per_m: float = _loop_config("pgo_drift_rotation_deg_per_m")
    consistency_ratio: float = _loop_config("pgo_consistency_ratio")  # loop chi2 / mean odometry chi2 of its cycle
    consistency_floor_chi2: float = 25.0  # a loop below this chi2 is always consistent

    @classmethod
    def from_config(cls, loop: LoopConfig) -> PoseGraphParams:
        return cls(**{f.name: getattr(loop, f.metadata["loop_config"]) for f in fields(cls)
                      if "loop_config" in f.metadata})


@dataclass(frozen=True)
class LoopConstraint:
    """A loop constraint: ``T_ij`` is keyframe j's pose in keyframe i's camera frame."""

    i: int
    j: int
    T_ij: np.ndarray
    sigma_rotation_deg: float | None = None  # None: PoseGraphParams.loop_sigma_rotation_deg
    sigma_translation: float | None = None


@dataclass
class LoopVerdict:
    """What the guard decided for one loop edge, with the numbers it used.

    ``weight`` is 1 for a kept edge and 0 for a rejected one. Residuals are those of the edge under
    the optimised poses (kept) or under the poses it was judged against (rejected).
    """

    i: int
    j: int
    kept: bool
    weight: float
    reason: str
    residual_translation: float
    residual_rotation_deg: float
    chi2: float


@dataclass
class PoseGraphSolution:
    """Outcome of one optimisation: corrected poses, errors, iterations and every loop's verdict."""

    poses: dict[int, np.ndarray]  # kf id -> optimised T_wc
    error_before: float  # GTSAM graph error (½ Σ χ²) of the final graph at the initial poses
    error_after: float
    iterations: int  # LM iterations of the final optimisation
    loops: list[LoopVerdict] = field(default_factory=list)  # every loop added, in order


class PoseGraph:
    """Keyframe vertices with odometry and loop edges; ``optimize`` corrects the poses in place."""

    def __init__(self, params: PoseGraphParams = PoseGraphParams()):
        self.params = params
        self._poses: dict[int, np.ndarray] = {}
        self._odometry: list[tuple[int, int, np.ndarray]] = []
        self._loops: list[LoopConstraint] = []
        self._rejected: dict[int, LoopVerdict] = {}  # loop index -> verdict

    def add_keyframe(self, kf_id: int, T_wc: np.ndarray) -> None:
        """A vertex with its current estimate (camera-to-world)."""
        if kf_id in self._poses:
            raise ValueError(f"pose graph: keyframe {kf_id} already exists")
        self._poses[kf_id] = _as_pose(T_wc, f"keyframe {kf_id} pose")

    def add_odometry(self, i: int, j: int, T_ij: np.ndarray) -> None:
        """An odometry edge between consecutive keyframes i < j."""
        self._require(i, j)
        if not i < j:
            raise ValueError(f"pose graph: odometry edge {i}->{j} must go forward in keyframe order")
        self._odometry.append((i, j, _as_pose(T_ij, f"odometry {i}->{j}")))

    def add_loop(self, edge: LoopConstraint) -> None:
        """A loop edge; it is judged at the next ``optimize``."""
        self._require(edge.i, edge.j)
        _as_pose(edge.T_ij, f"loop {edge.i}->{edge.j}")
        self._loops.append(edge)

    def information(self, edge: LoopConstraint) -> np.ndarray:
        """The 6x6 information matrix a loop edge enters the graph with (GTSAM order: rotation, translation)."""
        return np.diag(1.0 / self._loop_sigmas(edge) ** 2)

    def pose(self, kf_id: int) -> np.ndarray:
        return self._poses[kf_id].copy()

    def path_length(self, i: int, j: int) -> float:
        """Metres of keyframe path between keyframes i and j (current estimates)."""
        return self._path_length(i, j, self._poses)

    def drift_bound(self, i: int, j: int) -> tuple[float, float]:
        """(metres, degrees) odometry may have drifted over the keyframe path between i and j: the
        plausibility bound a loop i-j is judged by (module docstring, guard 1)."""
        p = self.params
        path = self._path_length(i, j, self._poses)
        return p.drift_translation + p.drift_translation_per_m * path, p.drift_rotation_deg + p.drift_rotation_deg_per_m * path

    def poses(self) -> dict[int, np.ndarray]:
        return {k: v.copy() for k, v in self._poses.items()}

    def optimize(self) -> PoseGraphSolution:
        """Judge the loops, optimise with the kept ones, and adopt the optimised poses."""
        p = self.params
        initial = self.poses()
        for idx, edge in enumerate(self._loops):
            if idx in self._rejected:
                continue
            verdict = self._plausibility(edge, initial)
            if verdict is not None:
                self._rejected[idx] = verdict
        active = [idx for idx in range(len(self._loops)) if idx not in self._rejected]
        while True:
            graph, values = self._build(initial, active)
            lm = gtsam.LevenbergMarquardtParams()
            lm.setMaxIterations(p.max_iterations)
            optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, lm)
            result = optimizer.optimize()
            poses = {k: result.atPose3(k).matrix() for k in initial}
            broken = self._implausible_poses(initial, poses)
            if broken is not None and active:
                newest = active.pop()  # the loop most recently added is the one that broke the graph
                e = self._loops[newest]
                t, r, chi2 = self._residual(e, initial)
                self._rejected[newest] = LoopVerdict(e.i, e.j, False, 0.0, broken, t, r, chi2)
                continue
            judged = {idx: self._consistency(self._loops[idx], poses) for idx in active}
            bad = [(excess, idx) for idx, (excess, _) in judged.items() if excess > 1.0]
            if not bad:
                break
            _, worst = max(bad)
            self._rejected[worst] = judged[worst][1]
            active.remove(worst)
        self._poses = poses
        verdicts = []
        for idx in range(len(self._loops)):
            verdicts.append(self._rejected[idx] if idx in self._rejected else judged[idx][1])
        return PoseGraphSolution(
            poses=self.poses(),
            error_before=float(graph.error(values)),
            error_after=float(graph.error(result)),
            iterations=int(optimizer.iterations()),
            loops=verdicts,
        )

    def _require(self, i: int, j: int) -> None:
        for k in (i, j):
            if k not in self._poses:
                raise ValueError(f"pose graph: no keyframe {k}")
        if i == j:
            raise ValueError(f"pose graph: edge {i}->{j} joins a keyframe to itself")

    def _odometry_noise(self):
        p = self.params
        return _diagonal(p.odometry_sigma_rotation_deg, p.odometry_sigma_translation)

    def _loop_sigmas(self, edge: LoopConstraint) -> np.ndarray:
        p = self.params
        rot = p.loop_sigma_rotation_deg if edge.sigma_rotation_deg is None else edge.sigma_rotation_deg
        tr = p.loop_sigma_translation if edge.sigma_translation is None else edge.sigma_translation
        return _sigmas(rot, tr)

    def _build(self, initial: dict[int, np.ndarray], active: list[int]):
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        for k, T in initial.items():
            values.insert(k, gtsam.Pose3(T))
        first = next(iter(initial))  # the first keyframe added
        prior = gtsam.noiseModel.Diagonal.Sigmas(np.full(6, self.params.prior_sigma))
        graph.add(gtsam.PriorFactorPose3(first, gtsam.Pose3(initial[first]), prior))
        odo = self._odometry_noise()
        for i, j, T in self._odometry:
            graph.add(gtsam.BetweenFactorPose3(i, j, gtsam.Pose3(T), odo))
        for idx in active:
            e = self._loops[idx]
            noise = gtsam.noiseModel.Diagonal.Sigmas(self._loop_sigmas(e))
            graph.add(gtsam.BetweenFactorPose3(e.i, e.j, gtsam.Pose3(e.T_ij), noise))
        return graph, values

    def _path_length(self, i: int, j: int, poses: dict[int, np.ndarray]) -> float:
        lo, hi = min(i, j), max(i, j)
        ids = sorted(k for k in poses if lo <= k <= hi)
        return float(sum(np.linalg.norm(poses[b][:3, 3] - poses[a][:3, 3]) for a, b in zip(ids, ids[1:])))

    def _implausible_poses(self, initial: dict[int, np.ndarray], poses: dict[int, np.ndarray]) -> str | None:
        """Why the optimised poses cannot be adopted (None: they can): a non-finite or non-rigid pose, or a
        keyframe moved farther than drift could have taken it (``drift_translation`` + the whole keyframe path)."""
        limit = self.params.drift_translation + self._path_length(min(initial), max(initial), initial)
        for k, T in poses.items():
            if not np.all(np.isfinite(T)):
                return f"implausible: the optimised pose of keyframe {k} is not finite"
            R = T[:3, :3]
            if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) <= 0:
                return f"implausible: the optimised pose of keyframe {k} is not a rigid transform"
            moved = float(np.linalg.norm(T[:3, 3] - initial[k][:3, 3]))
            if moved > limit:
                return (f"implausible: the optimisation moves keyframe {k} by {moved:.3f} m, more than "
                        f"{limit:.3f} m (the keyframe path plus drift_translation)")
        return None

    def _residual(self, edge: LoopConstraint, poses: dict[int, np.ndarray]) -> tuple[float, float, float]:
        """Translation (m), rotation (deg) and χ² of a loop edge under ``poses``."""
        predicted = np.linalg.inv(poses[edge.i]) @ poses[edge.j]
        xi = gtsam.Pose3.Logmap(gtsam.Pose3(edge.T_ij).between(gtsam.Pose3(predicted)))
        chi2 = float(np.sum((xi / self._loop_sigmas(edge)) ** 2))
        E = np.linalg.inv(edge.T_ij) @ predicted
        return float(np.linalg.norm(E[:3, 3])), _angle_deg(E[:3, :3]), chi2

    def _plausibility(self, edge: LoopConstraint, poses: dict[int, np.ndarray]) -> LoopVerdict | None:
        p = self.params
        t, r, chi2 = self._residual(edge, poses)
        path = self._path_length(edge.i, edge.j, poses)
        max_t = p.drift_translation + p.drift_translation_per_m * path
        max_r = p.drift_rotation_deg + p.drift_rotation_deg_per_m * path
        if t <= max_t and r <= max_r:
            return None
        why = (f"implausible: disagrees with the estimate by {t:.3f} m / {r:.2f} deg, more than odometry "
               f"drifts over {path:.2f} m ({max_t:.3f} m / {max_r:.2f} deg)")
        return LoopVerdict(edge.i, edge.j, False, 0.0, why, t, r, chi2)

    def _consistency(self, edge: LoopConstraint, poses: dict[int, np.ndarray]) -> tuple[float, LoopVerdict]:
        """(excess, verdict): excess > 1 means the loop is inconsistent with the optimised graph."""
        p = self.params
        t, r, chi2 = self._residual(edge, poses)
        lo, hi = min(edge.i, edge.j), max(edge.i, edge.j)
        sig = _sigmas(p.odometry_sigma_rotation_deg, p.odometry_sigma_translation)
        odo = []
        for i, j, T in self._odometry:
            if lo <= i and j <= hi:
                pred = gtsam.Pose3(np.linalg.inv(poses[i]) @ poses[j])
                odo.append(float(np.sum((gtsam.Pose3.Logmap(gtsam.Pose3(T).between(pred)) / sig) ** 2)))
        mean_odo = float(np.mean(odo)) if odo else 0.0
        limit = max(p.consistency_ratio * mean_odo, p.consistency_floor_chi2)
        excess = chi2 / limit
        if excess <= 1.0:
            return excess, LoopVerdict(edge.i, edge.j, True, 1.0, "", t, r, chi2)
        why = (f"inconsistent: after optimisation its chi2 {chi2:.1f} exceeds {limit:.1f} "
               f"({p.consistency_ratio} x the mean odometry chi2 {mean_odo:.2f} of its cycle)")
        return excess, LoopVerdict(edge.i, edge.j, False, 0.0, why, t, r, chi2)


def _sigmas(rotation_deg: float, translation: float) -> np.ndarray:
    """GTSAM Pose3 tangent order: rotation (rad) first, then translation (m)."""
    return np.array([np.radians(rotation_deg)] * 3 + [translation] * 3)


def _diagonal(rotation_deg: float, translation: float):
    return gtsam.noiseModel.Diagonal.Sigmas(_sigmas(rotation_deg, translation))


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def _as_pose(T: np.ndarray, what: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"pose graph: {what} is not a finite 4x4 matrix")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) <= 0:
        raise ValueError(f"pose graph: {what} has no rotation in its upper-left 3x3")
    return T.copy()
