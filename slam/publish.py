"""The map the back-end publishes: its optimiser's values on stated power-of-two grids, a row re-sent
only when it moved.

The optimiser keeps its full-precision state. At every map delta the back-end derives the
*published* map from it (:meth:`Publisher.publish`): each parameter rounded to its grid
(``PublishConfig``), and a parameter of a row already published (its centre, rotation, extents,
colour or opacity) re-published only when its rounded value moved by at least ``deadband`` quanta
from the published one; otherwise it keeps its published value, so the published map is within
(deadband + ½) quanta of the optimiser's. A row inactive before and after (``hold_inactive``) keeps
every published value: the tracker renders only active rows, while mapping goes on refining the
inactive map from other keyframes (the paper's N_i frames), so re-sending those rows would record
nearly half of every delta for a map nobody renders. A held row is published anew when it is active
again, and the back-end's last delta (reason "final", :meth:`Publisher.publish` with
``hold=False``) brings every row to the optimiser's values. The front-end tracks against exactly this map and the run records exactly it,
so the run rebuilds the map the SLAM used. Rounded values have their low mantissa bits zero, which
is what makes them cheap on disk.

Structure is always current: added rows are published at once, removed rows leave at once, and the
active flag (which rows the tracker renders) is the optimiser's, and so is the anchor keyframe t_c
(which keyframe's correction the row follows). The back-end's own bookkeeping d_c and t_l (which
keyframe is closest, when a splat turns inactive) is published as it was when the row was added. A loop correction moves the published rows with their
anchor keyframe t_c by that keyframe's ΔT and back onto the grids (:func:`follow`, the code the
run reader predicts with too), so a correction re-sends no values, only which rows moved.
"""
from __future__ import annotations

import numpy as np

from slam.config import PublishConfig
from slam.events import PoseGraphResult, SplatArrays

PARAMETERS = ("means", "quats", "scales", "colors", "opacities")  # each published on its own


def on_grid(x: np.ndarray, bits: int) -> np.ndarray:
    """``x`` rounded to the nearest multiple of 2^-bits (ties to even; -0.0 made +0.0, as the run reader's
    prediction + k quanta gives it); exact in float32."""
    s = np.float32(2.0 ** bits)
    return (np.rint(x * s) / s + np.float32(0.0)).astype(np.float32)


def to_significant_bits(x: np.ndarray, bits: int) -> np.ndarray:
    """Positive ``x`` rounded to ``bits`` significant bits (a relative grid of 2^-bits)."""
    m, e = np.frexp(x.astype(np.float32))
    return np.ldexp(np.rint(m * np.float32(2.0 ** bits)) / np.float32(2.0 ** bits), e).astype(np.float32)


def rounded(s: SplatArrays, cfg: PublishConfig) -> SplatArrays:
    """Every row of ``s`` on the publication grids (opacities kept inside (0, 1): a logit exists)."""
    q = np.float32(2.0 ** -cfg.opacities_bits)
    return SplatArrays(
        ids=s.ids.copy(), means=on_grid(s.means, cfg.means_bits), quats=on_grid(s.quats, cfg.quats_bits),
        scales=to_significant_bits(s.scales, cfg.scales_bits),
        colors=np.clip(on_grid(s.colors, cfg.colors_bits), 0, 1),
        opacities=np.clip(on_grid(s.opacities, cfg.opacities_bits), q, 1 - q),
        active=s.active.copy(), t_c=s.t_c.copy(), d_c=on_grid(s.d_c, cfg.d_c_bits), t_l=s.t_l.copy())


def moved(new: SplatArrays, old: SplatArrays, cfg: PublishConfig) -> dict[str, np.ndarray]:
    """Per parameter, per row: its rounded value in ``new`` differs from ``old`` (the same ids) by at
    least ``deadband`` quanta in some component (scales: relatively, in units of 2^-scales_bits)."""
    band = max(cfg.deadband, 0.0)
    out = {}
    for name in PARAMETERS:
        a, b = getattr(new, name).astype(np.float64), getattr(old, name).astype(np.float64)
        if name == "scales":
            a, b = np.log2(a), np.log2(b)
        d = np.abs(a - b).reshape(len(new), int(np.prod(a.shape[1:]))).max(axis=1, initial=0.0)
        out[name] = (d > 0) & (d >= band * 2.0 ** -getattr(cfg, f"{name}_bits"))
    return out


def correction_of(result: PoseGraphResult) -> dict[int, np.ndarray]:
    """Per keyframe, the rigid motion ΔT (4×4, float64) an applied pose-graph correction gave it."""
    return {int(k): a @ np.linalg.inv(b) for k, b, a in zip(result.keyframe_ids, result.poses_before, result.poses_after)}


def move_rows(rows: SplatArrays, correction: dict[int, np.ndarray] | None) -> SplatArrays:
    """The rows moved with their anchor keyframe's ΔT where ``correction`` has it (float32 torch,
    ``slam.geometry.rigid_motion`` as the back-end's map moves them, then normalised); the others as they were."""
    out = rows.take(np.arange(len(rows)))
    if not correction or not len(rows):
        return out
    sel = np.flatnonzero(np.isin(rows.t_c, np.fromiter(correction, np.int64)))
    if not len(sel):
        return out
    import torch

    from slam.geometry import rigid_motion

    with torch.no_grad():
        T = torch.as_tensor(np.stack([correction[int(k)] for k in rows.t_c[sel]])).to(torch.float32)
        means, q = rigid_motion(torch.from_numpy(rows.means[sel]), torch.from_numpy(rows.quats[sel]), T)
        out.means[sel] = means.numpy()
        out.quats[sel] = (q / q.norm(dim=-1, keepdim=True)).numpy()
    return out


def follow(rows: SplatArrays, correction: dict[int, np.ndarray] | None, means_bits: int | None = None,
           quats_bits: int | None = None) -> SplatArrays:
    """:func:`move_rows`, then the moved centres and rotations back on their grids (when given): how the
    published map follows a loop correction, and how the run reader predicts it."""
    out = move_rows(rows, correction)
    if correction and len(rows) and means_bits is not None:
        sel = np.isin(rows.t_c, np.fromiter(correction, np.int64))
        out.means[sel] = on_grid(out.means[sel], means_bits)
        out.quats[sel] = on_grid(out.quats[sel], quats_bits)
    return out


class Publisher:
    """The published map (``map``), moved on by the optimiser's exports and by loop corrections."""

    def __init__(self, cfg: PublishConfig):
        if cfg.enabled and cfg.means_bits == 0:
            raise ValueError("publish.means_bits 0 (from the camera) is filled in by Config.for_camera before publishing")
        self.cfg = cfg
        self.map = SplatArrays.empty()

    @property
    def holds(self) -> bool:
        """Whether inactive rows are held (so the run's last delta has rows to bring up to date)."""
        return self.cfg.enabled and self.cfg.hold_inactive

    def publish(self, full: SplatArrays, hold: bool = True) -> SplatArrays:
        """The published map after the optimiser reached ``full`` (its export, rows sorted by id);
        ``hold=False``: inactive rows too are published as they moved (the run's last delta)."""
        if not self.cfg.enabled:
            self.map = full
            return full
        new = rounded(full, self.cfg)
        known = np.isin(new.ids, self.map.ids)
        rows = np.flatnonzero(known)
        old = self.map.take(np.searchsorted(self.map.ids, new.ids[rows]))
        moves = moved(new.take(rows), old, self.cfg)
        if hold and self.holds:
            held = ~old.active & ~new.active[rows]
            moves = {name: m & ~held for name, m in moves.items()}
        for name, m in moves.items():
            getattr(new, name)[rows[~m]] = getattr(old, name)[~m]
        for name in ("d_c", "t_l"):  # as published when the row was added
            getattr(new, name)[rows] = getattr(old, name)
        self.map = new
        return new

    def correct(self, result: PoseGraphResult) -> None:
        """An applied loop correction: every published row follows its anchor keyframe."""
        if result.applied:
            c = self.cfg
            self.map = follow(self.map, correction_of(result), *((c.means_bits, c.quats_bits) if c.enabled else ()))
