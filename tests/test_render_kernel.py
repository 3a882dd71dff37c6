"""The compiled CPU kernel against the float64 PyTorch reference: outputs, gradients (the pose's
included), the tracking path, partial output gradients, determinism, and the build fallback."""
import logging

import pytest
import torch

from slam.render import Camera, Splats, build, render
from slam.render.scenes import decision_margins, random_scene, room_camera, room_scene

OUTPUTS = ("color", "depth", "normal", "opacity")
PARAMS = ("means", "quats", "scales", "colors", "opacities")


def _scenes():
    yield "random", random_scene(120, seed=11, dtype=torch.float32), Camera(40.0, 40.0, 34.5, 22.0, 70, 45, torch.eye(4))
    yield "room", room_scene(3000, seed=0), room_camera(64, 48)


SCENES = {name: (s, c) for name, s, c in _scenes()}


def _as(s: Splats, cam: Camera, dtype, grad=True):
    leaves = Splats(*(getattr(s, n).detach().to(dtype).clone().requires_grad_(grad) for n in PARAMS))
    return leaves, Camera(cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height, cam.world_to_camera.to(dtype))


def _weighted(out, names=OUTPUTS, seed=0):
    g = torch.Generator().manual_seed(seed)
    total = 0
    for n in names:
        t = getattr(out, n)
        total = total + (t * torch.rand(t.shape, generator=g, dtype=torch.float64).to(t.dtype)).sum()
    return total


def _run(s, cam, backend, dtype, names=OUTPUTS, splat_grads=True):
    leaves, c = _as(s, cam, dtype, grad=splat_grads)
    tau = torch.zeros(6, dtype=dtype, requires_grad=True)
    out = render(leaves, c, tau=tau, backend=backend)
    _weighted(out, names).backward()
    grads = {n: getattr(leaves, n).grad for n in PARAMS}
    grads["tau"] = tau.grad
    return out, grads


def _rel(a, b):
    return ((a.double() - b.double()).abs().max() / b.double().abs().max().clamp_min(1e-30)).item()


@pytest.mark.parametrize("scene", sorted(SCENES))
def test_kernel_matches_reference_outputs_and_gradients(scene):
    s, cam = SCENES[scene]
    assert min(decision_margins(s, cam).values()) > 2e-5  # no pair where float32 may decide otherwise
    out, grads = _run(s, cam, "cpu", torch.float32)
    ref, ref_grads = _run(s, cam, "reference", torch.float64)
    assert ref.opacity.max() > 0.9
    for n in OUTPUTS + ("contribution",):
        assert getattr(out, n).dtype == torch.float32
        assert _rel(getattr(out, n), getattr(ref, n)) < 1e-5, n
    assert torch.equal(out.visible, ref.visible)
    for n in PARAMS + ("tau",):
        assert _rel(grads[n], ref_grads[n]) < 1e-4, n


def test_tracking_path_gives_the_same_pose_gradient():
    s, cam = SCENES["room"]
    _, full = _run(s, cam, "cpu", torch.float32)
    _, tracking = _run(s, cam, "cpu", torch.float32, splat_grads=False)
    assert all(tracking[n] is None for n in PARAMS)
    assert torch.equal(tracking["tau"], full["tau"])


@pytest.mark.parametrize("names", [("depth",), ("opacity",), ("color", "depth"), ("normal",)])
def test_gradients_of_some_outputs_only(names):
    s, cam = SCENES["random"]
    _, grads = _run(s, cam, "cpu", torch.float32, names=names)
    _, ref = _run(s, cam, "reference", torch.float64, names=names)
    for n in ("means", "quats", "scales", "opacities", "tau"):
        assert _rel(grads[n], ref[n]) < 1e-4, (names, n)


def test_identical_inputs_give_bit_identical_results_whatever_the_thread_count():
    s, cam = SCENES["room"]
    results = []
    try:
        for n in (2, 2, 1, 3):  # the kernel pool's count, as a run sets it (slam/repro.py)
            build.get().set_threads(n)
            results.append(_run(s, cam, "cpu", torch.float32))
    finally:
        build.get().set_threads(0)
    (o0, g0) = results[0]
    for o, g in results[1:]:
        for n in OUTPUTS + ("contribution", "visible"):
            assert torch.equal(getattr(o, n), getattr(o0, n)), n
        for n in PARAMS + ("tau",):
            assert torch.equal(g[n], g0[n]), n


def test_a_failed_build_is_said_once_and_auto_falls_back_to_the_reference(monkeypatch, caplog):
    def broken(verbose=False):
        raise RuntimeError("Error building extension: no compiler")

    monkeypatch.setattr(build, "build", broken)
    monkeypatch.setattr(build, "_module", None)
    monkeypatch.setattr(build, "_failure", None)
    s, cam = SCENES["random"]
    with caplog.at_level(logging.WARNING, logger="slam.render"):
        out = render(s, cam)
        again = render(s, cam)
    warnings = [r for r in caplog.records if r.name == "slam.render"]
    assert len(warnings) == 1 and "\n" not in warnings[0].getMessage()
    assert "no compiler" in warnings[0].getMessage()
    ref = render(s, cam, backend="reference")
    assert torch.equal(out.color, ref.color) and torch.equal(again.depth, ref.depth)
    with pytest.raises(RuntimeError, match="could not be built"):
        render(s, cam, backend="cpu")


def test_cpu_backend_rejects_float64():
    s, cam = SCENES["random"]
    s64, c64 = _as(s, cam, torch.float64, grad=False)
    with pytest.raises(ValueError, match="float32"):
        render(s64, c64, backend="cpu")


@pytest.mark.slow
@pytest.mark.skipif(__import__("platform").machine() not in ("x86_64", "AMD64"), reason="x86-64 targets")
@pytest.mark.parametrize("march,simd", [("x86-64", "portable"), ("x86-64-v3", "avx2")])
def test_other_simd_paths_match_the_reference(tmp_path, march, simd):
    """The AVX2 and the portable paths build, agree with the reference and give the native path's
    bits (the exact arithmetic, slam/repro.py); slow: each is another compile."""
    import subprocess
    import sys

    code = (
        "import torch\n"
        "from slam.render import build, render\n"
        "from slam.render.scenes import room_scene, room_camera\n"
        f"assert build.get().simd() == '{simd}'\n"
        "s, c = room_scene(3000, seed=0), room_camera(64, 48)\n"
        "o = render(s, c, backend='cpu')\n"
        "torch.save({'color': o.color, 'depth': o.depth}, r'%s')\n" % (tmp_path / "out.pt")
    )
    env = dict(__import__("os").environ, GSLOG_RENDER_MARCH=march)
    subprocess.run([sys.executable, "-c", code], check=True, env=env)
    out = torch.load(tmp_path / "out.pt")
    s, cam = SCENES["room"]
    ref, _ = _run(s, cam, "reference", torch.float64)
    assert _rel(out["color"], ref.color) < 1e-5 and _rel(out["depth"], ref.depth) < 1e-5
    native = render(room_scene(3000, seed=0), room_camera(64, 48), backend="cpu")
    assert torch.equal(out["color"], native.color) and torch.equal(out["depth"], native.depth)


def test_an_edge_on_splat_gives_finite_gradients_like_the_reference():
    """A splat seen almost exactly edge-on (found in a real run: view cos 7e-4) once gave NaN pose
    gradients: its homography denominator is ~0 where the low-pass filter wins, and 0·inf leaked."""
    T_cw = torch.tensor([[0.9830084443092346, 0.009651931934058666, -0.18330635130405426, 0.22845600545406342],
                         [-0.02919062413275242, 0.9941285252571106, -0.10419370979070663, -0.028992895036935806],
                         [0.18122440576553345, 0.10777412354946136, 0.9775184988975525, -0.037382129579782486],
                         [0.0, 0.0, 0.0, 1.0]])
    cam = Camera(138.5640646055102, 138.5640646055102, 79.5, 59.5, 160, 120, T_cw)
    grads = {}
    for backend in ("cpu", "reference"):
        s = Splats(torch.tensor([[1.0892494916915894, 0.2424740493297577, 2.1544477939605713]], requires_grad=True),
                   torch.tensor([[0.2078293412923813, 0.09762116521596909, 0.6997838020324707, -0.6764463782310486]], requires_grad=True),
                   torch.tensor([[0.008470248430967331, 0.008457833901047707]], requires_grad=True),
                   torch.tensor([[0.36290043592453003, 0.27303242683410645, 0.31422102451324463]], requires_grad=True),
                   torch.tensor([0.9937483072280884], requires_grad=True))
        tau = torch.zeros(6, requires_grad=True)
        out = render(s, cam, tau=tau, backend=backend)
        (out.color.sum() + out.depth.sum() + out.opacity.sum()).backward()
        grads[backend] = [tau.grad] + [t.grad for t in (s.means, s.quats, s.scales, s.colors, s.opacities)]
        assert all(torch.isfinite(g).all() for g in grads[backend]), backend
    for a, b in zip(grads["cpu"], grads["reference"]):
        assert torch.allclose(a, b, rtol=1e-3, atol=1e-3 * float(b.abs().max()) + 1e-6)


def test_a_higher_alpha_threshold_matches_the_reference_with_that_threshold(monkeypatch):
    """tracking.coarse_alpha_min: the kernel's support box and α test from its amin argument, against
    the reference with ALPHA_MIN set to the same value — outputs and the pose gradient (PoseRaster)."""
    import numpy as np

    from slam.render import cpu, reference
    from slam.render.api import AutogradPoseRaster

    s, cam = SCENES["room"]
    T = cam.world_to_camera.double().numpy()
    fast = cpu.PoseRaster(s)
    out = fast.render(cam, T, alpha_min=0.05)
    monkeypatch.setattr(reference, "ALPHA_MIN", 0.05)
    slow = AutogradPoseRaster(Splats(*(getattr(s, n).detach().double() for n in PARAMS)), "reference")
    ref = slow.render(cam, T)
    faint = fast.render(cam, T)  # the default threshold: more pairs, so a different image
    assert _rel(faint.opacity, out.opacity) > 1e-3
    for n in OUTPUTS + ("contribution",):
        assert _rel(getattr(out, n), getattr(ref, n)) < 1e-5, n
    out = fast.render(cam, T, alpha_min=0.05)
    g = torch.Generator().manual_seed(1)
    gc, gd = torch.rand(out.color.shape, generator=g), torch.rand(out.depth.shape, generator=g)
    mine = fast.pose_gradient(gc, gd)
    theirs = slow.pose_gradient(gc.double(), gd.double())
    assert np.abs(mine - theirs).max() / np.abs(theirs).max() < 1e-4
