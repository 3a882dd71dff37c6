"""The static HTML report of a suite (``results/report.html``): the results table, ATE per session
and config, and each session's trajectories seen from above, as inline SVG (matplotlib), one file
that opens in any browser with nothing beside it.

"From above" is the plane of the two principal directions of the ground-truth path (a camera's
world frame has no agreed "up" across datasets: TUM is z-up, Replica and OpenCV-style frames y-down).
"""
from __future__ import annotations

import html
import io
from pathlib import Path

import numpy as np

VERDICT_COLOURS = {"within": "#d4f4dd", "improved": "#d4e8f4", "new": "#eeeeee", "regressed": "#f8d0d0",
                   "failed": "#f8d0d0"}


def _svg(fig) -> str:
    buf = io.StringIO()
    fig.savefig(buf, format="svg", bbox_inches="tight")
    text = buf.getvalue()
    return text[text.index("<svg"):]


def _ate_figure(rows: list[dict], sessions: list[str], configs: list[str]) -> str:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(4.0, 1.2 * len(sessions) * max(1, len(configs)) / 2), 3.2))
    width = 0.8 / max(1, len(configs))
    by = {(r["session"], r["config"]): r for r in rows}
    for i, c in enumerate(configs):
        values = [by[(s, c)].get("ate_rmse_m") for s in sessions]
        x = np.arange(len(sessions)) + (i - (len(configs) - 1) / 2) * width
        ax.bar(x, [np.nan if v is None else v for v in values], width, label=c)
    ax.set_xticks(np.arange(len(sessions)), sessions, rotation=30 if len(sessions) > 6 else 0)
    ax.set_ylabel("ATE RMSE (m)")
    ax.legend(fontsize="small")
    ax.set_title("ATE per session and config")
    svg = _svg(fig)
    plt.close(fig)
    return svg


def _top_view(gt: np.ndarray) -> np.ndarray:
    """(3, 2): the two principal directions of the ground-truth positions."""
    centred = gt - gt.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    return vt[:2].T


def _trajectory_figure(session: str, gt, estimates: dict[str, np.ndarray]) -> str:
    import matplotlib.pyplot as plt

    from gslog import metrics

    fig, ax = plt.subplots(figsize=(3.6, 3.6))
    basis = _top_view(gt.poses[:, :3, 3]) if gt is not None and len(gt) > 2 else np.eye(3)[:, :2]
    if gt is not None:
        p = gt.poses[:, :3, 3] @ basis
        ax.plot(p[:, 0], p[:, 1], "k--", lw=1, label="ground truth")
    for name, est in estimates.items():
        poses = est.poses
        if gt is not None:
            try:  # in the ground truth's frame, as the ATE measures it
                poses = metrics.ate(est, gt, "se3").alignment.apply(poses)
            except ValueError:  # cannot be aligned (e.g. a static camera): as recorded
                pass
        p = poses[:, :3, 3] @ basis
        ax.plot(p[:, 0], p[:, 1], lw=1.2, label=name)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(session, fontsize="medium")
    ax.legend(fontsize="x-small")
    svg = _svg(fig)
    plt.close(fig)
    return svg


def write_report(rows: list[dict], out: Path, title: str, table_cells, notes) -> str:
    """The report's HTML text (the caller writes it atomically); ``table_cells``/``notes`` from gslog.suite."""
    import matplotlib

    matplotlib.use("Agg")
    from gslog.run_reader import open_run

    sessions = list(dict.fromkeys(r["session"] for r in rows))
    configs = list(dict.fromkeys(r["config"] for r in rows))
    parts = [f"<h1>{html.escape(title)}</h1>"]
    head, body = table_cells
    parts.append("<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr>")
    for r, cells in zip(rows, body):
        colour = VERDICT_COLOURS.get(r["verdict"], "#ffffff")
        parts.append(f'<tr style="background:{colour}">' + "".join(f"<td>{html.escape(c)}</td>" for c in cells)
                     + "</tr>")
        if notes(r):
            parts.append(f'<tr><td></td><td colspan="{len(head) - 1}" class="note">{html.escape(notes(r))}</td></tr>')
    parts.append("</table>")
    parts.append(f'<div class="fig">{_ate_figure(rows, sessions, configs)}</div>')
    parts.append("<h2>Trajectories seen from above</h2><div class=\"grid\">")
    for s in sessions:
        gt, estimates = None, {}
        for r in rows:
            if r["session"] != s or r.get("error") or not r.get("run"):
                continue
            with open_run(out / r["run"]) as run:
                estimates[r["config"]] = run.trajectory()
                gt = gt if gt is not None else run.ground_truth()
        if estimates:
            parts.append(f'<div class="fig">{_trajectory_figure(s, gt, estimates)}</div>')
    parts.append("</div>")
    style = ("body{font-family:sans-serif;margin:1.5em}table{border-collapse:collapse}"
             "td,th{border:1px solid #bbb;padding:2px 8px;text-align:left}.note{font-size:small;color:#444}"
             ".grid{display:flex;flex-wrap:wrap;gap:1em}.fig svg{max-width:100%;height:auto}")
    return (f"<!DOCTYPE html><html><head><meta charset=\"utf-8\"><title>{html.escape(title)}</title>"
            f"<style>{style}</style></head><body>{''.join(parts)}</body></html>\n")
