"""The PyTorch reference renderer: readable, vectorised, differentiable by autograd — the oracle.

Semantics (shared by the compiled kernel, which gets these constants from here):
- Splat k in camera space: centre μ_c, axes t_uc, t_vc, normal t_nc = R_cw·R. Its homography
  T = K·[s_u t_uc, s_v t_vc, μ_c] maps (u, v, 1) to homogeneous pixels; rows r0, r1, r2.
- Ray–splat intersection without a matrix inverse: the pixel (x, y) ray meets the splat plane at
  (u, v, 1) ∝ p = (x r2 − r0) × (y r2 − r1) = x·(r1×r2) + y·(r2×r0) + r0×r1, and the intersection
  depth is z = det(T) / p_2.
- G = exp(−ρ/2), ρ = min(u² + v², 2·|pixel − projected centre|²): the screen-space low-pass fallback
  keeps edge-on splats at least a pixel wide; where it wins, z is the centre depth.
- α = min(0.99, o·G); pairs with α < 1/255 are skipped; front-to-back in order of centre depth;
  a pixel stops before the splat that would take its transmittance below 1e-4.
- Culling first: the centre is in front of NEAR, and the whole α ≥ 1/255 disc is in front of the
  camera plane (else its projection is unbounded); the pixel box is the exact α ≥ 1/255 support.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .types import Camera, RenderOutput, Splats

NEAR = 0.01
ALPHA_MAX = 0.99
ALPHA_MIN = 1.0 / 255.0
T_MIN = 1e-4
FILTER_INV_SQUARE = 2.0


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (N,4) wxyz → rotation matrices (N,3,3)."""
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(q.shape[:-1] + (3, 3))


@dataclass
class Projection:
    """Per-splat screen-space quantities (differentiable) and the culling result (not)."""

    A: torch.Tensor  # (N,3) r1×r2: p = A x + B y + C
    B: torch.Tensor
    C: torch.Tensor
    det: torch.Tensor  # (N,) det T: intersection depth z = det / p_2
    center: torch.Tensor  # (N,2) projected centre, for the low-pass filter
    depth: torch.Tensor  # (N,) centre depth μ_c.z, the blending order
    normal: torch.Tensor  # (N,3) t_nc
    visible: torch.Tensor  # (N,) bool
    box: torch.Tensor  # (N,4) int64 xmin, xmax, ymin, ymax (inclusive) where visible


def support_box(Tu, Tv, Tw, opacities, width: int, height: int):
    """Pixel box of the α ≥ ALPHA_MIN (1/255) support (3D ellipse ∪ low-pass disc) and the visibility mask.

    Computed in float64 from detached inputs; the kernel does the same in double.
    """
    Tu, Tv, Tw = Tu.double(), Tv.double(), Tw.double()
    lnv = torch.log((1.0 / ALPHA_MIN) * opacities.double())  # 1 / (1/255) is 255 exactly
    r3 = 2.0 * lnv  # u² + v² bound of the ellipse part

    def dual(i, j):
        return r3 * (Tu[:, i] * Tu[:, j] + Tv[:, i] * Tv[:, j]) - Tw[:, i] * Tw[:, j]

    d22 = dual(2, 2)
    safe = torch.where(d22 < 0, d22, -torch.ones_like(d22))
    r2 = torch.sqrt(lnv.clamp_min(0.0))  # radius of the low-pass disc
    cz = torch.where(Tw[:, 2] > NEAR, Tw[:, 2], torch.ones_like(d22))
    lims = []
    for axis, size in ((0, width), (1, height)):
        c = dual(axis, 2) / safe
        half = torch.sqrt((c * c - dual(axis, axis) / safe).clamp_min(0.0))
        centre = Tw[:, axis] / cz
        pad = 0.01 + 1e-3 * torch.maximum(half, r2)
        lo = torch.minimum(c - half, centre - r2) - pad
        hi = torch.maximum(c + half, centre + r2) + pad
        lo = torch.nan_to_num(lo, nan=float(size), posinf=float(size), neginf=-1.0).clamp(-1.0, float(size))
        hi = torch.nan_to_num(hi, nan=-1.0, posinf=float(size), neginf=-1.0).clamp(-1.0, float(size))
        lims += [torch.ceil(lo).clamp_min(0).long(), torch.floor(hi).clamp_max(size - 1).long()]
    box = torch.stack(lims, dim=-1)
    visible = ((Tw[:, 2] > NEAR) & (lnv > 0) & (d22 < 0)
               & (box[:, 0] <= box[:, 1]) & (box[:, 2] <= box[:, 3]))
    return box, visible


def project(splats: Splats, camera: Camera, world_to_camera: torch.Tensor) -> Projection:
    R_cw, t_cw = world_to_camera[:3, :3], world_to_camera[:3, 3]
    q = splats.quats / splats.quats.norm(dim=-1, keepdim=True)
    R_c = R_cw @ quat_to_rotmat(q)
    mu_c = splats.means @ R_cw.T + t_cw
    K = torch.tensor([[camera.fx, 0.0, camera.cx], [0.0, camera.fy, camera.cy], [0.0, 0.0, 1.0]],
                     dtype=mu_c.dtype, device=mu_c.device)
    Tu = (R_c[:, :, 0] * splats.scales[:, 0:1]) @ K.T
    Tv = (R_c[:, :, 1] * splats.scales[:, 1:2]) @ K.T
    Tw = mu_c @ K.T
    T = torch.stack([Tu, Tv, Tw], dim=-1)  # (N,3,3), columns Tu Tv Tw
    r0, r1, r2 = T[:, 0], T[:, 1], T[:, 2]
    A, B, C = torch.cross(r1, r2, dim=-1), torch.cross(r2, r0, dim=-1), torch.cross(r0, r1, dim=-1)
    with torch.no_grad():
        box, visible = support_box(Tu, Tv, Tw, splats.opacities, int(camera.width), int(camera.height))
    zsafe = torch.where(visible, Tw[:, 2], torch.ones_like(Tw[:, 2]))
    return Projection(A=A, B=B, C=C, det=(r0 * A).sum(-1), center=Tw[:, :2] / zsafe[:, None],
                      depth=Tw[:, 2], normal=R_c[:, :, 2], visible=visible, box=box)


def _pairs(proj: Projection, width: int):
    """(splat, pixel) pairs of every visible splat's box, in (pixel, centre depth) order."""
    vis = torch.nonzero(proj.visible).squeeze(1)
    order = vis[torch.sort(proj.depth.detach()[vis], stable=True).indices]
    box = proj.box[order]
    bw = box[:, 1] - box[:, 0] + 1
    counts = bw * (box[:, 3] - box[:, 2] + 1)
    splat = torch.repeat_interleave(order, counts)
    start = torch.repeat_interleave(torch.cumsum(counts, 0) - counts, counts)
    local = torch.arange(splat.numel(), device=splat.device) - start
    bwp = torch.repeat_interleave(bw, counts)
    px = torch.repeat_interleave(box[:, 0], counts) + local % bwp
    py = torch.repeat_interleave(box[:, 2], counts) + local // bwp
    pixel = py * width + px
    pixel, perm = torch.sort(pixel, stable=True)
    return splat[perm], pixel, px[perm], py[perm]


def _pair_alpha(proj: Projection, opacities, splat, px, py):
    """α, intersection depth and validity of each pair (differentiable where the inputs are)."""
    x = px.to(proj.A.dtype)[:, None]
    y = py.to(proj.A.dtype)[:, None]
    p = proj.A[splat] * x + proj.B[splat] * y + proj.C[splat]
    p2 = p[:, 2]
    ok = p2 != 0
    p2s = torch.where(ok, p2, torch.ones_like(p2))
    rho3 = (p[:, 0] ** 2 + p[:, 1] ** 2) / p2s ** 2
    d = torch.cat([x, y], dim=1) - proj.center[splat]
    rho2 = FILTER_INV_SQUARE * (d ** 2).sum(-1)
    rho = torch.minimum(rho3, rho2)
    alpha = torch.clamp_max(opacities[splat] * torch.exp(-0.5 * rho), ALPHA_MAX)
    z = torch.where(rho3 <= rho2, proj.det[splat] / p2s, proj.depth[splat])
    return alpha, z, ok & (alpha >= ALPHA_MIN)


def _exclusive_log_transmittance(log1m: torch.Tensor, pixel: torch.Tensor) -> torch.Tensor:
    """Σ log(1 − α) of the earlier pairs of the same pixel, in float64 (a float32 running sum over
    a million pairs loses the per-pixel values)."""
    cs = torch.cumsum(log1m.double(), 0)
    incl_start = torch.ones_like(pixel, dtype=torch.bool)
    incl_start[1:] = pixel[1:] != pixel[:-1]
    first = torch.cummax(torch.where(incl_start, torch.arange(pixel.numel(), device=pixel.device),
                                     torch.zeros_like(pixel)), 0).values
    base = torch.cat([cs.new_zeros(1), cs])[first]
    return cs - base - log1m.double()


def render_reference(splats: Splats, camera: Camera, world_to_camera: torch.Tensor) -> RenderOutput:
    """Render with plain PyTorch ops; gradients come from autograd."""
    W, H = int(camera.width), int(camera.height)
    proj = project(splats, camera, world_to_camera)
    with torch.no_grad():
        splat, pixel, px, py = _pairs(proj, W)
        alpha, _, ok = _pair_alpha(proj, splats.opacities, splat, px, py)
        splat, pixel, px, py, alpha = splat[ok], pixel[ok], px[ok], py[ok], alpha[ok]
        log1m = torch.log1p(-alpha)
        t_incl = torch.exp(_exclusive_log_transmittance(log1m, pixel) + log1m.double())
        keep = t_incl >= T_MIN  # monotone along a pixel: the early stop
        splat, pixel, px, py = splat[keep], pixel[keep], px[keep], py[keep]

    alpha, z, _ = _pair_alpha(proj, splats.opacities, splat, px, py)
    trans = torch.exp(_exclusive_log_transmittance(torch.log1p(-alpha), pixel)).to(alpha.dtype)
    w = alpha * trans

    def accumulate(values: torch.Tensor) -> torch.Tensor:
        out = values.new_zeros((H * W,) + values.shape[1:])
        return out.index_add(0, pixel, values)

    opacity = accumulate(w)
    color = accumulate(w[:, None] * splats.colors[splat])
    depth_sum = accumulate(w * z)
    normal = accumulate(w[:, None] * proj.normal[splat])
    hit = opacity > 0
    depth = torch.where(hit, depth_sum / torch.where(hit, opacity, torch.ones_like(opacity)),
                        torch.zeros_like(opacity))
    contribution = w.detach().new_zeros(len(splats)).index_add(0, splat, w.detach())
    return RenderOutput(color=color.reshape(H, W, 3), depth=depth.reshape(H, W), normal=normal.reshape(H, W, 3),
                        opacity=opacity.reshape(H, W), contribution=contribution, visible=proj.visible)
