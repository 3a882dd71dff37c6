"""The `gslog` command: parses arguments, calls one library function per command, maps errors to exit codes."""
from __future__ import annotations

import os
import sys

# torch's OpenMP threads spin while idle and starve the renderer's own worker pool; set before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from slam.repro import apply_env  # noqa: E402

apply_env()  # the libraries' code paths, fixed before torch and numpy load (slam/repro.py)

import click  # noqa: E402

from gslog import __version__  # noqa: E402
from gslog.errors import InputError  # noqa: E402
from converters.registry import folder_formats  # noqa: E402


@click.group()
@click.version_option(__version__, prog_name="gslog")
def gslog() -> None:
    """Record RGB-D sessions, replay them through 2DGS-SLAM, inspect and diff the runs."""


# --- data in: record / info / recover -------------------------------------------------------
def _source_flags(f):
    """Every source's options as flags (converters/registry.py): --frames, --width, --max-dt, ..."""
    from converters.registry import command_line_flags

    for name, dest, text, kwargs in reversed(command_line_flags()):
        f = click.option(name, dest, default=None, help=text, **kwargs)(f)
    return f


@gslog.command()
@click.argument("source")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Session file to write (.mcap).")
@click.option("--format", "fmt", type=click.Choice(list(folder_formats())), default=None,
              help="Dataset folder format (detected when left out).")
@click.option("--start", type=click.IntRange(min=0), default=0, show_default=True, help="First source frame.")
@click.option("--end", type=click.IntRange(min=1), default=None, help="Stop before this source frame.")
@click.option("--stride", type=click.IntRange(min=1), default=1, show_default=True, help="Keep every N-th frame.")
@click.option("--scale", type=click.FloatRange(min=0, max=4, min_open=True), default=1.0, show_default=True,
              help="Resolution scale, at most 4 (intrinsics scaled to match).")
@_source_flags
@click.option("--color", "color", type=click.Choice(["raw", "jpeg", "png"]), default="raw", show_default=True,
              help="Colour as raw rgb8 Image or CompressedImage.")
@click.option("--jpeg-quality", type=click.IntRange(1, 100), default=95, show_default=True)
@click.option("--mesh", "mesh_path", type=click.Path(dir_okay=False), default=None,
              help="synthetic: also write the room's exact mesh (PLY), a reference for gslog eval --reference-mesh.")
@click.option("--json", "as_json", is_flag=True, help="Print what was written as JSON.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def record(source, output, fmt, start, end, stride, scale, color, jpeg_quality, mesh_path, as_json, no_progress,
           **source_options):
    """Convert SOURCE into a session .mcap.

    SOURCE: a TUM RGB-D / Replica / exported ScanNet folder, a ScanNet .sens, a RealSense .bag/.db3,
    'realsense' (live camera; Ctrl-C stops) or 'synthetic' (built-in textured room).
    """
    from converters.record import record as record_session

    if mesh_path is not None and source != "synthetic":
        raise click.BadParameter("only the synthetic source has an exact mesh", param_hint="--mesh")
    try:
        result = record_session(source, output, fmt=fmt, options=source_options, start=start, end=end, stride=stride,
                                scale=scale, color_format=None if color == "raw" else color,
                                jpeg_quality=jpeg_quality, progress=not no_progress)
    except KeyboardInterrupt:
        click.echo(f"gslog: interrupted; frames recorded so far are in {output}", err=True)
        raise
    if mesh_path is not None:
        from converters.synthetic import room_mesh
        from gslog.mesh import triangle_mesh, write_mesh

        write_mesh(mesh_path, triangle_mesh(*room_mesh()))
    if as_json:
        from gslog.jsonout import dumps

        click.echo(dumps({**result, "mesh": mesh_path}))
        return
    gt = f", ground truth for {result['ground_truth']}" if result["ground_truth"] else ", no ground truth"
    if 0 < result["ground_truth"] < result["frames"]:
        gt += f" ({result['frames'] - result['ground_truth']} frames without a valid pose)"
    click.echo(f"{result['path']}: {result['frames']} frames{gt}")
    if mesh_path is not None:
        click.echo(f"{mesh_path}: the room's exact mesh")


@gslog.command()
@click.argument("file", type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
def info(file, as_json):
    """Describe an .mcap: frames, duration, resolution, intrinsics, topics, ground truth, metadata."""
    from gslog.info import file_info, format_info, to_json

    d = file_info(file)
    click.echo(to_json(d) if as_json else format_info(d))


@gslog.command()
@click.argument("broken", type=click.Path())
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Valid .mcap to write.")
@click.option("--json", "as_json", is_flag=True, help="Print what was kept and dropped as JSON.")
def recover(broken, output, as_json):
    """Rewrite a truncated .mcap (a killed recording or run) into a valid file."""
    from gslog.mcap_io import recover as recover_file

    r = recover_file(broken, output)
    if as_json:
        from gslog.jsonout import dumps

        click.echo(dumps({"path": str(output), **r}))
        return
    click.echo(f"{output}: kept {r['kept']} messages on {len(r['counts'])} topics; dropped "
               f"{r['damaged_chunks']} damaged chunk(s) and {r['cut_bytes']} cut-off bytes")



# --- replay: config / run / export --------------------------------------------------------
def _config_flags(f):
    """The flags that resolve a run's config (gslog run, gslog config show)."""
    from slam.config import PRESETS

    for flag in reversed([
        click.option("--preset", type=click.Choice(PRESETS), default=None,
                     help="Per-dataset preset (a file in slam/presets/; default: the one of the session's source)."),
        click.option("--config", "config_path", type=click.Path(), default=None, help="YAML config (over the preset)."),
        click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
                     help="Config override, e.g. --set tracking.max_iterations=60 (repeatable)."),
        click.option("--scale", type=click.FloatRange(min=0, max=4, min_open=True), default=None,
                     help="Resolution scale, at most 4, intrinsics scaled to match (same as --set input.scale=S)."),
        click.option("--seed", type=int, default=None, help="Random seed (same as --set seed=N)."),
        click.option("--realtime", is_flag=True, help="Free-running mode: frames paced by their stamps, late ones dropped."),
    ]):
        f = flag(f)
    return f


def _config_sets(overrides, scale, seed, realtime) -> list[str]:
    sets = list(overrides)
    if scale is not None:
        sets.append(f"input.scale={scale!r}")
    if seed is not None:
        sets.append(f"seed={seed}")
    if realtime:
        sets.append("mode=realtime")
    return sets


@gslog.group("config")
def config_group() -> None:
    """The SLAM config: the per-dataset presets and the config a run would use."""


@config_group.command("show")
@click.argument("session", type=click.Path(), required=False)
@_config_flags
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of YAML.")
def config_show(session, preset, config_path, overrides, scale, seed, realtime, as_json):
    """Print the effective config `gslog run SESSION` would use with the same flags (YAML, usable as --config).

    Without SESSION: the default preset, or --preset's.
    """
    import yaml

    from gslog.jsonout import dumps
    from gslog.replay import session_config
    from slam.config import FRAME_ITERATIONS, SMALL_FRAME_ITERATIONS, preset_path

    cfg = session_config(session, config_path, _config_sets(overrides, scale, seed, realtime), preset)
    if as_json:
        click.echo(dumps({"preset_file": str(preset_path(cfg.preset)), "config": cfg.to_dict()}))
        return
    click.echo(f"# effective config; preset {cfg.preset!r} from {preset_path(cfg.preset)}"
               + (f", then {config_path}" if config_path else "") + (", then --set" if overrides else ""))
    if cfg.publish.means_bits == 0:  # no session given: its camera decides
        click.echo("# publish.means_bits 0: the grid of the session's camera (`gslog config show SESSION` prints it)")
    if cfg.tracking.optimizer == "auto":
        click.echo("# tracking.optimizer auto: newton on frames without a coarser level, else adam (`gslog config show SESSION`)")
    if cfg.mapping.iterations == 0:
        click.echo(f"# mapping.iterations 0: {SMALL_FRAME_ITERATIONS} a keyframe on frames without a coarser level, else "
                   f"{FRAME_ITERATIONS} (`gslog config show SESSION`)")
    click.echo(yaml.safe_dump(cfg.to_dict(), sort_keys=False), nl=False)


@config_group.command("presets")
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of text.")
def config_presets(as_json) -> None:
    """List the presets and their files (each key in them commented with why)."""
    from gslog.jsonout import dumps
    from slam.config import PRESETS, preset_path

    if as_json:
        click.echo(dumps({"presets": {name: str(preset_path(name)) for name in PRESETS}}))
        return
    for name in PRESETS:
        click.echo(f"{name:<10} {preset_path(name)}")


@gslog.command()
@click.argument("session", type=click.Path())
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Run file to write (.mcap).")
@_config_flags
@click.option("--frames", type=click.IntRange(min=1), default=None, help="Stop after this many frames.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def run(session, output, preset, config_path, overrides, scale, seed, realtime, frames, as_json, no_progress):
    """Replay SESSION through 2DGS-SLAM and record every pose, keyframe and map delta into a run .mcap."""
    from slam.process_start import start_early

    start_early()  # the back-end's fork server imports on the other core while this process imports below
    from gslog.replay import format_summary, run as run_session, to_json

    sets = _config_sets(overrides, scale, seed, realtime)
    try:
        result = run_session(session, output, config_path=config_path, overrides=sets, frames=frames,
                             progress=not no_progress, preset=preset)
    except KeyboardInterrupt:
        click.echo(f"gslog: interrupted; what was recorded so far is in {output}", err=True)
        raise
    click.echo(to_json(result) if as_json else format_summary(result))


def _seconds_ns(text: str | None) -> int | None:
    from gslog.trajectory import seconds_to_ns

    if text is None:
        return None
    try:
        return seconds_to_ns(text)
    except ValueError:
        raise click.BadParameter("a time in seconds, e.g. 1305031102.175304", param_hint="--time") from None


@gslog.command()
@click.argument("run_file", metavar="RUN", type=click.Path())
@click.option("--ply", type=click.Path(dir_okay=False), default=None, help="Map PLY to write (default RUN.ply).")
@click.option("--tum", type=click.Path(dir_okay=False), default=None, help="Trajectory TUM file to write (default RUN.tum).")
@click.option("--time", "at", default=None,
              help="Sensor time in seconds (as in the TUM file) of the map to export (default: end of the run).")
@click.option("--mesh", "mesh_path", type=click.Path(dir_okay=False), default=None,
              help="Also write a triangle mesh (PLY): the map's rendered depth at the keyframes, TSDF-fused.")
@click.option("--voxel", type=click.FloatRange(min=0, min_open=True), default=0.01, show_default=True,
              help="--mesh: TSDF voxel size (m).")
@click.option("--session", "session_path", type=click.Path(), default=None,
              help="--mesh: the session (its cameras; default: the one the run names).")
@click.option("--sh-degree", type=click.IntRange(0, 3), default=0, show_default=True,
              help="Spherical-harmonics degree of the PLY: >0 adds zero f_rest_* fields (INRIA 3DGS loader).")
@click.option("--points", type=click.Path(dir_okay=False), default=None,
              help="Also write the splat centres with colour as a point-cloud PLY (Open3D, CloudCompare, MeshLab).")
@click.option("--json", "as_json", is_flag=True, help="Print what was written as JSON.")
def export(run_file, ply, tum, at, mesh_path, voxel, session_path, sh_degree, points, as_json):
    """Write a run's map (PLY, 3DGS layout) and trajectory (TUM, as evo reads it), and optionally a mesh.

    Given a session instead of a run: its ground truth as TUM (--tum, default SESSION.gt.tum)."""
    from gslog.export import export_run

    d = export_run(run_file, ply, tum, _seconds_ns(at), sh_degree=sh_degree, points=points)
    if mesh_path is not None:
        from gslog.evaluation import export_mesh

        d["mesh"] = export_mesh(run_file, mesh_path, session=session_path, time_ns=_seconds_ns(at), voxel=voxel)
    if as_json:
        from gslog.jsonout import dumps

        click.echo(dumps(d))
        return
    if "ply" in d:
        click.echo(f"{d['ply']}: {d['splats']} splats")
    if "points" in d:
        click.echo(f"{d['points']}: {d['splats']} points")
    click.echo(f"{d['tum']}: {d['poses']} poses")
    if mesh_path is not None:
        m = d["mesh"]
        click.echo(f"{m['mesh']}: {m['vertices']} vertices, {m['triangles']} triangles "
                   f"(rendered depth of {m['keyframes']} keyframes, TSDF)")


@gslog.command("eval")
@click.argument("run_file", metavar="RUN", type=click.Path())
@click.option("--session", "session_path", type=click.Path(), default=None,
              help="The session the run was made from (default: the one the run names, beside it).")
@click.option("--time", "at", default=None, help="Sensor time in seconds of the map to evaluate (default: end).")
@click.option("--every", type=click.IntRange(min=1), default=5, show_default=True,
              help="Also evaluate every N-th tracked frame (besides every keyframe).")
@click.option("--reference-mesh", type=click.Path(), default=None,
              help="Reference mesh (PLY/OBJ, e.g. from record synthetic --mesh or ScanNet _vh_clean_2.ply).")
@click.option("--mesh", "mesh_path", type=click.Path(dir_okay=False), default=None, help="Write the fused mesh (PLY).")
@click.option("--voxel", type=click.FloatRange(min=0, min_open=True), default=0.01, show_default=True,
              help="TSDF voxel size (m) of the fused mesh.")
@click.option("--mesh-density", type=click.FloatRange(min=0, min_open=True), default=10000.0, show_default=True,
              help="Points sampled per square metre of each mesh for accuracy/completion/F1 (a perfect mesh: "
                   "0.5 cm accuracy, 95.7% F1 at the default).")
@click.option("--worst", type=click.IntRange(min=0), default=5, show_default=True,
              help="List the N frame-to-frame steps with the largest translation error (where tracking jumped).")
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def evaluate(run_file, session_path, at, every, reference_mesh, mesh_path, voxel, mesh_density, worst, as_json,
             no_progress):
    """The paper's evaluation of a run: ATE/RPE, PSNR/SSIM/depth L1 of renders, map size, speed, memory,
    loops, the worst frame-to-frame steps, and with --reference-mesh the TSDF mesh's accuracy/completion/F1
    at 1 cm."""
    from gslog.evaluation import evaluate_run, format_report, to_json

    report = evaluate_run(run_file, session=session_path, time_ns=_seconds_ns(at), every=every,
                          reference_mesh=reference_mesh, mesh_out=mesh_path, voxel=voxel, density=mesh_density,
                          progress=not no_progress, worst=worst)
    click.echo(to_json(report) if as_json else format_report(report))



# --- inspect: diff / view -----------------------------------------------------------------
def _diff_options(f):
    """A flag per tolerance (gslog.diff.Tolerances): --max-ate 0.01, --same-keyframes, ..."""
    from gslog.diff.tolerances import Tolerances

    for name, kind, text in reversed(Tolerances.flags()):
        if kind is bool:
            f = click.option(name, is_flag=True, default=None, help=f"Tolerance: require {text}.")(f)
        else:
            f = click.option(name, type=kind, default=None, help=f"Tolerance: {text}.")(f)
    return f


@gslog.command()
@click.argument("a", type=click.Path())
@click.argument("b", type=click.Path())
@click.option("--align", type=click.Choice(["se3", "sim3", "none"]), default="se3", show_default=True,
              help="Umeyama alignment for ATE/RPE (evo_ape -a / -as).")
@click.option("--assoc", type=click.Choice(["evo", "tum"]), default="evo", show_default=True,
              help="Stamp association: evo's nearest stamp (0.01 s) or TUM associate.py's greedy one-to-one (0.02 s).")
@click.option("--max-diff", type=float, default=None, help="Association window in seconds (default per --assoc).")
@click.option("--rpe-delta", type=click.IntRange(min=1), default=1, show_default=True, help="RPE step in frames.")
@click.option("--ground-truth", "ground_truth", type=click.Path(), default=None,
              help="Ground truth (TUM file or session) when neither input has one.")
@click.option("--session", "session_path", type=click.Path(), default=None,
              help="The session the runs were made from (checked against their recorded hash; default: where they recorded it).")
@click.option("--tolerances", "tolerances_file", type=click.Path(), default=None,
              help="YAML file of tolerances (names as the flags, e.g. max_ate: 0.01); flags override it.")
@_diff_options
@click.option("--eval", "evaluate", is_flag=True,
              help="Runs: also compare the renders' metrics (PSNR, SSIM, depth L1; needs their sessions).")
@click.option("--every", type=click.IntRange(min=1), default=5, show_default=True,
              help="--eval: also evaluate every N-th frame.")
@click.option("--reference-mesh", type=click.Path(), default=None, help="--eval: reference mesh for mesh F1.")
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
@click.option("--rerun", "rerun_path", type=click.Path(dir_okay=False), default=None,
              help="Also write a Rerun recording (.rrd) overlaying A and B.")
def diff(a, b, align, assoc, max_diff, rpe_delta, ground_truth, session_path, tolerances_file, evaluate, every,
         reference_mesh, as_json, rerun_path, **limits):
    """Compare B with A (runs, sessions' ground truth, or TUM trajectory files).

    Exit 0 within tolerance, 1 beyond it, 2 on bad input. With no tolerance given, B must
    reproduce A: same poses (to 1e-9), keyframes, loops, config and messages.
    """
    from gslog.diff import Settings, Tolerances, diff_files, format_report, to_json
    from gslog.outputs import check_outputs

    check_outputs([rerun_path], [a, b, ground_truth, tolerances_file])
    tol = Tolerances.from_yaml(tolerances_file) if tolerances_file else Tolerances()
    tol = tol.merged(Tolerances.from_mapping({k: v for k, v in limits.items() if v is not None}, "command line"))
    result = diff_files(a, b, tol, Settings(align=align, assoc=assoc, max_diff=max_diff, rpe_delta=rpe_delta),
                        ground_truth=ground_truth, session=session_path, evaluate=evaluate, every=every,
                        reference_mesh=reference_mesh)
    click.echo(to_json(result) if as_json else format_report(result))
    if rerun_path:
        from gslog.view_diff import write_overlay

        write_overlay(result, rerun_path)
    if not result.within_tolerance:
        sys.exit(1)  # click returns (does not raise) Exit codes under standalone_mode=False


@gslog.command()
@click.argument("file", type=click.Path())
@click.option("--save", type=click.Path(dir_okay=False), default=None, help="Write the recording to this .rrd file.")
@click.option("--spawn", is_flag=True,
              help="Open the Rerun viewer (the default when none of --save, --serve, --connect, --stdout is given).")
@click.option("--serve", is_flag=True,
              help="Serve a web viewer until Ctrl-C, on this machine only (127.0.0.1) unless --bind opens it wider.")
@click.option("--connect", "connect", is_flag=False, flag_value="9876", default=None, metavar="[URL]",
              help="Stream into a viewer that is already open: its gRPC URL (rerun+http://HOST:PORT/proxy) or port; "
                   "alone: port 9876 on this machine, where `rerun` listens. Put FILE before a bare --connect.")
@click.option("--stdout", "to_stdout", is_flag=True,
              help="Write the recording to standard output, for a pipe: gslog view FILE --stdout | rerun -")
@click.option("--blueprint", "layout", type=click.Path(dir_okay=False), default=None,
              help="Show the recording with this layout (.rbl, the viewer's Save blueprint…) instead of gslog's.")
@click.option("--session", "session_path", type=click.Path(), default=None,
              help="Run files: the session to take images from (default: the one the run names).")
@click.option("--no-render", is_flag=True, help="Run files: do not render the map at keyframes.")
@click.option("--grpc-port", type=click.IntRange(1, 65535), default=9876, show_default=True,
              help="Port of the viewer's gRPC server (--spawn, --serve).")
@click.option("--web-port", type=click.IntRange(1, 65535), default=9090, show_default=True,
              help="Port of the web viewer (--serve).")
@click.option("--bind", metavar="ADDRESS", default="127.0.0.1", show_default=True,
              help="--serve: address the gRPC server and web viewer listen on; 0.0.0.0 serves the recording, "
                   "unauthenticated, to anyone on the network.")
@click.option("--json", "as_json", is_flag=True, help="Print what was logged as JSON.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def view(file, save, spawn, serve, connect, to_stdout, layout, session_path, no_render, grpc_port, web_port, bind,
         as_json, no_progress):
    """Show a session or run .mcap in Rerun (colour, depth, trajectories, map, loops, decisions, plots)."""
    from gslog.view import Output, connect_url, view as view_file

    if to_stdout and (save or spawn or serve or connect is not None):
        raise click.UsageError("--stdout is the recording's only output; tee it or use --save for a file too")
    if to_stdout and as_json:
        raise click.UsageError("--stdout carries the recording; --json would corrupt it")
    output = Output(save=save, spawn=spawn or not (save or serve or connect is not None or to_stdout), serve=serve,
                    grpc_port=grpc_port, web_port=web_port, bind=bind,
                    connect=None if connect is None else connect_url(connect), stdout=to_stdout)
    result = view_file(file, output, session=session_path, render_keyframes=not no_render, layout=layout,
                       progress=not no_progress,
                       on_serve=lambda url: click.echo(f"serving the web viewer at {url} (Ctrl-C stops)",
                                                       err=as_json))
    if as_json:
        from gslog.jsonout import dumps

        click.echo(dumps({**result, "rrd": None if save is None else str(save), "connect": output.connect}))
        return
    if result.get("note"):
        click.echo(f"gslog: {file}: {result['note']}", err=True)
    sent = f" -> {save}" if save else f" -> {output.connect}" if output.connect else ""
    click.echo(f"{file}: {result['kind']}, {result['frames']} frames{sent}", err=to_stdout)


# --- suites -------------------------------------------------------------------------------
@gslog.command()
@click.argument("suite_file", metavar="SUITE", type=click.Path())
@click.option("-o", "--output", required=True, type=click.Path(file_okay=False),
              help="Result folder: jobs/ (run files), results.json, results.md, report.html; re-runs skip finished jobs.")
@click.option("--baseline", type=click.Path(file_okay=False), default=None,
              help="Previous result folder to compare with (overrides the suite file's baseline).")
@click.option("--jobs", type=click.IntRange(min=1), default=None,
              help="Local pool size (default: CPUs / the jobs' thread count).")
@click.option("--ray", "ray_address", metavar="ADDRESS", default=None,
              help="Run the jobs on a Ray cluster instead: 'auto' (the local cluster `ray start` made) or its address.")
@click.option("--json", "as_json", is_flag=True, help="Print the results as JSON.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def suite(suite_file, output, baseline, jobs, ray_address, as_json, no_progress):
    """Run every session × config of SUITE, compare each with the baseline; exit 1 on a regression or failure."""
    from pathlib import Path

    from gslog.suite import PoolExecutor, RayExecutor, format_table, results_dict, run_suite
    from gslog.suite_file import RESULTS_NAME, load_suite
    from gslog.jsonout import dumps

    if jobs is not None and ray_address is not None:
        raise click.UsageError("--jobs is for the local pool; a Ray cluster schedules by its CPUs")
    spec = load_suite(suite_file)
    if baseline is not None:
        if not (Path(baseline) / RESULTS_NAME).is_file():
            raise InputError(baseline, f"not a suite result folder (no {RESULTS_NAME})")
        spec.baseline = Path(baseline)
    executor = RayExecutor(ray_address) if ray_address else PoolExecutor(jobs)
    try:
        result = run_suite(spec, output, executor, progress=not no_progress,
                           on_note=lambda s: click.echo(f"gslog: {s}", err=True))
    except KeyboardInterrupt:
        click.echo(f"gslog: interrupted; finished jobs are kept in {output} (run again to resume)", err=True)
        raise
    click.echo(dumps(results_dict(result, spec)) if as_json else format_table(result))
    if result.exit_code:
        sys.exit(result.exit_code)


def main() -> None:
    """Entry point: bad input is one line on stderr and exit code 2, never a traceback."""
    try:
        sys.exit(gslog.main(standalone_mode=False, prog_name="gslog") or 0)
    except InputError as e:
        click.echo(f"gslog: error: {e}", err=True)
        sys.exit(2)
    except click.exceptions.Abort:
        click.echo("gslog: interrupted", err=True)
        sys.exit(130)
    except click.UsageError as e:  # one line, not click's usage block
        if isinstance(e, getattr(click.exceptions, "NoArgsIsHelpError", ())) and e.ctx is not None:
            click.echo(e.ctx.get_help())  # plain `gslog`: the help text, as click shows it
            sys.exit(e.exit_code)
        where = e.ctx.command_path if e.ctx is not None else "gslog"
        message = " ".join(e.format_message().split())
        click.echo(f"gslog: error: {message} (see '{where} --help')", err=True)
        sys.exit(e.exit_code)
    except click.ClickException as e:
        click.echo(f"gslog: error: {' '.join(e.format_message().split())}", err=True)
        sys.exit(e.exit_code)
    except click.exceptions.Exit as e:
        sys.exit(e.exit_code)


if __name__ == "__main__":
    main()
