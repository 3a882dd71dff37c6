"""TUM RGB-D: the real fr1/xyz lists with generated images; association, ground truth, cameras, errors."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from helpers import color_image, depth_image, write_color, write_depth
from gslog.source_types import Calibration
from converters.tum import CAMERAS, TumOptions, TumSource, associate, read_file_list
from gslog.errors import InputError
from converters.record import record
from gslog.session import depth_to_metres, open_session
from slam.types import Intrinsics

W, H = 8, 6
SMALL = Calibration(Intrinsics(6.0, 6.0, 3.5, 2.5, W, H))


def _tum_folder(real_data, tmp_path, name="rgbd_dataset_freiburg1_xyz", width=W, height=H, limit=None):
    """The real fr1/xyz lists, and small images generated under every listed name."""
    src = real_data / "tum_fr1_xyz_metadata" / "rgbd_dataset_freiburg1_xyz"
    folder = tmp_path / name
    folder.mkdir()
    for f in ("rgb.txt", "depth.txt", "groundtruth.txt"):
        shutil.copy(src / f, folder / f)
    if limit is not None:  # the first ``limit`` entries of each image list
        for f in ("rgb.txt", "depth.txt"):
            lines = (folder / f).read_text().splitlines()
            (folder / f).write_text("\n".join(lines[:3 + limit]) + "\n")
    for i, (_, fields) in enumerate(list(read_file_list(folder / "rgb.txt").items())[:limit]):
        write_color(folder / fields[0], color_image(i, width, height))
    for i, (_, fields) in enumerate(list(read_file_list(folder / "depth.txt").items())[:limit]):
        write_depth(folder / fields[0], depth_image(i, width, height))
    return folder


def test_fr1_xyz_pairs_equal_orbslam2_association(real_data, tmp_path):
    folder = _tum_folder(real_data, tmp_path)
    src = TumSource(folder, camera=SMALL)
    ref = [tuple(line.split()) for line in
           (real_data / "orbslam2_tum_associations/associations/fr1_xyz.txt").read_text().splitlines() if line.strip()]
    assert len(src.pairs) == 792
    assert src.pairs == ref


def test_fr1_xyz_session_round_trip(real_data, tmp_path):
    folder = _tum_folder(real_data, tmp_path)
    out = tmp_path / "fr1_xyz.mcap"
    result = record(str(folder), out, options=TumOptions(camera=SMALL), progress=False)
    assert result["frames"] == 792
    src = TumSource(folder, camera=SMALL)
    gt_rows = read_file_list(folder / "groundtruth.txt")
    gt_t = np.array([float(k) for k in gt_rows])
    with open_session(out) as s:
        assert s.frame_count == 792 and s.has_ground_truth
        assert s.metadata["source_format"] == "tum" and s.metadata["depth_encoding"] == "32FC1"
        assert s.calibration == SMALL
        frames = list(s.frames())
    for f, sf, (rgb_stamp, _, _, _) in zip(frames, src.frames(), src.pairs):
        assert f.stamp_ns == sf.stamp_ns == int(rgb_stamp.replace(".", "")) * 1000
        np.testing.assert_array_equal(f.color, sf.color)
        np.testing.assert_array_equal(f.depth, depth_to_metres(sf.depth, 1 / 5000))
        np.testing.assert_array_equal(f.depth, (sf.depth.astype(np.float64) / 5000).astype(np.float32))
    # ground truth: linear interpolation of the bracketing groundtruth.txt rows at the colour stamp
    t = float(src.pairs[100][0])
    j = int(np.searchsorted(gt_t, t))
    rows = [np.array([float(x) for x in gt_rows[k][:3]]) for k in list(gt_rows)[j - 1:j + 1]]
    s_ = (t - gt_t[j - 1]) / (gt_t[j] - gt_t[j - 1])
    np.testing.assert_allclose(frames[100].gt_pose[:3, 3], rows[0] + s_ * (rows[1] - rows[0]), atol=1e-9)
    R = frames[100].gt_pose[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)


def test_association_matches_associate_py_rules():
    # greedy by smallest difference: 1.00 takes 1.005 (0.005) before 1.02 could; one-to-one
    rgb = ["1.00", "1.02", "2.00"]
    depth = ["1.005", "1.019", "2.5"]
    assert associate(rgb, depth, 0.02) == [("1.00", "1.005"), ("1.02", "1.019")]
    assert associate(rgb, depth, 0.001) == []


def test_camera_from_sequence_name_and_override(real_data, tmp_path):
    folder = _tum_folder(real_data, tmp_path, "rgbd_dataset_freiburg2_test", 640, 480, limit=3)
    assert TumSource(folder).info.calibration == CAMERAS["fr2"]
    assert TumSource(folder, camera="fr3").info.calibration == CAMERAS["fr3"]
    custom = TumSource(folder, camera=(500, 501, 320, 240)).info.calibration.intrinsics
    assert (custom.fx, custom.fy, custom.width, custom.height) == (500, 501, 640, 480)
    with pytest.raises(InputError, match="unknown TUM camera"):
        TumSource(folder, camera="fr9")
    small = _tum_folder(real_data, tmp_path, limit=3)
    with pytest.raises(InputError, match="image is 8x6, camera fr1 is 640x480"):
        TumSource(small)


def test_bad_inputs(real_data, tmp_path):
    folder = _tum_folder(real_data, tmp_path)
    first_rgb = folder / read_file_list(folder / "rgb.txt")[next(iter(read_file_list(folder / "rgb.txt")))][0]
    with pytest.raises(InputError, match="no such folder"):
        TumSource(tmp_path / "nope")
    (folder / "depth.txt").rename(folder / "depth.bak")
    with pytest.raises(InputError, match="depth.txt: missing"):
        TumSource(folder, camera=SMALL)
    (folder / "depth.bak").rename(folder / "depth.txt")
    first_rgb.unlink()
    with pytest.raises(InputError, match=f"{first_rgb.name}: missing image"):
        TumSource(folder, camera=SMALL)
    write_color(first_rgb, color_image(0, W, H))
    pairs = TumSource(folder, camera=SMALL).pairs
    (folder / pairs[3][3]).write_bytes(b"\x89PNG garbage")
    with pytest.raises(InputError, match=f"{Path(pairs[3][3]).name}: not a readable image"):
        list(TumSource(folder, camera=SMALL).frames())
    write_depth(folder / pairs[3][3], depth_image(0, W + 1, H))
    with pytest.raises(InputError, match="depth is 9x6, colour 8x6"):
        list(TumSource(folder, camera=SMALL).frames())
    write_color(folder / pairs[3][3], color_image(0, W, H))
    with pytest.raises(InputError, match="16-bit"):
        list(TumSource(folder, camera=SMALL).frames())
