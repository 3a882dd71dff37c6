"""The SLAM config: paper defaults, per-dataset presets, YAML, dotted overrides with type checks."""
from __future__ import annotations

import pytest

from slam.config import Config, load_config


def test_paper_defaults():
    c = Config()
    assert (c.keyframes.covisibility, c.keyframes.distance, c.tracking.max_iterations) == (0.9, 0.15, 120)
    assert (c.mapping.ssim_weight, c.mapping.depth_weight, c.mapping.normal_weight) == (0.125, 0.5, 0.02)
    assert (c.mapping.n_active, c.mapping.n_inactive, c.mapping.voxel_size) == (3, 2, 0.05)
    assert (c.loop.revisit_area, c.loop.overlap_ratio) == (0.5, 0.5)
    assert c.loop.similarity_threshold == 0.1  # s_r on gslog's own normalised retrieval score (config.py), not the paper's 0.025
    assert c.mode == "deterministic" and c.backend_process and c.loop.enabled and c.device == "auto"


@pytest.mark.parametrize("fmt,lam,eps", [("replica", 10.0, 0.005), ("tum", 1.0, 0.045), ("scannet", 5.0, 0.045),
                                         ("synthetic", 10.0, 0.045), ("realsense", 1.0, 0.045)])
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


@pytest.mark.parametrize("bad,match", [
    ("mapping.first_iterations=-1", r"mapping.first_iterations: must be in \[0, 100000\], got -1"),
    ("tracking.max_iterations=100000000000000000000", "tracking.max_iterations: must be in"),
    ("splat_init.sample_fraction=5", r"sample_fraction: must be in \(0, 1\]"),
    ("tracking.lr_translation=nan", "lr_translation: must be a finite number"),
    ("input.scale=1e400", "input.scale: must be a finite number"),
    ("input.scale=1e6", r"input.scale: must be in \(0, 4\]"),
    ("splat_init.depth_max=-1", "depth_max: must be > 0"),
    ("splat_init.depth_min=6", "depth_min .* must be below splat_init.depth_max"),
    ("render_backend=bogus", "render_backend: 'bogus' is not one of auto, reference, cpu"),
    ("device=gpu", "device: 'gpu' is not auto, cpu, cuda or cuda:N"),
])
def test_values_out_of_range_are_rejected_at_resolve_time(bad, match):
    with pytest.raises(ValueError, match=match):
        load_config("tum", overrides=[bad])


def test_every_limit_names_a_config_key_and_the_defaults_and_presets_pass():
    from slam.config import LIMITS, PRESETS, dotted
    from slam.render.api import BACKENDS

    keys = set(dotted(Config().to_dict()))
    assert set(LIMITS) <= keys
    assert LIMITS["render_backend"].values == BACKENDS and LIMITS["preset"].values == tuple(PRESETS)
    for name in PRESETS:
        load_config(name).validate()


def test_cuda_without_cuda_says_so():
    import torch

    if torch.cuda.is_available():
        pytest.skip("this torch has CUDA")
    with pytest.raises(ValueError, match="has no CUDA device"):
        load_config(None, overrides=["device=cuda"])
    assert Config.from_dict(Config(device="cuda").to_dict()).device == "cuda"  # a recorded config still reads


# The presets as they were before they became files (slam/config.py's PRESETS dict): a preset file
# must give exactly these values, so moving them changed no run.
PRESET_VALUES = {
    "default": {},
    "replica": {"tracking.depth_weight": 10.0, "loop.tracking_error": 0.005},
    "synthetic": {"tracking.depth_weight": 10.0},
    "tum": {"tracking.depth_weight": 1.0, "tracking.lr_rotation": 0.003, "tracking.lr_translation": 0.0015,
            "loop.tracking_error": 0.045},
    "scannet": {"tracking.depth_weight": 5.0, "loop.tracking_error": 0.045},
    "realsense": {"tracking.depth_weight": 1.0, "tracking.lr_rotation": 0.003, "tracking.lr_translation": 0.0015,
                  "loop.tracking_error": 0.045},
}


@pytest.mark.parametrize("name", sorted(PRESET_VALUES))
def test_each_preset_file_loads_and_gives_its_values(name):
    import yaml

    from slam.config import PRESETS, dotted, preset_path

    assert name in PRESETS and preset_path(name).is_file()
    text = preset_path(name).read_text()
    assert text.lstrip().startswith("#")  # a file a user reads: it says what it is for
    data = yaml.safe_load(text)
    assert isinstance(data, dict)
    expected = {**dotted(Config().to_dict()), **PRESET_VALUES[name], "preset": name}
    assert dotted(load_config(name).to_dict()) == expected


def test_every_preset_file_is_a_preset():
    from slam.config import PRESET_DIR, PRESETS

    assert sorted(p.stem for p in PRESET_DIR.glob("*.yaml")) == sorted(PRESETS) == sorted(PRESET_VALUES)


@pytest.mark.parametrize("text,match", [
    ("tracking:\n  depth_weigth: 1.0\n", "unknown config key 'tracking.depth_weigth'"),
    ("loop:\n  tracking_error: -1\n", "loop.tracking_error: must be > 0"),
    ("- 1\n", "top level must be a mapping"),
    ("tracking: [\n", "cannot read it as YAML"),
])
def test_a_bad_preset_file_is_an_error_naming_the_file(tmp_path, monkeypatch, text, match):
    import slam.config as C
    from gslog.errors import InputError
    from gslog.replay import resolve_config

    (tmp_path / "tum.yaml").write_text(text)
    monkeypatch.setattr(C, "PRESET_DIR", tmp_path)
    with pytest.raises(C.PresetError, match=match) as e:
        load_config("tum")
    assert str(tmp_path / "tum.yaml") in str(e.value)
    with pytest.raises(InputError, match=match) as e:  # what `gslog run` reports: the preset file, not --config
        resolve_config("tum", None)
    assert e.value.path == str(tmp_path / "tum.yaml")


def test_the_centres_grid_follows_the_camera():
    """An eighth of a pixel at 1 m, to the nearest power of two: the sample's camera (f = 277 px at
    320x240) gets 2^-11 m, at half its resolution 2^-10, at twice 2^-12; a grid set is kept, and a
    publisher refuses the 0 that only says "from the camera"."""
    from slam.publish import Publisher
    from slam.types import Intrinsics

    k = Intrinsics(277.13, 277.13, 159.5, 119.5, 320, 240)
    assert [Config().for_camera(k.scaled(s)).publish.means_bits for s in (0.4, 0.5, 1, 2)] == [10, 10, 11, 12]
    assert Config().override(["publish.means_bits=9"]).for_camera(k).publish.means_bits == 9
    with pytest.raises(ValueError, match="means_bits 0"):
        Publisher(Config().publish)


def test_the_newton_tracker_refuses_depth_noise_weights():
    with pytest.raises(ValueError, match="depth_noise_exponent"):
        Config().override(["tracking.optimizer=newton", "tracking.depth_noise_exponent=2"])
    Config().override(["tracking.depth_noise_exponent=2"])  # Adam takes them


def test_the_optimizer_follows_the_frames_coarse_levels():
    """"auto" is Newton on a frame without a coarser level (160x120 and below, or coarse_levels 0) and
    Adam on one with (320x240 and above) or with depth noise weights, which Newton does not take; a
    choice set is kept, and the level count is the one the tracker's pyramid makes."""
    import torch

    from slam.config import coarse_levels_of
    from slam.tracking import pyramid
    from slam.types import Intrinsics

    k = Intrinsics(277.13, 277.13, 159.5, 119.5, 320, 240)
    assert Config().tracking.optimizer == "auto"
    assert [Config().for_camera(k.scaled(s)).tracking.optimizer for s in (0.4, 0.5, 1, 2)] == [
        "newton", "newton", "adam", "adam"]
    assert Config().override(["tracking.coarse_levels=0"]).for_camera(k).tracking.optimizer == "newton"
    assert Config().override(["tracking.depth_noise_exponent=2"]).for_camera(k.scaled(0.5)).tracking.optimizer == "adam"
    assert Config().override(["tracking.optimizer=adam"]).for_camera(k.scaled(0.5)).tracking.optimizer == "adam"
    for w, h, levels in ((320, 240, 1), (640, 480, 2), (640, 480, 3), (322, 240, 1), (321, 240, 1), (160, 120, 1),
                         (48, 36, 1), (480, 240, 2)):
        K = Intrinsics(w, w, w / 2, h / 2, w, h)
        assert len(pyramid(K, torch.zeros(h, w, 3), torch.zeros(h, w), levels)) - 1 == coarse_levels_of(w, h, levels)


def test_the_mapping_iterations_follow_the_frames_size():
    """0 gives 20 iterations a keyframe to a frame too small for a coarser tracking level (160x120 and
    below, an odd side) and 12 to a larger one, whatever tracking.coarse_levels says; a count set is kept,
    and a mapper handed the unfilled 0 takes its own camera's count rather than none."""
    import torch

    from slam.mapping import Mapper
    from slam.types import Intrinsics

    k = Intrinsics(277.13, 277.13, 159.5, 119.5, 320, 240)
    assert Config().mapping.iterations == 0
    assert [Config().for_camera(k.scaled(s)).mapping.iterations for s in (0.25, 0.5, 1, 2)] == [20, 20, 12, 12]
    assert Config().for_camera(Intrinsics(300, 300, 160.5, 120, 321, 240)).mapping.iterations == 20
    assert Config().override(["tracking.coarse_levels=0"]).for_camera(k).mapping.iterations == 12
    assert Config().override(["mapping.iterations=7"]).for_camera(k.scaled(0.5)).mapping.iterations == 7
    assert Mapper(Config(), k.scaled(0.5), torch.device("cpu")).iterations == 20
    assert Mapper(Config(), k, torch.device("cpu")).iterations == 12
