"""`gslog diff A B`: how B differs from A, and whether that is within tolerance.

Every input becomes a :class:`RunRecord` first (:func:`load_record`): a TUM trajectory file is its
poses; a session MCAP is its ground truth; a run MCAP (read with gslog.run_reader) adds its
ground truth, keyframe decisions, loop candidates and edges, map sizes, final map, config and
per-topic message digests. :func:`compare` then works on records only, so every comparison applies
to whichever inputs carry the data:

- poses: per-frame translation/rotation of B from A, raw (runs of one session share a world frame);
- ATE and RPE of B w.r.t. A, and of each w.r.t. ground truth (A's, else B's, else ``--ground-truth``);
- keyframe sets, loop verdicts and edges, map sizes, final-map chamfer distance;
- config and metadata keys that changed; per-topic message streams, first differing message;
- the first frame (sensor time) at which B departs from A beyond tolerance, and on which topic.

:func:`compare` returns a :class:`DiffResult` that holds both records and the alignments, which is
what a Rerun overlay of the two runs draws from.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from gslog.jsonout import dumps
from gslog import metrics
from gslog.errors import InputError, read_yaml_file
from gslog.run_format import RESOURCES_METADATA
from gslog.trajectory import Trajectory, format_stamp, read_tum
from slam.config import dotted
from slam.events import KeyframeDecision, LoopCandidate, LoopEdge, SplatArrays

MCAP_MAGIC = b"\x89MCAP0\r\n"
POSE_TOPIC = "pose"  # divergence label for the trajectory itself


@dataclass
class MapSizes:
    """Splat counts after each map sync."""

    stamps_ns: np.ndarray
    total: np.ndarray
    active: np.ndarray


@dataclass
class RunRecord:
    """What gslog diff compares, whatever file it came from. Fields a source lacks stay None."""

    path: str
    kind: str  # "tum", "session" or "run"
    trajectory: Trajectory  # the poses this input stands for (a session: its ground truth)
    ground_truth: Trajectory | None = None
    keyframes: list[KeyframeDecision] | None = None
    loop_candidates: list[LoopCandidate] | None = None
    loop_edges: list[LoopEdge] | None = None
    map_sizes: MapSizes | None = None
    final_map: SplatArrays | None = None
    config: dict | None = None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    streams: dict[str, list[tuple[int, bytes]]] | None = None  # topic -> [(log_time_ns, sha256)]

    def summary(self) -> dict:
        return {"path": self.path, "kind": self.kind, "poses": len(self.trajectory),
                "ground_truth": self.ground_truth is not None}


# --- loading --------------------------------------------------------------------------------
def _is_mcap(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except OSError as e:
        raise InputError(path, f"cannot read ({e.strerror})") from None


def _stream_digests(reader, skip: set[str]) -> dict[str, list[tuple[int, bytes]]]:
    streams: dict[str, list[tuple[int, bytes]]] = {}
    for m in reader.raw_messages():
        if m.topic not in skip:
            streams.setdefault(m.topic, []).append((m.log_time_ns, hashlib.sha256(m.data).digest()))
    return streams


def _load_session(path: Path, with_streams: bool) -> RunRecord:
    from gslog.mcap_io import McapReader
    from gslog.session import SESSION_METADATA, SOURCE_METADATA, open_session

    with open_session(path) as s:
        if not s.has_ground_truth:
            raise InputError(path, "session has no ground truth poses to compare")
        gt = Trajectory(*s.ground_truth())
        meta = {SESSION_METADATA: dict(s.metadata), SOURCE_METADATA: dict(s.source_metadata)}
    streams = None
    if with_streams:
        with McapReader(path) as r:
            streams = _stream_digests(r, set())
    return RunRecord(str(path), "session", gt, ground_truth=gt, metadata=meta, streams=streams)


def _load_run(path: Path, with_streams: bool) -> RunRecord:
    """A run file through gslog.run_reader; the timing topic (wall-clock) is left out of the streams."""
    from gslog import run_format as R
    from gslog.run_reader import open_run

    with open_run(path) as run:
        trajectory = run.trajectory()
        if len(trajectory) == 0:
            raise InputError(path, "run has no tracked poses")
        stamps, total, active = run.map_sizes()
        return RunRecord(
            str(path), "run", trajectory, ground_truth=run.ground_truth(),
            keyframes=[e for _, e in run.events(R.KEYFRAME_TOPIC)],
            loop_candidates=[e for _, e in run.events(R.LOOP_CANDIDATE_TOPIC)],
            loop_edges=[e for _, e in run.events(R.LOOP_EDGE_TOPIC)],
            map_sizes=MapSizes(stamps, total, active), final_map=run.map_at(None), config=run.config,
            metadata=run.metadata, streams=_stream_digests(run, {R.TIMING_TOPIC}) if with_streams else None)


def load_record(path, with_streams: bool = False) -> RunRecord:
    """Any gslog diff input as a RunRecord; ``with_streams`` also digests every message (MCAP inputs)."""
    path = Path(path)
    if not _is_mcap(path):
        return RunRecord(str(path), "tum", read_tum(path))
    from gslog.file_kind import RUN, SESSION, mcap_kind

    kind = mcap_kind(path)
    if kind == RUN:
        return _load_run(path, with_streams)
    if kind == SESSION:
        return _load_session(path, with_streams)
    raise InputError(path, "MCAP file without gslog session metadata: gslog diff reads sessions, "
                           "run files and TUM trajectory files")


# --- tolerances -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Tolerances:
    """Limits B may depart from A by; None = not checked. Units: metres, degrees."""

    max_trans: float | None = None             # per-frame |t_B - t_A|
    max_rot: float | None = None               # per-frame angle(R_A⁻¹ R_B)
    max_ate: float | None = None               # ATE RMSE of B w.r.t. A
    max_ate_gt: float | None = None            # ATE RMSE of B w.r.t. ground truth
    max_ate_gt_increase: float | None = None   # ATE_gt(B) - ATE_gt(A)
    max_rpe_trans: float | None = None         # RPE RMSE of B w.r.t. A, translation
    max_rpe_rot: float | None = None           # RPE RMSE of B w.r.t. A, rotation
    max_map_chamfer: float | None = None       # chamfer distance of final splat centres
    max_splat_count_diff: int | None = None    # |n_B - n_A| over common map syncs
    same_keyframes: bool | None = None
    same_loops: bool | None = None
    same_config: bool | None = None
    identical_streams: bool | None = None      # every topic equal message for message
    # gslog eval metrics (EVAL_TOLERANCES): B worse than A by at most
    max_psnr_drop: float | None = None         # dB, PSNR at the keyframes
    max_ssim_drop: float | None = None         # SSIM at the keyframes
    max_depth_l1_increase: float | None = None  # cm, depth L1 at the keyframes
    max_map_mb_increase: float | None = None   # MB, the map's PLY
    max_fps_drop: float | None = None          # frames/s of the run
    max_peak_memory_increase: float | None = None  # MB, peak resident memory, gslog + back-end
    max_f1_drop: float | None = None           # mesh F1 at 1 cm (needs --reference-mesh)

    @classmethod
    def names(cls) -> list[str]:
        return [f.name for f in fields(cls)]

    def given(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if v is not None}

    @classmethod
    def from_yaml(cls, path) -> "Tolerances":
        path = Path(path)
        data = read_yaml_file(path, "tolerance file")
        if data is None:
            return cls()
        if not isinstance(data, dict):
            raise InputError(path, "expected a mapping of tolerance names to values")
        return cls.from_mapping(data, path)

    @classmethod
    def from_mapping(cls, data: dict, where) -> "Tolerances":
        kinds = {f.name: f.type for f in fields(cls)}
        out = {}
        for key, value in data.items():
            name = str(key).replace("-", "_")
            if name not in kinds:
                raise InputError(where, f"unknown tolerance {key!r} (known: {', '.join(kinds)})")
            if value is None:
                continue
            if "bool" in kinds[name]:
                if not isinstance(value, bool):
                    raise InputError(where, f"tolerance {key!r} must be true or false, got {value!r}")
            else:
                if isinstance(value, bool):
                    raise InputError(where, f"tolerance {key!r} must be a number, got {value!r}")
                try:
                    value = float(value)
                except (TypeError, ValueError):
                    raise InputError(where, f"tolerance {key!r} must be a number, got {value!r}") from None
                if math.isnan(value) or value < 0:
                    raise InputError(where, f"tolerance {key!r} must be >= 0, got {value!r}")
            out[name] = value
        return cls(**out)

    def merged(self, override: "Tolerances") -> "Tolerances":
        return Tolerances(**{**self.given(), **override.given()})


# With no tolerance given, diff asks "does B reproduce A?": poses equal up to float64 round-off
# (a TUM round trip rotates by ~1e-14 deg) and every recorded decision, config key and message equal.
IDENTICAL = Tolerances(max_trans=1e-9, max_rot=1e-9, same_keyframes=True, same_loops=True,
                       same_config=True, identical_streams=True)


# --- comparisons ----------------------------------------------------------------------------
def dict_changes(a: dict, b: dict) -> dict:
    """Dotted keys whose values differ: {"changed": {k: [a, b]}, "only_a": {...}, "only_b": {...}}."""
    fa, fb = dotted(a, keep_empty=True), dotted(b, keep_empty=True)
    return {
        "changed": {k: [fa[k], fb[k]] for k in sorted(fa.keys() & fb.keys()) if fa[k] != fb[k]},
        "only_a": {k: fa[k] for k in sorted(fa.keys() - fb.keys())},
        "only_b": {k: fb[k] for k in sorted(fb.keys() - fa.keys())},
    }


def _changes_empty(c: dict) -> bool:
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
@dataclass(frozen=True)
class Settings:
    align: str = "se3"
    assoc: str = "evo"
    max_diff: float | None = None
    rpe_delta: int = 1

    def to_dict(self) -> dict:
        return {"align": self.align, "assoc": self.assoc,
                "max_diff_s": metrics.ASSOC_MAX_DIFF[self.assoc] if self.max_diff is None else self.max_diff,
                "rpe_delta_frames": self.rpe_delta}


@dataclass
class DiffResult:
    """The report (JSON-ready ``report``), the verdict, and what an overlay view needs."""

    a: RunRecord
    b: RunRecord
    ground_truth: Trajectory | None
    report: dict
    violations: list[dict]
    ate_b_wrt_a: metrics.AteResult | None

    @property
    def within_tolerance(self) -> bool:
        return not self.violations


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
        report["different_sessions"] = {"a": _session_of(a), "b": _session_of(b)}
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

    violations = _check(report, tol, ate_ab, rpe_ab, ate_gt)
    not_finite = non_finite_quantities(report)
    if not_finite:  # a NaN passes every `value > bound` test: it is a failure of its own
        violations.insert(0, {"check": "finite", "not_finite": not_finite})
    report["divergence"] = _first_divergence(report, tol)
    report["tolerances"] = tol.given()
    report["violations"] = violations
    report["within_tolerance"] = not violations
    return DiffResult(a, b, gt, report, violations, ate_ab)


def _session_of(rec: RunRecord) -> str | None:
    """What identifies the session a run was made from: its content hash, else its file hash."""
    from gslog.run_format import RUN_METADATA

    meta = rec.metadata.get(RUN_METADATA, {}) if rec.kind == "run" else {}
    return meta.get("session_content_hash") or meta.get("session_hash") or None


def different_sessions(a: RunRecord, b: RunRecord) -> bool:
    """True for two runs that name different sessions (runs that name none are not told apart)."""
    sa, sb = _session_of(a), _session_of(b)
    return sa is not None and sb is not None and sa != sb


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


def _check(report: dict, tol: Tolerances, ate_ab, rpe_ab, ate_gt) -> list[dict]:
    v: list[dict] = []
    b_path = report["b"]["path"]

    def limit(name, value, bound, **detail):
        if bound is not None and value > bound:
            v.append({"check": name, "value": value, "limit": bound, **detail})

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
        v.append({"check": "same_keyframes", "only_a": len(kf["only_a"]), "only_b": len(kf["only_b"])})
    lp = report.get("loops")
    if tol.same_loops and lp and (lp["verdict_differences"] or lp["edges_added"] or lp["edges_removed"]
                                  or lp["edges_changed"]):
        v.append({"check": "same_loops", "verdicts": len(lp["verdict_differences"]),
                  "edges_added": len(lp["edges_added"]), "edges_removed": len(lp["edges_removed"]),
                  "edges_changed": len(lp["edges_changed"])})
    mp = report.get("map", {})
    if "final" in mp:
        limit("max_map_chamfer", mp["final"]["chamfer_m"], tol.max_map_chamfer)
    if "sizes" in mp:
        limit("max_splat_count_diff", mp["sizes"]["max_count_diff"], tol.max_splat_count_diff)
    cfg = report.get("config")
    if tol.same_config and cfg is not None and not _changes_empty(cfg):
        v.append({"check": "same_config", "keys": sorted({**cfg["changed"], **cfg["only_a"], **cfg["only_b"]})})
    st = report.get("streams")
    if tol.identical_streams and st:
        bad = [t for t, d in st.items() if d["first_difference"] is not None]
        if bad:
            v.append({"check": "identical_streams", "topics": bad})
    return v


def _first_divergence(report: dict, tol: Tolerances) -> dict | None:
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
    return {"stamp_ns": int(stamp), "time": format_stamp(stamp), "topic": topic}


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


def run_sessions(records: list[RunRecord], session=None) -> Path | None:
    """The session the run inputs were made from: ``session`` (``--session``), checked against every
    run's recorded content hash (InputError if one was made from another), else the first one found
    where a run recorded it (gslog.run_reader.find_session); None when there is none."""
    from gslog.run_format import RUN_METADATA
    from gslog.run_reader import find_session

    found = None
    for r in records:
        if r.kind == "run":
            path, _ = find_session(r.path, r.metadata.get(RUN_METADATA, {}), session)
            found = found or path
    return found


def diff_files(path_a, path_b, tolerances: Tolerances | None = None, settings: Settings = Settings(),
               ground_truth=None, session=None, evaluate: bool = False, every: int = 5,
               reference_mesh=None) -> DiffResult:
    """Load both inputs (message digests only when both are MCAP files) and compare them; two runs
    also get their gslog eval metrics compared (:func:`add_eval`).

    Ground truth: ``ground_truth`` if given, else an input's own, else the runs' session (``session``
    or the one they recorded, :func:`run_sessions`)."""
    both_mcap = _is_mcap(Path(path_a)) and _is_mcap(Path(path_b))
    a = load_record(path_a, with_streams=both_mcap)
    b = load_record(path_b, with_streams=both_mcap)
    gt = None if ground_truth is None else load_record(ground_truth)
    if session is not None or (gt is None and a.ground_truth is None and b.ground_truth is None):
        found = run_sessions([a, b], session)
        if gt is None and found is not None and a.ground_truth is None and b.ground_truth is None:
            gt = _load_session(found, False)
    result = compare(a, b, tolerances, settings, gt)
    tol = tolerances or Tolerances()
    if a.kind == b.kind == "run" or evaluate or any(getattr(tol, t) is not None for t in EVAL_TOLERANCES):
        add_eval(result, tol, render=evaluate or reference_mesh is not None or any(
            getattr(tol, t) is not None for t, (_, _, renders) in EVAL_TOLERANCES.items() if renders),
            every=every, reference_mesh=reference_mesh)
    return result


# --- gslog eval metrics ---------------------------------------------------------------------
EVAL_TOLERANCES = {  # tolerance: (gslog.evaluation.headline metric, +1 if a rise is worse / -1 a fall, needs renders)
    "max_psnr_drop": ("psnr_keyframes_db", -1, True),
    "max_ssim_drop": ("ssim_keyframes", -1, True),
    "max_depth_l1_increase": ("depth_l1_keyframes_cm", 1, True),
    "max_map_mb_increase": ("ply_mb", 1, False),
    "max_fps_drop": ("fps", -1, False),
    "max_peak_memory_increase": ("peak_rss_mb_total", 1, False),
    "max_f1_drop": ("mesh_f1", -1, True),
}


def add_eval(result: DiffResult, tol: Tolerances, *, render: bool, every: int = 5, reference_mesh=None) -> None:
    """Both runs' gslog eval metrics (with ``render``: the renders' too, which needs their sessions),
    B minus A, into ``report["eval"]``, and the eval tolerances checked."""
    from gslog.evaluation import evaluate_run, headline

    for rec in (result.a, result.b):
        if rec.kind != "run":
            raise InputError(rec.path, "gslog eval metrics compare two run files")
    ea, eb = (evaluate_run(rec.path, every=every, reference_mesh=reference_mesh, render=render)
              for rec in (result.a, result.b))
    ha, hb = headline(ea), headline(eb)
    r = result.report
    r["eval"] = {name: {"a": ha[name], "b": hb[name], "delta": hb[name] - ha[name]} for name in ha}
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
            result.violations.append({"check": name, "value": worse, "limit": bound})
    r["within_tolerance"] = not result.violations


def _eval_lines(r: dict) -> list[str]:
    ev = r.get("eval")
    if not ev:
        return []
    fmt = lambda v: "n/a" if v is None or not math.isfinite(v) else f"{v:.6g}"  # noqa: E731
    return ["", "gslog eval metrics (A -> B, delta)"] + [
        f"  {name:<24} {fmt(d['a'])} -> {fmt(d['b'])}  ({fmt(d['delta'])})" for name, d in ev.items()
        if math.isfinite(d["a"]) or math.isfinite(d["b"])]


# --- terminal report ------------------------------------------------------------------------
def _stat_line(label: str, st: dict | None, unit: str, scale: float = 1.0) -> str:
    if st is None:
        return f"  {label:<26} -"
    return (f"  {label:<26} rmse {st['rmse'] * scale:.6f}  mean {st['mean'] * scale:.6f}  "
            f"median {st['median'] * scale:.6f}  max {st['max'] * scale:.6f} {unit}  (n={st['count']})")


def _ate_line(label: str, d: dict) -> list[str]:
    if "unavailable" in d:
        return [f"  {label:<26} n/a: {d['unavailable']}"]
    lines = [_stat_line(label, d["translation_m"], "m")]
    if d["align"]["method"] == "sim3":
        lines.append(f"  {'':<26} scale {d['align']['scale']:.6f}")
    return lines


def format_report(result: DiffResult) -> str:
    r = result.report
    s = r["settings"]
    out = ["note: A and B are runs of different sessions; each is measured against its own ground truth", ""] \
        if "different_sessions" in r else []
    out += [f"A: {r['a']['path']} ({r['a']['kind']}, {r['a']['poses']} poses)",
           f"B: {r['b']['path']} ({r['b']['kind']}, {r['b']['poses']} poses)",
           f"association {s['assoc']} (max {s['max_diff_s']} s), alignment {s['align']}, RPE delta {s['rpe_delta_frames']} frame(s)",
           "", "poses (B vs A, raw)",
           f"  matched {r['poses']['pairs']}, unmatched A {r['poses']['unmatched_a']}, B {r['poses']['unmatched_b']}",
           _stat_line("translation difference", r["poses"]["translation_m"], "m"),
           _stat_line("rotation difference", r["poses"]["rotation_deg"], "deg")]
    out += ["", "trajectory error"] + _ate_line("ATE B w.r.t. A", r["ate_b_wrt_a"])
    rpe = r["rpe_b_wrt_a"]
    if "unavailable" in rpe:
        out.append(f"  {'RPE B w.r.t. A':<26} n/a: {rpe['unavailable']}")
    else:
        out += [_stat_line("RPE B w.r.t. A, trans", rpe["translation_m"], "m"),
                _stat_line("RPE B w.r.t. A, rot", rpe["rotation_deg"], "deg")]
    gt = r.get("ground_truth")
    if gt:
        out.append(f"  ground truth: {gt['from']}")
        for name in ("a", "b"):
            if f"ate_{name}" in gt:
                out += _ate_line(f"ATE {name.upper()} w.r.t. GT", gt[f"ate_{name}"])
    if "keyframes" in r:
        k = r["keyframes"]
        out += ["", f"keyframes: A {k['a']}, B {k['b']}; only in A {len(k['only_a'])}, only in B {len(k['only_b'])}"]
    if "loops" in r:
        lp = r["loops"]
        out += ["", f"loops: edges A {lp['edges_a']}, B {lp['edges_b']}; added {len(lp['edges_added'])}, "
                    f"removed {len(lp['edges_removed'])}, changed {len(lp['edges_changed'])}; "
                    f"verdicts differing {len(lp['verdict_differences'])}"]
    for part, d in r.get("map", {}).items():
        out.append("")
        if part == "sizes":
            out.append(f"map sizes: final A {d['final_a']}, B {d['final_b']}; max count difference {d['max_count_diff']}")
        else:
            out.append(f"final map: A {d['splats_a']} splats, B {d['splats_b']}; chamfer {d['chamfer_m']:.6f} m"
                       + (" (identical)" if d["identical"] else ""))
    for part in ("config", "metadata"):
        c = r.get(part)
        if c is None or _changes_empty(c):
            continue
        out += ["", f"{part} differences"]
        out += [f"  {k}: {va!r} -> {vb!r}" for k, (va, vb) in c["changed"].items()]
        out += [f"  {k}: only in A ({v!r})" for k, v in c["only_a"].items()]
        out += [f"  {k}: only in B ({v!r})" for k, v in c["only_b"].items()]
    st = r.get("streams")
    if st:
        differing = {t: d for t, d in st.items() if d["first_difference"] is not None}
        out += ["", f"message streams: {len(st)} topics, {len(differing)} differ"]
        out += [f"  {t}: A {d['a']}, B {d['b']} messages, first difference at #{d['first_difference']['index']}"
                for t, d in differing.items()]
    out += _eval_lines(r)
    pr = r.get("profile")
    if pr is not None and result.violations and "unrecorded" in pr:
        out += ["", f"run {pr['unrecorded']} records no reproducibility profile (made by an older gslog): "
                "bit-identical results are not to be expected"]
    elif pr is not None and result.violations:
        keys = ", ".join(pr["differ"]) or "nothing"
        out += ["", f"reproducibility profiles differ in: {keys} — "
                + ("the profiles alone give bit-identical results, so the difference is from the input, "
                   "the config or the code" if pr["identity_expected"]
                   else "bit-identical results are not to be expected")]
    dv = r["divergence"]
    out.append("")
    if dv:
        out.append(f"first divergence: t={dv['time']} s on {dv['topic']}")
    if result.violations:
        out.append("BEYOND TOLERANCE: " + "; ".join(violation_text(v) for v in result.violations))
    else:
        out.append("within tolerance (" + ", ".join(f"{k}={v}" for k, v in r["tolerances"].items()) + ")")
    return "\n".join(out)


def to_json(result: DiffResult) -> str:
    """The report as JSON (numpy scalars become plain numbers; inf/nan become null)."""
    return dumps(result.report)


def violation_text(v: dict) -> str:
    if v["check"] == "finite":
        return "not finite: " + ", ".join(v["not_finite"])
    if "value" in v:
        return f"{v['check']} {v['value']:.6g} > {v['limit']:.6g}"
    return v["check"] + " (" + ", ".join(f"{k}={val}" for k, val in v.items() if k != "check") + ")"
