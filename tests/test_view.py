"""gslog view: the .rrd it writes, read back with rerun.chunk, holds the expected entities and rows; it
streams into a running `rerun` (--connect, --stdout), whose layouts it leaves the user in charge of."""
from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import time
import urllib.request
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
import rerun.blueprint as rrb
import rerun.chunk as rc

from converters.synthetic import SyntheticSource
from gslog import view as V
from gslog.session import open_session, write_session
from gslog.trajectory import Trajectory, matrix_to_quat_xyzw
from slam.events import (
    DroppedFrame, KeyframeDecision, LoopCandidate, LoopEdge, MapDelta, PoseEstimate, PoseGraphResult, SplatArrays,
    Timing, apply_map_delta,
)
from helpers import REPO, SCREENSHOT_ENV, start_gslog

N_FRAMES, W, H = 8, 48, 36
KEYFRAME_AT = (0, 3, 6)


def rrd_rows(path) -> dict[str, dict[str, int]]:
    """entity path -> component -> rows holding it (static rows under the key "static:<component>")."""
    out: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    for chunk in rc.RrdReader(path).stream():  # not .store(): `rerun --save` writes no footer
        rb = chunk.to_record_batch()
        for name in rb.schema.names:
            if ":" not in name or name.startswith("rerun.") or name in chunk.timeline_names:
                continue
            col = rb.column(name)
            out[chunk.entity_path][("static:" if chunk.is_static else "") + name] += len(col) - col.null_count
    return out


def rrd_timelines(path) -> set[str]:
    return {t for chunk in rc.RrdReader(path).store().stream() for t in chunk.timeline_names}


@pytest.fixture(scope="module")
def session_path(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("view") / "session.mcap"
    write_session(SyntheticSource(frames=N_FRAMES, width=W, height=H), path)
    return path


# --- sessions -------------------------------------------------------------------------------
def test_session_view_from_cli(session_path, tmp_path, gslog_cli):
    rrd = tmp_path / "s.rrd"
    r = gslog_cli("view", session_path, "--save", rrd, "--no-progress")
    assert r.returncode == 0, r.stderr
    assert f"session, {N_FRAMES} frames" in r.stdout
    rows = rrd_rows(rrd)
    assert rows["/world/camera"]["Transform3D:translation"] == N_FRAMES  # the ground-truth pose of every frame
    assert rows["/world/camera"]["static:Pinhole:image_from_camera"] == 1
    assert rows["/world/camera/color"]["Image:buffer"] == N_FRAMES
    assert rows["/world/camera/depth"]["DepthImage:buffer"] == N_FRAMES
    assert rows["/world/camera/depth"]["DepthImage:meter"] == N_FRAMES
    assert rows["/world/trajectory/ground_truth"]["static:LineStrips3D:strips"] == 1
    assert {"frame", "sensor_time"} <= rrd_timelines(rrd)
    assert "log_time" not in rrd_timelines(rrd)  # no wall-clock timeline


def test_session_view_poses_and_pixels_are_the_sessions(session_path, tmp_path):
    """The logged transforms are the ground truth and the images are the session's pixels."""
    rrd = tmp_path / "s.rrd"
    V.view(session_path, V.Output(save=rrd), progress=False)
    with open_session(session_path) as s:
        frames = list(s.frames())
    trans, images = [], []
    for chunk in rc.RrdReader(rrd).store().stream():
        rb = chunk.to_record_batch()
        if chunk.entity_path == "/world/camera" and "Transform3D:translation" in rb.schema.names:
            trans += rb.column("Transform3D:translation").to_pylist()
        if chunk.entity_path == "/world/camera/color":
            images += rb.column("Image:buffer").to_pylist()
    np.testing.assert_allclose(np.array(trans).reshape(-1, 3), [f.gt_pose[:3, 3] for f in frames], atol=1e-6)
    assert bytes(np.array(images[-1], np.uint8)) == frames[-1].color.tobytes()


def test_view_of_a_real_realsense_recording(real_data, tmp_path, gslog_cli):
    """A real D435 .bag recorded into a session (16UC1 mm depth) and viewed: colour and metric depth."""
    session = tmp_path / "d435.mcap"
    r = gslog_cli("record", real_data / "librealsense_bag" / "single_depth_color_640x480.bag", "-o", session,
                  "--no-progress")
    assert r.returncode == 0, r.stderr
    rrd = tmp_path / "d435.rrd"
    r = gslog_cli("view", session, "--save", rrd, "--no-progress")
    assert r.returncode == 0, r.stderr
    with open_session(session) as s:
        (frame,) = list(s.frames())
        k = s.calibration.intrinsics
    rows = rrd_rows(rrd)
    assert rows["/world/camera/color"]["Image:buffer"] == 1 and "/world/trajectory/ground_truth" not in rows
    for chunk in rc.RrdReader(rrd).store().stream():
        rb = chunk.to_record_batch()
        if chunk.entity_path == "/world/camera/depth":
            depth = np.frombuffer(bytes(np.array(rb.column("DepthImage:buffer").to_pylist()[0], np.uint8)), np.float32)
            np.testing.assert_array_equal(depth.reshape(480, 640), frame.depth)
            assert rb.column("DepthImage:meter").to_pylist()[0] == [1.0]
        if chunk.entity_path == "/world/camera" and "Pinhole:image_from_camera" in rb.schema.names:
            m = np.array(rb.column("Pinhole:image_from_camera").to_pylist()[0]).reshape(3, 3).T  # column-major
            np.testing.assert_allclose(m, [[k.fx, 0, k.cx + 0.5], [0, k.fy, k.cy + 0.5], [0, 0, 1]], rtol=1e-6)


def test_world_up_follows_the_cameras():
    T = np.eye(4)
    T[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]  # camera y (down) along world -z: world z is up
    assert V.world_coordinates(T[None]) == rr.ViewCoordinates.RIGHT_HAND_Z_UP
    assert V.world_coordinates(np.eye(4)[None]) == rr.ViewCoordinates.RIGHT_HAND_Y_DOWN


def test_view_bad_input(session_path, tmp_path, gslog_cli):
    missing = gslog_cli("view", tmp_path / "nope.mcap", "--save", tmp_path / "x.rrd")
    assert missing.returncode == 2 and "nope.mcap: no such file" in missing.stderr
    text = tmp_path / "notes.mcap"
    text.write_text("not an mcap\n")
    bad = gslog_cli("view", text, "--save", tmp_path / "x.rrd")
    assert bad.returncode == 2 and "notes.mcap" in bad.stderr and "Traceback" not in bad.stderr
    nowhere = tmp_path / "missing" / "x.rrd"
    r = gslog_cli("view", session_path, "--save", nowhere)
    assert r.returncode == 2 and f"{nowhere}: output folder does not exist" in r.stderr
    unwritable = tmp_path / "a_folder.rrd"
    unwritable.mkdir()
    r = gslog_cli("view", session_path, "--save", unwritable)
    assert r.returncode == 2 and str(unwritable) in r.stderr and "Traceback" not in r.stderr


def test_spawn_without_a_display_is_a_clear_error(session_path, tmp_path, gslog_cli, monkeypatch):
    """`gslog view FILE` opens the viewer by default; with no display that is a one-line error."""
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    r = gslog_cli("view", session_path, "--no-progress")
    assert r.returncode == 2
    assert "no display to open the Rerun viewer on" in r.stderr and "--save" in r.stderr


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listening_on(port: int) -> set[str]:
    """The IPv4 addresses a TCP socket listens on at ``port`` (Linux /proc/net/tcp)."""
    out = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        addr, hexport = local.split(":")
        if state == "0A" and int(hexport, 16) == port:
            out.add(socket.inet_ntoa(bytes.fromhex(addr)[::-1]))
    return out


def test_serve_hosts_a_web_viewer_until_ctrl_c(session_path):
    grpc_port, web_port = _free_port(), _free_port()
    p = start_gslog("view", session_path, "--serve", "--no-progress", "--grpc-port", grpc_port,
                    "--web-port", web_port, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = p.stdout.readline()
        # the server's path: /proxy up to rerun-sdk 0.46, /relay from 0.47
        assert re.search(rf"http://127\.0\.0\.1:{web_port}/\?url=rerun%2Bhttp%3A%2F%2F127\.0\.0\.1%3A{grpc_port}"
                         r"%2F(proxy|relay)\b", line), line
        with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=10) as r:
            assert r.status == 200 and b"Rerun" in r.read()
        # both servers on this machine only, unless --bind says otherwise
        assert _listening_on(grpc_port) == {"127.0.0.1"} and _listening_on(web_port) == {"127.0.0.1"}
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    assert f"session, {N_FRAMES} frames" in out


# --- into a viewer that is already running: --connect, --stdout ------------------------------
def _rerun(*args, **kw) -> subprocess.Popen:
    """The ``rerun`` executable of the rerun-sdk under test, headless: ``rerun --save`` is the viewer's
    own gRPC server (or stdin reader, with ``-``) writing what it receives to an .rrd."""
    return subprocess.Popen([V.rerun_executable(), *map(str, args)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, **kw)


def _stop(proc: subprocess.Popen) -> str:
    """Stop the viewer (Ctrl-C: `rerun --save` finishes its file and exits) and return its stderr. One that
    has not exited 30 s after the Ctrl-C (seen once on a loaded machine, after it had written everything)
    is killed: the callers check the file's content themselves."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
        err = b"(killed 30 s after Ctrl-C) " + err
    return err.decode(errors="replace")


def _wait_listening(port: int, proc: subprocess.Popen, timeout_s: float = 30) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, _stop(proc)
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return
        except OSError:
            time.sleep(0.1)
    raise AssertionError(f"rerun did not listen on port {port}: {_stop(proc)}")


def _blueprint_activations(rrd) -> list[tuple[str, str, str]]:
    """(application id, make_active, make_default) of each blueprint in ``rrd``, as `rerun rrd print` shows them."""
    out = subprocess.run([V.rerun_executable(), "rrd", "print", str(rrd)], capture_output=True, text=True,
                         timeout=120, check=True).stdout
    return re.findall(r'BlueprintActivationCommand\(StoreId\(Blueprint, "([^"]+)", "[^"]*"\), '
                      r"make_active: (\w+), make_default: (\w+)\)", out)


@pytest.fixture(scope="module")
def session_rrd(session_path, tmp_path_factory) -> Path:
    rrd = tmp_path_factory.mktemp("saved") / "session.rrd"
    V.view(session_path, V.Output(save=rrd), progress=False)
    return rrd


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # `rerun --save` writes none
def test_connect_streams_into_a_running_viewer(session_path, session_rrd, tmp_path, gslog_cli):
    """A running `rerun` receives over gRPC the same recording as --save writes."""
    port, got = _free_port(), tmp_path / "received.rrd"
    viewer = _rerun("--save", got, "--port", port)
    try:
        _wait_listening(port, viewer)
        r = gslog_cli("view", session_path, "--connect", port, "--no-progress")
        assert r.returncode == 0, r.stderr
        assert f"session, {N_FRAMES} frames -> rerun+http://127.0.0.1:{port}/proxy" in r.stdout
        _wait_written(got, rrd_rows(session_rrd))
    finally:
        err = _stop(viewer)
    assert got.is_file(), err
    assert rrd_rows(got) == rrd_rows(session_rrd)
    assert _blueprint_activations(got) == [(V.SESSION_APPLICATION_ID, "false", "true")]


def _wait_written(rrd, want: dict, timeout_s: float = 30) -> None:
    """Until ``rerun --save`` has written ``want``'s rows to ``rrd``: gslog returns once its data is sent,
    and the viewer may still be writing when it is stopped (the stop would cut what it had not written)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if rrd.is_file() and rrd_rows(rrd) == want:
                return
        except Exception:  # a chunk half written: read again
            pass
        time.sleep(0.2)



def test_connect_to_nothing_or_a_bad_url_is_one_line(session_path, gslog_cli, monkeypatch):
    url = f"rerun+http://127.0.0.1:{_free_port()}/proxy"
    r = gslog_cli("view", session_path, "--connect", url, "--no-progress")
    assert r.returncode == 2 and f"{url}: no Rerun viewer answers" in r.stderr and "Traceback" not in r.stderr
    r = gslog_cli("view", session_path, "--connect=http://127.0.0.1:9876", "--no-progress")
    assert r.returncode == 2 and "not a Rerun gRPC URL" in r.stderr
    r = gslog_cli("view", session_path, "--connect", 9876, "--stdout", "--no-progress")
    assert r.returncode == 2 and "--stdout is the recording's only output" in r.stderr
    # a bare --connect is the viewer that plain `rerun` starts on this machine
    asked = []

    def refuse(url):
        asked.append(url)
        raise V.InputError(url, "refused in this test")

    monkeypatch.setattr(V, "check_reachable", refuse)  # port 9876 may be another program's here
    r = gslog_cli("view", session_path, "--connect", "--no-progress")
    assert r.returncode == 2 and asked == ["rerun+http://127.0.0.1:9876/proxy"], r.stderr


def test_stdout_pipes_into_rerun(session_path, session_rrd, tmp_path):
    """`gslog view FILE --stdout | rerun -`: the pipe carries the recording, the summary goes to stderr."""
    got = tmp_path / "piped.rrd"
    gslog = start_gslog("view", session_path, "--stdout", "--no-progress", stdout=subprocess.PIPE,
                        stderr=subprocess.PIPE)
    viewer = _rerun("--save", got, "-", stdin=gslog.stdout)
    gslog.stdout.close()  # the viewer holds the read end now
    try:
        assert gslog.wait(timeout=120) == 0
        viewer.wait(timeout=60)
    finally:
        err = _stop(viewer)
        if gslog.poll() is None:
            gslog.kill()
    assert f"session, {N_FRAMES} frames" in gslog.stderr.read().decode()
    assert viewer.returncode == 0 and got.is_file(), err
    assert rrd_rows(got) == rrd_rows(session_rrd)


def test_stdout_to_a_terminal_is_refused(session_path):
    import pty

    leader, follower = pty.openpty()
    try:
        p = start_gslog("view", session_path, "--stdout", "--no-progress", stdout=follower, stderr=subprocess.PIPE)
        _, err = p.communicate(timeout=60)
    finally:
        os.close(follower)
        os.close(leader)
    assert p.returncode == 2 and "standard output is a terminal" in err.decode() and "rerun -" in err.decode()


def test_view_json(session_path, tmp_path, gslog_cli):
    rrd = tmp_path / "s.rrd"
    r = gslog_cli("view", session_path, "--save", rrd, "--json", "--no-progress")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == {"path": str(session_path), "kind": "session", "frames": N_FRAMES,
                                    "ground_truth": N_FRAMES, "rrd": str(rrd), "connect": None}


def test_each_layout_is_the_default_blueprint_of_its_own_application(session_rrd, run_rrd):
    """The viewer keeps a user's edits of the layout per application id and shows them instead of a
    default blueprint (Rerun's ``default_blueprint``; ``send_blueprint`` would make it active and
    overwrite them): sessions and runs each have their own, so neither replaces the other."""
    assert _blueprint_activations(session_rrd) == [(V.SESSION_APPLICATION_ID, "false", "true")]
    assert _blueprint_activations(run_rrd[0]) == [(V.RUN_APPLICATION_ID, "false", "true")]
    for rrd, app in ((session_rrd, V.SESSION_APPLICATION_ID), (run_rrd[0], V.RUN_APPLICATION_ID)):
        assert [e.application_id for e in rc.RrdReader(rrd).recordings()] == [app]


def _viewer_settled(viewer, recordings: int, timeout_s: float = 90):
    """The viewer's state once it holds ``recordings`` recordings and loads nothing more."""
    deadline = time.monotonic() + timeout_s
    while True:
        state = viewer.get_state()
        if not state.loading and len(state.recordings) >= recordings:
            return state
        assert time.monotonic() < deadline, f"the viewer has {len(state.recordings)} of {recordings} recordings"
        time.sleep(0.2)


def _layout_names(blueprint) -> dict[str, str]:
    """view name -> its blueprint entity path, in a blueprint as ``rerun.Viewer.get_blueprint`` reads it."""
    return {c["ViewBlueprint"]["display_name"]: path for path, c in blueprint.blueprint.items() if "ViewBlueprint" in c}


def test_a_running_viewer_keeps_the_users_layout(session_path, run_file, gslog_cli, monkeypatch):
    """In the real viewer (headless): a layout the user changed stays when the next recording of its
    kind arrives (gslog's layout is only the default), and a run still gets the run layout."""
    monkeypatch.setenv("RUST_LOG", "error")
    port = _free_port()
    viewer = rr.Viewer.spawn(headless=True, port=port, executable_path=V.rerun_executable())
    try:
        def show(path, recordings: int) -> dict[str, str]:
            r = gslog_cli("view", path, "--connect", port, "--no-render", "--no-progress")
            assert r.returncode == 0, r.stderr
            state = _viewer_settled(viewer, recordings)
            return _layout_names(viewer.get_blueprint(store_id=state.active_recording))

        first = show(session_path, 1)
        assert set(first) == {"3D", "colour", "depth"}
        viewer.set_blueprint({first["colour"]: {"ViewBlueprint": {"display_name": "my colour"}}}, mode="partial",
                             store_id=viewer.get_state().active_recording)  # the user renames a view
        assert set(show(session_path, 2)) == {"3D", "my colour", "depth"}  # kept, not reset to gslog's
        run_views = set(show(run_file, 3))
        assert "decisions" in run_views and "my colour" not in run_views  # the session's layout stays the session's
    finally:
        viewer.quit()


def _view_names(rrd) -> set[str]:
    """The names of the views in the blueprints of ``rrd``."""
    reader = rc.RrdReader(rrd)
    names = set()
    for entry in reader.blueprints():
        for chunk in reader.stream(store=entry):
            rb = chunk.to_record_batch()
            for col in (c for c in rb.schema.names if c == "ViewBlueprint:display_name"):
                names.update(n for row in rb.column(col).to_pylist() if row for n in row)
    return names


def test_a_saved_layout_replaces_gslogs(session_path, session_rrd, tmp_path, gslog_cli):
    """--blueprint FILE.rbl: the user's layout (as the viewer's "Save blueprint…" writes it), made
    active, instead of gslog's; the data are the same."""
    layout, rrd = tmp_path / "mine.rbl", tmp_path / "mine.rrd"
    rrb.Blueprint(rrb.Spatial3DView(origin=V.WORLD, name="my 3D view")).save(V.SESSION_APPLICATION_ID, layout)
    r = gslog_cli("view", session_path, "--save", rrd, "--blueprint", layout, "--no-progress")
    assert r.returncode == 0, r.stderr
    assert _view_names(session_rrd) == {"3D", "colour", "depth"}  # gslog's layout
    assert _view_names(rrd) == {"my 3D view"}
    assert _blueprint_activations(rrd) == [(V.SESSION_APPLICATION_ID, "true", "true")]
    assert rrd_rows(rrd) == rrd_rows(session_rrd)
    for bad, words in ((session_rrd, "holds no layout alone"), (session_path, "not a Rerun blueprint file"),
                       (tmp_path / "none.rbl", "no such file")):
        r = gslog_cli("view", session_path, "--save", tmp_path / "x.rrd", "--blueprint", bad, "--no-progress")
        assert r.returncode == 2 and f"{bad}: {words}" in r.stderr and "Traceback" not in r.stderr, r.stderr


# --- runs (events built here from the session's ground truth) -------------------------------
def _splats_from_frame(f, k, first_id: int, keyframe_id: int, stride: int = 6) -> SplatArrays:
    """Camera-facing splats on the frame's depth, one per ``stride`` pixels, coloured by the image."""
    v, u = np.mgrid[stride // 2:k.height:stride, stride // 2:k.width:stride]
    z = f.depth[v, u]
    cam = np.stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z], -1).reshape(-1, 3)
    T = f.gt_pose
    n = len(cam)
    q_xyzw = matrix_to_quat_xyzw(np.repeat(T[None, :3, :3], n, 0))
    return SplatArrays(
        ids=np.arange(first_id, first_id + n), means=cam @ T[:3, :3].T + T[:3, 3], quats=q_xyzw[:, [3, 0, 1, 2]],
        scales=np.repeat((z.reshape(-1) * stride / k.fx * 0.4)[:, None], 2, 1),
        colors=f.color[v, u].reshape(-1, 3) / 255.0, opacities=np.full(n, 0.99), active=np.ones(n, bool),
        t_c=np.full(n, keyframe_id), d_c=z.reshape(-1), t_l=np.full(n, keyframe_id))


def _run_events(frames, k) -> list:
    """A plausible run: every frame tracked, keyframes at KEYFRAME_AT with a map sync each (plus one
    unsynced debug delta), the first keyframe's splats deactivated later, a rejected and an accepted
    loop candidate, one loop edge and a pose-graph correction."""
    empty, none = SplatArrays.empty(), np.zeros(0, np.int64)
    events, next_id, seq, kf_ids = [], 0, 0, {}
    for f in frames:
        t, i = f.stamp_ns, f.index
        T = f.gt_pose.copy()
        T[:3, 3] += [0.002 * i, 0.0, 0.0]
        events.append(PoseEstimate(t, i, T, iterations=10 + i, loss=0.1 / (i + 1), converged=True,
                                   exposure=np.zeros(2)))
        events.append(Timing(t, i, "tracking", 20.0 + i))
        is_kf = i in KEYFRAME_AT
        kf = len(kf_ids) if is_kf else -1
        events.append(KeyframeDecision(t, i, is_kf, kf, float("nan") if i == 0 else 0.5, 0.01 * i,
                                       ("first" if i == 0 else "covisibility") if is_kf else ""))
        if not is_kf:
            continue
        kf_ids[kf] = i
        added = _splats_from_frame(f, k, next_id, kf)
        if kf == 1:  # a debug per-iteration delta first: applied to the map, not a sync
            events.append(MapDelta(t, i, kf, seq, False, "iteration", added.take(slice(0, 3)), none, empty, none,
                                   none, next_id + 3, next_id + 3, 5, 0.2))
            seq += 1
            added = added.take(slice(3, None))
        deact = np.arange(0, 5) if kf == 2 else none
        events.append(MapDelta(t, i, kf, seq, True, "init" if kf == 0 else "keyframe", added, none, empty, none,
                               deact, 0, 0, 30, 0.05))
        next_id = int(added.ids.max()) + 1
        seq += 1
        events.append(Timing(t, i, "mapping", 150.0))
    t_last, last = frames[-1].stamp_ns, frames[-1].index
    rel = np.eye(4)
    events.append(LoopCandidate(t_last, last, 2, 1, "revisit", float("nan"), -1, 0.1, float("nan"), False,
                                "overlap 0.10 below 0.30", np.full((4, 4), np.nan)))
    events.append(LoopCandidate(t_last, last, 2, 0, "retrieval", 0.8, 120, 0.7, 0.01, True, "verified", rel))
    events.append(LoopEdge(t_last, 2, 0, rel, np.eye(6)))
    before = np.stack([frames[kf_ids[j]].gt_pose for j in range(3)])
    after = before.copy()
    after[:, :3, 3] += 0.01
    events.append(PoseGraphResult(t_last, 1.5, 0.1, 4, np.arange(3), before, after, applied=True))
    events.append(DroppedFrame(t_last, last))
    return events


@pytest.fixture(scope="module")
def run_rrd(session_path, tmp_path_factory):
    with open_session(session_path) as s:
        frames, k = list(s.frames()), s.calibration.intrinsics
        gt = Trajectory(*s.ground_truth())
    events = _run_events(frames, k)
    rrd = tmp_path_factory.mktemp("run") / "run.rrd"
    rec, _ = V.open_recording(V.Output(save=rrd), V.run_blueprint(), "run", V.RUN_APPLICATION_ID)
    counts = V.log_run(rec, events, frames=frames, intrinsics=k, ground_truth=gt)
    rec.flush()
    rec.disconnect()
    return rrd, counts, frames, events


def test_run_view_entities_and_rows(run_rrd):
    rrd, counts, frames, events = run_rrd
    rows = rrd_rows(rrd)
    n, n_kf = N_FRAMES, len(KEYFRAME_AT)
    assert counts == {"kind": "run", "frames": n, "poses": n, "keyframes": n_kf, "map_syncs": n_kf, "renders": n_kf,
                      "loop_candidates": 2, "loop_edges": 1, "pose_graph": 1, "dropped": 1, "images": n}
    assert rows["/world/camera"]["Transform3D:translation"] == n  # a pose per frame
    assert rows["/world/trajectory/estimated"]["LineStrips3D:strips"] == n - 1  # a segment per step
    segments = np.array([v[0] for _, v in _column(rrd, "/world/trajectory/estimated", "LineStrips3D:strips")])
    tracked = np.array([e.T_wc[:3, 3] for e in events if isinstance(e, PoseEstimate)])
    np.testing.assert_allclose(segments[:, 0], tracked[:-1], atol=1e-6)
    np.testing.assert_allclose(segments[:, 1], tracked[1:], atol=1e-6)
    assert rows["/world/ground_truth/camera"]["Transform3D:translation"] == n
    assert rows["/world/trajectory/ground_truth"]["static:LineStrips3D:strips"] == 1
    assert rows["/world/camera/color"]["Image:buffer"] == n and rows["/world/camera/depth"]["DepthImage:buffer"] == n
    # the map at every keyframe sync, one entity per state, logged whole when the sync changed it
    # (the inactive map first at sync 3, which deactivates five splats), the debug delta logs nothing
    map_rows = {e: c["GaussianSplats3D:centers"] for e, c in rows.items() if e.startswith("/world/map/")}
    assert map_rows == {"/world/map/active": n_kf, "/world/map/inactive": 1}
    assert rows["/keyframe/render/color"]["Image:buffer"] == n_kf
    assert rows["/keyframe/render/depth"]["DepthImage:buffer"] == n_kf
    # keyframes re-drawn at each keyframe, the loop edge and the pose-graph correction
    assert rows["/world/keyframes"]["Points3D:positions"] == n_kf + 2
    assert rows["/world/loops"]["LineStrips3D:strips"] == 2
    # text: a decision per frame, two loop verdicts, the edge, the pose graph, the dropped frame
    assert rows["/log/decisions"]["TextLog:text"] == n + 2 + 1 + 1 + 1
    assert rows["/plots/tracking/loss"]["Scalars:scalars"] == n
    assert rows["/plots/tracking/iterations"]["Scalars:scalars"] == n
    assert rows["/plots/timing/fps"]["Scalars:scalars"] == n
    assert rows["/plots/timing/mapping_ms"]["Scalars:scalars"] == n_kf
    assert rows["/plots/map/active"]["Scalars:scalars"] == n_kf
    assert rows["/plots/mapping/iterations"]["Scalars:scalars"] == n_kf + 1
    assert n - 3 <= rows["/plots/ate/rmse"]["Scalars:scalars"] <= n  # once three poses can be aligned
    from gslog.metrics import ate
    est = Trajectory(np.array([e.stamp_ns for e in events if isinstance(e, PoseEstimate)]),
                     np.array([e.T_wc for e in events if isinstance(e, PoseEstimate)]))
    gt = Trajectory(np.array([f.stamp_ns for f in frames]), np.array([f.gt_pose for f in frames]))
    ate_plot = [v[0] for _, v in _column(rrd, "/plots/ate/rmse", "Scalars:scalars")]
    assert np.isclose(ate_plot[-1], ate(est, gt, "se3").rmse, rtol=1e-9, atol=1e-12)  # = gslog diff's ATE
    assert np.isclose(ate_plot[-2], ate(est.take(np.arange(n - 1)), gt, "se3").rmse, rtol=1e-9, atol=1e-12)
    assert {"frame", "sensor_time"} <= rrd_timelines(rrd)


# --- run files (written by gslog's recorder from the same events) ---------------------------
@pytest.fixture(scope="module")
def run_file(session_path, run_rrd) -> Path:
    """The events of ``run_rrd`` recorded into a run .mcap beside the session, with its ground truth."""
    from gslog.recorder import RunRecorder
    from gslog.hashing import file_sha256
    from gslog.run_format import FORMAT_VERSION, RUN_METADATA

    _, _, frames, events = run_rrd
    path = session_path.parent / "run.mcap"
    meta = {RUN_METADATA: {"format_version": FORMAT_VERSION, "session": session_path.name,
                           "session_hash": file_sha256(session_path)}}
    with RunRecorder(path, meta) as rec:
        for f in frames:
            rec.ground_truth(f.stamp_ns, f.gt_pose)
        rec.record(events)
    return path


def test_run_file_view_equals_the_events_view(run_file, run_rrd, tmp_path, gslog_cli):
    """`gslog view RUN` finds the session beside the run and logs what the events themselves give."""
    rrd = tmp_path / "run.rrd"
    r = gslog_cli("view", run_file, "--save", rrd, "--no-progress")
    assert r.returncode == 0, r.stderr
    assert f"run, {N_FRAMES} frames" in r.stdout and "give --session" not in r.stderr
    rows = rrd_rows(rrd)
    assert rows.pop("/" + V.PSNR_PLOT)["Scalars:scalars"] == len(KEYFRAME_AT)  # the run file's view adds gslog eval's PSNR
    assert rows == rrd_rows(run_rrd[0])
    quick = tmp_path / "quick.rrd"
    assert gslog_cli("view", run_file, "--save", quick, "--no-progress", "--no-render").returncode == 0
    rows = rrd_rows(quick)
    assert "/keyframe/render/color" not in rows and rows["/world/camera/color"]["Image:buffer"] == N_FRAMES


def test_run_file_without_its_session(run_file, session_path, tmp_path, gslog_cli):
    moved = tmp_path / "run.mcap"
    moved.write_bytes(run_file.read_bytes())
    rrd = tmp_path / "alone.rrd"
    r = gslog_cli("view", moved, "--save", rrd, "--no-progress")
    assert r.returncode == 0, r.stderr
    assert f"session {session_path.name} not found beside the run; give --session" in r.stderr
    rows = rrd_rows(rrd)
    assert rows["/world/camera"]["Transform3D:translation"] == N_FRAMES
    assert rows["/world/trajectory/ground_truth"]["static:LineStrips3D:strips"] == 1  # the run's own copy
    assert "/world/camera/color" not in rows and "/keyframe/render/color" not in rows
    # --session brings the images back; a session the run was not made from is bad input
    with_session = tmp_path / "with.rrd"
    r = gslog_cli("view", moved, "--session", session_path, "--save", with_session, "--no-progress")
    assert r.returncode == 0, r.stderr
    assert rrd_rows(with_session)["/world/camera/color"]["Image:buffer"] == N_FRAMES
    other = tmp_path / "other.mcap"
    write_session(SyntheticSource(frames=2, width=W, height=H, seed=1), other)
    r = gslog_cli("view", moved, "--session", other, "--save", tmp_path / "x.rrd")
    assert r.returncode == 2 and "other.mcap: not the session run run.mcap was made from" in r.stderr
    r = gslog_cli("view", session_path, "--session", other, "--save", tmp_path / "x.rrd")
    assert r.returncode == 2 and "--session applies to run files" in r.stderr


def _column(rrd, entity, component) -> list:
    out = []
    for chunk in rc.RrdReader(rrd).store().stream():
        rb = chunk.to_record_batch()
        if chunk.entity_path == entity and component in rb.schema.names:
            frames = rb.column("frame").to_pylist() if "frame" in rb.schema.names else [None] * len(rb)
            out += [(fr, v) for fr, v in zip(frames, rb.column(component).to_pylist()) if v is not None]
    return sorted(out, key=lambda x: -1 if x[0] is None else x[0])


def _map_at(rrd, frame: int, state: str) -> np.ndarray:
    """Centres of the splats of ``state`` ("active"/"inactive") a viewer shows at ``frame`` (latest at)."""
    latest: dict[str, tuple[int, list]] = {}
    for chunk in rc.RrdReader(rrd).store().stream():
        if chunk.entity_path != f"/world/map/{state}":
            continue
        rb = chunk.to_record_batch()
        for fr, v in zip(rb.column("frame").to_pylist(), rb.column("GaussianSplats3D:centers").to_pylist()):
            if fr <= frame and (chunk.entity_path not in latest or latest[chunk.entity_path][0] <= fr):
                latest[chunk.entity_path] = (fr, v)
    parts = [np.array(v, np.float32).reshape(-1, 3) for _, v in latest.values()]
    return np.concatenate(parts) if parts else np.zeros((0, 3), np.float32)


def _sorted_rows(a: np.ndarray) -> np.ndarray:
    return a[np.lexsort(a.T[::-1])]


def test_run_view_map_is_rebuilt_from_deltas(run_rrd):
    """At every sync the viewer's latest-at map (active and inactive) is the map rebuilt from the deltas."""
    rrd, _, _, events = run_rrd
    state, checked = SplatArrays.empty(), 0
    for e in events:
        if not isinstance(e, MapDelta):
            continue
        state = apply_map_delta(state, e)
        if not e.synced:
            continue
        for name, mask in (("active", state.active), ("inactive", ~state.active)):
            shown = _map_at(rrd, e.frame_index, name)
            np.testing.assert_array_equal(_sorted_rows(shown), _sorted_rows(state.means[mask]))
        checked += 1
    assert checked == len(KEYFRAME_AT) and (~state.active).sum() == 5


def test_run_view_render_matches_the_keyframe_input(run_rrd):
    """The map rendered at the first keyframe's pose reproduces that frame at its splats' centres."""
    rrd, _, frames, _ = run_rrd
    _, depth0 = _column(rrd, "/keyframe/render/depth", "DepthImage:buffer")[0]
    _, color0 = _column(rrd, "/keyframe/render/color", "Image:buffer")[0]
    depth = np.frombuffer(bytes(np.array(depth0, np.uint8)), np.float32).reshape(H, W)
    color = np.array(color0, np.uint8).reshape(H, W, 3)
    f0 = frames[KEYFRAME_AT[0]]
    assert (depth > 0).mean() > 0.5
    v, u = np.mgrid[3:H:6, 3:W:6]  # where _splats_from_frame put the splat centres
    assert np.median(np.abs(depth[v, u] - f0.depth[v, u]) / f0.depth[v, u]) < 0.01
    assert np.median(np.abs(color[v, u].astype(int) - f0.color[v, u].astype(int))) < 10


def test_run_view_draws_ground_truth_in_the_slam_world(session_path, tmp_path):
    """A SLAM that starts at the identity: ground truth is moved so both trajectories start together."""
    with open_session(session_path) as s:
        frames, k = list(s.frames()), s.calibration.intrinsics
        gt = Trajectory(*s.ground_truth())
    first_inv = np.linalg.inv(gt.poses[0])
    est = [first_inv @ f.gt_pose for f in frames]  # exact tracking, in the first camera's frame
    events = [PoseEstimate(f.stamp_ns, f.index, T, 5, 0.1, True, np.zeros(2)) for f, T in zip(frames, est)]
    rrd = tmp_path / "anchored.rrd"
    rec, _ = V.open_recording(V.Output(save=rrd), V.run_blueprint(), "anchored", V.RUN_APPLICATION_ID)
    V.log_run(rec, events, frames=frames, intrinsics=k, ground_truth=gt)
    rec.disconnect()
    strip = np.array(_column(rrd, "/world/trajectory/ground_truth", "LineStrips3D:strips")[0][1][0])
    np.testing.assert_allclose(strip, np.array(est)[:, :3, 3], atol=1e-5)
    gt_cam = np.array([v for _, v in _column(rrd, "/world/ground_truth/camera", "Transform3D:translation")])
    np.testing.assert_allclose(gt_cam.reshape(-1, 3), np.array(est)[:, :3, 3], atol=1e-5)
    ate = [v for _, v in _column(rrd, "/plots/ate/rmse", "Scalars:scalars")]
    assert len(ate) >= N_FRAMES - 2 and np.max(ate) < 1e-6  # SE(3)-aligned ATE of exact tracking is zero


def test_splats_archetype_is_flat_and_tells_inactive_apart():
    s = SplatArrays(ids=[0, 1], means=np.zeros((2, 3)), quats=[[1, 0, 0, 0], [0.5, 0.5, 0.5, 0.5]],
                    scales=[[0.1, 0.2], [0.3, 0.05]], colors=[[1, 0, 0], [0, 1, 0]], opacities=[0.8, 0.4],
                    active=[True, False], t_c=[0, 0], d_c=[1, 1], t_l=[0, 0])
    a = V.splats_archetype(s, inactive=False)
    scales = np.array(a.scales.as_arrow_array().to_pylist())
    np.testing.assert_allclose(scales[:, :2], [[0.1, 0.2], [0.3, 0.05]], rtol=1e-6)
    assert np.all(scales[:, 2] < 0.05 * scales[:, :2].min(axis=1))
    np.testing.assert_allclose(a.quaternions.as_arrow_array().to_pylist()[1], [0.5, 0.5, 0.5, 0.5])
    rgba_active = a.colors.as_arrow_array().to_pylist()
    rgba_inactive = V.splats_archetype(s, inactive=True).colors.as_arrow_array().to_pylist()
    assert rgba_active[0] == 0xFF0000CC  # red, alpha 0.8
    assert (rgba_inactive[0] & 0xFF) < (rgba_active[0] & 0xFF)  # fainter
    assert rgba_inactive[0] != rgba_active[0]


@pytest.mark.slow
def test_headless_screenshot_is_not_blank(run_rrd, tmp_path):
    """scripts/screenshot drives the viewer bundled in rerun-sdk headless and rejects blank images."""
    rrd = run_rrd[0]
    shot = tmp_path / "shot.png"
    r = subprocess.run([REPO / "scripts" / "screenshot", rrd, shot], capture_output=True, text=True, timeout=300,
                       env=SCREENSHOT_ENV)
    assert r.returncode == 0, r.stdout + r.stderr
    assert shot.stat().st_size > 10_000 and "colourful pixels" in r.stdout
    empty = tmp_path / "empty.rrd"
    rec, _ = V.open_recording(V.Output(save=empty), V.run_blueprint(), "empty", V.RUN_APPLICATION_ID)
    rec.flush()
    rec.disconnect()
    blank = subprocess.run([REPO / "scripts" / "screenshot", empty, tmp_path / "blank.png"], capture_output=True,
                           text=True, timeout=300, env=SCREENSHOT_ENV)
    assert blank.returncode != 0 and "loaded no recording with data" in blank.stderr


@pytest.mark.slow
def test_view_of_a_real_gslog_run(tmp_path, gslog_cli):
    """`gslog run` on a tiny synthetic session, then `gslog view`: a pose per frame, the map of every
    sync (latest-at equal to run_reader's map), and a screenshot that is not blank."""
    from gslog.run_reader import open_run

    session = tmp_path / "tiny.mcap"
    write_session(SyntheticSource(frames=6, width=64, height=48), session)
    run = tmp_path / "tiny_run.mcap"
    r = gslog_cli("run", session, "-o", run, "--no-progress", "--set", "mapping.first_iterations=30",
                  "--set", "mapping.iterations=5", "--set", "tracking.max_iterations=20")
    assert r.returncode == 0, r.stderr
    rrd = tmp_path / "run.rrd"
    r = gslog_cli("view", run, "--save", rrd, "--no-progress")
    assert r.returncode == 0, r.stderr
    rows = rrd_rows(rrd)
    with open_run(run) as rr_:
        n_poses = len(rr_.trajectory())
        syncs = [(t, d) for t, d in rr_.map_deltas() if d.synced]
        final = rr_.map_at(None)
        texts = sum(len(rr_.events(t)) for t in ("/slam/keyframe", "/slam/loop/candidate", "/slam/loop/edge",
                                                   "/slam/pose_graph", "/slam/dropped_frame"))
    assert rows["/world/camera"]["Transform3D:translation"] == n_poses == 6
    assert rows["/world/camera/color"]["Image:buffer"] == 6
    assert rows["/plots/map/total"]["Scalars:scalars"] == len(syncs) >= 1
    assert rows["/keyframe/render/color"]["Image:buffer"] == len(syncs)
    assert rows["/log/decisions"]["TextLog:text"] == texts >= 6  # every decision, one per frame at least
    last_frame = max(d.frame_index for _, d in syncs)
    for state, mask in (("active", final.active), ("inactive", ~final.active)):
        np.testing.assert_array_equal(_sorted_rows(_map_at(rrd, last_frame, state)),
                                      _sorted_rows(final.means[mask]))
    shot = tmp_path / "shot.png"
    s = subprocess.run([REPO / "scripts" / "screenshot", rrd, shot], capture_output=True, text=True, timeout=300,
                       env=SCREENSHOT_ENV)
    assert s.returncode == 0, s.stdout + s.stderr
