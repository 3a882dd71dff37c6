"""`gslog suite`: every session × config of a suite file, run, measured and compared with a baseline.

Jobs are content-addressed: a job's key is the sha256 of the session's content hash, the fully
resolved config (preset, config file, overrides, scale), the frame limit, the gslog version and the
compiled renderer's build name (slam.render.build.module_name). A job writes ``jobs/KEY.mcap`` (the
run, through gslog.replay.run like ``gslog run``) and then ``jobs/KEY.json`` (its measurements),
each atomically; a job whose ``KEY.json`` exists is finished and is skipped by a re-run, so a killed
or interrupted suite resumes where it stopped and a changed config re-runs only the jobs it changes.
A failed job writes no ``KEY.json`` and runs again next time.

Each job runs with its config's ``threads`` (torch intra-op threads), whatever the pool size, so the
results do not depend on ``--jobs``. Executors: a local process pool (:class:`PoolExecutor`) or a
Ray cluster (:class:`RayExecutor`); both call :func:`run_job` on the same specs, and sessions and
outputs reach Ray workers by path (shared storage), not through the object store.

After the jobs, each one is compared with the baseline's job of the same session and config by
gslog.diff's library API under the suite's tolerances (``IDENTICAL`` when none are given):
verdict ``within``, ``regressed`` (with the first diverging frame and topic), ``improved`` (beyond
the tolerances, but closer to the ground truth than the baseline), ``failed`` or ``new`` (no
baseline job). The table goes to ``results.json``, ``results.md`` and ``report.html`` (with plots,
gslog.suite_report) in the output folder.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np

from gslog import __version__
from gslog.errors import InputError
from gslog.jsonout import dumps, plain
from gslog.outputs import PARTIAL_SUFFIX, atomic_output
from gslog.suite_file import RESULTS_NAME, Suite

JOBS_DIR = "jobs"
REPORT_NAME = "report.html"
VERDICTS = ("within", "improved", "new", "regressed", "failed")
FAILING = ("regressed", "failed")  # verdicts that make `gslog suite` exit 1
# env vars a Ray worker needs as the driver has them (the compiled-renderer cache, OpenMP's idle policy)
WORKER_ENV = ("GSLOG_CACHE", "GSLOG_RENDER_MARCH", "OMP_WAIT_POLICY")


@dataclass
class Job:
    """One session × config; ``error`` set when it cannot even be planned (e.g. a corrupt session)."""

    session: str
    config: str
    session_path: str
    config_path: str | None
    overrides: list[str]
    frames: int | None
    threads: int
    key: str | None = None
    error: str | None = None

    def spec(self, out: Path) -> dict:
        """What a worker needs, as plain data (pickled for the pool, serialised for Ray)."""
        return {"session": self.session, "config": self.config, "session_path": self.session_path,
                "config_path": self.config_path, "overrides": self.overrides, "frames": self.frames,
                "threads": self.threads, "key": self.key, "out": str(out)}


def renderer_build() -> str:
    """The renderer build a job's key names: the compiled kernel's keyed module name."""
    from slam.render.build import module_name

    return module_name()


def plan(suite: Suite) -> list[Job]:
    """Every session × config with its key; a session that cannot be read gives failed jobs, not an error."""
    from gslog.replay import resolve_config, session_content_hash
    from gslog.session import open_session

    common = {"gslog_version": __version__, "renderer": renderer_build()}
    jobs = []
    for s in suite.sessions:
        content, source_format, problem = None, None, None
        try:
            with open_session(s.path) as session:
                source_format = session.metadata.get("source_format")
            content = session_content_hash(s.path)
        except InputError as e:
            problem = str(e)
        except Exception as e:  # a damaged file: this session's jobs fail, the others run
            problem = f"{s.path}: cannot read the session ({type(e).__name__}: {e})"
        for c in suite.configs:
            overrides = list(c.overrides) + ([f"input.scale={s.scale!r}"] if s.scale is not None else [])
            job = Job(s.name, c.name, str(s.path), None if c.config_path is None else str(c.config_path), overrides,
                      s.frames, threads=1, error=problem)
            if problem is None:
                try:
                    cfg = resolve_config(source_format, c.config_path, overrides)
                except InputError as e:
                    job.error = str(e)
                else:
                    job.threads = cfg.threads
                    ident = {**common, "session_content_hash": content, "config": cfg.to_dict(), "frames": s.frames}
                    job.key = hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:24]
            jobs.append(job)
    return jobs


# --- one job (runs in a worker) -------------------------------------------------------------
def job_paths(out: Path, key: str) -> tuple[Path, Path]:
    """The run file and the measurements file of a job."""
    return out / JOBS_DIR / f"{key}.mcap", out / JOBS_DIR / f"{key}.json"


_worker = {"running": False, "interrupted": False}  # a pool worker's state, for its SIGINT handler


def _on_sigint(signum, frame) -> None:
    """Ctrl-C in a pool worker: the running job stops (its run file is finished, as gslog run's);
    an idle worker only notes it, so it neither dies with a traceback nor starts another job."""
    _worker["interrupted"] = True
    if _worker["running"]:
        raise KeyboardInterrupt


def _pool_worker_init() -> None:
    import signal

    signal.signal(signal.SIGINT, _on_sigint)


def run_job(spec: dict) -> dict:
    """Run one job (gslog.replay.run), measure it and write ``KEY.json``; failures are returned, not raised."""
    row = {k: spec[k] for k in ("session", "config", "key")}
    if _worker["interrupted"]:
        return {**row, "error": "interrupted", "interrupted": True}
    _worker["running"] = True
    try:
        return _run_job(spec, row)
    except KeyboardInterrupt:
        _worker["interrupted"] = True
        # a Ctrl-C that lands as the run file is being opened or closed can leave its .partial; the job
        # runs again on resume, so it goes (a run interrupted while running is finished, as gslog run's)
        run_path = job_paths(Path(spec["out"]), spec["key"])[0]
        for leftover in run_path.parent.glob(run_path.name + ".*" + PARTIAL_SUFFIX):
            leftover.unlink(missing_ok=True)
        return {**row, "error": "interrupted", "interrupted": True}
    finally:
        _worker["running"] = False


def _run_job(spec: dict, row: dict) -> dict:
    import torch

    from gslog import metrics, replay
    from gslog import run_format as R
    from gslog.run_reader import open_run

    out = Path(spec["out"])
    run_path, result_path = job_paths(out, spec["key"])
    row["run"] = str(run_path.relative_to(out))
    torch.set_num_threads(spec["threads"])  # the job's own thread count, whatever the pool's size
    t0 = time.perf_counter()
    try:
        r = replay.run(spec["session_path"], run_path, config_path=spec["config_path"], overrides=spec["overrides"],
                       frames=spec["frames"], progress=False)
        with open_run(run_path) as run:
            est, gt = run.trajectory(), run.ground_truth()
            candidates = [e for _, e in run.events(R.LOOP_CANDIDATE_TOPIC)]
            render_backend = run.metadata.get(R.RUN_METADATA, {}).get("render_backend", "")
        rpe = None
        if gt is not None and len(est) > 1:
            try:
                rpe = metrics.rpe(est, gt, 1, "se3")
            except ValueError:
                rpe = None
        evals = _eval_columns(run_path, spec["session_path"])
    except InputError as e:
        return {**row, "error": str(e)}
    except Exception as e:
        lines = [ln.strip() for ln in f"{type(e).__name__}: {e}".splitlines() if ln.strip()]
        return {**row, "error": lines[0] if len(lines) == 1 else f"{lines[0]} {lines[-1]}"}
    row.update({
        "frames": r.frames, "keyframes": r.keyframes, "splats": r.splats, "active_splats": r.active_splats,
        "dropped_frames": r.dropped_frames, "wall_s": r.wall_s, "fps": r.fps,
        "job_s": time.perf_counter() - t0,
        "ate_rmse_m": None if r.ate is None else r.ate.rmse,
        "rpe_trans_rmse_m": None if rpe is None else rpe.translation.rmse,
        "rpe_rot_rmse_deg": None if rpe is None else rpe.rotation.rmse,
        "loops_accepted": sum(1 for c in candidates if c.accepted),
        "loops_rejected": sum(1 for c in candidates if not c.accepted),
        "renderer": renderer_build(), "render_backend": render_backend, "threads": spec["threads"],
    })
    row.update(evals)
    with atomic_output(result_path) as tmp:  # written last: its presence means the job is finished
        Path(tmp).write_text(dumps(row))
    return row


EVAL_METRICS = ("psnr_keyframes_db", "ssim_keyframes", "depth_l1_keyframes_cm", "ply_mb", "peak_rss_mb_total")


def _eval_columns(run_path: Path, session_path: str) -> dict:
    """gslog eval's headline metrics of a finished job (renders at its keyframes; None where not computed)."""
    from gslog.evaluation import evaluate_run, headline

    h = headline(evaluate_run(run_path, session=session_path))
    return {k: (h[k] if math.isfinite(h[k]) else None) for k in EVAL_METRICS}


def finished(out: Path, key: str) -> dict | None:
    """The measurements of a finished job, or None (never run, interrupted, or its run file is gone)."""
    run_path, result_path = job_paths(out, key)
    if not (result_path.is_file() and run_path.is_file()):
        return None
    try:
        return json.loads(result_path.read_text())
    except (OSError, ValueError):
        return None


# --- executors ------------------------------------------------------------------------------
class PoolExecutor:
    """A local pool of ``jobs`` spawned worker processes (each job may start its own back-end process)."""

    def __init__(self, jobs: int | None = None):
        self.workers = jobs  # None: default_jobs() of the jobs to run
        self._pool = None

    def __enter__(self) -> "PoolExecutor":
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        self._pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                         initializer=_pool_worker_init)
        return self

    def run(self, specs: list[dict]) -> Iterator[dict]:
        from concurrent.futures import FIRST_COMPLETED, wait

        pending = {self._pool.submit(run_job, s): s for s in specs}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                spec = pending.pop(f)
                try:
                    yield f.result()
                except Exception as e:  # the worker died (killed, out of memory)
                    yield {**{k: spec[k] for k in ("session", "config", "key")}, "error": f"worker died ({e})"}

    def __exit__(self, *exc) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


class RayExecutor:
    """Jobs as Ray tasks on a cluster (``address``: "auto", "ray://host:10001", "host:6379").

    Each task asks for its job's thread count in CPUs. Workers get the driver's PYTHONPATH (gslog's
    checkout) and WORKER_ENV through Ray's runtime_env; sessions and outputs are shared paths.
    """

    def __init__(self, address: str):
        self.address = address

    def __enter__(self) -> "RayExecutor":
        try:
            import ray
        except ImportError:
            raise InputError("--ray", "Ray is not installed (pip install 'gslog[ray]')") from None
        root = str(Path(__file__).resolve().parents[1])
        paths = [root] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p and p != root]
        env = {"PYTHONPATH": os.pathsep.join(paths), **{k: os.environ[k] for k in WORKER_ENV if k in os.environ}}
        try:
            ray.init(address=self.address, runtime_env={"env_vars": env}, log_to_driver=False,
                     logging_level="ERROR", configure_logging=True)
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise InputError("--ray", f"cannot connect to a Ray cluster at {self.address!r} "
                                      f"({' '.join(str(e).split())[:200]})") from None
        self._ray = ray
        self.workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        return self

    def run(self, specs: list[dict]) -> Iterator[dict]:
        ray = self._ray
        task = ray.remote(run_job)
        refs = {task.options(num_cpus=min(s["threads"], self.workers), max_retries=0).remote(s): s for s in specs}
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1)
            spec = refs.pop(done[0])
            try:
                yield ray.get(done[0])
            except ray.exceptions.RayError as e:
                yield {**{k: spec[k] for k in ("session", "config", "key")},
                       "error": f"Ray task failed ({' '.join(str(e).split())[:200]})"}

    def __exit__(self, *exc) -> None:
        self._ray.shutdown()  # a driver that leaves (Ctrl-C too) takes its unfinished tasks with it


# --- the suite ------------------------------------------------------------------------------
@dataclass
class SuiteResult:
    rows: list[dict]
    ran: int
    skipped: int
    wall_s: float

    @property
    def exit_code(self) -> int:
        return 1 if any(r["verdict"] in FAILING for r in self.rows) else 0

    def counts(self) -> dict[str, int]:
        return {v: sum(1 for r in self.rows if r["verdict"] == v) for v in VERDICTS}


def run_suite(suite: Suite, out: str | os.PathLike, executor, progress: bool = True,
              on_note: Callable[[str], None] = lambda s: None) -> SuiteResult:
    """Plan, run the unfinished jobs on ``executor``, compare with the baseline, write the tables."""
    from tqdm import tqdm

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(out, "output is not a folder")
    try:
        (out / JOBS_DIR).mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(out, f"cannot create the result folder ({e.strerror or type(e).__name__})") from None
    t0 = time.perf_counter()
    jobs = plan(suite)
    rows: dict[tuple[str, str], dict] = {}
    todo = []
    for j in jobs:
        done = finished(out, j.key) if j.key else None
        if j.error is not None:
            rows[(j.session, j.config)] = {"session": j.session, "config": j.config, "key": None, "error": j.error}
        elif done is not None:
            rows[(j.session, j.config)] = done
        else:
            todo.append(j)
    skipped = len(jobs) - len(todo) - sum(1 for j in jobs if j.error is not None)
    if skipped:
        on_note(f"{skipped} finished job(s) skipped, {len(todo)} to run")
    if getattr(executor, "workers", 0) is None:
        executor.workers = default_jobs(j.threads for j in todo)
    if todo:  # nothing to run: no pool started, no cluster contacted
        with tqdm(total=len(jobs), initial=len(jobs) - len(todo), unit="job", desc="suite",
                  disable=not progress, file=sys.stderr, dynamic_ncols=True) as bar, executor as ex:
            left = len(todo)
            bar.set_postfix(running=min(ex.workers, left), left=left, refresh=True)
            for row in ex.run([j.spec(out) for j in todo]):
                if row.get("interrupted"):  # the workers saw a Ctrl-C before this process did
                    raise KeyboardInterrupt
                rows[(row["session"], row["config"])] = row
                left -= 1
                bar.set_postfix(running=min(ex.workers, left), left=left, refresh=False)
                bar.update(1)
    ordered = [rows[(j.session, j.config)] for j in jobs]
    baseline = _baseline_rows(suite.baseline)
    for row in ordered:
        row.update(verdict(row, out, suite, baseline))
    result = SuiteResult(ordered, len(todo), skipped, time.perf_counter() - t0)
    write_results(result, suite, out)
    return result


# --- verdicts -------------------------------------------------------------------------------
def _baseline_rows(baseline: Path | None) -> dict[tuple[str, str], dict]:
    if baseline is None:
        return {}
    path = baseline / RESULTS_NAME
    try:
        data = json.loads(path.read_text())
        return {(r["session"], r["config"]): r for r in data["jobs"]}
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise InputError(path, f"not a gslog suite results file ({type(e).__name__})") from None


def verdict(row: dict, out: Path, suite: Suite, baseline: dict[tuple[str, str], dict]) -> dict:
    """``verdict`` (and for a regression ``divergence`` and ``violations``) of one job's row."""
    from gslog.diff import diff_files

    if row.get("error"):
        return {"verdict": "failed"}
    base = baseline.get((row["session"], row["config"]))
    if base is None or base.get("error") or not base.get("run"):
        return {"verdict": "new"}
    base_run = suite.baseline / base["run"]
    try:
        d = diff_files(base_run, out / row["run"], suite.tolerances if suite.tolerances.given() else None)
    except InputError as e:
        return {"verdict": "failed", "error": f"diff with the baseline: {e}"}
    if d.within_tolerance:
        return {"verdict": "within"}
    texts = [v.text() for v in d.violations]
    gt = d.sections.get("ground_truth", {})
    ate_a, ate_b = gt.get("ate_a", {}).get("translation_m"), gt.get("ate_b", {}).get("translation_m")
    absolute = {"finite", "max_ate_gt"}  # beyond these B is not better whatever the baseline did
    if ate_a and ate_b and ate_b["rmse"] < ate_a["rmse"] and not absolute & {v.check for v in d.violations}:
        return {"verdict": "improved", "violations": texts}
    div = None
    if d.divergence is not None:
        stamps = d.b.trajectory.stamps_ns
        div = {**d.divergence.to_dict(), "frame": int(np.searchsorted(stamps, d.divergence.stamp_ns))}
    return {"verdict": "regressed", "violations": texts, "divergence": div}


# --- tables ---------------------------------------------------------------------------------
COLUMNS = (  # header, row key, format
    ("session", "session", "{}"), ("config", "config", "{}"), ("ATE m", "ate_rmse_m", "{:.4f}"),
    ("RPE m", "rpe_trans_rmse_m", "{:.4f}"), ("RPE deg", "rpe_rot_rmse_deg", "{:.3f}"), ("fps", "fps", "{:.2f}"),
    ("keyframes", "keyframes", "{}"), ("loops +/-", None, None), ("splats", "splats", "{}"),
    ("PSNR dB", "psnr_keyframes_db", "{:.2f}"), ("SSIM", "ssim_keyframes", "{:.3f}"),
    ("depth L1 cm", "depth_l1_keyframes_cm", "{:.2f}"), ("PLY MB", "ply_mb", "{:.2f}"),
    ("peak MB", "peak_rss_mb_total", "{:.0f}"), ("verdict", "verdict", "{}"),
)


def _cells(row: dict) -> list[str]:
    cells = []
    for _, key, fmt in COLUMNS:
        if key is None:
            a, r = row.get("loops_accepted"), row.get("loops_rejected")
            cells.append("-" if a is None else f"{a}/{r}")
        else:
            v = row.get(key)
            cells.append("-" if v is None else fmt.format(v))
    return cells


def note(row: dict) -> str:
    """What to say under a row: the error, or the first divergence and the violations."""
    if row.get("error"):
        return row["error"]
    div = row.get("divergence")
    text = "; ".join(row.get("violations", []))
    if div:
        text = f"first divergence at frame {div['frame']} (t={div['time']}) on {div['topic']}: " + text
    return text


def format_table(result: SuiteResult) -> str:
    head = [h for h, _, _ in COLUMNS]
    body = [_cells(r) for r in result.rows]
    widths = [max(len(x) for x in col) for col in zip(head, *body)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(head, widths))]
    for row, cells in zip(result.rows, body):
        lines.append("  ".join(c.ljust(w) for c, w in zip(cells, widths)).rstrip())
        if note(row):
            lines.append(f"    {note(row)}")
    counts = ", ".join(f"{n} {v}" for v, n in result.counts().items() if n)
    lines.append(f"{len(result.rows)} jobs: {counts} ({result.ran} run, {result.skipped} already finished, "
                 f"{result.wall_s:.1f} s)")
    return "\n".join(lines)


def format_markdown(result: SuiteResult, suite: Suite) -> str:
    head = [h for h, _, _ in COLUMNS]
    lines = [f"# gslog suite: {suite.path.name}", "",
             f"baseline: {suite.baseline if suite.baseline else 'none'}; tolerances: "
             + (", ".join(f"{k}={v}" for k, v in suite.tolerances.given().items()) or "identical runs"), "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in _cells(r)) + " |" for r in result.rows]
    notes = [(r, note(r)) for r in result.rows if note(r)]
    if notes:
        lines += [""] + [f"- **{r['session']} × {r['config']}** ({r['verdict']}): {n}" for r, n in notes]
    return "\n".join(lines) + "\n"


def results_dict(result: SuiteResult, suite: Suite) -> dict:
    return {"suite": str(suite.path), "gslog_version": __version__,
            "baseline": None if suite.baseline is None else str(suite.baseline),
            "tolerances": suite.tolerances.given(), "counts": result.counts(), "ran": result.ran,
            "skipped": result.skipped, "exit_code": result.exit_code, "jobs": plain(result.rows)}


def write_results(result: SuiteResult, suite: Suite, out: Path) -> None:
    with atomic_output(out / RESULTS_NAME) as tmp:
        Path(tmp).write_text(dumps(results_dict(result, suite)))
    with atomic_output(out / "results.md") as tmp:
        Path(tmp).write_text(format_markdown(result, suite))
    from gslog.suite_report import write_report

    text = write_report(result.rows, out, f"gslog suite: {suite.path.name}",
                        ([h for h, _, _ in COLUMNS], [_cells(r) for r in result.rows]), note)
    with atomic_output(out / REPORT_NAME) as tmp:
        Path(tmp).write_text(text)


def default_jobs(threads: Iterable[int]) -> int:
    """As many jobs as the CPUs hold at each job's thread count."""
    return max(1, (os.cpu_count() or 1) // max(list(threads) or [1]))
