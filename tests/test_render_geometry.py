"""Geometric truths of the 2DGS renderer, for every backend: true depth, plane normals,
multi-view depth consistency, opacity bounds, Σ C_k = Σ opacity, empty scenes, the pose perturbation."""
import math

import pytest
import torch

from slam.render import Camera, Splats, render, se3_exp
from slam.render.scenes import look_at, quats_from_normals, random_scene

BACKENDS = ["reference", "cpu"]


def _dtype(backend):
    return torch.float64 if backend == "reference" else torch.float32


def _camera(width, height, T, dtype, f=60.0):
    return Camera(f, f, (width - 1) / 2, (height - 1) / 2, width, height, T.to(dtype))


@pytest.mark.parametrize("backend", BACKENDS)
def test_fronto_parallel_splat_renders_its_depth_at_its_centre(backend):
    dt = _dtype(backend)
    cam = _camera(33, 25, torch.eye(4), dt)
    z, i, j = 2.3, 20, 7  # centre on pixel (20, 7)
    mean = torch.tensor([[(i - cam.cx) * z / cam.fx, (j - cam.cy) * z / cam.fy, z]], dtype=dt)
    s = Splats(mean, torch.tensor([[1.0, 0, 0, 0]], dtype=dt), torch.tensor([[0.1, 0.05]], dtype=dt),
               torch.tensor([[0.2, 0.5, 0.9]], dtype=dt), torch.tensor([0.8], dtype=dt))
    out = render(s, cam, backend=backend)
    tol = 1e-10 if dt == torch.float64 else 1e-5
    assert abs(out.depth[j, i].item() - z) < tol * z
    assert abs(out.opacity[j, i].item() - 0.8) < tol
    assert torch.allclose(out.color[j, i], 0.8 * torch.tensor([0.2, 0.5, 0.9], dtype=dt), atol=tol)
    assert torch.allclose(out.normal[j, i], torch.tensor([0, 0, 0.8], dtype=dt), atol=tol)
    # elsewhere the disc is a plane at depth z too: every hit pixel renders z
    hit = out.opacity > 0
    assert hit.sum() > 20
    assert torch.allclose(out.depth[hit], torch.full_like(out.depth[hit], z), atol=1e-4 * z)
    assert bool(out.visible[0]) and out.contribution[0] > 0


def _plane_splats(point, normal, dt, n_side=48, extent=2.4, seed=0):
    """A dense grid of splats lying exactly on the plane through ``point`` with ``normal``."""
    g = torch.Generator().manual_seed(seed)
    n = torch.tensor(normal, dtype=torch.float64)
    n = n / n.norm()
    q = quats_from_normals(n.expand(n_side * n_side, 3).clone(), g)
    a = torch.linalg.cross(n, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    a = a / a.norm()
    b = torch.linalg.cross(n, a)
    s = torch.linspace(-extent, extent, n_side, dtype=torch.float64)
    uu, vv = torch.meshgrid(s, s, indexing="ij")
    means = torch.tensor(point, dtype=torch.float64) + uu.reshape(-1, 1) * a + vv.reshape(-1, 1) * b
    scale = torch.full((n_side * n_side, 2), 2 * extent / n_side, dtype=torch.float64)
    colors = torch.rand((n_side * n_side, 3), generator=g, dtype=torch.float64)
    return Splats(means.to(dt), q.to(dt), scale.to(dt), colors.to(dt), torch.full((n_side * n_side,), 0.95, dtype=dt)), n


@pytest.mark.parametrize("backend", BACKENDS)
def test_plane_renders_its_normal_and_the_same_depth_from_two_viewpoints(backend):
    dt = _dtype(backend)
    X = (0.1, -0.2, 0.05)  # a surface point on the plane
    splats, n = _plane_splats(X, (0.3, -0.2, 1.0), dt)
    W, H = 41, 31  # odd sizes: the look-at target lies on the centre pixel
    for eye in [(0.4, 0.1, 2.2), (-0.9, -0.7, 1.6)]:
        T = look_at(eye, X, up=(0.0, 1.0, 0.0), dtype=torch.float64)
        cam = _camera(W, H, T, dt)
        out = render(splats, cam, backend=backend)
        cx, cy = W // 2, H // 2
        # the centre pixel sees X: its depth is the distance along the optical axis
        true_depth = torch.linalg.norm(torch.tensor(X, dtype=torch.float64) - torch.tensor(eye, dtype=torch.float64))
        tol = 1e-6 if dt == torch.float64 else 2e-5
        assert abs(out.depth[cy, cx].item() - true_depth.item()) < tol * true_depth.item()
        # every well-covered pixel back-projects onto the plane, with the plane's normal
        full = out.opacity > 0.99
        assert full.float().mean() > 0.5
        ys, xs = torch.nonzero(full, as_tuple=True)
        d = out.depth[full].double()
        pc = torch.stack([(xs - cam.cx) / cam.fx * d, (ys - cam.cy) / cam.fy * d, d], -1)
        pw = (pc - T[:3, 3]) @ T[:3, :3]
        off_plane = ((pw - torch.tensor(X, dtype=torch.float64)) @ n).abs()
        assert off_plane.max() < (1e-6 if dt == torch.float64 else 1e-4)
        n_cam = T[:3, :3] @ n
        rendered = out.normal[full].double() / out.opacity[full].double()[:, None]
        assert (rendered @ n_cam).min() > 1 - 1e-6


@pytest.mark.parametrize("backend", BACKENDS)
def test_opacity_is_bounded_and_contributions_sum_to_it(backend):
    dt = _dtype(backend)
    s = random_scene(150, seed=3, dtype=dt)
    out = render(s, _camera(48, 36, torch.eye(4), dt, f=40.0), backend=backend)
    assert out.opacity.min() >= 0 and out.opacity.max() <= 1
    assert out.opacity.max() > 0.9
    rel = 1e-10 if dt == torch.float64 else 1e-5
    assert abs(out.contribution.sum().item() - out.opacity.sum().item()) <= rel * out.opacity.sum().item()
    assert not bool(((out.contribution > 0) & ~out.visible).any())
    assert out.contribution.shape == (150,) and out.visible.dtype == torch.bool


@pytest.mark.parametrize("backend", BACKENDS)
def test_empty_scenes_render_empty_images(backend):
    dt = _dtype(backend)
    cam = _camera(20, 10, torch.eye(4), dt)
    z = torch.zeros((0, 3), dtype=dt)
    empty = Splats(z, torch.zeros((0, 4), dtype=dt), torch.zeros((0, 2), dtype=dt), z.clone(), torch.zeros(0, dtype=dt))
    out = render(empty, cam, backend=backend)
    assert out.color.shape == (10, 20, 3) and out.depth.shape == (10, 20) and out.normal.shape == (10, 20, 3)
    assert out.opacity.abs().sum() == 0 and out.contribution.shape == (0,)
    behind = random_scene(20, seed=1, dtype=dt)
    behind.means = -behind.means  # all behind the camera
    out = render(behind, cam, backend=backend)
    assert out.opacity.abs().sum() == 0 and not bool(out.visible.any())


@pytest.mark.parametrize("backend", BACKENDS)
def test_tau_perturbs_the_pose_on_the_left_and_gradients_reach_every_input(backend):
    dt = _dtype(backend)
    s = random_scene(60, seed=5, dtype=dt)
    T = torch.eye(4, dtype=dt)
    tau = torch.tensor([0.02, -0.01, 0.03, 0.01, -0.02, 0.015], dtype=dt)
    moved = render(s, _camera(40, 30, se3_exp(tau) @ T, dt), backend=backend)
    leaves = [s.means, s.quats, s.scales, s.colors, s.opacities]
    for t in leaves:
        t.requires_grad_(True)
    tau.requires_grad_(True)
    out = render(s, _camera(40, 30, T, dt), tau=tau, backend=backend)
    for name in ("color", "depth", "normal", "opacity"):
        assert torch.allclose(getattr(out, name), getattr(moved, name), atol=1e-5)
    loss = out.color.sum() + out.depth.sum() + out.normal.sum() + out.opacity.sum()
    loss.backward()
    for t in leaves + [tau]:
        assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0
    # each output alone carries gradient to the pose
    for name in ("color", "depth", "normal", "opacity"):
        tau.grad = None
        out = render(s, _camera(40, 30, T, dt), tau=tau, backend=backend)
        getattr(out, name).sum().backward()
        assert tau.grad.abs().sum() > 0, name
    assert math.isfinite(loss.item())
