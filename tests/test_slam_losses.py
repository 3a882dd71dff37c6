"""Mapping and tracking losses against their definitions."""
from __future__ import annotations

import torch
import torch.nn.functional as F

from slam.losses import depth_to_normals, masked_depth_error, normal_mask, pixel_rays, ssim
from slam.types import Intrinsics

K = Intrinsics(40.0, 40.0, 19.5, 14.5, 40, 30)


def test_ssim_equals_the_dense_window_definition():
    torch.manual_seed(0)
    a = torch.rand(30, 40, 3)
    b = (a + 0.1 * torch.randn(30, 40, 3)).clamp(0, 1)
    g = torch.exp(-(torch.arange(11.0) - 5) ** 2 / (2 * 1.5**2))
    g = g / g.sum()
    w = (g[:, None] * g[None]).expand(3, 1, 11, 11)
    m = lambda t: F.conv2d(t, w, padding=5, groups=3)  # noqa: E731
    x, y = a.permute(2, 0, 1)[None], b.permute(2, 0, 1)[None]
    mx, my = m(x), m(y)
    sxx, syy, sxy = m(x * x) - mx * mx, m(y * y) - my * my, m(x * y) - mx * my
    ref = (((2 * mx * my + 1e-4) * (2 * sxy + 9e-4)) / ((mx * mx + my * my + 1e-4) * (sxx + syy + 9e-4))).mean()
    assert torch.allclose(ssim(a, b), ref, atol=1e-6)
    assert torch.allclose(ssim(a, a), torch.tensor(1.0))


def test_depth_normals_of_a_tilted_plane_face_the_camera():
    n_true = torch.tensor([0.3, -0.2, -1.0])
    n_true = n_true / n_true.norm()
    rays = pixel_rays(K)
    # plane n·X = -2: depth along each ray z = -2 / (n·d) with d = ray / ray_z
    d = rays / rays[..., 2:]
    depth = -2.0 / (d @ n_true)
    depth[:5, :5] = 0  # a hole: no normal there or next to it
    normals, ok = depth_to_normals(depth, K)
    assert not ok[:6, :5].any() and not ok[:5, :6].any() and ok[10:20, 10:30].all()
    assert torch.allclose(normals[ok], n_true.expand(int(ok.sum()), 3), atol=1e-4)
    assert normal_mask(normals, rays)[ok].all()  # they face the camera
    assert not normal_mask(-normals, rays)[ok].any()


def test_masked_depth_error_counts_only_masked_valid_pixels():
    rays = pixel_rays(K)
    normal = -rays
    opacity = torch.ones(30, 40)
    opacity[:, :20] = 0.5  # left half under-reconstructed: M_o drops it
    depth = torch.full((30, 40), 2.0)
    depth[0] = 0  # no measurement
    rendered = depth + 0.1
    e = masked_depth_error(rendered, depth, opacity, normal, rays, 0.95)
    assert abs(e - 0.1 * (29 * 20) / (30 * 40)) < 1e-6


def _grads(fn, *tensors):
    leaves = [t.clone().requires_grad_(True) for t in tensors]
    value = fn(*leaves)
    value.backward()
    return float(value.detach()), [t.grad for t in leaves]


def test_compiled_ssim_and_normal_loss_equal_the_autograd_graphs():
    """The kernel's SSIM and normal loss (value and gradients, the parts of its mapping loss) against the
    torch definitions."""
    import slam.losses as L
    from slam.render import build, cpu

    if not cpu.available():
        import pytest
        pytest.skip("compiled renderer unavailable")
    kernel = build.get()
    torch.manual_seed(0)
    a = torch.rand(30, 40, 3)
    b = (a * 0.8 + 0.1 * torch.rand(30, 40, 3)).clamp(0, 1)
    depth = 1 + 0.3 * torch.rand(30, 40)
    depth[5:9, 10:14] = 0
    normal = torch.randn(30, 40, 3)
    has = torch.rand(30, 40) > 0.1
    value, grad = kernel.ssim(a, b, L._gaussian_1d(), L.SSIM_C1, L.SSIM_C2, True)
    n_value, g_depth, g_normal = kernel.normal_loss(depth, normal, has, K.fx, K.fy, K.cx, K.cy, True)
    compiled = [(float(value), [grad]), (float(n_value), [g_depth, g_normal])]
    graph = [_grads(lambda x: L.ssim(x, b), a), _grads(lambda d, n: L.normal_loss(d, n, has, K), depth, normal)]
    for (v1, g1), (v2, g2) in zip(compiled, graph):
        assert abs(v1 - v2) < 1e-6
        for x, y in zip(g1, g2):
            assert torch.allclose(x, y, rtol=1e-4, atol=1e-5 * float(y.abs().max()))


def test_compiled_mapping_loss_equals_the_autograd_graph(monkeypatch):
    """The kernel's whole mapping loss of a view (value, gradients in colour, depth and normal) against the
    torch definition, with holes in the target depth, transparent pixels and an exact colour match."""
    import slam.losses as L
    from slam.render import cpu

    if not cpu.available():
        import pytest
        pytest.skip("compiled renderer unavailable")
    torch.manual_seed(1)
    color = torch.rand(30, 40, 3)
    color_r = (color * 0.8 + 0.1 * torch.rand(30, 40, 3)).clamp(0, 1)
    color_r[0, :5] = color[0, :5]  # no L1 gradient where the colours agree
    depth = 1 + 0.3 * torch.rand(30, 40)
    depth[5:9, 10:14] = 0
    depth_r = depth + 0.02 * torch.randn(30, 40)
    normal_r = torch.randn(30, 40, 3)
    opacity = torch.rand(30, 40)
    opacity[20:, :6] = 0  # no depth or normal loss there

    def loss(c, d, nr):
        return L.mapping_loss(c, d, nr, opacity, color, depth, K, 0.2, 0.5, 0.05)

    compiled = _grads(loss, color_r, depth_r, normal_r)
    monkeypatch.setattr(L, "_kernel", lambda: None)
    graph = _grads(loss, color_r, depth_r, normal_r)
    assert abs(compiled[0] - graph[0]) < 1e-6
    for x, y in zip(compiled[1], graph[1]):
        assert torch.allclose(x, y, rtol=1e-4, atol=1e-5 * float(y.abs().max()))


def test_compiled_tracking_loss_and_tangent_gradient_equal_autograd(monkeypatch):
    """The tracker's hand-made gradients: the kernel's tracking loss against autograd's, and
    ∂L/∂τ at τ = 0 from ∂L/∂T_cw against autograd through Exp(τ)·T_cw."""
    import slam.losses as L
    from slam.render.se3 import se3_exp
    from slam.tracking import tangent_gradient

    torch.manual_seed(1)
    color_r, color = torch.rand(30, 40, 3), torch.rand(30, 40, 3)
    depth_r, depth = 1 + torch.rand(30, 40), 1 + torch.rand(30, 40)
    depth[0] = 0
    normal, opacity, rays = -torch.rand(30, 40, 3), torch.rand(30, 40), pixel_rays(K)
    args = (color_r, depth_r, normal, opacity, color, depth, rays, (0.05, -0.02), 10.0, 0.3, 0.7)  # depth, colour masks
    fused = L.tracking_loss_and_grads(*args)
    monkeypatch.setattr(L, "_kernel", lambda: None)
    graph = L.tracking_loss_and_grads(*args)
    assert abs(fused[0] - graph[0]) < 1e-6
    assert torch.allclose(fused[1], graph[1], atol=1e-9) and torch.allclose(fused[2], graph[2], atol=1e-9)
    assert abs(fused[3] - graph[3]).max() < 1e-6

    weights = L.depth_noise_weights(depth, 1.5, 2)  # the depth term per pixel over its noise (Kinect: sigma ~ z^2)
    weighted = [L.tracking_loss_and_grads(*args, weights)]
    monkeypatch.undo()
    weighted.append(L.tracking_loss_and_grads(*args, weights))
    assert abs(weighted[0][0] - weighted[1][0]) < 1e-6
    assert torch.allclose(weighted[0][2], weighted[1][2], atol=1e-9)
    assert not torch.allclose(weighted[0][2], graph[2]) and torch.equal(weighted[0][1], graph[1])
    ones = torch.where(depth > 0, torch.ones_like(depth), torch.zeros_like(depth))
    assert all(torch.equal(a, b) for a, b in zip(L.tracking_loss_and_grads(*args, ones)[1:3], fused[1:3]))

    T = se3_exp(torch.tensor([0.1, -0.2, 0.3, 0.2, -0.1, 0.4], dtype=torch.float64))
    target = torch.randn(4, 4, dtype=torch.float64)
    tau = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    ((se3_exp(tau) @ T) * target).sum().backward()
    assert torch.allclose(torch.as_tensor(tangent_gradient(target.numpy(), T.numpy())), tau.grad, atol=1e-12)


def test_compiled_mapping_loss_has_the_same_bits_at_any_thread_count():
    """SSIM's blurs, the normal loss's per-pixel terms and the mapping loss's per-pixel passes run on the
    kernel's threads (an image large enough for them to); the value and every gradient keep their bits."""
    import slam.losses as L
    from slam.render import build, cpu

    if not cpu.available():
        import pytest
        pytest.skip("compiled renderer unavailable")
    kernel = build.get()
    torch.manual_seed(2)
    h, w = 120, 160
    color = torch.rand(h, w, 3)
    color_r = (color * 0.8 + 0.1 * torch.rand(h, w, 3)).clamp(0, 1)
    depth = 1 + 0.3 * torch.rand(h, w)
    depth[40:60, 10:50] = 0
    depth_r = depth + 0.02 * torch.randn(h, w)
    normal_r, opacity = torch.randn(h, w, 3), torch.rand(h, w)
    results = []
    try:
        for n in (1, 2, 3):
            kernel.set_threads(n)
            results.append(kernel.mapping_loss(color_r, depth_r, normal_r, opacity, color, depth, L._gaussian_1d(),
                                               L.SSIM_C1, L.SSIM_C2, K.fx, K.fy, K.cx, K.cy, 0.125, 0.5, 0.02, True))
    finally:
        kernel.set_threads(0)
    for other in results[1:]:
        for x, y in zip(results[0], other):
            assert torch.equal(x, y)


def test_depth_noise_weights_follow_the_sensor_noise():
    """(z_ref / z)^k, 1 at the reference depth, at most DEPTH_WEIGHT_MAX, 0 without depth, None when off."""
    import slam.losses as L

    depth = torch.tensor([[2.0, 1.0, 4.0], [0.0, 0.25, 2.0]])
    w = L.depth_noise_weights(depth, 2.0, 2)
    assert torch.equal(w, torch.tensor([[1.0, 4.0, 0.25], [0.0, L.DEPTH_WEIGHT_MAX, 1.0]]))
    assert torch.equal(L.depth_noise_weights(depth, 2.0, 1), torch.tensor([[1.0, 2.0, 0.5], [0.0, 4.0, 1.0]]))
    assert L.depth_noise_weights(depth, 2.0, 0) is None
