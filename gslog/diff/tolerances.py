"""`gslog diff` tolerances: each is one field of :class:`Tolerances` (its name, type, unit and help), from
which the command-line flags (``--max-ate``), the YAML keys (``max_ate``) and the eval metrics derive.

Adding a metric with a tolerance: one field here (an eval metric names its gslog eval headline in
``eval_metric``; a trajectory or map check is also a line in comparison.check).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import NamedTuple

from gslog.errors import InputError, read_yaml_file


class EvalMetric(NamedTuple):
    """A gslog eval headline metric a tolerance bounds: +1 if a rise is worse, -1 a fall; needs renders."""

    metric: str
    sign: int
    renders: bool


def _limit(help: str, eval_metric: EvalMetric | None = None, kind: type = float):
    return field(default=None, metadata={"help": help, "kind": kind, "eval": eval_metric})


def _require(help: str):
    return field(default=None, metadata={"help": help, "kind": bool, "eval": None})


@dataclass(frozen=True)
class Tolerances:
    """Limits B may depart from A by; None = not checked. Units: metres, degrees."""

    max_trans: float | None = _limit("per-frame translation of B from A (m)")
    max_rot: float | None = _limit("per-frame rotation of B from A (deg)")
    max_ate: float | None = _limit("ATE RMSE of B w.r.t. A (m)")
    max_ate_gt: float | None = _limit("ATE RMSE of B w.r.t. ground truth (m)")
    max_ate_gt_increase: float | None = _limit("ATE RMSE w.r.t. ground truth, B minus A (m)")
    max_rpe_trans: float | None = _limit("RPE RMSE of B w.r.t. A, translation (m)")
    max_rpe_rot: float | None = _limit("RPE RMSE of B w.r.t. A, rotation (deg)")
    max_map_chamfer: float | None = _limit("chamfer distance of the final splat centres (m)")
    max_splat_count_diff: int | None = _limit("splat count difference at a common map sync", kind=int)
    same_keyframes: bool | None = _require("same keyframes")
    same_loops: bool | None = _require("same loops")
    same_config: bool | None = _require("same config")
    identical_streams: bool | None = _require("identical streams")  # every topic equal message for message
    # gslog eval metrics: B worse than A by at most
    max_psnr_drop: float | None = _limit("keyframe PSNR, A minus B (dB; renders: gslog eval)",
                                         EvalMetric("psnr_keyframes_db", -1, True))
    max_ssim_drop: float | None = _limit("keyframe SSIM, A minus B (renders)", EvalMetric("ssim_keyframes", -1, True))
    max_depth_l1_increase: float | None = _limit("keyframe depth L1, B minus A (cm; renders)",
                                                 EvalMetric("depth_l1_keyframes_cm", 1, True))
    max_map_mb_increase: float | None = _limit("map PLY size, B minus A (MB)", EvalMetric("ply_mb", 1, False))
    max_fps_drop: float | None = _limit("frames/s of the run, A minus B", EvalMetric("fps", -1, False))
    max_peak_memory_increase: float | None = _limit("peak resident memory, gslog + back-end, B minus A (MB)",
                                                    EvalMetric("peak_rss_mb_total", 1, False))
    max_f1_drop: float | None = _limit("mesh F1 at 1 cm, A minus B (needs --reference-mesh)",
                                       EvalMetric("mesh_f1", -1, True))

    @classmethod
    def names(cls) -> list[str]:
        return [f.name for f in fields(cls)]

    @classmethod
    def flags(cls) -> list[tuple[str, type, str]]:
        """(``--flag-name``, value type (bool: a switch), help) of every tolerance, in field order."""
        return [("--" + f.name.replace("_", "-"), f.metadata["kind"], f.metadata["help"]) for f in fields(cls)]

    def given(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if v is not None}

    @classmethod
    def from_yaml(cls, path) -> Tolerances:
        path = Path(path)
        data = read_yaml_file(path, "tolerance file")
        if data is None:
            return cls()
        if not isinstance(data, dict):
            raise InputError(path, "expected a mapping of tolerance names to values")
        return cls.from_mapping(data, path)

    @classmethod
    def from_mapping(cls, data: dict, where) -> Tolerances:
        kinds = {f.name: f.metadata["kind"] for f in fields(cls)}
        out = {}
        for key, value in data.items():
            name = str(key).replace("-", "_")
            if name not in kinds:
                raise InputError(where, f"unknown tolerance {key!r} (known: {', '.join(kinds)})")
            if value is None:
                continue
            if kinds[name] is bool:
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

    def merged(self, override: Tolerances) -> Tolerances:
        return Tolerances(**{**self.given(), **override.given()})


# With no tolerance given, diff asks "does B reproduce A?": poses equal up to float64 round-off
# (a TUM round trip rotates by ~1e-14 deg) and every recorded decision, config key and message equal.
IDENTICAL = Tolerances(max_trans=1e-9, max_rot=1e-9, same_keyframes=True, same_loops=True,
                       same_config=True, identical_streams=True)

EVAL_TOLERANCES: dict[str, EvalMetric] = {f.name: f.metadata["eval"] for f in fields(Tolerances)
                                          if f.metadata["eval"] is not None}
