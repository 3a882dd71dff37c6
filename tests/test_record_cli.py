"""`gslog record` / `gslog info` from the command line: options, frame selection, bad input handling."""
from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from helpers import color_image, depth_image, write_color, write_depth
from converters.synthetic import SyntheticSource
from gslog.errors import InputError
from converters.record import SelectedSource
from converters.registry import open_source
from gslog.session import open_session


def test_console_script_runs(tmp_path):
    from helpers import run_gslog

    out = tmp_path / "s.mcap"
    r = run_gslog("record", "synthetic", "-o", out, "--frames", 2, "--width", 16, "--height", 12)
    assert r.returncode == 0 and out.exists(), r.stderr
    r = run_gslog("info", tmp_path / "missing.mcap")
    assert r.returncode == 2 and r.stderr.strip() == f"gslog: error: {tmp_path / 'missing.mcap'}: no such file"


def test_record_synthetic_and_info_json(tmp_path, gslog_cli):
    out = tmp_path / "s.mcap"
    r = gslog_cli("record", "synthetic", "-o", out, "--frames", 6, "--width", 32, "--height", 24, "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "6 frames" in r.stdout
    r = gslog_cli("info", out, "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["session"]["frames"] == 6 and d["session"]["ground_truth"] is True
    assert (d["session"]["width"], d["session"]["height"]) == (32, 24)
    assert d["topics"]["/camera/color/image_raw"] == {"schema": "sensor_msgs/msg/Image", "count": 6}
    assert d["metadata"]["gslog.session"]["source_format"] == "synthetic"
    assert abs(d["session"]["duration_s"] - 5 / 30) < 1e-6
    text = gslog_cli("info", out).stdout
    assert "frames:       6" in text and "ground truth: yes" in text and "resolution:   32x24" in text


def _completions(words: str) -> list[str]:
    import subprocess

    from helpers import start_gslog

    p = start_gslog(env={"_GSLOG_COMPLETE": "bash_complete", "COMP_WORDS": words,
                         "COMP_CWORD": str(len(words.split()) - 1)}, stdout=subprocess.PIPE, text=True)
    out, _ = p.communicate(timeout=60)
    assert p.returncode == 0
    return out.split()


def test_shell_completion_through_click():
    """README's completion line: click completes gslog's commands and options."""
    assert _completions("gslog rec") == ["plain,record", "plain,recover"]
    assert "plain,--connect" in _completions("gslog view x.mcap --con")


def test_every_command_has_json():
    """Every command (each of a group's too) reports something; each prints it as JSON with --json (issue 12)."""
    import click

    import cli

    def leaves(group, prefix=""):
        for name, c in group.commands.items():
            yield from leaves(c, f"{prefix}{name} ") if isinstance(c, click.Group) else [(f"{prefix}{name}", c)]

    names = [name for name, _ in leaves(cli.gslog)]
    assert "config presets" in names and "run" in names
    assert [name for name, c in leaves(cli.gslog) if not any("--json" in p.opts for p in c.params)] == []


def test_record_and_recover_json(tmp_path, gslog_cli):
    """--json prints what the text line says, as the other commands' --json do (gslog/jsonout.py)."""
    from gslog.mcap_io import McapReader

    out, mesh = tmp_path / "s.mcap", tmp_path / "room.ply"
    # 16 raw frames at 320x240 (8.6 MB) fill three 4 MiB chunks whatever the machine's speed, so a cut at
    # two thirds leaves whole chunks to recover
    r = gslog_cli("record", "synthetic", "-o", out, "--frames", 16, "--width", 320, "--height", 240, "--mesh", mesh,
                  "--json", "--no-progress")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == {"frames": 16, "ground_truth": 16, "path": str(out), "mesh": str(mesh)}
    assert mesh.is_file()
    cut = tmp_path / "cut.mcap"
    data = out.read_bytes()
    cut.write_bytes(data[:len(data) * 2 // 3])  # cut inside the data: the last record is incomplete
    fixed = tmp_path / "fixed.mcap"
    r = gslog_cli("recover", cut, "-o", fixed, "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    with McapReader(fixed) as f:
        counts = f.topic_counts()
    assert d["path"] == str(fixed) and d["counts"] == counts and d["kept"] == sum(counts.values()) > 0
    assert d["damaged_chunks"] == 0 and d["cut_bytes"] > 0
    text = gslog_cli("recover", cut, "-o", tmp_path / "again.mcap").stdout
    assert f"kept {d['kept']} messages on {len(counts)} topics" in text and f"{d['cut_bytes']} cut-off bytes" in text


def test_record_a_synthetic_tour_from_the_cli(tmp_path, gslog_cli):
    from converters.synthetic import trajectory

    out = tmp_path / "tour.mcap"
    r = gslog_cli("record", "synthetic", "-o", out, "--trajectory", "tour", "--laps", 1.5, "--frames", 9,
                  "--width", 16, "--height", 12, "--no-progress")
    assert r.returncode == 0, r.stderr
    with open_session(out) as s:
        gt = np.array([f.gt_pose for f in s.frames()])
    np.testing.assert_allclose(gt, trajectory("tour", 9, laps=1.5), atol=1e-12)
    r = gslog_cli("record", "synthetic", "-o", tmp_path / "bad.mcap", "--trajectory", "tour", "--laps", 0)
    assert r.returncode == 2 and "--laps" in r.stderr and "Traceback" not in r.stderr


def test_frame_range_stride_scale(tmp_path, gslog_cli):
    out = tmp_path / "sel.mcap"
    r = gslog_cli("record", "synthetic", "-o", out, "--frames", 12, "--width", 32, "--height", 24,
                  "--start", 2, "--end", 11, "--stride", 3, "--scale", 0.5, "--color", "png", "--no-progress")
    assert r.returncode == 0, r.stderr
    src = SyntheticSource(12, 32, 24)
    with open_session(out) as s:
        k = s.calibration.intrinsics
        assert (k.width, k.height) == (16, 12)
        assert k == src.intrinsics.scaled(0.5)
        frames = list(s.frames())
        assert s.color_topic == "/camera/color/image_raw/compressed"
    assert [f.stamp_ns for f in frames] == [src.stamp_ns(i) for i in (2, 5, 8)]
    full = list(src.frames())
    for f, i in zip(frames, (2, 5, 8)):
        # nearest-exact: the depth of pixel (r, c) is the source depth at (2r + 1, 2c + 1)
        np.testing.assert_array_equal(f.depth, full[i].depth[1::2, 1::2])
        assert f.color.shape == (12, 16, 3)
        np.testing.assert_allclose(f.gt_pose, full[i].gt_pose, atol=1e-12)


def test_selected_source_counts():
    src = SyntheticSource(10, 16, 12)
    assert SelectedSource(src, 1, None, 2).info.frame_count == 5
    assert SelectedSource(src, 0, 4, 1).info.frame_count == 4
    assert SelectedSource(src, 0, None, 1, max_frames=3).info.frame_count == 3
    assert len(list(SelectedSource(src, 0, None, 1, max_frames=3).frames())) == 3
    with pytest.raises(InputError, match="past the last frame"):
        SelectedSource(src, 10)


SMALL = ["--intrinsics", "12,12,7.5,5.5"]


def _tum(tmp_path, n=4, width=16, height=12):
    folder = tmp_path / "rgbd_dataset_freiburg3_tiny"
    rgb, depth = ["# rgb"], ["# depth"]
    for i in range(n):
        t = 10 + i / 30
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth.append(f"{t + 0.004:.6f} depth/{t + 0.004:.6f}.png")
        write_color(folder / f"rgb/{t:.6f}.png", color_image(i, width, height))
        write_depth(folder / f"depth/{t + 0.004:.6f}.png", depth_image(i, width, height))
    (folder / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (folder / "depth.txt").write_text("\n".join(depth) + "\n")
    return folder


def test_bad_inputs_one_line_exit_2_no_file(tmp_path, gslog_cli):
    out = tmp_path / "out.mcap"
    folder = _tum(tmp_path)
    cases = [
        (["record", tmp_path / "missing", "-o", out], "missing: no such file or folder"),
        (["record", tmp_path, "-o", out], "not a TUM RGB-D, Replica (NICE-SLAM) or exported ScanNet folder"),
        (["record", folder, "-o", out, "--format", "replica"], "results: missing (not a Replica folder?)"),
        (["record", folder, "-o", out, "--start", 10, *SMALL], "past the last frame"),
        (["record", folder, "-o", out], "image is 16x12, camera fr3 is 640x480"),
        (["record", "synthetic", "-o", tmp_path / "nodir" / "x.mcap"], "output folder does not exist"),
        (["info", tmp_path / "nothing.mcap"], "nothing.mcap: no such file"),
    ]
    (tmp_path / "bad.txt").write_text("x")
    cases.append((["record", tmp_path / "bad.txt", "-o", out], "not a recognised input"))
    # a corrupt image in the middle of the sequence: conversion stops, no half-written file
    depth_files = sorted((folder / "depth").iterdir())
    depth_files[2].write_bytes(b"\x89PNG\r\n\x1a\n not really")
    cases.append((["record", folder, "-o", out, "--no-progress", *SMALL], f"{depth_files[2].name}: not a readable image"))
    for args, message in cases:
        r = gslog_cli(*args)
        assert r.returncode == 2, (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("gslog: error: ") and message in lines[0], (args, r.stderr)
        assert "Traceback" not in r.stderr
        assert not out.exists(), args
    write_depth(depth_files[2], depth_image(2, 16, 8))  # mismatched size
    r = gslog_cli("record", folder, "-o", out, "--no-progress", *SMALL)
    assert r.returncode == 2 and "depth is 16x8, colour 16x12" in r.stderr and not out.exists()


def test_tum_folder_records_with_detected_camera(tmp_path, gslog_cli):
    folder = _tum(tmp_path, 2, 640, 480)
    out = tmp_path / "fr3.mcap"
    r = gslog_cli("record", folder, "-o", out, "--scale", 0.25, "--no-progress")
    assert r.returncode == 0, r.stderr
    with open_session(out) as s:
        assert s.frame_count == 2 and not s.has_ground_truth
        k = s.calibration.intrinsics
        assert (k.width, k.height) == (160, 120) and abs(k.fx - 535.4 / 4) < 1e-9


def test_missing_realsense_library_is_one_clear_message(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # import fails as it does without libusb
    with pytest.raises(InputError, match="libusb-1.0"):
        open_source("realsense")
    bag = tmp_path / "x.bag"
    bag.write_bytes(b"")
    with pytest.raises(InputError, match="libusb-1.0"):
        open_source(str(bag))
