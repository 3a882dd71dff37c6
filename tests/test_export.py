"""gslog export: the PLY follows the 3DGS layout splat viewers load; the TUM file is the run's trajectory."""
from __future__ import annotations

import numpy as np

from gslog.export import FLAT_SCALE, SH_C0, export_run, write_ply
from gslog.run_reader import open_run
from gslog.trajectory import format_stamp, quat_xyzw_to_matrix, read_tum
from slam.events import SplatArrays

def read_ply(path):
    """A minimal independent PLY reader: header lines, then the binary vertex records."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    assert header[0] == "ply" and header[1] == "format binary_little_endian 1.0"
    count = int(next(h for h in header if h.startswith("element vertex")).split()[-1])
    names = [h.split()[2] for h in header if h.startswith("property")]
    assert all(h.split()[1] == "float" for h in header if h.startswith("property"))
    return np.frombuffer(data[end:], dtype=[(n, "<f4") for n in names], count=count), names


def test_ply_holds_3dgs_parameters_of_2d_splats(tmp_path):
    rng = np.random.default_rng(3)
    n = 50
    q = rng.normal(size=(n, 4))
    s = SplatArrays(ids=np.arange(n), means=rng.normal(size=(n, 3)), quats=q * 3.0,  # unnormalised on purpose
                    scales=rng.uniform(0.001, 0.1, (n, 2)), colors=rng.uniform(size=(n, 3)),
                    opacities=rng.uniform(0.05, 0.99, n), active=np.ones(n, bool), t_c=np.zeros(n),
                    d_c=np.zeros(n), t_l=np.zeros(n))
    path = tmp_path / "map.ply"
    assert write_ply(path, s) == n
    v, names = read_ply(path)
    assert names == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
                     "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    np.testing.assert_array_equal(np.stack([v["x"], v["y"], v["z"]], 1), s.means)
    rgb = 0.5 + SH_C0 * np.stack([v["f_dc_0"], v["f_dc_1"], v["f_dc_2"]], 1)
    np.testing.assert_allclose(rgb, s.colors, atol=1e-6)
    np.testing.assert_allclose(1 / (1 + np.exp(-v["opacity"].astype(np.float64))), s.opacities, rtol=1e-5)
    np.testing.assert_allclose(np.exp(np.stack([v["scale_0"], v["scale_1"]], 1)), s.scales, rtol=1e-5)
    np.testing.assert_allclose(np.exp(v["scale_2"]), FLAT_SCALE, rtol=1e-5)
    rot = np.stack([v["rot_0"], v["rot_1"], v["rot_2"], v["rot_3"]], 1)  # w x y z
    unit = s.quats / np.linalg.norm(s.quats, axis=1, keepdims=True)
    np.testing.assert_allclose(rot, unit, atol=1e-6)
    for i in range(n):  # the normal is the splat's third rotation axis
        w, x, y, z = unit[i]
        np.testing.assert_allclose([v["nx"][i], v["ny"][i], v["nz"][i]],
                                   quat_xyzw_to_matrix([x, y, z, w])[:, 2], atol=1e-6)


def test_export_writes_the_final_map_and_the_trajectory(tiny_run, tmp_path):
    run_path, result = tiny_run
    d = export_run(run_path, tmp_path / "m.ply", tmp_path / "t.tum")
    assert d["splats"] == len(result.final_map) > 0
    v, _ = read_ply(tmp_path / "m.ply")
    np.testing.assert_array_equal(np.stack([v["x"], v["y"], v["z"]], 1), result.final_map.means)
    tum = read_tum(tmp_path / "t.tum")
    with open_run(run_path) as run:
        traj = run.trajectory()
    np.testing.assert_array_equal(tum.stamps_ns, traj.stamps_ns)
    np.testing.assert_allclose(tum.poses, traj.poses, atol=1e-12)


def test_export_at_a_time_gives_the_map_and_poses_up_to_it(tiny_run, tmp_path, gslog_cli):
    run_path, _ = tiny_run
    with open_run(run_path) as run:
        traj = run.trajectory()
        t_mid = int(traj.stamps_ns[3])
        expected = run.map_at(t_mid)
        final = run.map_at(None)
    assert 0 < len(expected) < len(final)
    r = gslog_cli("export", run_path, "--ply", tmp_path / "m.ply", "--tum", tmp_path / "t.tum",
                  "--time", format_stamp(t_mid))  # exact: synthetic stamps are real dates
    assert r.returncode == 0, r.stderr
    assert f"{len(expected)} splats" in r.stdout and "4 poses" in r.stdout
    v, _ = read_ply(tmp_path / "m.ply")
    np.testing.assert_array_equal(np.stack([v["x"], v["y"], v["z"]], 1), expected.means)
    assert len(read_tum(tmp_path / "t.tum")) == 4


def test_export_defaults_beside_the_run(tiny_run, tmp_path):
    run_path, _ = tiny_run
    copy = tmp_path / "r.mcap"
    copy.write_bytes(run_path.read_bytes())
    d = export_run(copy)
    assert d["ply"] == str(tmp_path / "r.ply") and d["tum"] == str(tmp_path / "r.tum")


def test_export_bad_input_is_one_line_exit_2(tiny_run, tmp_path, gslog_cli, real_data):
    run_path, _ = tiny_run
    for args, words in [
        (("export", tmp_path / "missing.mcap"), "no such file"),
        (("export", real_data / "evo_mcap_example" / "nav2_turtlebot.mcap", "--ply", tmp_path / "x.ply"),
         "not a gslog run"),
        (("export", run_path, "--ply", tmp_path / "x.ply", "--tum", tmp_path / "x.tum", "--time", "-5"),
         "before the run's first frame"),
        (("export", run_path, "--ply", tmp_path / "nope" / "x.ply"), "output folder does not exist"),
    ]:
        r = gslog_cli(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert words in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
