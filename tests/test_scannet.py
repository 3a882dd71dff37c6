"""ScanNet converters on files written in the real formats: a version-4 .sens and an exported folder."""
from __future__ import annotations

import hashlib

import cv2
import numpy as np
import pytest

from _scannet_data import INTRINSIC_DEPTH, jpeg_bytes, make_scene, write_exported, write_sens
from converters.scannet import ExportedSource, SensSource
from gslog.errors import InputError


def _decoded(rgb: np.ndarray) -> np.ndarray:
    """What a JPEG decoder gives back for the colour the test wrote (the source image, decoded)."""
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(jpeg_bytes(rgb), np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _block_mean(rgb: np.ndarray, f: int) -> np.ndarray:
    h, w = rgb.shape[0] // f, rgb.shape[1] // f
    return rgb.reshape(h, f, w, f, 3).astype(np.float64).mean(axis=(1, 3))


def _check_intrinsics(info, width, height, as_stored):
    """Calibration = intrinsic_depth at the depth resolution, value for value as the file stores it."""
    k = info.calibration.intrinsics
    assert (k.width, k.height) == (width, height)
    stored = [as_stored(INTRINSIC_DEPTH[r, c]) for r, c in ((0, 0), (1, 1), (0, 2), (1, 2))]
    assert [k.fx, k.fy, k.cx, k.cy] == stored
    assert info.calibration.distortion == (0.0,) * 5


def _float32(v):  # .sens stores float32
    return float(np.float32(v))


def _text(v):  # the export writes '%f'
    return float(f"{v:f}")


def test_sens_frames_poses_intrinsics_and_invalid_pose(tmp_path):
    scene = make_scene(n=4, invalid=(1,))
    path = write_sens(tmp_path / "scene0000_00.sens", scene)
    src = SensSource(path)
    info = src.info
    assert info.source_format == "scannet-sens" and info.sequence == "scene0000_00"
    assert info.frame_count == 4 and info.depth_scale == 0.001
    assert info.input_hash == "sha256:" + hashlib.sha256(path.read_bytes()).hexdigest()
    assert info.extra["invalid_poses"] == "1" and info.extra["invalid_pose_frames"] == "1"
    assert info.extra["color_resized_from"] == "64x48"
    assert info.extra["timestamps"] == "frame index at 30 fps"
    _check_intrinsics(info, 32, 24, _float32)

    frames = list(src.frames())
    assert len(frames) == 4
    assert [f.stamp_ns for f in frames] == [round(i * 1e9 / 30) for i in range(4)]
    for i, (f, depth, pose) in enumerate(zip(frames, scene.depths, scene.poses)):
        assert f.depth.dtype == np.uint16 and np.array_equal(f.depth, depth)
        assert f.color.dtype == np.uint8 and f.color.shape == (24, 32, 3)
        # colour went to the depth resolution: a 2x area average of the decoded source image
        assert np.abs(f.color - _block_mean(_decoded(scene.colors[i]), 2)).max() <= 1.0
        if i == 1:
            assert f.gt_pose is None
        else:
            assert np.array_equal(f.gt_pose, pose.astype(np.float64))


def test_sens_native_resolution_colour_exact_and_sens_timestamps(tmp_path):
    scene = make_scene(n=3, depth_size=(32, 24), color_size=(32, 24), invalid=(), timestamps=True)
    src = SensSource(write_sens(tmp_path / "s.sens", scene, depth_shift=4000.0))
    assert src.info.depth_scale == 1 / 4000.0
    assert "color_resized_from" not in src.info.extra
    assert src.info.extra["invalid_poses"] == "0"
    assert src.info.extra["timestamps"] == ".sens timestamp_depth (microseconds)"
    frames = list(src.frames())
    assert [f.stamp_ns for f in frames] == [t * 1000 for t in scene.timestamps_us]
    for f, color in zip(frames, scene.colors):
        assert np.array_equal(f.color, _decoded(color))
    assert all(f.gt_pose is not None for f in frames)


@pytest.mark.parametrize("cut", [2, 30, 300, 369, -500, -9])
def test_truncated_sens_is_one_line_input_error(tmp_path, cut):
    full = write_sens(tmp_path / "full.sens", make_scene(n=3)).read_bytes()
    # header: 319 bytes; 369 is inside frame 0's header; -9 cuts the last depth (IMU count: last 8 bytes)
    path = tmp_path / "cut.sens"
    path.write_bytes(full[:cut])
    with pytest.raises(InputError) as e:
        SensSource(path)
    assert e.value.path == str(path)
    assert "truncated" in e.value.problem and "\n" not in str(e.value)


def test_bad_sens_files(tmp_path):
    scene = make_scene(n=2)
    with pytest.raises(InputError, match="version 4"):
        SensSource(write_sens(tmp_path / "v3.sens", scene, version=3))
    with pytest.raises(InputError, match="no such file"):
        SensSource(tmp_path / "missing.sens")
    # a corrupt zlib depth payload is caught when that frame is decoded, after the good frames
    frames = SensSource(write_sens(tmp_path / "bad.sens", scene, corrupt_depth_frame=1)).frames()
    assert np.array_equal(next(frames).depth, scene.depths[0])
    with pytest.raises(InputError, match="frame 1 cannot be decompressed"):
        next(frames)


def test_exported_folder(tmp_path):
    scene = make_scene(n=4, invalid=(2,))
    folder = write_exported(tmp_path / "scene0001_00", scene, numbers=[0, 10, 20, 30])
    src = ExportedSource(folder)
    info = src.info
    assert info.source_format == "scannet-exported" and info.sequence == "scene0001_00"
    assert info.frame_count == 4 and info.depth_scale == 0.001
    assert info.extra["invalid_poses"] == "1" and info.extra["invalid_pose_frames"] == "20"
    assert info.input_hash.startswith("sha256:") and len(info.input_hash) == 71
    _check_intrinsics(info, 32, 24, _text)

    frames = list(src.frames())
    assert [f.stamp_ns for f in frames] == [round(n * 1e9 / 30) for n in (0, 10, 20, 30)]
    for i, f in enumerate(frames):
        assert np.array_equal(f.depth, scene.depths[i])
        assert f.color.shape == (24, 32, 3)
        assert np.abs(f.color - _block_mean(_decoded(scene.colors[i]), 2)).max() <= 1.0
        if i == 2:
            assert f.gt_pose is None
        else:  # poses are exported with 6 decimals
            np.testing.assert_allclose(f.gt_pose, scene.poses[i], atol=5e-7)
    # the hash covers the content: changing one pose changes it
    (folder / "pose" / "10.txt").write_text((folder / "pose" / "10.txt").read_text().replace("1.000000", "0.999999", 1))
    assert ExportedSource(folder).info.input_hash != info.input_hash


def test_exported_native_resolution_colour_exact(tmp_path):
    scene = make_scene(n=2, color_size=(32, 24), invalid=())
    src = ExportedSource(write_exported(tmp_path / "e", scene))
    for f, color in zip(src.frames(), scene.colors):
        assert np.array_equal(f.color, _decoded(color))


def test_bad_exported_folders(tmp_path):
    scene = make_scene(n=3, invalid=())
    folder = write_exported(tmp_path / "e", scene)
    (folder / "pose" / "1.txt").unlink()
    with pytest.raises(InputError, match="has no pose") as e:
        ExportedSource(folder)
    assert e.value.path.endswith("1.txt")

    folder = write_exported(tmp_path / "f", scene)
    (folder / "color" / "2.jpg").write_bytes(b"not a jpeg")
    src = ExportedSource(folder)
    with pytest.raises(InputError, match="cannot be decoded"):
        list(src.frames())

    folder = write_exported(tmp_path / "g", scene)
    cv2.imwrite(str(folder / "depth" / "0.png"), np.zeros((24, 32), np.uint8))
    with pytest.raises(InputError, match="16-bit"):
        ExportedSource(folder)

    folder = write_exported(tmp_path / "h", scene)
    cv2.imwrite(str(folder / "depth" / "2.png"), np.zeros((12, 16), np.uint16))
    with pytest.raises(InputError, match="first frame"):
        list(ExportedSource(folder).frames())

    with pytest.raises(InputError, match="not an exported ScanNet folder"):
        ExportedSource(tmp_path)


# --- end to end: `gslog record` -> session .mcap -> gslog.session reader ------------------------


def _check_session(out, src, scene, invalid):
    from gslog.session import depth_to_metres, open_session

    with open_session(out) as s:
        assert s.frame_count == len(scene.depths)
        assert s.calibration == src.info.calibration
        assert s.metadata["source_format"] == src.info.source_format
        assert s.metadata["input_hash"] == src.info.input_hash
        assert s.metadata["depth_encoding"] == "16UC1"
        assert s.source_metadata["invalid_poses"] == str(len(invalid))
        stamps, poses = s.ground_truth()
        assert len(stamps) == len(scene.depths) - len(invalid)  # invalid poses are never copied
        frames = list(s.frames())
    expected = list(src.frames())
    for i, (f, e) in enumerate(zip(frames, expected)):
        assert f.stamp_ns == e.stamp_ns
        assert np.array_equal(f.depth, depth_to_metres(e.depth, 0.001))  # exact, in metres
        np.testing.assert_allclose(f.depth, scene.depths[i] * 0.001, rtol=1e-7)
        assert np.array_equal(f.color, e.color)
        assert (f.gt_pose is None) == (i in invalid)
        if f.gt_pose is not None:
            # PoseStamped keeps a quaternion: the (6-decimal or float32) rotation comes back orthonormalised
            np.testing.assert_allclose(f.gt_pose, e.gt_pose, atol=1e-6)


def test_record_sens_end_to_end(tmp_path, gslog_cli):
    scene = make_scene(n=4, invalid=(1,))
    sens = write_sens(tmp_path / "scene0002_00.sens", scene)
    out = tmp_path / "s.mcap"
    r = gslog_cli("record", sens, "-o", out, "--no-progress")
    assert r.returncode == 0, r.stderr
    _check_session(out, SensSource(sens), scene, invalid=[1])


def test_record_exported_end_to_end(tmp_path, gslog_cli):
    scene = make_scene(n=3, invalid=(0,))
    folder = write_exported(tmp_path / "scene0003_00", scene)
    out = tmp_path / "e.mcap"
    r = gslog_cli("record", folder, "-o", out, "--no-progress")
    assert r.returncode == 0, r.stderr
    _check_session(out, ExportedSource(folder), scene, invalid=[0])


def test_record_truncated_sens_fails_cleanly(tmp_path, gslog_cli):
    data = write_sens(tmp_path / "full.sens", make_scene(n=3)).read_bytes()
    cut = tmp_path / "cut.sens"
    cut.write_bytes(data[:-100])
    out = tmp_path / "t.mcap"
    r = gslog_cli("record", cut, "-o", out, "--no-progress")
    assert r.returncode == 2
    assert r.stderr.startswith(f"gslog: error: {cut}: truncated .sens file") and r.stderr.count("\n") == 1
    assert not out.exists()
