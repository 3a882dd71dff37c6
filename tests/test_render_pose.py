"""The pose gradient: against central finite differences, and good enough to recover a pose."""
import math

import pytest
import torch

from slam.render import Camera, render, se3_exp
from slam.render.se3 import perturb_pose
from slam.render.scenes import decision_margins, random_scene, room_camera, room_scene


def _loss(out, seed=0):
    g = torch.Generator().manual_seed(seed)
    total = 0
    for n in ("color", "depth", "normal", "opacity"):
        t = getattr(out, n)
        total = total + (t * torch.rand(t.shape, generator=g, dtype=torch.float64).to(t.dtype)).sum()
    return total


@pytest.mark.parametrize("backend", ["reference", "cpu"])
def test_pose_gradient_matches_central_differences(backend):
    s64 = random_scene(120, seed=19, dtype=torch.float64)
    cam = Camera(40.0, 40.0, 34.5, 22.0, 70, 45, torch.eye(4, dtype=torch.float64))
    assert min(decision_margins(s64, cam).values()) > 1e-4  # ±h moves no pair across a decision
    tau0 = torch.tensor([0.01, -0.02, 0.015, 0.02, 0.01, -0.015], dtype=torch.float64)
    h = 1e-7
    fd = torch.zeros(6, dtype=torch.float64)
    with torch.no_grad():
        for i in range(6):
            e = torch.zeros(6, dtype=torch.float64)
            e[i] = h
            fd[i] = (_loss(render(s64, cam, tau=tau0 + e, backend="reference"))
                     - _loss(render(s64, cam, tau=tau0 - e, backend="reference"))) / (2 * h)
    dtype = torch.float64 if backend == "reference" else torch.float32
    s = random_scene(120, seed=19, dtype=dtype)
    c = Camera(cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height, cam.world_to_camera.to(dtype))
    tau = tau0.to(dtype).requires_grad_(True)
    _loss(render(s, c, tau=tau, backend=backend)).backward()
    rel = ((tau.grad.double() - fd).abs().max() / fd.abs().max()).item()
    assert rel < (1e-6 if dtype == torch.float64 else 1e-4)


def _pose_error(T, T_true):
    E = T.double() @ torch.linalg.inv(T_true.double())
    R = E[:3, :3]
    skew = torch.stack([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]).norm() / 2
    angle = math.degrees(math.atan2(float(skew), (float(torch.trace(R)) - 1) / 2))
    return float(E[:3, 3].norm()), angle


def test_adam_on_tau_recovers_a_pose_2cm_1deg_off():
    s = room_scene(8000, seed=1)
    target_cam = room_camera(96, 72)
    with torch.no_grad():
        target = render(s, target_cam)
    mask = (target.opacity > 0.95).float()
    axis = torch.tensor([0.3, -0.8, 0.5])
    start = se3_exp(torch.cat([torch.tensor([0.012, -0.01, 0.0125]),
                               math.radians(1.0) * axis / axis.norm()])) @ target_cam.world_to_camera
    t0, a0 = _pose_error(start, target_cam.world_to_camera)
    assert abs(t0 - 0.02) < 1e-3 and abs(a0 - 1.0) < 1e-3
    cam = Camera(target_cam.fx, target_cam.fy, target_cam.cx, target_cam.cy, 96, 72, start)
    tau = torch.zeros(6, requires_grad=True)
    opt = torch.optim.Adam([tau], lr=4e-3)
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=0.975)
    for _ in range(120):
        opt.zero_grad()
        out = render(s, cam, tau=tau)
        loss = (mask[..., None] * (out.color - target.color).abs()).mean() + (mask * (out.depth - target.depth).abs()).mean()
        loss.backward()
        opt.step()
        sched.step()
    t, a = _pose_error(se3_exp(tau.detach()) @ start, target_cam.world_to_camera)
    assert t < 1e-3 and a < 0.05, (t, a)


@pytest.mark.parametrize("size", [1e-4, 0.03, 0.5, 2.0])  # below and above the series' θ² bound (1e-2)
def test_perturb_pose_is_se3_exp_times_the_pose_with_its_gradients(size):
    """render(tau=...)'s Exp(τ)·T: one autograd node in closed form, against the autograd of se3_exp and
    against central differences (gradcheck), for τ and for the pose it perturbs."""
    g = torch.Generator().manual_seed(int(size * 1e4))
    tau = (torch.randn(6, generator=g, dtype=torch.float64) * size).requires_grad_(True)
    T = se3_exp(torch.randn(6, generator=g, dtype=torch.float64)).requires_grad_(True)
    assert torch.autograd.gradcheck(perturb_pose, (tau, T), eps=1e-6, atol=1e-8)
    weights = torch.randn(4, 4, generator=g, dtype=torch.float64)
    (perturb_pose(tau, T) * weights).sum().backward()
    g_tau, g_T = tau.grad.clone(), T.grad.clone()
    tau.grad = T.grad = None
    (se3_exp(tau) @ T * weights).sum().backward()
    assert torch.allclose(perturb_pose(tau, T), se3_exp(tau) @ T, rtol=0, atol=1e-15)
    assert torch.allclose(g_tau, tau.grad, rtol=0, atol=1e-14)
    assert torch.allclose(g_T, T.grad, rtol=0, atol=1e-14)


def test_perturb_pose_keeps_the_pose_dtype_and_checks_the_twist():
    T = torch.eye(4, dtype=torch.float32)
    out = perturb_pose(torch.zeros(6, dtype=torch.float64, requires_grad=True), T)
    assert out.dtype == torch.float32 and torch.equal(out, T)
    with pytest.raises(ValueError, match="shape"):
        perturb_pose(torch.zeros(3), T)
