"""The terminal report of a `gslog diff` result, and its JSON."""
from __future__ import annotations

import math

from gslog.diff.comparison import changes_empty
from gslog.diff.result import DiffResult
from gslog.jsonout import dumps


def _eval_lines(ev: dict | None) -> list[str]:
    if not ev:
        return []
    fmt = lambda v: "n/a" if v is None or not math.isfinite(v) else f"{v:.6g}"  # noqa: E731
    return ["", "gslog eval metrics (A -> B, delta)"] + [
        f"  {name:<24} {fmt(d['a'])} -> {fmt(d['b'])}  ({fmt(d['delta'])})" for name, d in ev.items()
        if math.isfinite(d["a"]) or math.isfinite(d["b"])]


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
    r = result.sections
    s = result.settings
    out = ["note: A and B are runs of different sessions; each is measured against its own ground truth", ""] \
        if "different_sessions" in r else []
    out += [f"A: {r['a']['path']} ({r['a']['kind']}, {r['a']['poses']} poses)",
           f"B: {r['b']['path']} ({r['b']['kind']}, {r['b']['poses']} poses)",
           f"association {s.assoc} (max {s.max_diff_s} s), alignment {s.align}, RPE delta {s.rpe_delta} frame(s)",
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
        if c is None or changes_empty(c):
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
    out += _eval_lines(result.eval)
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
    dv = result.divergence
    out.append("")
    if dv:
        out.append(f"first divergence: t={dv.time} s on {dv.topic}")
    if result.violations:
        out.append("BEYOND TOLERANCE: " + "; ".join(v.text() for v in result.violations))
    else:
        out.append("within tolerance (" + ", ".join(f"{k}={v}" for k, v in result.tolerances.given().items()) + ")")
    return "\n".join(out)


def to_json(result: DiffResult) -> str:
    """The report as JSON (numpy scalars become plain numbers; inf/nan become null)."""
    return dumps(result.to_dict())
