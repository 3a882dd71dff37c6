"""Comparing two records (gslog.diff.load) section by section, and judging the result against the
tolerances: every comparison applies to whichever inputs carry the data (see gslog/diff/__init__.py).

Adding a metric: its section in ``compare`` and, with a tolerance, a line in ``check`` (and one field
in tolerances.py).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from gslog import metrics
from gslog.diff.load import (POSE_TOPIC, RunRecord, different_sessions, is_mcap, load_record, load_session,
                                 run_sessions, session_of)
from gslog.diff.result import DiffResult, Divergence, Settings, Violation
from gslog.diff.tolerances import EVAL_TOLERANCES, IDENTICAL, Tolerances
from gslog.errors import InputError
from gslog.run_format import RESOURCES_METADATA
from slam.config import dotted
from slam.events import KeyframeDecision, LoopCandidate

def dict_changes(a: dict, b: dict) -> dict:
    """Dotted keys whose values differ: {"changed": {k: [a, b]}, "only_a": {...}, "only_b": {...}}."""
    fa, fb = dotted(a, keep_empty=True), dotted(b, keep_empty=True)
    return {
        "changed": {k: [fa[k], fb[k]] for k in sorted(fa.keys() & fb.keys()) if fa[k] != fb[k]},
        "only_a": {k: fa[k] for k in sorted(fa.keys() - fb.keys())},
        "only_b": {k: fb[k] for k in sorted(fb.keys() - fa.keys())},
    }


def changes_empty(c: dict) -> bool:
    return not (c["changed"] or c["only_a"] or c["only_b"])


def compare_streams(a: dict, b: dict) -> dict[str, dict]:
    """Per topic: message counts and the first message (index, A's log time) where the two differ."""
    out = {}
    for topic in sorted(a.keys() | b.keys()):
        sa, sb = a.get(topic, []), b.get(topic, [])
        first = None
        for i in range(min(len(sa), len(sb))):
            if sa[i] != sb[i]:
                first = {"index": i, "stamp_ns": min(sa[i][0], sb[i][0])}
                break
        if first is None and len(sa) != len(sb):
            i = min(len(sa), len(sb))
            first = {"index": i, "stamp_ns": (sa if len(sa) > i else sb)[i][0]}
        out[topic] = {"a": len(sa), "b": len(sb), "first_difference": first}
    return out


def compare_keyframes(a: list[KeyframeDecision], b: list[KeyframeDecision]) -> dict:
    """Keyframe sets (by frame stamp) and the first frame whose decision differs."""
    ka = {k.stamp_ns for k in a if k.is_keyframe}
    kb = {k.stamp_ns for k in b if k.is_keyframe}
    da = {k.stamp_ns: k.is_keyframe for k in a}
    db = {k.stamp_ns: k.is_keyframe for k in b}
    differing = sorted(t for t in da.keys() & db.keys() if da[t] != db[t])
    return {"a": len(ka), "b": len(kb), "only_a": sorted(ka - kb), "only_b": sorted(kb - ka),
            "first_difference_ns": differing[0] if differing else None}


def _verdict(c: LoopCandidate) -> tuple:
    return (c.accepted, c.reason)


def compare_loops(a_cand, b_cand, a_edges, b_edges, pose_tol: float = 1e-9) -> dict:
    """Loop verdicts (by stamp and keyframe pair) and loop edges added, removed or changed."""
    va = {(c.stamp_ns, c.keyframe_id, c.candidate_keyframe_id): c for c in a_cand or []}
    vb = {(c.stamp_ns, c.keyframe_id, c.candidate_keyframe_id): c for c in b_cand or []}
    verdicts = []
    for key in sorted(va.keys() | vb.keys()):
        ca, cb = va.get(key), vb.get(key)
        if ca is None or cb is None or _verdict(ca) != _verdict(cb):
            verdicts.append({"stamp_ns": key[0], "keyframe": key[1], "candidate": key[2],
                             "a": None if ca is None else {"accepted": ca.accepted, "reason": ca.reason},
                             "b": None if cb is None else {"accepted": cb.accepted, "reason": cb.reason}})
    ea = {(e.from_keyframe, e.to_keyframe): e for e in a_edges or []}
    eb = {(e.from_keyframe, e.to_keyframe): e for e in b_edges or []}
    changed = []
    for key in sorted(ea.keys() & eb.keys()):
        d = ea[key].relative_pose - eb[key].relative_pose
        if not np.all(np.abs(d) <= pose_tol):
            changed.append(list(key))
    return {
        "verdict_differences": verdicts,
        "first_difference_ns": verdicts[0]["stamp_ns"] if verdicts else None,
        "edges_a": len(ea), "edges_b": len(eb),
        "edges_added": [list(k) for k in sorted(eb.keys() - ea.keys())],
        "edges_removed": [list(k) for k in sorted(ea.keys() - eb.keys())],
        "edges_changed": changed,
    }


def chamfer_distance(p: np.ndarray, q: np.ndarray, chunk: int = 512) -> float:
    """Symmetric mean nearest-neighbour distance between point sets (N,3) and (M,3)."""
    import torch

    a = torch.as_tensor(np.asarray(p, np.float64))
    b = torch.as_tensor(np.asarray(q, np.float64))
    if len(a) == 0 or len(b) == 0:
        return 0.0 if len(a) == len(b) else math.inf

    def mean_nn(x, y):
        return float(sum(torch.cdist(x[i:i + chunk], y).min(dim=1).values.sum() for i in range(0, len(x), chunk)) / len(x))

    return 0.5 * (mean_nn(a, b) + mean_nn(b, a))


def compare_maps(a: RunRecord, b: RunRecord) -> dict:
    out: dict[str, Any] = {}
    if a.map_sizes is not None and b.map_sizes is not None:
        common, ia, ib = np.intersect1d(a.map_sizes.stamps_ns, b.map_sizes.stamps_ns, return_indices=True)
        dt = np.abs(a.map_sizes.total[ia].astype(np.int64) - b.map_sizes.total[ib])
        out["sizes"] = {
            "final_a": {"total": int(a.map_sizes.total[-1]), "active": int(a.map_sizes.active[-1])}
            if len(a.map_sizes.total) else None,
            "final_b": {"total": int(b.map_sizes.total[-1]), "active": int(b.map_sizes.active[-1])}
            if len(b.map_sizes.total) else None,
            "common_syncs": int(common.size),
            "max_count_diff": int(dt.max()) if dt.size else 0,
            "first_difference_ns": int(common[np.argmax(dt > 0)]) if np.any(dt > 0) else None,
        }
    if a.final_map is not None and b.final_map is not None:
        out["final"] = {"splats_a": len(a.final_map), "splats_b": len(b.final_map),
                        "identical": a.final_map.equals(b.final_map),
                        "chamfer_m": chamfer_distance(a.final_map.means, b.final_map.means)}
    return out


# --- the whole diff -------------------------------------------------------------------------
def _metric(fn, *args, **kw):
    """A metric or the reason it cannot be computed (e.g. a static camera cannot be aligned)."""
    try:
        return fn(*args, **kw), None
    except ValueError as e:
        return None, str(e)


def _stats_dict(values: np.ndarray) -> dict | None:
    return metrics.Stats.of(values).to_dict() if len(values) else None


def compare(a: RunRecord, b: RunRecord, tolerances: Tolerances | None = None,
            settings: Settings = Settings(), ground_truth: RunRecord | None = None) -> DiffResult:
    """Compare B with A; ``tolerances`` None means :data:`IDENTICAL`."""
    tol = IDENTICAL if tolerances is None or not tolerances.given() else tolerances
    s = settings
    kw = dict(assoc=s.assoc, max_diff=s.max_diff)
    try:
        pd = metrics.pose_differences(a.trajectory, b.trajectory, **kw)
    except ValueError as e:
        raise InputError(b.path, f"no pose matches {a.path}: {e}") from None
    report: dict[str, Any] = {"a": a.summary(), "b": b.summary(), "settings": s.to_dict()}
    over = np.zeros(len(pd.translation_m), bool)
    if tol.max_trans is not None:
        over |= pd.translation_m > tol.max_trans
    if tol.max_rot is not None:
        over |= pd.rotation_deg > tol.max_rot
    first_over = int(np.argmax(over)) if over.any() else None
    report["poses"] = {
        "pairs": len(pd.association),
        "unmatched_a": len(a.trajectory) - len(pd.association),
        "unmatched_b": len(b.trajectory) - len(pd.association),
        "translation_m": _stats_dict(pd.translation_m),
        "rotation_deg": _stats_dict(pd.rotation_deg),
        "first_over_tolerance": None if first_over is None else {
            "frame": int(pd.association.ref_idx[first_over]), "stamp_ns": int(pd.stamps_ns[first_over]),
            "translation_m": float(pd.translation_m[first_over]), "rotation_deg": float(pd.rotation_deg[first_over])},
    }
    ate_ab, why = _metric(metrics.ate, b.trajectory, a.trajectory, s.align, **kw)
    report["ate_b_wrt_a"] = ate_ab.to_dict() if ate_ab else {"unavailable": why}
    rpe_ab, why = _metric(metrics.rpe, b.trajectory, a.trajectory, s.rpe_delta, s.align, **kw)
    report["rpe_b_wrt_a"] = rpe_ab.to_dict() if rpe_ab else {"unavailable": why}

    gt_rec = ground_truth or (a if a.ground_truth is not None else b if b.ground_truth is not None else None)
    gt = None if gt_rec is None else (gt_rec.ground_truth if gt_rec.ground_truth is not None else gt_rec.trajectory)
    own_gt = ground_truth is None and different_sessions(a, b)
    if own_gt:  # B's ground truth is not A's: each run is measured against its own
        report["different_sessions"] = {"a": session_of(a), "b": session_of(b)}
    ate_gt: dict[str, metrics.AteResult | None] = {}
    if gt is not None:
        report["ground_truth"] = {"from": f"each run's own ({a.path}, {b.path})" if own_gt else gt_rec.path}
        for name, rec in (("a", a), ("b", b)):
            rec_gt = rec.ground_truth if own_gt and rec.ground_truth is not None else gt
            if rec.trajectory is rec_gt:
                continue
            res, why = _metric(metrics.ate, rec.trajectory, rec_gt, s.align, **kw)
            r2, why2 = _metric(metrics.rpe, rec.trajectory, rec_gt, s.rpe_delta, s.align, **kw)
            ate_gt[name] = res
            report["ground_truth"][f"ate_{name}"] = res.to_dict() if res else {"unavailable": why}
            report["ground_truth"][f"rpe_{name}"] = r2.to_dict() if r2 else {"unavailable": why2}

    if a.keyframes is not None and b.keyframes is not None:
        report["keyframes"] = compare_keyframes(a.keyframes, b.keyframes)
    if (a.loop_candidates is not None or a.loop_edges is not None) and \
            (b.loop_candidates is not None or b.loop_edges is not None):
        report["loops"] = compare_loops(a.loop_candidates, b.loop_candidates, a.loop_edges, b.loop_edges)
    maps = compare_maps(a, b)
    if maps:
        report["map"] = maps
    profile = compare_profiles(a, b)
    if profile is not None:
        report["profile"] = profile
    if a.config is not None and b.config is not None:
        report["config"] = dict_changes(a.config, b.config)
        if profile is not None and profile["identity_expected"]:  # the thread count is the profile's to judge
            report["config"]["changed"].pop("threads", None)
    report["metadata"] = dict_changes(*({k: v for k, v in r.metadata.items() if k != RESOURCES_METADATA}
                                        for r in (a, b)))  # wall-clock values: compared in "eval"
    if a.streams is not None and b.streams is not None:
        report["streams"] = compare_streams(a.streams, b.streams)

    violations = check(report, tol, ate_ab, rpe_ab, ate_gt)
    not_finite = non_finite_quantities(report)
    if not_finite:  # a NaN passes every `value > bound` test: it is a failure of its own
        violations.insert(0, Violation("finite", detail={"not_finite": not_finite}))
    return DiffResult(a, b, s, tol, gt, ate_ab, report, violations, first_divergence(report, tol))


# Compared quantities (report sections) that must be finite; the chamfer distance of an empty and
# a non-empty map is inf by definition and is checked by its tolerance instead.
_FINITE_SECTIONS = ("poses", "ate_b_wrt_a", "rpe_b_wrt_a", "ground_truth")


def non_finite_quantities(report: dict) -> list[str]:
    """Dotted names of the NaN/inf numbers among the compared quantities of ``report``."""
    found: list[str] = []

    def walk(value, name):
        if isinstance(value, dict):
            for k, v in value.items():
                walk(v, f"{name}.{k}")
        elif isinstance(value, float | np.floating) and not math.isfinite(value):
            found.append(name)

    for section in _FINITE_SECTIONS:
        walk(report.get(section), section)
    chamfer = report.get("map", {}).get("final", {}).get("chamfer_m")
    if chamfer is not None and math.isnan(chamfer):
        found.append("map.final.chamfer_m")
    return found


def _require(result, name: str, what: str, path: str):
    if result is None:
        raise InputError(path, f"tolerance {name} needs {what}, which cannot be computed for these inputs")
    return result


def check(report: dict, tol: Tolerances, ate_ab, rpe_ab, ate_gt) -> list[Violation]:
    """The tolerances B is beyond, judged from the report's sections."""
    v: list[Violation] = []
    b_path = report["b"]["path"]

    def limit(name, value, bound):
        if bound is not None and value > bound:
            v.append(Violation(name, value, bound))

    poses = report["poses"]
    if poses["translation_m"] is not None:
        limit("max_trans", poses["translation_m"]["max"], tol.max_trans)
        limit("max_rot", poses["rotation_deg"]["max"], tol.max_rot)
    if tol.max_ate is not None:
        limit("max_ate", _require(ate_ab, "max_ate", "the ATE of B w.r.t. A", b_path).rmse, tol.max_ate)
    if tol.max_rpe_trans is not None:
        limit("max_rpe_trans", _require(rpe_ab, "max_rpe_trans", "the RPE", b_path).translation.rmse, tol.max_rpe_trans)
    if tol.max_rpe_rot is not None:
        limit("max_rpe_rot", _require(rpe_ab, "max_rpe_rot", "the RPE", b_path).rotation.rmse, tol.max_rpe_rot)
    if tol.max_ate_gt is not None or tol.max_ate_gt_increase is not None:
        b_gt = _require(ate_gt.get("b"), "max_ate_gt", "B's ATE w.r.t. ground truth", b_path)
        limit("max_ate_gt", b_gt.rmse, tol.max_ate_gt)
        if tol.max_ate_gt_increase is not None:
            a_gt = _require(ate_gt.get("a"), "max_ate_gt_increase", "A's ATE w.r.t. ground truth", report["a"]["path"])
            limit("max_ate_gt_increase", b_gt.rmse - a_gt.rmse, tol.max_ate_gt_increase)
    kf = report.get("keyframes")
    if tol.same_keyframes and kf and (kf["only_a"] or kf["only_b"] or kf["first_difference_ns"] is not None):
        v.append(Violation("same_keyframes", detail={"only_a": len(kf["only_a"]), "only_b": len(kf["only_b"])}))
    lp = report.get("loops")
    if tol.same_loops and lp and (lp["verdict_differences"] or lp["edges_added"] or lp["edges_removed"]
                                  or lp["edges_changed"]):
        v.append(Violation("same_loops", detail={
            "verdicts": len(lp["verdict_differences"]), "edges_added": len(lp["edges_added"]),
            "edges_removed": len(lp["edges_removed"]), "edges_changed": len(lp["edges_changed"])}))
    mp = report.get("map", {})
    if "final" in mp:
        limit("max_map_chamfer", mp["final"]["chamfer_m"], tol.max_map_chamfer)
    if "sizes" in mp:
        limit("max_splat_count_diff", mp["sizes"]["max_count_diff"], tol.max_splat_count_diff)
    cfg = report.get("config")
    if tol.same_config and cfg is not None and not changes_empty(cfg):
        v.append(Violation("same_config", detail={"keys": sorted({**cfg["changed"], **cfg["only_a"], **cfg["only_b"]})}))
    st = report.get("streams")
    if tol.identical_streams and st:
        bad = [t for t, d in st.items() if d["first_difference"] is not None]
        if bad:
            v.append(Violation("identical_streams", detail={"topics": bad}))
    return v


def first_divergence(report: dict, tol: Tolerances) -> Divergence | None:
    """The earliest sensor time at which a checked aspect differs, and the topic it shows on."""
    events: list[tuple[int, str]] = []
    fo = report["poses"]["first_over_tolerance"]
    if fo is not None:
        events.append((fo["stamp_ns"], POSE_TOPIC))
    if tol.same_keyframes and report.get("keyframes", {}).get("first_difference_ns") is not None:
        events.append((report["keyframes"]["first_difference_ns"], "keyframes"))
    if tol.same_loops and report.get("loops", {}).get("first_difference_ns") is not None:
        events.append((report["loops"]["first_difference_ns"], "loops"))
    sizes = report.get("map", {}).get("sizes")
    if tol.max_splat_count_diff is not None and sizes and sizes["first_difference_ns"] is not None:
        events.append((sizes["first_difference_ns"], "map"))
    if tol.identical_streams:
        for topic, d in report.get("streams", {}).items():
            if d["first_difference"] is not None:
                events.append((d["first_difference"]["stamp_ns"], topic))
    if not events:
        return None
    stamp, topic = min(events)
    return Divergence(int(stamp), topic)


def compare_profiles(a: RunRecord, b: RunRecord) -> dict | None:
    """Which reproducibility-profile keys (slam/repro.py) differ, and whether identity is still expected."""
    from gslog.run_format import RUN_METADATA
    from slam.repro import compare

    if a.kind != "run" or b.kind != "run":
        return None
    ma, mb = (r.metadata.get(RUN_METADATA, {}) for r in (a, b))
    if "profile" not in ma and "profile" not in mb:
        return None
    if "profile" not in ma or "profile" not in mb:  # a run made before runs recorded their profile
        return {"differ": {}, "unrecorded": "A" if "profile" not in ma else "B", "identity_expected": False}
    differ, expected = compare(ma, mb)
    return {"differ": {k: [ma.get(k), mb.get(k)] for k in differ}, "identity_expected": expected}



def diff_files(path_a, path_b, tolerances: Tolerances | None = None, settings: Settings = Settings(),
               ground_truth=None, session=None, evaluate: bool = False, every: int = 5,
               reference_mesh=None) -> DiffResult:
    """Load both inputs (message digests only when both are MCAP files) and compare them; two runs
    also get their gslog eval metrics compared (:func:`add_eval`).

    Ground truth: ``ground_truth`` if given, else an input's own, else the runs' session (``session``
    or the one they recorded, :func:`run_sessions`)."""
    both_mcap = is_mcap(Path(path_a)) and is_mcap(Path(path_b))
    a = load_record(path_a, with_streams=both_mcap)
    b = load_record(path_b, with_streams=both_mcap)
    gt = None if ground_truth is None else load_record(ground_truth)
    if session is not None or (gt is None and a.ground_truth is None and b.ground_truth is None):
        found = run_sessions([a, b], session)
        if gt is None and found is not None and a.ground_truth is None and b.ground_truth is None:
            gt = load_session(found, False)
    result = compare(a, b, tolerances, settings, gt)
    tol = tolerances or Tolerances()
    if a.kind == b.kind == "run" or evaluate or any(getattr(tol, t) is not None for t in EVAL_TOLERANCES):
        add_eval(result, tol, render=evaluate or reference_mesh is not None or any(
            getattr(tol, t) is not None for t, m in EVAL_TOLERANCES.items() if m.renders),
            every=every, reference_mesh=reference_mesh)
    return result



def add_eval(result: DiffResult, tol: Tolerances, *, render: bool, every: int = 5, reference_mesh=None) -> None:
    """Both runs' gslog eval metrics (with ``render``: the renders' too, which needs their sessions),
    B minus A, into ``result.eval``, and the eval tolerances checked."""
    from gslog.evaluation import evaluate_run, headline

    for rec in (result.a, result.b):
        if rec.kind != "run":
            raise InputError(rec.path, "gslog eval metrics compare two run files")
    ea, eb = (evaluate_run(rec.path, every=every, reference_mesh=reference_mesh, render=render)
              for rec in (result.a, result.b))
    ha, hb = headline(ea), headline(eb)
    result.eval = {name: {"a": ha[name], "b": hb[name], "delta": hb[name] - ha[name]} for name in ha}
    for name, (metric, sign, renders) in EVAL_TOLERANCES.items():
        bound = getattr(tol, name)
        if bound is None:
            continue
        worse = sign * (hb[metric] - ha[metric])
        if not math.isfinite(worse):
            part = "rendering" if renders else "resources"
            why = "; ".join(sorted({str(e[part]["unavailable"]) for e in (ea, eb) if "unavailable" in e[part]}))
            raise InputError(result.b.path, f"tolerance {name} needs {metric} of both runs, which cannot be computed"
                             + (f" ({why})" if why else ""))
        if worse > bound:
            result.violations.append(Violation(name, worse, bound))


