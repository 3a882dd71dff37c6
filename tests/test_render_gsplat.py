"""An independent oracle: gsplat's pure-PyTorch 2DGS projection and accumulation, in float64.

gsplat's conventions are switched to ours: its pixel centres sit at +0.5 (we shift cx, cy by 0.5),
its low-pass filter is centred on the 1σ box centre (we pass the projected centre), and its
compositing (two CUDA-only nerfacc scans, replaced here by a pure-torch stand-in) gets our α cap
0.99, 1/255 skip and 1e-4 early stop. Outputs and gradients (autograd through gsplat) must agree.
"""
import sys
import types

import pytest
import torch

gsplat_impl = pytest.importorskip("gsplat.cuda._torch_impl_2dgs")

from slam.render import Camera, Splats, render  # noqa: E402
from slam.render.scenes import look_at, quats_from_normals  # noqa: E402

W, H = 26, 20


def _render_weight_from_alpha(alphas, ray_indices, n_rays):
    """Front-to-back weights per ray with our conventions (pairs arrive sorted by ray, then depth)."""
    weights = torch.zeros_like(alphas)
    trans = torch.ones_like(alphas)
    alphas = torch.clamp_max(alphas, 0.99)
    for ray in torch.unique(ray_indices).tolist():
        idx = torch.nonzero(ray_indices == ray).squeeze(1)
        a = alphas[idx]
        a = torch.where(a >= 1.0 / 255.0, a, torch.zeros_like(a))
        t_incl = torch.cumprod(1.0 - a, 0)
        t_excl = torch.cat([t_incl.new_ones(1), t_incl[:-1]])
        alive = (t_incl >= 1e-4).to(a.dtype).detach()
        weights = weights.index_put((idx,), a * t_excl * alive)
        trans = trans.index_put((idx,), t_excl)
    return weights, trans


def _accumulate_along_rays(weights, values, ray_indices, n_rays):
    src = weights[:, None] if values is None else weights[:, None] * values
    return src.new_zeros((n_rays, src.shape[1])).index_add(0, ray_indices, src)


@pytest.fixture
def fake_nerfacc(monkeypatch):
    mod = types.ModuleType("nerfacc")
    mod.render_weight_from_alpha = _render_weight_from_alpha
    mod.accumulate_along_rays = _accumulate_along_rays
    monkeypatch.setitem(sys.modules, "nerfacc", mod)


def _scene(seed=7, n=24):
    g = torch.Generator().manual_seed(seed)
    eye = torch.tensor([0.3, -0.2, -0.4], dtype=torch.float64)
    T = look_at(eye.tolist(), (0.0, 0.1, 2.0), up=(0.0, -1.0, 0.0), dtype=torch.float64)
    means = torch.stack([torch.rand(n, generator=g, dtype=torch.float64) * 1.6 - 0.8,
                         torch.rand(n, generator=g, dtype=torch.float64) * 1.2 - 0.5,
                         1.5 + torch.rand(n, generator=g, dtype=torch.float64)], 1)
    # normals facing the camera (gsplat flips them so; ours are the splats' own t_n)
    view = (means - eye) / (means - eye).norm(dim=-1, keepdim=True)
    normals = -view + 0.6 * torch.randn((n, 3), generator=g, dtype=torch.float64)
    normals = torch.where(((normals * view).sum(-1, keepdim=True) < 0), normals, -normals)
    quats = quats_from_normals(normals, g)
    scales = 0.05 + 0.2 * torch.rand((n, 2), generator=g, dtype=torch.float64)
    colors = torch.rand((n, 3), generator=g, dtype=torch.float64)
    opacities = 0.3 + 0.69 * torch.rand(n, generator=g, dtype=torch.float64)
    cam = Camera(22.0, 23.0, 12.3, 9.6, W, H, T)
    return Splats(means, quats, scales, colors, opacities), cam


def _gsplat_render(s: Splats, cam: Camera):
    K = torch.tensor([[cam.fx, 0, cam.cx + 0.5], [0, cam.fy, cam.cy + 0.5], [0, 0, 1]], dtype=torch.float64)
    scales3 = torch.cat([s.scales, torch.ones_like(s.scales[:, :1])], 1)
    radii, _, depths, M, normals = gsplat_impl._fully_fused_projection_2dgs(
        s.means, s.quats, scales3, cam.world_to_camera[None], K[None], W, H)
    T_sl = M[0]  # K·[s_u t_uc, s_v t_vc, μ_c] (gsplat transposes it back before returning)
    centre = T_sl[:, :2, 2] / T_sl[:, 2:3, 2]  # our filter centre (the projected μ_c), in gsplat's pixel frame
    front = torch.nonzero(depths[0] > 0.01).squeeze(1)
    order = front[torch.argsort(depths[0, front].detach(), stable=True)]
    pix = torch.arange(W * H)
    gaussian_ids = order.repeat(W * H)
    pixel_ids = pix.repeat_interleave(order.numel())
    color, alpha, normal = gsplat_impl.accumulate_2dgs(
        centre[None], M, s.opacities[None], s.colors[None], normals, gaussian_ids, pixel_ids,
        torch.zeros_like(pixel_ids), W, H)
    return color[0], alpha[0, ..., 0], normal[0]


def _leaves(s: Splats, dtype):
    return Splats(*(t.detach().to(dtype).clone().requires_grad_(True)
                    for t in (s.means, s.quats, s.scales, s.colors, s.opacities)))


def _loss(color, opacity, normal):
    g = torch.Generator().manual_seed(0)
    weights = [torch.rand(t.shape, generator=g, dtype=torch.float64) for t in (color, opacity, normal)]
    return sum((t * w.to(t.dtype)).sum() for t, w in zip((color, opacity, normal), weights))


@pytest.mark.parametrize("backend", ["reference", "cpu"])
def test_gsplat_2dgs_agrees_with_our_renderer(fake_nerfacc, backend):
    base, cam = _scene()
    gs = _leaves(base, torch.float64)
    g_color, g_alpha, g_normal = _gsplat_render(gs, cam)
    assert g_alpha.max() > 0.9 and (g_alpha > 0).float().mean() > 0.5  # a real, overlapping scene
    _loss(g_color, g_alpha, g_normal).backward()

    dtype = torch.float64 if backend == "reference" else torch.float32
    ours = _leaves(base, dtype)
    cam_d = Camera(cam.fx, cam.fy, cam.cx, cam.cy, W, H, cam.world_to_camera.to(dtype))
    out = render(ours, cam_d, backend=backend)
    _loss(out.color, out.opacity, out.normal).backward()
    out_tol, grad_tol = (1e-10, 1e-9) if dtype == torch.float64 else (1e-5, 1e-4)
    for mine, theirs in ((out.color, g_color), (out.opacity, g_alpha), (out.normal, g_normal)):
        err = (mine.double() - theirs).abs().max() / theirs.abs().max()
        assert err < out_tol
    for name in ("means", "quats", "scales", "colors", "opacities"):
        mine, theirs = getattr(ours, name).grad.double(), getattr(gs, name).grad
        err = (mine - theirs).abs().max() / theirs.abs().max()
        assert err < grad_tol, (name, err.item())
