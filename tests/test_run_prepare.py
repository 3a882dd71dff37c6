"""What the replayer hands the SLAM: undistorted, scaled frames and the config resolved from the session."""
from __future__ import annotations

import json
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest

from gslog.source_types import Calibration
from gslog.errors import InputError
from gslog.replay import FramePreparer, flatten_config, resolve_config
from gslog.run_reader import unflatten
from gslog.session import SessionFrame
from slam.config import preset_path
from slam.types import Intrinsics

# TUM fr1 (PAPER.md), on a 160x120 crop-free downscale of its 640x480 image
FR1 = Intrinsics(517.306408 / 4, 516.469215 / 4, (318.643040 + 0.5) / 4 - 0.5, (255.313989 + 0.5) / 4 - 0.5, 160, 120)
FR1_DIST = (0.262383, -0.953104, -0.005358, 0.002628, 1.163314)


def coded_frame(k: Intrinsics) -> SessionFrame:
    """Depth encodes each pixel's own index, so an output pixel tells which input pixel it took."""
    v, u = np.mgrid[0:k.height, 0:k.width]
    depth = (1.0 + (v * k.width + u) * 1e-4).astype(np.float32)
    color = np.dstack([u % 256, v % 256, (u + v) % 256]).astype(np.uint8)
    return SessionFrame(0, 0, color, depth, None)


def test_undistortion_takes_each_pixel_from_where_the_lens_put_it():
    prep = FramePreparer(Calibration(FR1, "plumb_bob", FR1_DIST))
    assert prep.intrinsics == FR1
    f = prep(coded_frame(FR1))
    valid = f.depth > 0
    idx = np.rint((f.depth[valid].astype(np.float64) - 1.0) / 1e-4).astype(int)
    src_u, src_v = idx % FR1.width, idx // FR1.width
    v, u = np.nonzero(valid)
    # where the lens maps the ray of each undistorted pixel (the forward distortion model)
    rays = np.stack([(u - FR1.cx) / FR1.fx, (v - FR1.cy) / FR1.fy, np.ones(len(u))], 1)
    proj, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), FR1.matrix(), np.array(FR1_DIST))
    proj = proj.reshape(-1, 2)
    assert np.max(np.abs(src_u - proj[:, 0])) <= 0.5 + 1e-3 and np.max(np.abs(src_v - proj[:, 1])) <= 0.5 + 1e-3
    # nearest neighbour: every output depth is an input depth; pixels mapped from outside are invalid
    assert np.isin(f.depth[valid], coded_frame(FR1).depth).all()
    assert valid.mean() > 0.8 and not valid.all()


def test_no_distortion_means_frames_pass_through():
    k = Intrinsics(100.0, 100.0, 79.5, 59.5, 160, 120)
    sf = coded_frame(k)
    f = FramePreparer(Calibration(k))(sf)
    np.testing.assert_array_equal(f.depth, sf.depth)
    np.testing.assert_array_equal(f.color, sf.color)


def test_scale_resizes_frames_and_intrinsics():
    k = Intrinsics(100.0, 100.0, 79.5, 59.5, 160, 120)
    prep = FramePreparer(Calibration(k), scale=0.5)
    sf = coded_frame(k)
    f = prep(sf)
    assert f.color.shape == (60, 80, 3) and f.depth.shape == (60, 80) and f.depth.dtype == np.float32
    assert f.intrinsics == k.scaled(0.5) == prep.intrinsics
    assert np.isin(f.depth, sf.depth).all()  # no depth invented between surfaces
    np.testing.assert_array_equal(f.loop_color, sf.color)  # loop features see the session's own resolution
    np.testing.assert_array_equal(f.loop_depth, sf.depth)  # and are lifted to 3D with its depth
    unscaled = FramePreparer(Calibration(k))(sf)
    assert unscaled.loop_color is None and unscaled.loop_depth is None  # unscaled: the images themselves


def test_unsupported_distortion_model_is_bad_input():
    with pytest.raises(InputError, match="cannot undistort"):
        FramePreparer(Calibration(FR1, "equidistant", (0.1, 0.0, 0.0, 0.0)), where="s.mcap")
    # ... unless undistortion is off
    FramePreparer(Calibration(FR1, "equidistant", (0.1, 0.0, 0.0, 0.0)), undistort=False)


def test_config_preset_then_yaml_then_set(tmp_path):
    assert resolve_config("synthetic").tracking.depth_weight == 10.0
    assert resolve_config("tum").tracking.depth_weight == 1.0
    assert resolve_config("some_new_format").preset == "default"
    assert resolve_config("scannet-sens").preset == "scannet" and resolve_config("realsense-bag").preset == "realsense"
    y = tmp_path / "c.yaml"
    y.write_text(textwrap.dedent("""\
        tracking:
          depth_weight: 3.0
          max_iterations: 50
    """))
    cfg = resolve_config("tum", y, ["tracking.max_iterations=7"])
    assert (cfg.tracking.depth_weight, cfg.tracking.max_iterations, cfg.tracking.lr_rotation) == (3.0, 7, 0.003)


def test_config_errors_name_their_source(tmp_path):
    with pytest.raises(InputError, match=r"^--set: unknown config key 'tracking.nope'"):
        resolve_config("synthetic", None, ["tracking.nope=1"])
    with pytest.raises(InputError, match="--set: config key 'seed': expected int"):
        resolve_config("synthetic", None, ["seed=abc"])
    with pytest.raises(InputError, match="no such config file"):
        resolve_config("synthetic", tmp_path / "none.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("tracking: [1, 2\n")
    with pytest.raises(InputError, match="bad.yaml: not a YAML file"):
        resolve_config("synthetic", bad)
    bad.write_text("mapping:\n  bogus: 1\n")
    with pytest.raises(InputError, match="bad.yaml: unknown config key 'mapping.bogus'"):
        resolve_config("synthetic", bad)


def test_recorded_config_reads_back_as_the_resolved_config():
    cfg = resolve_config("tum", None, ["mapping.iterations=4", "record.map_every_iteration=true"])
    assert unflatten(flatten_config(cfg.to_dict())) == cfg.to_dict()


def test_run_preset_flag_and_config_show(gslog_cli, tmp_path):
    """`gslog config show` prints the config a run would use; it reads back as --config to the same config."""
    import yaml

    from slam.config import load_config

    r = gslog_cli("config", "show", "--preset", "tum", "--set", "seed=4")
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("# effective config; preset 'tum' from ") and "tum.yaml" in r.stdout.splitlines()[0]
    assert r.stdout.splitlines()[1].startswith("# publish.means_bits 0: the grid of the session's camera")
    assert r.stdout.splitlines()[2].startswith("# tracking.optimizer auto: newton on frames without a coarser level")
    assert r.stdout.splitlines()[3].startswith("# mapping.iterations 0: 20 a keyframe on frames without a coarser level")
    shown = yaml.safe_load(r.stdout)
    assert shown == load_config("tum", overrides=["seed=4"]).to_dict()
    p = tmp_path / "shown.yaml"
    p.write_text(r.stdout)
    assert resolve_config(None, p).to_dict() == shown
    assert resolve_config("synthetic", None, preset="replica").loop.tracking_error == 0.005  # --preset wins
    r = gslog_cli("config", "presets")
    assert r.returncode == 0 and [line.split()[0] for line in r.stdout.splitlines()][:2] == ["default", "realsense"]
    listed = json.loads(gslog_cli("config", "presets", "--json").stdout)["presets"]
    assert Path(listed["tum"]) == preset_path("tum") and preset_path("tum").is_file()
    r = gslog_cli("config", "show", "--preset", "kinect")
    assert r.returncode == 2 and "kinect" in r.stderr
