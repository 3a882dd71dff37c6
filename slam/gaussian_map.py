"""The back-end's splat map: parameters in optimisable form plus the SLAM bookkeeping of each splat.

Optimisable form: means, quaternions (normalised on use), log scales, colours (kept in [0,1] by
projection after each step) and opacity logits. Bookkeeping (numpy, row-aligned): stable int64 ids
assigned in creation order, active flag δ, closest keyframe t_c with distance d_c, last observing
keyframe t_l. The optimiser is a per-row Adam whose moments live here, so adding, removing and
moving splats keeps (or resets) exactly the state of the rows concerned.
"""
from __future__ import annotations

import numpy as np
import torch

from slam.events import SplatArrays
from slam.geometry import rigid_motion
from slam.render import Splats

PARAMS = ("means", "quats", "log_scales", "colors", "opacity_logits")
_WIDTH = {"means": 3, "quats": 4, "log_scales": 2, "colors": 3, "opacity_logits": 0}


def _compiled_adam(device: torch.device):
    """The compiled kernel module when the map lives on the CPU and it builds, else None (torch's code)."""
    if device.type != "cpu":
        return None
    from slam.render import build

    return build.get()


def _logit(p: torch.Tensor) -> torch.Tensor:
    p = p.clamp(1e-6, 1 - 1e-6)
    return torch.log(p) - torch.log1p(-p)


class GaussianMap:
    def __init__(self, device: torch.device | str = "cpu"):
        self.device = torch.device(device)
        self.params: dict[str, torch.Tensor] = {
            n: torch.zeros((0, _WIDTH[n]) if _WIDTH[n] else (0,), device=self.device) for n in PARAMS
        }
        self._m = {n: torch.zeros_like(p) for n, p in self.params.items()}
        self._v = {n: torch.zeros_like(p) for n, p in self.params.items()}
        self._steps = torch.zeros(0, dtype=torch.float32, device=self.device)
        self.ids = np.zeros(0, dtype=np.int64)
        self.active = np.zeros(0, dtype=bool)
        self.t_c = np.zeros(0, dtype=np.int64)
        self.d_c = np.zeros(0, dtype=np.float32)
        self.t_l = np.zeros(0, dtype=np.int64)
        self.next_id = 0
        for p in self.params.values():
            p.requires_grad_(True)

    def __len__(self) -> int:
        return len(self.ids)

    # --- structure -------------------------------------------------------------------------

    def add(self, means, quats, scales, colors, opacities, keyframe_id: int, d_c) -> np.ndarray:
        """Append splats created from keyframe ``keyframe_id`` (active, t_c = t_l = keyframe); returns their ids."""
        n = len(means)
        new = {
            "means": torch.as_tensor(means, dtype=torch.float32, device=self.device).reshape(n, 3),
            "quats": torch.as_tensor(quats, dtype=torch.float32, device=self.device).reshape(n, 4),
            "log_scales": torch.log(torch.as_tensor(scales, dtype=torch.float32, device=self.device).reshape(n, 2)),
            "colors": torch.as_tensor(colors, dtype=torch.float32, device=self.device).reshape(n, 3).clamp(0, 1),
            "opacity_logits": _logit(torch.as_tensor(opacities, dtype=torch.float32, device=self.device).reshape(n)),
        }
        with torch.no_grad():
            for name in PARAMS:
                self.params[name] = torch.cat([self.params[name].detach(), new[name]]).requires_grad_(True)
                self._m[name] = torch.cat([self._m[name], torch.zeros_like(new[name])])
                self._v[name] = torch.cat([self._v[name], torch.zeros_like(new[name])])
        self._steps = torch.cat([self._steps, torch.zeros(n, device=self.device)])
        ids = np.arange(self.next_id, self.next_id + n, dtype=np.int64)
        self.next_id += n
        self.ids = np.concatenate([self.ids, ids])
        self.active = np.concatenate([self.active, np.ones(n, dtype=bool)])
        self.t_c = np.concatenate([self.t_c, np.full(n, keyframe_id, dtype=np.int64)])
        self.t_l = np.concatenate([self.t_l, np.full(n, keyframe_id, dtype=np.int64)])
        self.d_c = np.concatenate([self.d_c, np.asarray(d_c, dtype=np.float32).reshape(n)])
        return ids

    def remove(self, mask: np.ndarray) -> np.ndarray:
        """Drop the rows where ``mask`` is true; returns their ids."""
        mask = np.asarray(mask, dtype=bool)
        keep_np = ~mask
        keep = torch.as_tensor(keep_np, device=self.device)
        removed = self.ids[mask]
        with torch.no_grad():
            for name in PARAMS:
                self.params[name] = self.params[name].detach()[keep].requires_grad_(True)
                self._m[name] = self._m[name][keep]
                self._v[name] = self._v[name][keep]
        self._steps = self._steps[keep]
        for attr in ("ids", "active", "t_c", "d_c", "t_l"):
            setattr(self, attr, getattr(self, attr)[keep_np])
        return removed

    # --- views -----------------------------------------------------------------------------

    def splats(self, rows: np.ndarray | None = None) -> Splats:
        """Renderer splats (activated values, differentiable) of the selected rows (bool mask or indices)."""
        p = self.params
        sel = slice(None) if rows is None else torch.as_tensor(rows, device=self.device)
        return Splats(
            means=p["means"][sel],
            quats=p["quats"][sel],
            scales=torch.exp(p["log_scales"][sel]),
            colors=p["colors"][sel],
            opacities=torch.sigmoid(p["opacity_logits"][sel]),
        )

    def world_means(self) -> np.ndarray:
        return self.params["means"].detach().cpu().numpy().copy()

    def export(self) -> SplatArrays:
        """The map as plain arrays (what map syncs carry and the front-end renders)."""
        with torch.no_grad():
            p = self.params
            q = p["quats"] / p["quats"].norm(dim=-1, keepdim=True)
            return SplatArrays(
                ids=self.ids.copy(),
                means=p["means"].cpu().numpy().copy(),
                quats=q.cpu().numpy(),
                scales=torch.exp(p["log_scales"]).cpu().numpy(),
                colors=p["colors"].cpu().numpy().copy(),
                opacities=torch.sigmoid(p["opacity_logits"]).cpu().numpy(),
                active=self.active.copy(),
                t_c=self.t_c.copy(),
                d_c=self.d_c.copy(),
                t_l=self.t_l.copy(),
            )

    # --- optimisation ----------------------------------------------------------------------

    def zero_grad(self) -> None:
        for p in self.params.values():
            p.grad = None

    @torch.no_grad()
    def adam_step(self, lrs: dict[str, float], betas=(0.9, 0.999), eps: float = 1e-15) -> int:
        """One Adam step on the rows that received a gradient (unseen splats keep still); returns their count.

        A row with a non-finite gradient in any parameter is left out of the step (its moments too), so a
        NaN/inf from one rendering never enters the map. On CPU the compiled kernel's ``sparse_adam`` does
        it in one pass over the rows; the torch code below is its reference (CUDA, no compiler)."""
        kernel = _compiled_adam(self.device)
        if kernel is not None:
            names = [n for n, p in self.params.items() if p.grad is not None]
            stepped = kernel.sparse_adam([self.params[n].detach() for n in names],
                                         [self.params[n].grad.contiguous() for n in names],
                                         [self._m[n] for n in names], [self._v[n] for n in names], self._steps,
                                         [float(lrs[n]) for n in names], float(betas[0]), float(betas[1]), float(eps))
            self.params["colors"].clamp_(0.0, 1.0)
            return int(stepped)
        return self._adam_step_torch(lrs, betas, eps)

    @torch.no_grad()
    def _adam_step_torch(self, lrs: dict[str, float], betas=(0.9, 0.999), eps: float = 1e-15) -> int:
        touched = torch.zeros(len(self), dtype=torch.bool, device=self.device)
        finite = torch.ones(len(self), dtype=torch.bool, device=self.device)
        for p in self.params.values():
            if p.grad is not None:
                g = p.grad.reshape(len(self), -1)
                touched |= (g != 0).any(dim=1)
                finite &= torch.isfinite(g).all(dim=1)
        touched &= finite
        if not bool(touched.any()):
            return 0
        self._steps[touched] += 1
        step = self._steps[touched]
        b1, b2 = betas
        for name, p in self.params.items():
            if p.grad is None:
                continue
            g = p.grad[touched]
            m = self._m[name][touched] * b1 + (1 - b1) * g
            v = self._v[name][touched] * b2 + (1 - b2) * g * g
            self._m[name][touched] = m
            self._v[name][touched] = v
            shape = (-1,) + (1,) * (g.dim() - 1)
            mhat = m / (1 - b1 ** step).reshape(shape)
            vhat = v / (1 - b2 ** step).reshape(shape)
            p[touched] -= lrs[name] * mhat / (vhat.sqrt() + eps)
        self.params["colors"].clamp_(0.0, 1.0)
        return int(touched.sum())

    @torch.no_grad()
    def transform_rows(self, rows: np.ndarray, T: torch.Tensor) -> None:
        """Rigidly move rows by per-row 4×4 world transforms ``T`` (R,4,4); their position and rotation moments are reset."""
        idx = torch.as_tensor(np.flatnonzero(rows) if rows.dtype == bool else rows, device=self.device)
        if len(idx) == 0:
            return
        means, quats = rigid_motion(self.params["means"][idx], self.params["quats"][idx], T.to(self.device, torch.float32))
        self.params["means"][idx], self.params["quats"][idx] = means, quats
        for name in ("means", "quats"):
            self._m[name][idx] = 0
            self._v[name][idx] = 0
