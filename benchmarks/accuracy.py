"""Accuracy of `gslog run` with its default config on synthetic sequences, loop closure on and off.

    .venv/bin/python benchmarks/accuracy.py                       # the whole set (hours on 2 cores)
    .venv/bin/python benchmarks/accuracy.py --only tour1.25 --res 160x120 --noise none
    .venv/bin/python benchmarks/accuracy.py --set loop.candidate_distance=0.5   # a changed default

The set (``SEQUENCES``): the synthetic room's closed "loop", "tour"s of 1, 1.25 and 1.5 laps and the
"open" path that never comes back, each noise-free and with the Kinect model (``--noise kinect``,
converters.kinect_noise), at 160x120 and 320x240. Every sequence is recorded once and run twice with
the default config (the "synthetic" preset): loop closure on and ``loop.enabled=false``.
One row per run: ATE RMSE (cm) and rotation RMSE (deg) after SE(3) alignment (the open path, a straight line: after aligning the first poses, marked *),
the drift: ATE RMSE after aligning the first poses (evo's --align_origin; an SE(3) alignment turns a
smoothly drifting path onto the truth, so a loop correction that removes drift can raise the ATE and
still lower this), the keyframe count,
loops accepted and rejected (LoopCandidate verdicts), false loops — accepted loops whose relative
pose T_candidate_current is wrong by more than 5 cm or 2 deg against ground truth — the worst
accepted loop's error, and frames/s (wall clock; read it with the load averages printed).
A run with loop closure on is followed by the ratios of its ATE and of its drift to the run without.
With ``--seeds N`` every run is repeated with the SLAM's seeds 0..N-1 (the session stays the same) and
each sequence gets a "mean" row: the seeds' mean ATE, drift and ratios of the means, with the seeds'
range of the ATE. One seed's row can move by a factor of two when a change only reshuffles the seeded
sampling (docs/accuracy.md), so a target is judged on the mean.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import _checkout  # noqa: E402,F401  (the checkout first on the import path, this folder last)

import numpy as np  # noqa: E402

from gslog import metrics  # noqa: E402
from gslog import run_format as R  # noqa: E402
from converters.record import record  # noqa: E402
from converters.synthetic import SyntheticOptions  # noqa: E402
from gslog.evaluation import loop_truth  # noqa: E402
from gslog.replay import run  # noqa: E402
from gslog.run_reader import open_run  # noqa: E402
from gslog.trajectory import Trajectory  # noqa: E402


@dataclass(frozen=True)
class Sequence:
    name: str
    trajectory: str
    frames: int
    laps: float = 1.0

    @property
    def returns(self) -> bool:
        """Whether the camera comes back to where it started (a loop should be accepted)."""
        return self.trajectory != "open"


SEQUENCES = [
    Sequence("loop", "loop", 120),
    Sequence("tour1", "tour", 160, 1.0),
    Sequence("tour1.25", "tour", 200, 1.25),
    Sequence("tour1.5", "tour", 240, 1.5),
    Sequence("open", "open", 120),
]
RESOLUTIONS = ("160x120", "320x240")
NOISES = ("none", "kinect")


def loadavg() -> str:
    return Path("/proc/loadavg").read_text().strip()


def trajectory_error(estimate: Trajectory, reference: Trajectory) -> tuple[metrics.AteResult, str]:
    """ATE after SE(3) Umeyama alignment, or, where the reference is a straight line (the "open" path:
    the rotation about it is undetermined), after aligning the first poses (evo's --align_origin)."""
    try:
        return metrics.ate(estimate, reference), "se3"
    except ValueError as e:
        if "degenerate" not in str(e):
            raise
    return origin_error(estimate, reference), "origin"


def origin_error(estimate: Trajectory, reference: Trajectory) -> metrics.AteResult:
    """ATE after aligning the first poses (evo's --align_origin): the drift from the start, which an
    SE(3) alignment partly hides (it turns a smoothly drifting path onto the truth)."""
    at = dict(zip(reference.stamps_ns.tolist(), reference.poses))
    first = at[int(estimate.stamps_ns[0])] @ np.linalg.inv(estimate.poses[0])
    return metrics.ate(Trajectory(estimate.stamps_ns, first @ estimate.poses), reference, align="none")


def measure(session: Path, overrides: list[str], keep: Path | None = None, label: str = "on") -> dict:
    """One run of ``session``; its run file is kept as ``keep/<session stem>_<label>.mcap`` when asked."""
    with tempfile.TemporaryDirectory() as d:
        out = (keep if keep is not None else Path(d)) / f"{session.stem}_{label}.mcap"
        t0 = time.perf_counter()
        result = run(session, out, overrides=overrides, progress=False)
        wall = time.perf_counter() - t0
        with open_run(out) as r:
            estimate, truth = r.trajectory(), r.ground_truth()
            a, align = trajectory_error(estimate, truth)
            drift = origin_error(estimate, truth)
            verdicts = [c for _, c in r.events(R.LOOP_CANDIDATE_TOPIC)]
            keyframe_of = {k.keyframe_id: k.stamp_ns for _, k in r.events(R.KEYFRAME_TOPIC) if k.is_keyframe}
            loops = [x for x in loop_truth(verdicts, keyframe_of, truth) if x.candidate.accepted]
            frames = len(estimate)
            seed = int(r.config["seed"])  # the run's own (a --set seed=N as well as --seeds)
    worst = max(loops, key=lambda x: x.pose_error_m, default=None)
    return dict(ate_cm=100 * a.rmse, drift_cm=100 * drift.rmse, rot_deg=a.rotation.rmse, align=align, keyframes=len(keyframe_of),
                accepted=len(loops), rejected=len(verdicts) - len(loops), false=sum(x.false for x in loops),
                worst=f"{100 * worst.pose_error_m:.1f}cm/{worst.pose_error_deg:.2f}d" if worst else "-",
                fps=frames / wall, splats=result.splats, seed=seed)


def _mean(runs: list[dict]) -> dict:
    """The seeds' mean of each figure of ``measure`` (false loops: their sum), with the ATE's range as the worst
    loop's column."""
    ate = [m["ate_cm"] for m in runs]
    mean = {k: float(np.mean([m[k] for m in runs])) for k in ("ate_cm", "drift_cm", "rot_deg", "fps")}
    counts = {k: round(float(np.mean([m[k] for m in runs]))) for k in ("keyframes", "accepted", "rejected")}
    return dict(mean, **counts, false=sum(m["false"] for m in runs), align=runs[0]["align"],
                worst=f"ATE {min(ate):.2f}-{max(ate):.2f}")


def _row(name: str, res: str, noise: str, label: str, seed: str, m: dict, off: dict | None = None) -> str:
    """One line of the table; given ``off``, the run without loop closure, also the ATE and drift over its."""
    ratio = f"{m['ate_cm'] / off['ate_cm']:.2f}" if off else ""
    drift_ratio = f"{m['drift_cm'] / off['drift_cm']:.2f}" if off else ""
    origin = "*" if m["align"] == "origin" else " "
    return (f"{name:<10} {res:<8} {noise:<7} {label:<5} {seed:>4} {m['ate_cm']:6.2f}{origin} {m['rot_deg']:7.2f} "
            f"{m['drift_cm']:8.2f} {m['keyframes']:4d} {m['accepted']:4d} {m['rejected']:4d} "
            f"{m['false']:5d} {m['worst']:>14} {m['fps']:6.2f} {ratio:>7} {drift_ratio:>12}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="*", default=None, help="sequence names (default: all)")
    ap.add_argument("--res", nargs="*", default=list(RESOLUTIONS))
    ap.add_argument("--noise", nargs="*", default=list(NOISES), choices=NOISES)
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="config override (key=value)")
    ap.add_argument("--loops", nargs="*", default=["on", "off"], choices=("on", "off"),
                    help="which runs: loop closure on, off (default both; the on/off ratio needs both)")
    ap.add_argument("--seeds", type=int, default=1,
                    help="run each sequence with the SLAM's seeds 0..N-1 and print their mean (default 1: seed 0)")
    ap.add_argument("--keep", type=Path, default=None,
                    help="keep sessions and run files in this folder (a session there is reused, not recorded again)")
    args = ap.parse_args()
    if args.keep is not None:
        args.keep.mkdir(parents=True, exist_ok=True)
    seqs = [s for s in SEQUENCES if args.only is None or s.name in args.only]
    print(f"load average before: {loadavg()}")
    print(f"overrides: {args.overrides or 'none (defaults)'}")
    head = f"{'sequence':<10} {'res':<8} {'noise':<7} {'loops':<5} {'seed':>4} {'ATE cm':>7} {'rot deg':>7} {'drift cm':>8} " \
           f"{'kf':>4} {'acc':>4} {'rej':>4} {'false':>5} {'worst loop':>14} {'fps':>6} {'on/off':>7} {'drift on/off':>12}"
    print(head)
    print("-" * len(head))
    totals = dict(false=0, missed=[], origin=False)
    with tempfile.TemporaryDirectory() as d:
        for res in args.res:
            w, h = (int(x) for x in res.split("x"))
            for noise in args.noise:
                for s in seqs:
                    session = (args.keep or Path(d)) / f"{s.name}_{res}_{noise}.mcap"
                    sensor = {} if noise == "none" else {"noise": noise}
                    if not session.exists():
                        record("synthetic", session, options=SyntheticOptions(
                            frames=s.frames, width=w, height=h, trajectory=s.trajectory, laps=s.laps, **sensor),
                            progress=False)
                    seeded = {"on": [], "off": []}
                    for seed in range(args.seeds):
                        overrides = args.overrides + ([f"seed={seed}"] if seed else [])
                        suffix = f"_seed{seed}" if seed else ""
                        on = measure(session, overrides, args.keep, "on" + suffix) if "on" in args.loops else None
                        off = measure(session, overrides + ["loop.enabled=false"], args.keep, "off" + suffix) \
                            if "off" in args.loops else None
                        for label, m in (("on", on), ("off", off)):
                            if m is None:
                                continue
                            seeded[label].append(m)
                            totals["origin"] |= m["align"] == "origin"
                            print(_row(s.name, res, noise, label, str(m["seed"]), m, off if label == "on" else None), flush=True)
                        if on is None:
                            continue
                        totals["false"] += on["false"]
                        if s.returns and on["accepted"] == 0:
                            totals["missed"].append(f"{s.name}/{res}/{noise}" + (f"/seed {seed}" if seed else ""))
                    if args.seeds > 1:
                        means = {label: _mean(ms) for label, ms in seeded.items() if ms}
                        for label, m in means.items():
                            print(_row(s.name, res, noise, label, "mean", m, means.get("off") if label == "on" else None),
                                  flush=True)
    if totals["origin"]:
        print("* ATE after aligning the first poses: the path is a straight line, SE(3) Umeyama is degenerate")
    print(f"false loops in all: {totals['false']}; returning sequences without an accepted loop: "
          f"{', '.join(totals['missed']) or 'none'}")
    print(f"load average after: {loadavg()}")


if __name__ == "__main__":
    main()
