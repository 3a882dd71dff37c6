"""The SLAM config: paper defaults, per-dataset presets, YAML, dotted overrides with type checks."""
from __future__ import annotations

import pytest

from slam.config import Config, load_config


def test_paper_defaults():
    c = Config()
    assert (c.keyframes.covisibility, c.keyframes.distance, c.tracking.max_iterations) == (0.9, 0.15, 120)
    assert (c.mapping.ssim_weight, c.mapping.depth_weight, c.mapping.normal_weight) == (0.125, 0.5, 0.02)
    assert (c.mapping.n_active, c.mapping.n_inactive, c.mapping.voxel_size) == (3, 2, 0.05)
    assert (c.loop.similarity_threshold, c.loop.revisit_area, c.loop.overlap_ratio) == (0.025, 0.5, 0.5)
    assert c.mode == "deterministic" and c.backend_process and c.loop.enabled and c.device == "auto"


@pytest.mark.parametrize("fmt,lam,eps", [("replica", 10.0, 0.005), ("tum", 1.0, 0.045), ("scannet", 5.0, 0.045),
                                         ("synthetic", 10.0, 0.005), ("realsense", 1.0, 0.045)])
def test_presets_set_the_per_dataset_values(fmt, lam, eps):
    c = load_config(fmt)
    assert c.preset == fmt and c.tracking.depth_weight == lam and c.loop.tracking_error == eps


def test_unknown_source_format():
    with pytest.raises(ValueError, match="kinect"):
        load_config("kinect")


def test_yaml_then_overrides(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("seed: 7\ntracking:\n  max_iterations: 40\ninput:\n  scale: 0.5\n")
    c = load_config("tum", p, ["tracking.max_iterations=30", "loop.enabled=false", "mapping.lr_means=1e-3"])
    assert (c.seed, c.tracking.max_iterations, c.input.scale, c.loop.enabled) == (7, 30, 0.5, False)
    assert c.mapping.lr_means == 1e-3 and isinstance(c.mapping.lr_means, float)
    assert c.tracking.depth_weight == 1.0  # the preset survives what the file does not touch


@pytest.mark.parametrize("bad,match", [
    ("tracking.max_iteration=3", "tracking.max_iteration"),
    ("nosuch=1", "nosuch"),
    ("tracking.max_iterations=1.5", "expected int"),
    ("loop.enabled=3", "expected bool"),
    ("input.scale=abc", "expected float"),
    ("tracking=1", "section"),
    ("seed", "key=value"),
    ("mode=fast", "mode"),
])
def test_bad_overrides_name_the_key(bad, match):
    with pytest.raises(ValueError, match=match):
        Config().override([bad])


def test_bad_yaml_key(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("mapping:\n  iters: 3\n")
    with pytest.raises(ValueError, match="mapping.iters"):
        load_config(None, p)


def test_to_dict_round_trip():
    c = load_config("scannet", overrides=["seed=3", "record.snapshot_every=2"])
    d = c.to_dict()
    assert d["tracking"]["depth_weight"] == 5.0 and d["seed"] == 3
    assert Config.from_dict(d) == c
