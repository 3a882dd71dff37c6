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
