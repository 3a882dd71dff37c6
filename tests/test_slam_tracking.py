"""Frame-to-map tracking recovers a perturbed pose; keyframe covisibility."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from converters.synthetic import SyntheticSource
from slam.config import Config
from slam.gaussian_map import GaussianMap
from slam.keyframes import KeyframeSelector, covisibility
from slam.losses import pixel_rays
from slam.render import Camera, render
from slam.render.se3 import se3_exp
from slam.splat_init import init_splats
from slam.tracking import track


BACKEND = "auto"  # the compiled kernel where it is built, else the reference


def _scene(width=48, height=36):
    """Splats lifted from every valid pixel of a synthetic frame, and that frame's rendering of them."""
    src = SyntheticSource(frames=60, width=width, height=height)
    sf = next(iter(src.frames()))
    K = src.intrinsics
    cfg = Config()
    c = init_splats(sf.color, sf.depth, K, sf.gt_pose, cfg.splat_init, np.random.default_rng(0), 1.0)
    m = GaussianMap()
    m.add(c.means, c.quats, c.scales * 1.5, c.colors, c.opacities, 0, c.distances)
    with torch.no_grad():
        splats = m.splats()
        splats = type(splats)(*(t.detach() for t in (splats.means, splats.quats, splats.scales, splats.colors, splats.opacities)))
        T_cw = torch.linalg.inv(torch.as_tensor(sf.gt_pose, dtype=torch.float64))
        out = render(splats, Camera.from_intrinsics(K, T_cw.float()), backend=BACKEND)
    return K, splats, T_cw, out.color.detach(), torch.where(out.opacity > 0.5, out.depth, 0).detach()


def _adam():
    """The tracking config of AdamW's steps (the default optimizer, "auto", takes Newton's on frames as small as these)."""
    cfg = Config().tracking
    cfg.optimizer = "adam"
    return cfg


def _newton():
    """The tracking config of the Newton steps, at full resolution only (where they are fastest)."""
    cfg = Config().tracking
    cfg.optimizer, cfg.coarse_levels = "newton", 0
    return cfg


def _pose_error(A, B):
    D = torch.linalg.inv(A) @ B
    ang = torch.rad2deg(torch.arccos(((torch.trace(D[:3, :3]) - 1) / 2).clamp(-1, 1)))
    return float(D[:3, 3].norm()), float(ang)


@pytest.mark.parametrize("optimizer,sparse,exponent,max_mm,max_deg,max_steps", [
    ("newton", False, 0, 1.2, 0.05, 20), ("adam", False, 0, 2.0, 0.1, 80), ("adam", True, 0, 2.0, 0.15, 80),
    ("adam", True, 2, 2.0, 0.15, 80)])
def test_tracking_recovers_a_perturbed_pose(optimizer, sparse, exponent, max_mm, max_deg, max_steps):
    """From 2 cm and 1° off (many frames' motion) on a 48×36 frame. Adam: with the coarse steps on half the
    pixels (864 of them here) the result is a little less exact (0.11° where every pixel gives 0.05°).
    Newton's steps get as close in far fewer steps (0.90 mm and 0.034° in 12 steps; Adam on every pixel
    1.25 mm and 0.076° in 78). Adam the same with the depth term weighted by a Kinect's noise (exponent 2)."""
    K, splats, T_true, color, depth = _scene()
    cfg = _adam() if optimizer == "adam" else _newton()
    cfg.depth_weight, cfg.depth_noise_exponent = 10.0, exponent
    cfg.coarse_sparse = sparse
    cfg.coarse_iterations, cfg.fine_iterations = 50, 30  # a start this far off needs more than a frame's budget
    start = se3_exp(torch.tensor([0.02, -0.015, 0.01, 0.012, -0.01, 0.008], dtype=torch.float64)) @ T_true
    t0, r0 = _pose_error(start, T_true)
    assert t0 > 0.02 and r0 > 0.8
    res = track(splats, K, start, color, depth, pixel_rays(K), cfg, backend=BACKEND, max_iterations=80)
    t1, r1 = _pose_error(res.T_cw, T_true)
    assert t1 < max_mm * 1e-3 and r1 < max_deg, (t1, r1, res.iterations)
    assert 1 <= res.iterations <= max_steps
    assert np.abs(res.exposure).max() < 0.05  # the same exposure: the gain/offset stay near identity


def test_the_default_optimizer_takes_newtons_steps_on_a_frame_without_a_coarser_level():
    """``track`` with "auto" on the 48×36 frame (no coarser level) is the Newton tracker, bit for bit; with
    depth noise weights (which Newton does not take) it is Adam."""
    K, splats, T_true, color, depth = _scene()
    start = se3_exp(torch.tensor([0.01, -0.008, 0.005, 0.01, -0.01, 0.008], dtype=torch.float64)) @ T_true

    def tracked(cfg, exponent=0):
        cfg.depth_noise_exponent = exponent
        res = track(splats, K, start.clone(), color, depth, pixel_rays(K), cfg, backend=BACKEND, max_iterations=30)
        return res.T_cw, res.iterations

    auto = Config().tracking
    assert auto.optimizer == "auto"
    pose, steps = tracked(auto)
    newton_pose, newton_steps = tracked(_newton())
    assert torch.equal(pose, newton_pose) and steps == newton_steps
    assert torch.equal(tracked(Config().tracking, 2)[0], tracked(_adam(), 2)[0])
    assert not torch.equal(pose, tracked(_adam())[0])


@pytest.mark.parametrize("optimizer", ["newton", "adam"])
def test_exposure_gain_is_estimated(optimizer):
    K, splats, T_true, color, depth = _scene()
    cfg = _adam() if optimizer == "adam" else _newton()
    cfg.depth_weight = 10.0
    darker = (color * 0.8).clamp(0, 1)
    res = track(splats, K, T_true, darker, depth, pixel_rays(K), cfg, backend=BACKEND, max_iterations=40)
    t1, r1 = _pose_error(res.T_cw, T_true)
    # log-gain toward log(0.8) = -0.22, the offset taking part of it. The stop test watches the pose only: with
    # the depth term on partly covered pixels too (tracking.opacity_mask 0.5) the pose converges in 23 steps
    # instead of 31 (1.5 mm off against 1.6), and the gain gets to -0.083 where it got to -0.120
    assert res.exposure[0] < -0.07
    assert t1 < 0.003 and r1 < 0.15


def test_covisibility_and_keyframe_rule():
    assert covisibility(np.array([1, 2, 3]), np.array([2, 3, 4])) == pytest.approx(0.5)
    assert covisibility(np.array([], dtype=np.int64), np.array([], dtype=np.int64)) == 0.0
    sel = KeyframeSelector(Config().keyframes)
    assert sel.decide(np.eye(4), np.arange(10)).reason == "first"
    sel.set_reference(np.eye(4), np.arange(10))
    assert not sel.decide(np.eye(4), np.arange(10)).is_keyframe
    T = np.eye(4)
    T[0, 3] = 0.2
    d = sel.decide(T, np.arange(9))  # covisibility 0.9 is not below c_k; 20 cm is beyond d_k
    assert d.is_keyframe and d.reason == "distance" and d.distance == pytest.approx(0.2)
    d = sel.decide(np.eye(4), np.arange(5, 15))
    assert d.reason == "covisibility" and d.covisibility == pytest.approx(5 / 15)


@pytest.mark.parametrize("optimizer", ["adam", "newton"])
@pytest.mark.parametrize("where", ["loss", "pose"])
def test_a_non_finite_step_keeps_the_best_finite_pose(monkeypatch, where, optimizer):
    """From the 4th step on the rendering (hence the loss) or the pose update turns NaN: tracking stops
    unconverged with the lowest-loss pose it saw, finite, instead of handing NaN on."""
    import dataclasses

    import slam.tracking as tracking_module

    K, splats, T_true, color, depth = _scene()
    cfg = _adam() if optimizer == "adam" else _newton()
    start = se3_exp(torch.tensor([0.02, -0.015, 0.01, 0.012, -0.01, 0.008], dtype=torch.float64)) @ T_true
    calls = []
    real_raster, real_exp = tracking_module.pose_raster, tracking_module.se3_exp_np

    class NanRaster:
        def __init__(self, raster):
            self._raster = raster

        def render(self, camera, T, alpha_min, sparse=-1):
            calls.append(1)
            out = self._raster.render(camera, T, alpha_min, sparse)
            return dataclasses.replace(out, color=out.color * float("nan")) if len(calls) > 3 else out

        def pose_gradient(self, g_color, g_depth):
            return self._raster.pose_gradient(g_color, g_depth)

        def cull(self, camera, T, margin):
            return self._raster.cull(camera, T, margin)

        def subset(self, index):
            return NanRaster(self._raster.subset(index))

    def nan_exp(step):
        calls.append(1)
        return real_exp(step) * (float("nan") if len(calls) > 3 else 1.0)

    if where == "loss":
        monkeypatch.setattr(tracking_module, "pose_raster", lambda *a: NanRaster(real_raster(*a)))
    else:
        monkeypatch.setattr(tracking_module, "se3_exp_np", nan_exp)
    res = track(splats, K, start, color, depth, pixel_rays(K), cfg, backend=BACKEND, max_iterations=80)
    assert not res.converged and res.iterations == 4
    assert torch.isfinite(res.T_cw).all() and np.isfinite(res.exposure).all() and np.isfinite(res.loss)
    assert torch.isfinite(res.contribution).all()
    # the best of the three finite steps: closer to the truth than the start
    assert _pose_error(res.T_cw, T_true)[0] < _pose_error(start, T_true)[0]


def test_se3_exp_np_matches_the_torch_exponential():
    from slam.render.se3 import matmul4, se3_exp_np

    for tau in ([1e-3, -2e-3, 5e-4, 2e-3, -1e-3, 3e-3], [0.1, 0.2, -0.3, 0.05, 0.09, -0.02],
                [0.3, -0.1, 0.2, 0.8, -0.4, 0.3], [0.0] * 6):
        t = torch.tensor(tau, dtype=torch.float64)
        np.testing.assert_allclose(se3_exp_np(t.numpy()), se3_exp(t).numpy(), rtol=0, atol=1e-15)
    A, B = se3_exp(torch.tensor([0.1, 0.2, 0.3, 0.4, 0.5, 0.6], dtype=torch.float64)).numpy(), np.arange(16.0).reshape(4, 4)
    np.testing.assert_allclose(matmul4(A, B), A @ B, rtol=1e-15)


def test_culled_tracking_gives_the_same_bits_as_rendering_every_splat():
    """Splats far outside the view (behind the camera, beside the frustum) are culled once per frame,
    and tracking on the subset returns exactly what tracking on all splats does."""
    from slam.render import Splats, cpu

    if not cpu.available():
        pytest.skip("the compiled renderer is not built")
    K, splats, T_true, color, depth = _scene()
    n = len(splats)
    # copies of the scene moved 100 m sideways and 5 m behind the camera: never visible
    T_wc = torch.linalg.inv(T_true).float()
    side = splats.means + T_wc[:3, 0] * 100.0
    behind = splats.means - T_wc[:3, 2] * 5.0
    more = Splats(torch.cat([splats.means, side, behind]), splats.quats.repeat(3, 1), splats.scales.repeat(3, 1),
                  splats.colors.repeat(3, 1), splats.opacities.repeat(3))
    start = se3_exp(torch.tensor([0.02, -0.015, 0.01, 0.012, -0.01, 0.008], dtype=torch.float64)) @ T_true
    cfg = _adam()
    index, zmin = cpu.PoseRaster(more).cull(Camera.from_intrinsics(K, torch.eye(4)), start.numpy(), cfg.cull_margin)
    assert 0 < len(index) <= n and zmin > 0  # only the scene itself is kept
    culled = track(more, K, start, color, depth, pixel_rays(K), cfg, max_iterations=30)
    cfg.cull = False
    every = track(more, K, start, color, depth, pixel_rays(K), cfg, max_iterations=30)
    assert culled.iterations == every.iterations
    assert torch.equal(culled.T_cw, every.T_cw) and culled.loss == every.loss
    assert torch.equal(culled.contribution, every.contribution) and (culled.contribution[n:] == 0).all()


def test_the_direct_pose_raster_gives_autograds_pose_gradient():
    from slam.losses import tracking_loss_and_grads
    from slam.render import cpu

    if not cpu.available():
        pytest.skip("the compiled renderer is not built")
    K, splats, T_true, color, depth = _scene()
    T = (se3_exp(torch.tensor([0.01, 0.0, -0.01, 0.005, 0.0, 0.004], dtype=torch.float64)) @ T_true).numpy()
    cam = Camera.from_intrinsics(K, torch.eye(4))
    grads = []
    for raster in (cpu.PoseRaster(splats), __import__("slam.render.api", fromlist=["x"]).AutogradPoseRaster(splats, "cpu")):
        out = raster.render(cam, T)
        _, g_c, g_d, _ = tracking_loss_and_grads(out.color, out.depth, out.normal, out.opacity, color, depth,
                                                 pixel_rays(K), (0.0, 0.0), 5.0, 0.5, 0.95)
        grads.append(raster.pose_gradient(g_c, g_d))
    assert np.abs(grads[0]).max() > 0
    assert np.array_equal(grads[0], grads[1])


def test_prepared_splats_render_the_same_bits_at_each_alpha_threshold():
    """PoseRaster derives each splat's rotation and support log once per α threshold (the kernel's
    ``prepare``); renders alternating thresholds give the same images and pose gradients as the kernel
    deriving them at every call."""
    from slam.render import build, cpu
    from slam.render.reference import ALPHA_MAX, ALPHA_MIN, FILTER_INV_SQUARE, NEAR, T_MIN

    if not cpu.available():
        pytest.skip("the compiled renderer is not built")
    K, splats, T_true, color, depth = _scene()
    T = (se3_exp(torch.tensor([0.01, 0.0, -0.01, 0.005, 0.0, 0.004], dtype=torch.float64)) @ T_true).numpy()
    cam = Camera.from_intrinsics(K, torch.eye(4))
    raster = cpu.PoseRaster(splats)
    tensors = [t.detach().contiguous() for t in (splats.means, splats.quats, splats.scales, splats.colors, splats.opacities)]
    view = torch.from_numpy(T.astype(np.float32))
    args = (float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy), int(cam.width), int(cam.height))
    for amin in (0.05, ALPHA_MIN, 0.05):
        out = raster.render(cam, T, amin)
        plain = build.get().forward(*tensors, view, *args, NEAR, ALPHA_MAX, amin, T_MIN, FILTER_INV_SQUARE,
                                    torch.empty(0, dtype=torch.float64), -1)
        for got, want in zip((out.color, out.depth, out.normal, out.opacity, out.contribution), plain[:5]):
            assert torch.equal(got, want)
        g_c, g_d = torch.full_like(out.color, 1e-3), torch.full_like(out.depth, -1e-3)
        empty = tensors[0].new_empty(0)
        *_, g_plain = build.get().backward(tensors[0], tensors[1], tensors[2], view, *args, NEAR, ALPHA_MAX, amin,
                                           T_MIN, FILTER_INV_SQUARE, *plain[6:], plain[3], plain[1], g_c, g_d,
                                           empty, empty, False, True, empty.double(), -1)
        assert np.array_equal(raster.pose_gradient(g_c, g_d), g_plain.double().numpy())


@pytest.mark.parametrize("colour", [0, 1])
def test_a_sparse_render_is_the_full_render_on_its_half_of_the_pixels(colour):
    """The kernel's sparse render draws one colour of the checkerboard of 8×2-pixel blocks with the bits
    of the full render and leaves the other empty; its pose gradient is the full render's with the loss
    gradient of the other half zeroed, and the autograd raster's masked render gives the same bits."""
    from slam.render import cpu
    from slam.render.api import AutogradPoseRaster, checkerboard

    if not cpu.available():
        pytest.skip("the compiled renderer is not built")
    K, splats, T_true, color, depth = _scene(width=64, height=40)
    T = (se3_exp(torch.tensor([0.01, 0.0, -0.01, 0.005, 0.0, 0.004], dtype=torch.float64)) @ T_true).numpy()
    cam = Camera.from_intrinsics(K, torch.eye(4))
    keep = checkerboard(K.height, K.width, colour)
    assert keep.sum() * 2 == keep.numel() and keep[0, 8 * colour] and not keep[2, 8 * colour] and not keep[0, 8 * (1 - colour)]
    raster = cpu.PoseRaster(splats)
    full = raster.render(cam, T)
    g_c = torch.linspace(-1e-3, 1e-3, full.color.numel()).reshape(full.color.shape)
    g_d = torch.full_like(full.depth, -1e-3)
    masked = raster.pose_gradient(g_c * keep[..., None], g_d * keep)
    for r in (raster, AutogradPoseRaster(splats, "cpu")):
        out = r.render(cam, T, sparse=colour)
        for got, want in ((out.color, full.color), (out.depth, full.depth), (out.opacity, full.opacity),
                          (out.normal, full.normal)):
            assert torch.equal(got[keep], want[keep]) and not got[~keep].any()
        assert full.opacity[~keep].max() > 0.5  # the other half had something to leave out
        assert np.array_equal(r.pose_gradient(g_c, g_d), masked)


def test_coarse_steps_render_half_the_pixels_at_the_coarsest_level_there_is():
    """Stages of coarse-to-fine tracking: a 320×240 frame takes its coarse steps sparse at 160×120, then
    its full-resolution ones at ``fine_lr_scale`` times the rates; a 160×120 frame, with no coarser level,
    takes them at its own resolution, then every pixel at the rates as they are."""
    from slam.tracking import _stages, pyramid
    from slam.types import Intrinsics

    def stages(levels):
        return [(s.K.width, s.full, s.sparse, s.steps, s.lr_scale) for s in _stages(levels, cfg, cfg.max_iterations)]

    cfg = _adam()
    assert cfg.fine_lr_scale != 1.0
    for w, h, coarse_width, fine_scale in ((320, 240, 160, cfg.fine_lr_scale), (160, 120, 160, 1.0)):
        K = Intrinsics(fx=w, fy=w, cx=w / 2, cy=h / 2, width=w, height=h)
        levels = pyramid(K, torch.zeros(h, w, 3), torch.zeros(h, w), cfg.coarse_levels)
        assert stages(levels) == [
            (coarse_width, False, True, cfg.coarse_iterations, 1.0), (w, True, False, cfg.fine_iterations, fine_scale)]
    cfg.coarse_sparse = False  # without: every step on every pixel, all of them at 160x120's own resolution
    assert stages(levels) == [(160, True, False, cfg.max_iterations, 1.0)]


def test_the_fine_learning_rates_apply_only_after_a_coarser_level(monkeypatch):
    """A frame with no coarser level tracks to the same bits whatever ``fine_lr_scale`` is; with a
    coarser level (the smallest side allowed lowered so 48×36 halves to 24×18) it ends elsewhere."""
    import slam.config

    K, splats, T_true, color, depth = _scene()
    T0 = se3_exp(torch.tensor([0.01, -0.008, 0.005, 0.01, -0.01, 0.008], dtype=torch.float64)) @ T_true

    def poses():
        out = []
        for scale in (1.0, 3.0):
            cfg = _adam()
            cfg.fine_lr_scale = scale
            out.append(track(splats, K, T0.clone(), color, depth, pixel_rays(K), cfg, backend=BACKEND).T_cw)
        return out

    assert torch.equal(*poses())
    monkeypatch.setattr(slam.config, "MIN_LEVEL_SIDE", 18)
    assert not torch.equal(*poses())


def test_the_coarse_steps_leave_the_last_stage_its_steps():
    """With fewer steps in all than one coarse stage takes, the coarse steps stop short so that the
    full-resolution stage still takes its ``fine_iterations``: its renders give the contributions that
    keyframe selection reads (all zero had it never run)."""
    K, splats, T_true, color, depth = _scene()
    cfg = _adam()
    cfg.coarse_iterations, cfg.fine_iterations, cfg.converge_window = 30, 12, 100  # no early stop
    res = track(splats, K, T_true.clone(), color, depth, pixel_rays(K), cfg, backend=BACKEND, max_iterations=20)
    assert res.iterations == 20 and res.contribution.sum() > 0
    cfg.fine_iterations = 40  # more than there are: every step at full resolution
    res = track(splats, K, T_true.clone(), color, depth, pixel_rays(K), cfg, backend=BACKEND, max_iterations=20)
    assert res.iterations == 20 and res.contribution.sum() > 0


def test_the_coarse_stages_stop_on_their_own_bound():
    """``coarse_converge_threshold`` decides when a coarse stage stops, ``converge_threshold`` when the
    full-resolution one does: each bound, set so that it always or never fires, gives the step count
    that follows from it."""
    K, splats, T_true, color, depth = _scene()
    cfg = _adam()
    cfg.coarse_iterations, cfg.fine_iterations, cfg.converge_window = 30, 12, 5
    counts = []
    for coarse, fine in ((1.0, 0.0), (0.0, 1.0)):
        cfg.coarse_converge_threshold, cfg.converge_threshold = coarse, fine
        counts.append(track(splats, K, T_true.clone(), color, depth, pixel_rays(K), cfg, backend=BACKEND).iterations)
    assert counts == [5 + 12, 30 + 5]


def _curvature_inputs(width=160, height=120):
    """A render 5 mm and 0.3° off the frame's pose, with the tracking loss's gradients there."""
    from slam.losses import tracking_loss_and_grads

    K, splats, T_true, color, depth = _scene(width, height)
    T = se3_exp(torch.tensor([0.005, -0.003, 0.002, 0.004, -0.003, 0.002], dtype=torch.float64)) @ T_true
    out = render(splats, Camera.from_intrinsics(K, T.float()), backend=BACKEND)
    _, g_c, g_d, _ = tracking_loss_and_grads(out.color.detach(), out.depth.detach(), out.normal.detach(),
                                             out.opacity.detach(), color, depth, pixel_rays(K), (0.05, 0.01),
                                             10.0, 0.5, 0.95)
    return (out.color.detach(), out.depth.detach(), color, depth, g_c, g_d, K, np.array([0.0] * 6 + [0.05, 0.01]))


def test_the_compiled_curvature_is_the_reference_curvature():
    """The kernel's Gauss-Newton curvature against the float64 numpy reference that spells it out: the
    same matrix to float32 rounding of the residuals (the median is taken of float32 residuals there)."""
    from slam.render import cpu
    from slam.tracking import curvature, curvature_reference

    if not cpu.available():
        pytest.skip("the compiled renderer is not built")
    args = _curvature_inputs()
    for exposure in (True, False):
        got, want = curvature(*args, exposure), curvature_reference(*args, exposure)
        assert np.allclose(got, want, rtol=1e-5, atol=1e-9 * np.abs(want).max()), np.abs(got - want).max()
        assert np.allclose(got, got.T) and np.linalg.eigvalsh(got).min() > -1e-9 * np.abs(got).max()
        assert (np.abs(got[6:]).max() > 0) == exposure  # the exposure rows only when it is estimated


def test_the_curvature_has_the_same_bits_at_any_thread_count():
    from slam.render import build, cpu
    from slam.tracking import curvature

    if not cpu.available():
        pytest.skip("the compiled renderer is not built")
    args = _curvature_inputs()  # 19200 pixels: past the kernel's threshold for using its helpers
    got = []
    try:
        for threads in (1, 2, 3):
            build.get().set_threads(threads)
            got.append(curvature(*args, True))
    finally:
        build.get().set_threads(0)
    assert np.array_equal(got[0], got[1]) and np.array_equal(got[0], got[2])


def test_the_damped_solve_is_a_plain_solve_and_skips_directions_without_curvature():
    from slam.tracking import solve_damped

    rng = np.random.default_rng(3)
    J = rng.normal(size=(40, 8))
    H, g = J.T @ J, rng.normal(size=8)
    np.testing.assert_allclose(solve_damped(H, g, 0.0), -np.linalg.solve(H, g), rtol=1e-9)
    mu = 0.5
    np.testing.assert_allclose(solve_damped(H, g, mu), -np.linalg.solve(H + mu * np.diag(np.diag(H)), g), rtol=1e-9)
    H[6:, :] = H[:, 6:] = 0.0  # no exposure curvature: no exposure step, the pose solved on its own
    x = solve_damped(H, g, 0.0)
    assert (x[6:] == 0).all()
    np.testing.assert_allclose(x[:6], -np.linalg.solve(H[:6, :6], g[:6]), rtol=1e-9)
