"""`gslog suite`: 4 tiny synthetic sessions × 2 configs on the process pool (and, slow, on a local Ray
cluster the test starts), resume after a removed result and after a kill, a changed config re-running
only its jobs, a worse config flagged as a regression with its first divergence, a corrupt session
failing alone, and one-line errors for bad suite files."""
from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import yaml

from helpers import REPO, run_gslog, start_gslog
from gslog import run_format as R
from gslog.diff import compare_streams, load_record
from gslog.run_reader import open_run
from slam import repro

TINY = {"mapping.first_iterations": 20, "mapping.iterations": 3, "tracking.max_iterations": 10,
        "keyframes.distance": 0.02, "backend_process": False, "threads": 1}
SESSIONS = 4


def write_suite(path: Path, configs: dict, sessions: str = "sessions/*.mcap", **extra) -> Path:
    path.write_text(yaml.safe_dump({"sessions": [{"path": sessions, "frames": 6}], "configs": configs, **extra}))
    return path


def small_suite(workspace: Path) -> Path:
    """Two of the sessions with the base config: 2 jobs, for the kill and Ctrl-C tests."""
    return write_suite(workspace / "small.yaml", {"base": suite_configs()["base"]}, sessions="sessions/s[01].mcap")


def suite_configs(**changes) -> dict:
    """Two configs: ``base`` and ``fewer`` (fewer tracking iterations), each overridable."""
    return {"base": {"set": {**TINY, **changes.get("base", {})}},
            "fewer": {"set": [f"{k}={v}" for k, v in {**TINY, "tracking.max_iterations": 4,
                                                       **changes.get("fewer", {})}.items()]}}


def rows(folder: Path) -> dict[tuple[str, str], dict]:
    data = json.loads((folder / "results.json").read_text())
    return {(r["session"], r["config"]): r for r in data["jobs"]}


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """Four synthetic sessions (different seeds) beside a suite file."""
    from converters.record import record

    from converters.synthetic import SyntheticOptions

    root = tmp_path_factory.mktemp("suite")
    (root / "sessions").mkdir()
    for i in range(SESSIONS):
        record("synthetic", root / "sessions" / f"s{i}.mcap", options=SyntheticOptions(frames=8, width=40, height=30, seed=i),
               progress=False)
    write_suite(root / "suite.yaml", suite_configs())
    return root


@pytest.fixture(scope="module")
def first(workspace):
    """The suite run once on a pool of 2: the baseline of the other tests."""
    out = workspace / "first"
    r = run_gslog("suite", workspace / "suite.yaml", "-o", out, "--jobs", "2", "--no-progress", timeout=600)
    assert r.returncode == 0, r.stderr
    return out, r


def test_pool_runs_every_session_and_config(first, workspace):
    out, r = first
    table = rows(out)
    assert sorted(table) == sorted((f"s{i}", c) for i in range(SESSIONS) for c in ("base", "fewer"))
    for row in table.values():
        assert row["verdict"] == "new" and row.get("error") is None
        assert row["frames"] == 6 and row["keyframes"] >= 1 and row["splats"] > 0 and row["threads"] == 1
        assert row["ate_rmse_m"] > 0 and row["rpe_trans_rmse_m"] > 0 and row["fps"] > 0
        assert row["loops_accepted"] + row["loops_rejected"] >= 0
        assert row["psnr_keyframes_db"] > 5 and 0 < row["ssim_keyframes"] <= 1  # gslog eval's columns
        assert row["depth_l1_keyframes_cm"] >= 0 and row["ply_mb"] > 0 and row["peak_rss_mb_total"] > 0
        run = load_record(out / row["run"])  # a complete run file, as gslog run writes it
        assert run.kind == "run" and len(run.trajectory) == 6
        assert run.config["tracking"]["max_iterations"] == (10 if row["config"] == "base" else 4)
    assert len({row["key"] for row in table.values()}) == 2 * SESSIONS
    assert "s3       fewer" in r.stdout and "8 jobs: 8 new (8 run, 0 already finished" in r.stdout
    md = (out / "results.md").read_text()
    assert "| session | config | ATE m |" in md and "| PSNR dB | SSIM | depth L1 cm | PLY MB | peak MB |" in md
    assert md.count("| new |") == 8
    assert not list((out / "jobs").glob("*.partial"))


def test_rerun_skips_finished_jobs_and_runs_a_removed_one(first, tmp_path):
    out = tmp_path / "again"
    shutil.copytree(first[0], out)
    removed = rows(out)[("s1", "fewer")]
    (out / "jobs" / f"{removed['key']}.json").unlink()
    r = run_gslog("suite", first[0].parent / "suite.yaml", "-o", out, "--baseline", first[0], "--no-progress",
                  timeout=300)
    assert r.returncode == 0, r.stderr
    assert "7 finished job(s) skipped, 1 to run" in r.stderr
    assert "(1 run, 7 already finished" in r.stdout
    assert all(row["verdict"] == "within" for row in rows(out).values())  # the re-run reproduced it


def test_killed_suite_resumes_and_reproduces_the_pool_results(first, workspace, tmp_path):
    out = tmp_path / "killed"
    p = start_gslog("suite", small_suite(workspace), "-o", out, "--jobs", "1", "--no-progress",
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        while not list((out / "jobs").glob("*.json")) and time.monotonic() < deadline and p.poll() is None:
            time.sleep(0.2)
        assert p.poll() is None, "the suite ended before it could be killed"
    finally:
        os.killpg(p.pid, signal.SIGKILL)  # the suite, its pool worker and what they started
        p.wait()
    done = len(list((out / "jobs").glob("*.json")))
    assert done == 1 and not (out / "results.json").exists()
    r = run_gslog("suite", small_suite(workspace), "-o", out, "--baseline", first[0], "--jobs", "2", "--no-progress",
                  timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "1 finished job(s) skipped, 1 to run" in r.stderr
    table = rows(out)
    assert sorted(table) == [("s0", "base"), ("s1", "base")]
    assert all(row["verdict"] == "within" for row in table.values()), r.stdout  # pool size 1 vs 2: same runs


def test_ctrl_c_stops_cleanly_and_keeps_finished_jobs(workspace, tmp_path):
    out = tmp_path / "interrupted"
    p = start_gslog("suite", small_suite(workspace), "-o", out, "--jobs", "1", "--no-progress",
                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 300
    while not list((out / "jobs").glob("*.json")) and time.monotonic() < deadline and p.poll() is None:
        time.sleep(0.2)
    assert p.poll() is None, "the suite ended before Ctrl-C"
    os.killpg(p.pid, signal.SIGINT)  # a terminal's Ctrl-C: the whole foreground group
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert "interrupted; finished jobs are kept in" in err and "Traceback" not in err, err
    finished = sorted((out / "jobs").glob("*.json"))
    assert len(finished) == 1 and not list((out / "jobs").glob("*.partial"))
    for f in finished:
        row = json.loads(f.read_text())
        assert row["frames"] == 6 and load_record(out / row["run"]).kind == "run"
    for run in (out / "jobs").glob("*.mcap"):  # an interrupted job's run file is complete, with its frames so far
        if not run.with_suffix(".json").exists():
            with open_run(run) as r:
                assert r.metadata[R.SUMMARY_METADATA]["interrupted"] == "true"


def test_changed_config_reruns_only_its_jobs_and_a_worse_one_regresses(first, workspace, tmp_path):
    out = tmp_path / "changed"
    shutil.copytree(first[0], out)
    suite = write_suite(workspace / "worse.yaml", suite_configs(fewer={"tracking.max_iterations": 1}),
                        tolerances={"max_trans": 0.002, "max_ate_gt_increase": 0.002}, baseline="first")
    r = run_gslog("suite", suite, "-o", out, "--no-progress", timeout=600)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "4 finished job(s) skipped, 4 to run" in r.stderr  # base is unchanged, fewer is new
    table = rows(out)
    for i in range(SESSIONS):
        assert table[(f"s{i}", "base")]["verdict"] == "within"
        worse = table[(f"s{i}", "fewer")]
        assert worse["verdict"] == "regressed", worse
        assert worse["divergence"]["topic"] == "pose" and 0 < worse["divergence"]["frame"] < 6
        assert any(v.startswith("max_trans") for v in worse["violations"])
    assert "first divergence at frame" in r.stdout and "regressed" in (out / "results.md").read_text()
    assert json.loads((out / "results.json").read_text())["exit_code"] == 1

    # the other way round: the 4-iteration runs against the 1-iteration baseline are improvements
    back = tmp_path / "back"
    shutil.copytree(first[0], back)
    r = run_gslog("suite", workspace / "suite.yaml", "-o", back, "--baseline", out, "--no-progress", timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "(0 run, 8 already finished" in r.stdout
    back_rows = rows(back)
    for i in range(SESSIONS):
        assert back_rows[(f"s{i}", "base")]["verdict"] == "within"
        better = back_rows[(f"s{i}", "fewer")]
        assert better["verdict"] == "improved" and better["ate_rmse_m"] < table[(f"s{i}", "fewer")]["ate_rmse_m"]


def test_corrupt_session_fails_alone(workspace, tmp_path):
    sessions = tmp_path / "sessions"
    sessions.mkdir()
    shutil.copy(workspace / "sessions" / "s0.mcap", sessions / "good.mcap")
    (sessions / "bad.mcap").write_bytes((workspace / "sessions" / "s1.mcap").read_bytes()[:30000])  # cut short
    suite = tmp_path / "suite.yaml"
    suite.write_text(yaml.safe_dump({"sessions": ["sessions/*.mcap"], "configs": {"base": {"set": TINY}}}))
    r = run_gslog("suite", suite, "-o", tmp_path / "out", "--no-progress", timeout=300)
    assert r.returncode == 1, r.stderr
    table = rows(tmp_path / "out")
    assert table[("bad", "base")]["verdict"] == "failed" and "bad.mcap" in table[("bad", "base")]["error"]
    assert table[("good", "base")]["verdict"] == "new" and table[("good", "base")]["frames"] == 8
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize("doc, message", [
    ({"configs": {"a": {}}}, "sessions: missing"),
    ({"sessions": ["nothing/*.mcap"], "configs": {"a": {}}}, "sessions[0].path: 'nothing/*.mcap' matches no session"),
    ({"sessions": [{"path": "s.mcap", "frames": 0}], "configs": {"a": {}}}, "sessions[0].frames: expected a whole"),
    ({"sessions": [{"path": "s.mcap", "scale": 9}], "configs": {"a": {}}}, "sessions[0].scale: config input.scale"),
    ({"sessions": ["s.mcap"], "configs": {"a": {"set": ["tracking.bogus=1"]}}},
     "configs.a: unknown config key 'tracking.bogus'"),
    ({"sessions": ["s.mcap"], "configs": {"a": {"set": {"keyframes.covisibility": 2}}}},
     "configs.a: config keyframes.covisibility: must be in [0, 1], got 2.0"),
    ({"sessions": ["s.mcap"], "configs": {"a": {"config": "missing.yaml"}}}, "missing.yaml: no such config file"),
    ({"sessions": ["s.mcap"], "configs": {"a": {"sets": []}}}, "configs.a.sets: unknown key"),
    ({"sessions": ["s.mcap"], "configs": {"a": {}}, "tolerances": {"max_tran": 1}}, "tolerances: unknown tolerance"),
    ({"sessions": ["s.mcap"], "configs": {"a": {}}, "tolerances": {"max_ate": -1}}, "tolerances: tolerance 'max_ate'"),
    ({"sessions": ["s.mcap"], "configs": {"a": {}}, "baseline": "nowhere"}, "baseline: "),
    ({"sessions": ["s.mcap"], "configs": {"a": {}}, "extra": 1}, "extra: unknown key"),
])
def test_bad_suite_file_is_one_line_exit_2(doc, message, tmp_path, gslog_cli):
    (tmp_path / "s.mcap").write_bytes(b"")  # never opened: the file is rejected first
    suite = tmp_path / "suite.yaml"
    suite.write_text(yaml.safe_dump(doc))
    r = gslog_cli("suite", str(suite), "-o", str(tmp_path / "out"))
    assert r.returncode == 2
    line = r.stderr.strip()
    assert "\n" not in line and line.startswith(f"gslog: error: {suite}: ") and message in line, line
    assert not (tmp_path / "out").exists()  # nothing ran


# --- Ray ------------------------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def ray_cluster(tmp_path):
    """A local Ray head (127.0.0.1, 2 CPUs, token auth) started and stopped by the test; yields its address."""
    pytest.importorskip("ray")
    ray_bin = Path(sys.executable).with_name("ray")
    token = tmp_path / "ray_token"
    token.write_text(secrets.token_hex(32))
    port = _free_port()
    # as a user's shell starts it: without the reproducibility profile, which `import gslog` applies in each worker
    env = dict({k: v for k, v in os.environ.items() if k not in repro.ENV}, RAY_AUTH_TOKEN_PATH=str(token),
               PYTHONPATH=str(REPO))
    temp = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))  # short: Ray's unix sockets live under it
    log = open(tmp_path / "ray_start.log", "w")
    head = subprocess.Popen([str(ray_bin), "start", "--head", "--block", "--node-ip-address", "127.0.0.1",
                             "--port", str(port), "--num-cpus", "2", "--include-dashboard", "false",
                             "--disable-usage-stats", "--temp-dir", str(temp)], env=env,
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    old = os.environ.get("RAY_AUTH_TOKEN_PATH")
    os.environ["RAY_AUTH_TOKEN_PATH"] = str(token)  # the suite's driver (run_gslog inherits it)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if head.poll() is not None:
                pytest.fail("ray start --head exited: " + (tmp_path / "ray_start.log").read_text()[-2000:])
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.5)
        yield f"127.0.0.1:{port}"
    finally:
        if old is None:
            os.environ.pop("RAY_AUTH_TOKEN_PATH", None)
        else:
            os.environ["RAY_AUTH_TOKEN_PATH"] = old
        try:
            os.killpg(head.pid, signal.SIGTERM)  # --block: ray start stops the head it started
            head.wait(30)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            pass
        try:
            os.killpg(head.pid, signal.SIGKILL)  # what is left of this head's own process group
        except ProcessLookupError:
            pass
        head.wait()
        log.close()
        shutil.rmtree(temp, ignore_errors=True)


@pytest.mark.slow
def test_ray_cluster_gives_the_pool_runs_byte_for_byte(first, workspace, ray_cluster, tmp_path):
    out = tmp_path / "ray"
    r = run_gslog("suite", workspace / "suite.yaml", "-o", out, "--ray", ray_cluster, "--baseline", first[0],
                  "--no-progress", timeout=900)
    assert r.returncode == 0, r.stdout + r.stderr
    pool, ray = rows(first[0]), rows(out)
    assert pool.keys() == ray.keys()
    for job, row in ray.items():
        assert row["verdict"] == "within" and row["key"] == pool[job]["key"]
        a = load_record(first[0] / pool[job]["run"], with_streams=True).streams
        b = load_record(out / row["run"], with_streams=True).streams
        assert R.TIMING_TOPIC not in a and a.keys() == b.keys()
        assert all(d["first_difference"] is None for d in compare_streams(a, b).values())
        for k in ("ate_rmse_m", "keyframes", "splats", "loops_accepted"):
            assert row[k] == pool[job][k]
        assert load_record(out / row["run"]).metadata[R.RUN_METADATA]["profile_in_effect"] == "yes"


# --- the HTML report in a real browser -------------------------------------------------------
def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def test_html_report_renders_in_headless_chromium(first, tmp_path):
    """Debian's chromium draws report.html: the table, the ATE bars (matplotlib's blue and orange, one
    colour per config) and the four trajectory panels; a blank or broken page fails."""
    import cv2
    import numpy as np

    browser = _chromium()
    if browser is None:
        pytest.skip("no chromium (Debian: apt-get install chromium)")
    report = first[0] / "report.html"
    text = report.read_text()
    assert text.count("<svg") == 1 + SESSIONS and "Trajectories seen from above" in text
    shot = tmp_path / "report.png"
    r = subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                        f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1200,1400",
                        f"--screenshot={shot}", report.as_uri()], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and shot.is_file(), r.stderr[-2000:]
    img = cv2.imread(str(shot))  # BGR
    assert img is not None and img.shape[:2] == (1400, 1200)

    def share(bgr, tol=40):
        return float(np.mean(np.all(np.abs(img.astype(int) - bgr) < tol, axis=2)))

    blue, orange = share((180, 119, 31)), share((14, 127, 255))  # matplotlib C0 #1f77b4, C1 #ff7f0e
    assert blue > 0.005 and orange > 0.005, (blue, orange)  # both configs' bars (and trajectories) drawn
    dark = float(np.mean(img.max(axis=2) < 80))  # text, axes, table borders, the ground truth's dashes
    assert 0.005 < dark < 0.3, dark
    rows_top = img[60:300, :]  # the results table: the verdict "new" rows are grey, not white
    assert np.mean(np.all(np.abs(rows_top.astype(int) - 238) < 3, axis=2)) > 0.05
