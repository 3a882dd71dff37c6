"""Synthetic splat scenes for the renderer's tests and benchmark: a furnished room seen from inside,
and a splat plane with known geometry."""
from __future__ import annotations

import math

import torch

from slam.geometry import rotmat_to_quat

from .types import Camera, Splats


def look_at(eye, target, up=(0.0, 0.0, 1.0), dtype=torch.float32) -> torch.Tensor:
    """World-to-camera (4,4) of a camera at ``eye`` looking at ``target`` (camera y points down)."""
    eye, target, up = (torch.tensor(v, dtype=torch.float64) for v in (eye, target, up))
    z = target - eye
    z = z / z.norm()
    x = torch.linalg.cross(z, up)
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    R = torch.stack([x, y, z])  # rows: camera axes in world
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T.to(dtype)


def kinect_camera(width: int, height: int, world_to_camera: torch.Tensor) -> Camera:
    """Kinect-like intrinsics (fx = fy = 525 at 640×480) scaled to width×height."""
    s = width / 640.0
    return Camera(525.0 * s, 525.0 * s, (width - 1) / 2.0, (height - 1) / 2.0, width, height, world_to_camera)


def quats_from_normals(normals: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """wxyz quaternions of rotations whose third column is ``normals``, random spin about it."""
    n = normals / normals.norm(dim=-1, keepdim=True)
    a = torch.randn(n.shape, generator=generator, dtype=n.dtype)
    tu = a - (a * n).sum(-1, keepdim=True) * n
    tu = tu / tu.norm(dim=-1, keepdim=True)
    tv = torch.linalg.cross(n, tu)
    R = torch.stack([tu, tv, n], dim=-1)
    return rotmat_to_quat(R)


def _room_boxes():
    """Axis-aligned boxes (lo, hi, inward) of a 6×5×3 m room (inward faces) and its furniture."""
    return [
        ((-3.0, -2.5, 0.0), (3.0, 2.5, 3.0), True),  # the room itself
        ((-2.5, -2.0, 0.0), (-0.9, -1.2, 0.75), False),  # table
        ((1.2, 1.5, 0.0), (2.6, 2.4, 2.0), False),  # cupboard
        ((0.5, -2.3, 0.0), (1.5, -1.5, 0.45), False),  # bed / sofa
        ((-1.8, 1.0, 0.0), (-1.2, 1.6, 1.1), False),  # column / plant
    ]


def room_scene(n: int, seed: int = 0, dtype=torch.float32) -> Splats:
    """``n`` splats on the faces of a furnished room, oriented with the surfaces, sized to cover them."""
    g = torch.Generator().manual_seed(seed)
    faces = []  # (origin, edge a, edge b, normal)
    for lo, hi, inward in _room_boxes():
        lo, hi = torch.tensor(lo, dtype=torch.float64), torch.tensor(hi, dtype=torch.float64)
        for axis in range(3):
            for side in (0, 1):
                if not inward and axis == 2 and side == 0:
                    continue  # furniture stands on the floor
                o = lo.clone()
                o[axis] = (lo if side == 0 else hi)[axis]
                a, b = [(i) for i in range(3) if i != axis]
                ea, eb = torch.zeros(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
                ea[a], eb[b] = hi[a] - lo[a], hi[b] - lo[b]
                nrm = torch.zeros(3, dtype=torch.float64)
                nrm[axis] = (1.0 if side == 1 else -1.0) * (-1.0 if inward else 1.0)
                faces.append((o, ea, eb, nrm))
    areas = torch.tensor([float(ea.norm() * eb.norm()) for _, ea, eb, _ in faces], dtype=torch.float64)
    face = torch.multinomial(areas / areas.sum(), n, replacement=True, generator=g)
    st = torch.rand((n, 2), generator=g, dtype=torch.float64)
    O = torch.stack([f[0] for f in faces])[face]  # noqa: E741  (the triangles' origins, as EA and EB are their edges)
    EA = torch.stack([f[1] for f in faces])[face]
    EB = torch.stack([f[2] for f in faces])[face]
    N = torch.stack([f[3] for f in faces])[face]
    means = O + st[:, :1] * EA + st[:, 1:] * EB + 0.002 * torch.randn((n, 1), generator=g, dtype=torch.float64) * N
    spacing = math.sqrt(float(areas.sum()) / n)
    scales = spacing * (0.3 + 0.3 * torch.rand((n, 2), generator=g, dtype=torch.float64))
    phase = torch.tensor([1.3, 2.1, 0.7], dtype=torch.float64)
    colors = 0.5 + 0.4 * torch.sin(3.0 * means @ torch.randn((3, 3), generator=g, dtype=torch.float64) + phase)
    opacities = 0.6 + 0.39 * torch.rand(n, generator=g, dtype=torch.float64)
    quats = quats_from_normals(N, g)
    return Splats(means.to(dtype), quats.to(dtype), scales.to(dtype), colors.clamp(0, 1).to(dtype), opacities.to(dtype))


def room_camera(width: int, height: int, dtype=torch.float32) -> Camera:
    """A camera inside the room looking at a corner with furniture (about a fifth of the room in view)."""
    return kinect_camera(width, height, look_at((-0.5, 0.3, 1.5), (2.0, 2.0, 1.0), dtype=dtype))


def random_scene(n: int, seed: int, dtype=torch.float64, depth=(1.5, 3.0), spread=0.8,
                 scale=(0.03, 0.25)) -> Splats:
    """``n`` randomly placed and oriented splats in front of the identity camera (looking along +z)."""
    g = torch.Generator().manual_seed(seed)
    z = depth[0] + (depth[1] - depth[0]) * torch.rand(n, generator=g, dtype=torch.float64)
    xy = spread * (2 * torch.rand((n, 2), generator=g, dtype=torch.float64) - 1) * z[:, None] * 0.5
    means = torch.cat([xy, z[:, None]], 1)
    quats = torch.randn((n, 4), generator=g, dtype=torch.float64)
    scales = scale[0] + (scale[1] - scale[0]) * torch.rand((n, 2), generator=g, dtype=torch.float64)
    colors = torch.rand((n, 3), generator=g, dtype=torch.float64)
    opacities = 0.2 + 0.79 * torch.rand(n, generator=g, dtype=torch.float64)
    return Splats(means.to(dtype), quats.to(dtype), scales.to(dtype), colors.to(dtype), opacities.to(dtype))


def decision_margins(splats: Splats, camera: Camera) -> dict[str, float]:
    """Smallest relative distance of any pair to each discrete decision of the renderer: α vs 1/255,
    transmittance vs 1e-4, the 3D-vs-low-pass switch, and the depths of two splats that meet on a pixel (their order).
    Float32 and float64 may decide such a pair differently, so tests that compare precisions use
    scenes with a margin."""
    from . import reference as ref

    s = Splats(*(t.detach().double() for t in (splats.means, splats.quats, splats.scales, splats.colors,
                                                 splats.opacities)))
    with torch.no_grad():
        proj = ref.project(s, camera, camera.world_to_camera.double())
        splat, pixel, px, py = ref._pairs(proj, int(camera.width))
        x, y = px.double()[:, None], py.double()[:, None]
        p = proj.A[splat] * x + proj.B[splat] * y + proj.C[splat]
        rho3 = (p[:, 0] ** 2 + p[:, 1] ** 2) / p[:, 2] ** 2
        rho2 = ref.FILTER_INV_SQUARE * ((torch.cat([x, y], 1) - proj.center[splat]) ** 2).sum(-1)
        alpha = torch.clamp_max(s.opacities[splat] * torch.exp(-0.5 * torch.minimum(rho3, rho2)), ref.ALPHA_MAX)
        margins = {"alpha": (alpha - ref.ALPHA_MIN).abs() / ref.ALPHA_MIN}
        ok = alpha >= ref.ALPHA_MIN
        margins["lowpass"] = ((rho3 - rho2).abs() / rho2.clamp_min(1e-12))[ok]
        a, pix = alpha[ok], pixel[ok]
        log1m = torch.log1p(-a)
        t_incl = torch.exp(ref._exclusive_log_transmittance(log1m, pix) + log1m)
        margins["transmittance"] = (t_incl - ref.T_MIN).abs() / ref.T_MIN
        z = proj.depth[splat[ok]]  # pairs are in (pixel, depth) order
        same = pix[1:] == pix[:-1]
        margins["depth_order"] = ((z[1:] - z[:-1]) / z[1:])[same]
        return {k: float(m.min()) if m.numel() else float("inf") for k, m in margins.items()}
