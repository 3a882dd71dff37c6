"""Sessions read by gslog's reader, by Rerun (bundled `rerun` CLI -> .rrd -> rerun.chunk) and by
an independent MCAP reader (@mcap/core under node)."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from gslog.source_types import Calibration, SourceFrame, SourceInfo
from converters.synthetic import SyntheticSource
from gslog import messages as M
from gslog.errors import InputError
from gslog.mcap_io import McapReader
from gslog.session import open_session, write_session
from helpers import REPO, rerun_exe, rrd_archetype_rows
from slam.types import Intrinsics

NODE_CACHE = Path(os.environ.get("GSLOG_NODE_CACHE", Path.home() / ".cache" / "gslog-tests" / "node"))


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    out = tmp_path_factory.mktemp("interop") / "syn.mcap"
    write_session(SyntheticSource(6, 32, 24), out)
    return out


class MillimetreSource:
    """A source with uint16 depth in 1 mm units (RealSense / ScanNet style) and partial ground truth."""

    def __init__(self, n=4, unit=0.001):
        self.n = n
        self.info = SourceInfo("test_mm", "mm", Calibration(Intrinsics(30, 31, 9.5, 7.5, 20, 16),
                                                              "plumb_bob", (0.1, -0.2, 0.001, 0.002, 0.05)),
                               unit, "sha256:0", n)

    def frames(self):
        rng = np.random.default_rng(7)
        for i in range(self.n):
            T = np.eye(4)
            T[:3, 3] = [i * 0.1, 0, 0]
            yield SourceFrame(5_000_000_000 + i * 40_000_000, rng.integers(0, 256, (16, 20, 3), dtype=np.uint8),
                              rng.integers(0, 8000, (16, 20), dtype=np.uint16), T if i % 2 == 0 else None)


def test_reader_api_and_millimetre_depth(tmp_path):
    out = tmp_path / "mm.mcap"
    write_session(MillimetreSource(), out)
    src = list(MillimetreSource().frames())
    with open_session(out) as s:
        assert s.metadata["depth_encoding"] == "16UC1" and s.metadata["depth_units"] == "millimetres"
        assert s.metadata["frame_count"] == "4" and s.metadata["interrupted"] == "false"
        assert s.calibration == MillimetreSource().info.calibration
        assert s.frame_count == 4 and s.has_ground_truth
        stamps, poses = s.ground_truth()
        np.testing.assert_array_equal(stamps, [src[0].stamp_ns, src[2].stamp_ns])
        assert stamps.dtype == np.int64 and poses.shape == (2, 4, 4)
        frames = list(s.frames())
    with McapReader(out) as r:
        depth_raw = [M.image_array(m) for _, _, m in r.messages([M.DEPTH_TOPIC])]
        assert {m.encoding for _, _, m in r.messages([M.DEPTH_TOPIC])} == {"16UC1"}
    for f, sf, raw in zip(frames, src, depth_raw):
        np.testing.assert_array_equal(raw, sf.depth)  # stored losslessly as the source's millimetres
        np.testing.assert_array_equal(f.depth, (sf.depth.astype(np.float64) * 0.001).astype(np.float32))
        np.testing.assert_array_equal(f.color, sf.color)
        assert (f.gt_pose is None) == (sf.gt_pose is None)
    assert [f.index for f in frames] == [0, 1, 2, 3]


def test_float32_millimetre_unit_is_kept_exactly(tmp_path):
    unit = float(np.float32(0.001))  # what librealsense reports
    out = tmp_path / "rs.mcap"
    write_session(MillimetreSource(2, unit), out)
    with open_session(out) as s:
        assert s.metadata["depth_encoding"] == "16UC1" and float(s.metadata["depth_unit_m"]) == unit
        for f, sf in zip(s.frames(), MillimetreSource(2, unit).frames()):
            np.testing.assert_array_equal(f.depth, (sf.depth.astype(np.float64) * unit).astype(np.float32))


def test_not_a_session(tmp_path):
    p = tmp_path / "other.mcap"
    from gslog.mcap_io import McapWriter

    with McapWriter(p) as w:
        w.write("/x", M.POSE_STAMPED, 1, M.pose_stamped(1, "world", np.eye(4)))
    with pytest.raises(InputError, match="not a session"):
        open_session(p)


def test_rerun_reads_archetypes(session, tmp_path):
    rrd = tmp_path / "syn.rrd"
    r = subprocess.run([rerun_exe(), "mcap", "convert", session, "-o", rrd], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    rows = rrd_archetype_rows(rrd)
    src = SyntheticSource(6, 32, 24)
    frames = list(src.frames())
    k = src.intrinsics
    color = rows[(M.COLOR_TOPIC, "Image:buffer")]
    assert len(color) == 6
    assert bytes(color[0][0]) == frames[0].color.tobytes()
    depth = rows[(M.DEPTH_TOPIC, "DepthImage:buffer")]
    assert len(depth) == 6
    assert np.array_equal(np.frombuffer(bytes(depth[3][0]), np.float32).reshape(24, 32), frames[3].depth)
    pinhole = rows[(M.COLOR_INFO_TOPIC, "Pinhole:image_from_camera")]
    assert len(pinhole) == 6
    np.testing.assert_allclose(pinhole[0][0], [k.fx, 0, 0, 0, k.fy, 0, k.cx, k.cy, 1], rtol=1e-6)
    assert rows[(M.COLOR_INFO_TOPIC, "Pinhole:resolution")][0][0] == [32, 24]
    translations = rows[(M.TF_TOPIC, "Transform3D:translation")]
    assert len(translations) == 6
    np.testing.assert_allclose(translations[2][0], frames[2].gt_pose[:3, 3], atol=1e-6)
    assert rows[(M.TF_TOPIC, "Transform3D:parent_frame")][0] == [M.WORLD_FRAME]
    assert rows[(M.TF_TOPIC, "Transform3D:child_frame")][0] == [M.COLOR_OPTICAL_FRAME]


def test_rerun_reads_compressed_colour(tmp_path):
    out, rrd = tmp_path / "jpeg.mcap", tmp_path / "jpeg.rrd"
    write_session(SyntheticSource(3, 32, 24), out, color_format="jpeg")
    r = subprocess.run([rerun_exe(), "mcap", "convert", out, "-o", rrd], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    blobs = rrd_archetype_rows(rrd)[(M.COLOR_COMPRESSED_TOPIC, "EncodedImage:blob")]
    assert len(blobs) == 3 and bytes(blobs[0][0])[:2] == b"\xff\xd8"  # JPEG start-of-image


def _node_modules() -> Path:
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip("node/npm not installed: the @mcap/core cross-check needs Node.js")
    modules = NODE_CACHE / "node_modules"
    if not (modules / "@mcap" / "core").is_dir() or not (modules / "fzstd").is_dir():
        NODE_CACHE.mkdir(parents=True, exist_ok=True)
        r = subprocess.run([npm, "install", "--no-audit", "--no-fund", "--silent", "--prefix", NODE_CACHE,
                            "@mcap/core@2", "fzstd@0.1"], capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, f"npm install @mcap/core failed: {r.stderr}"
    return modules


def test_mcap_core_under_node_counts_the_same(session, tmp_path):
    modules = _node_modules()
    jpeg = tmp_path / "jpeg.mcap"
    write_session(SyntheticSource(3, 16, 12), jpeg, color_format="jpeg")
    for path in (session, jpeg):
        r = subprocess.run(["node", REPO / "tests" / "node" / "count_topics.cjs", path], capture_output=True,
                           text=True, timeout=120, env=dict(os.environ, NODE_PATH=str(modules)))
        assert r.returncode == 0, r.stderr
        out = json.loads(r.stdout)
        with McapReader(path) as reader:
            assert out["counts"] == reader.topic_counts()
            assert out["profile"] == "ros2"
    assert Counter(out["counts"])[M.COLOR_COMPRESSED_TOPIC] == 3


def test_same_input_same_messages(tmp_path):
    """Sessions are deterministic message for message (chunk boundaries may follow wall time)."""
    paths = [tmp_path / "a.mcap", tmp_path / "b.mcap"]
    for p in paths:
        write_session(SyntheticSource(4, 16, 12, seed=2, depth_noise=0.01), p)
    streams = []
    for p in paths:
        with McapReader(p) as r:
            streams.append(([(m.topic, m.log_time_ns, m.data) for m in r.raw_messages()], r.metadata))
    assert streams[0] == streams[1]
