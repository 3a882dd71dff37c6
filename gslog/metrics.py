"""Trajectory metrics as evo computes them: association, Umeyama alignment, ATE, RPE, per-frame differences.

Numbers here must equal what ``evo_ape``/``evo_rpe`` print on the same TUM files, so each step follows
evo's definition (evo.core.sync, evo.core.geometry, evo.core.metrics):

- association ``evo``: for every stamp of the trajectory with fewer poses, the nearest stamp of the
  other one (first on ties), kept when ``|Δt| <= max_diff`` (0.01 s); ``tum``: TUM's ``associate.py``,
  greedy one-to-one in order of increasing ``|Δt|``, kept when ``|Δt| < max_diff`` (0.02 s);
- alignment: Umeyama of the estimate's positions onto the reference's, SE(3) or Sim(3);
- ATE: statistics of ``|p_est_aligned - p_ref|``; RPE: ``E = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j)`` over
  consecutive pairs ``j = i + delta`` (frames), translation norm and rotation angle.

Functions raise ValueError (no matching stamps, degenerate alignment); callers that know the file
turn it into an InputError.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gslog.trajectory import Trajectory

ASSOC_MAX_DIFF = {"evo": 0.01, "tum": 0.02}
ALIGNMENTS = ("se3", "sim3", "none")


@dataclass(frozen=True)
class Stats:
    """evo's statistics of an error array (std is the population standard deviation)."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    sse: float
    count: int

    @classmethod
    def of(cls, errors: np.ndarray) -> "Stats":
        e = np.asarray(errors, dtype=np.float64)
        if e.size == 0:
            raise ValueError("no errors to summarise")
        sq = e * e
        return cls(
            rmse=float(np.sqrt(np.mean(sq))), mean=float(np.mean(e)), median=float(np.median(e)),
            std=float(np.std(e)), min=float(np.min(e)), max=float(np.max(e)), sse=float(np.sum(sq)),
            count=int(e.size),
        )

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True)
class Association:
    """Matched pose indices: ``reference[ref_idx[k]]`` pairs with ``estimate[est_idx[k]]``."""

    ref_idx: np.ndarray
    est_idx: np.ndarray
    method: str
    max_diff: float

    def __len__(self) -> int:
        return int(self.ref_idx.shape[0])


def nearest(stamps: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each query, index into ``stamps`` of the nearest stamp (np.argmin's choice: lowest index on
    ties) and ``|stamps[i] - q|``, without the |queries|x|stamps| matrix evo builds row by row."""
    order = np.argsort(stamps, kind="stable")
    srt = stamps[order]
    pos = np.searchsorted(srt, queries, side="left")
    left = np.clip(pos - 1, 0, srt.size - 1)
    right = np.clip(pos, 0, srt.size - 1)
    d_left = np.abs(srt[left] - queries)
    d_right = np.abs(srt[right] - queries)
    # among equal stamps the stable sort keeps file order, so the block's first entry is argmin's pick
    i_left = order[np.searchsorted(srt, srt[left], side="left")]
    i_right = order[np.searchsorted(srt, srt[right], side="left")]
    take_left = (d_left < d_right) | ((d_left == d_right) & (i_left < i_right))
    return np.where(take_left, i_left, i_right), np.where(take_left, d_left, d_right)


def associate(reference: Trajectory, estimate: Trajectory, method: str = "evo",
              max_diff: float | None = None) -> Association:
    """Pair poses by stamp, by evo's rule (``evo``) or TUM ``associate.py``'s (``tum``); see the module doc."""
    if method not in ASSOC_MAX_DIFF:
        raise ValueError(f"unknown association {method!r} (choose from {', '.join(ASSOC_MAX_DIFF)})")
    max_diff = ASSOC_MAX_DIFF[method] if max_diff is None else float(max_diff)
    t_ref, t_est = reference.seconds(), estimate.seconds()
    if method == "evo":
        est_longer = len(estimate) > len(reference)
        short, long_ = (t_ref, t_est) if est_longer else (t_est, t_ref)
        idx_long, diff = nearest(long_, short)
        keep = diff <= max_diff
        idx_short = np.nonzero(keep)[0]
        idx_long = idx_long[keep]
        ref_idx, est_idx = (idx_short, idx_long) if est_longer else (idx_long, idx_short)
    else:
        ref_idx, est_idx = tum_associate(t_ref, t_est, max_diff)
    if ref_idx.size == 0:
        raise ValueError(f"no matching stamps within {max_diff} s ({method} association)")
    return Association(ref_idx.astype(np.int64), est_idx.astype(np.int64), method, max_diff)


def tum_associate(t_ref: np.ndarray, t_est: np.ndarray, max_diff: float) -> tuple[np.ndarray, np.ndarray]:
    """TUM associate.py: all pairs with ``|a - b| < max_diff`` sorted by (|a-b|, a, b), taken greedily
    when both stamps are still free; the result (index arrays) sorted by (a, b). Stamps in seconds.
    The one implementation: trajectories here, rgb/depth pairing in converters/tum.py."""
    order = np.argsort(t_est, kind="stable")
    srt = t_est[order]
    lo = np.searchsorted(srt, t_ref - 2 * max_diff, side="left")
    hi = np.searchsorted(srt, t_ref + 2 * max_diff, side="right")
    counts = hi - lo
    cand_ref = np.repeat(np.arange(t_ref.size), counts)
    cand_est = order[np.concatenate([np.arange(a, b) for a, b in zip(lo, hi)]).astype(np.int64)] \
        if counts.sum() else np.zeros(0, np.int64)
    diff = np.abs(t_ref[cand_ref] - t_est[cand_est])
    ok = diff < max_diff
    cand_ref, cand_est, diff = cand_ref[ok], cand_est[ok], diff[ok]
    rank = np.lexsort((t_est[cand_est], t_ref[cand_ref], diff))
    used_ref = np.zeros(t_ref.size, bool)
    used_est = np.zeros(t_est.size, bool)
    pairs = []
    for k in rank.tolist():
        a, b = cand_ref[k], cand_est[k]
        if not used_ref[a] and not used_est[b]:
            used_ref[a] = used_est[b] = True
            pairs.append((a, b))
    pairs.sort(key=lambda p: (t_ref[p[0]], t_est[p[1]]))
    arr = np.array(pairs, dtype=np.int64).reshape(-1, 2)
    return arr[:, 0], arr[:, 1]


@dataclass(frozen=True)
class Alignment:
    """``p ↦ scale · rotation · p + translation`` applied to the estimate (evo: scale, then transform)."""

    rotation: np.ndarray
    translation: np.ndarray
    scale: float
    method: str

    def apply(self, poses: np.ndarray) -> np.ndarray:
        out = np.array(poses, dtype=np.float64, copy=True)
        out[:, :3, :3] = self.rotation @ out[:, :3, :3]
        out[:, :3, 3] = self.scale * out[:, :3, 3] @ self.rotation.T + self.translation
        return out

    def matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def to_dict(self) -> dict:
        return {"method": self.method, "scale": self.scale, "matrix": self.matrix().tolist()}


def umeyama(x: np.ndarray, y: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares ``y ≈ c R x + t`` for (N,3) point sets (Umeyama 1991, as evo.core.geometry)."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    n = x.shape[0]
    mean_x, mean_y = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mean_x, y - mean_y
    sigma_x = float(np.sum(xc * xc)) / n
    cov = yc.T @ xc / n
    u, d, vt = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < 2:
        raise ValueError("degenerate point set (all positions on a line or a point): Umeyama alignment is not possible")
    s = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        s[2, 2] = -1.0
    r = u @ s @ vt
    c = float(np.trace(np.diag(d) @ s) / sigma_x) if with_scale else 1.0
    t = mean_y - c * (r @ mean_x)
    return r, t, c


def fit_alignment(estimate_positions: np.ndarray, reference_positions: np.ndarray, method: str = "se3") -> Alignment:
    """The Umeyama alignment of matched estimate positions onto reference positions."""
    if method not in ALIGNMENTS:
        raise ValueError(f"unknown alignment {method!r} (choose from {', '.join(ALIGNMENTS)})")
    if method == "none":
        return Alignment(np.eye(3), np.zeros(3), 1.0, method)
    r, t, c = umeyama(estimate_positions, reference_positions, with_scale=(method == "sim3"))
    return Alignment(r, t, c, method)


def rotation_angle(r: np.ndarray) -> np.ndarray:
    """Angle (radians) of each rotation in (N,3,3), accurate near 0 and π (atan2 of sin and cos parts)."""
    r = np.asarray(r)
    cos = (np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0
    skew = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    sin = np.linalg.norm(skew, axis=-1) / 2.0
    return np.arctan2(sin, cos)


def _inverse(poses: np.ndarray) -> np.ndarray:
    inv = np.tile(np.eye(4), (poses.shape[0], 1, 1))
    rt = np.transpose(poses[:, :3, :3], (0, 2, 1))
    inv[:, :3, :3] = rt
    inv[:, :3, 3] = -np.einsum("nij,nj->ni", rt, poses[:, :3, 3])
    return inv


@dataclass(frozen=True)
class AteResult:
    """Absolute trajectory error of an estimate w.r.t. a reference after association and alignment."""

    translation: Stats            # metres, |p_est_aligned - p_ref| (what evo_ape reports by default)
    rotation: Stats               # degrees, angle of R_ref⁻¹ R_est_aligned
    errors: np.ndarray            # (K,) per-pair translation errors, metres
    rotation_errors: np.ndarray   # (K,) per-pair rotation errors, degrees
    association: Association
    alignment: Alignment

    @property
    def rmse(self) -> float:
        return self.translation.rmse

    def to_dict(self) -> dict:
        return {
            "pairs": len(self.association),
            "assoc": self.association.method,
            "max_diff_s": self.association.max_diff,
            "align": self.alignment.to_dict(),
            "translation_m": self.translation.to_dict(),
            "rotation_deg": self.rotation.to_dict(),
        }


def ate(estimate: Trajectory, reference: Trajectory, align: str = "se3", assoc: str = "evo",
        max_diff: float | None = None) -> AteResult:
    """ATE of ``estimate`` w.r.t. ``reference`` (evo_ape: ``-a`` is ``se3``, ``-as`` is ``sim3``)."""
    a = associate(reference, estimate, assoc, max_diff)
    ref = reference.poses[a.ref_idx]
    est = estimate.poses[a.est_idx]
    al = fit_alignment(est[:, :3, 3], ref[:, :3, 3], align)
    est = al.apply(est)
    trans = np.linalg.norm(est[:, :3, 3] - ref[:, :3, 3], axis=1)
    rel = np.transpose(ref[:, :3, :3], (0, 2, 1)) @ est[:, :3, :3]
    rot = np.degrees(rotation_angle(rel))
    return AteResult(Stats.of(trans), Stats.of(rot), trans, rot, a, al)


@dataclass(frozen=True)
class RpeResult:
    """Relative pose error over index pairs (i, i + delta) of the associated poses."""

    translation: Stats   # metres
    rotation: Stats      # degrees
    delta: int
    association: Association
    alignment: Alignment
    errors: np.ndarray           # (K,) per-pair translation errors, metres
    rotation_errors: np.ndarray  # (K,) per-pair rotation errors, degrees
    pair_idx: np.ndarray         # (K, 2) estimate indices of each pair's two poses

    def to_dict(self) -> dict:
        return {
            "pairs": self.translation.count,
            "delta_frames": self.delta,
            "assoc": self.association.method,
            "max_diff_s": self.association.max_diff,
            "align": self.alignment.to_dict(),
            "translation_m": self.translation.to_dict(),
            "rotation_deg": self.rotation.to_dict(),
        }


def rpe(estimate: Trajectory, reference: Trajectory, delta: int = 1, align: str = "none",
        assoc: str = "evo", max_diff: float | None = None) -> RpeResult:
    """RPE as evo_rpe (delta in frames, consecutive pairs; its default is no alignment, which for
    SE(3) changes nothing; ``sim3`` rescales the estimate first)."""
    if int(delta) != delta or delta < 1:
        raise ValueError(f"RPE delta must be a positive whole number of frames, got {delta}")
    delta = int(delta)
    a = associate(reference, estimate, assoc, max_diff)
    ref = reference.poses[a.ref_idx]
    est = estimate.poses[a.est_idx]
    al = fit_alignment(est[:, :3, 3], ref[:, :3, 3], align)
    est = al.apply(est)
    ids = np.arange(0, len(a), delta)
    i, j = ids[:-1], ids[1:]
    if i.size == 0:
        raise ValueError(f"RPE with delta {delta} needs more than {delta} matched poses, got {len(a)}")
    q_rel = _inverse(ref[i]) @ ref[j]
    p_rel = _inverse(est[i]) @ est[j]
    e = _inverse(q_rel) @ p_rel
    trans = np.linalg.norm(e[:, :3, 3], axis=1)
    rot = np.degrees(rotation_angle(e[:, :3, :3]))
    return RpeResult(Stats.of(trans), Stats.of(rot), delta, a, al, trans, rot, np.stack([a.est_idx[i], a.est_idx[j]], 1))


@dataclass(frozen=True)
class PoseDifferences:
    """Per-frame differences of B from A in their common world frame (no alignment)."""

    stamps_ns: np.ndarray        # A's stamps of the matched frames
    translation_m: np.ndarray    # |t_b - t_a|
    rotation_deg: np.ndarray     # angle of R_a⁻¹ R_b
    association: Association


def pose_differences(a: Trajectory, b: Trajectory, assoc: str = "evo",
                     max_diff: float | None = None) -> PoseDifferences:
    """How far B's pose is from A's at every associated frame, raw: two runs of one session share a world frame."""
    asc = associate(a, b, assoc, max_diff)
    pa, pb = a.poses[asc.ref_idx], b.poses[asc.est_idx]
    trans = np.linalg.norm(pb[:, :3, 3] - pa[:, :3, 3], axis=1)
    rot = np.degrees(rotation_angle(np.transpose(pa[:, :3, :3], (0, 2, 1)) @ pb[:, :3, :3]))
    return PoseDifferences(a.stamps_ns[asc.ref_idx], trans, rot, asc)
