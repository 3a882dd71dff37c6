"""What `gslog diff` returns: a typed result (verdict, violations, first divergence, both records) whose
``to_dict()`` is the ``--json`` report; the comparison sections inside it are plain JSON-ready dicts."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from gslog import metrics
from gslog.diff.load import RunRecord
from gslog.diff.tolerances import Tolerances
from gslog.trajectory import Trajectory, format_stamp


@dataclass(frozen=True)
class Settings:
    """How poses are paired and aligned."""

    align: str = "se3"
    assoc: str = "evo"
    max_diff: float | None = None
    rpe_delta: int = 1

    @property
    def max_diff_s(self) -> float:
        """The association window in effect (the method's default when none was given)."""
        return metrics.ASSOC_MAX_DIFF[self.assoc] if self.max_diff is None else self.max_diff

    def to_dict(self) -> dict:
        return {"align": self.align, "assoc": self.assoc, "max_diff_s": self.max_diff_s,
                "rpe_delta_frames": self.rpe_delta}


@dataclass(frozen=True)
class Violation:
    """One tolerance B is beyond: a ``value`` over its ``limit``, or a required sameness (``detail``)."""

    check: str
    value: float | None = None
    limit: float | None = None
    detail: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict:
        bound = {"value": self.value, "limit": self.limit} if self.value is not None else {}
        return {"check": self.check, **bound, **self.detail}

    def text(self) -> str:
        if self.check == "finite":
            return "not finite: " + ", ".join(self.detail["not_finite"])
        if self.value is not None:
            return f"{self.check} {self.value:.6g} > {self.limit:.6g}"
        return self.check + " (" + ", ".join(f"{k}={v}" for k, v in self.detail.items()) + ")"


@dataclass(frozen=True)
class Divergence:
    """The earliest sensor time at which a checked aspect differs, and the topic it shows on."""

    stamp_ns: int
    topic: str

    @property
    def time(self) -> str:
        return format_stamp(self.stamp_ns)

    def to_dict(self) -> dict:
        return {"stamp_ns": self.stamp_ns, "time": self.time, "topic": self.topic}


@dataclass
class DiffResult:
    """The verdict and everything it rests on; ``sections`` are the report's comparison sections in
    report order (a, b, settings, poses, ate_b_wrt_a, ...), ``eval`` gslog eval's metrics of both runs."""

    a: RunRecord
    b: RunRecord
    settings: Settings
    tolerances: Tolerances
    ground_truth: Trajectory | None
    ate_b_wrt_a: metrics.AteResult | None
    sections: dict[str, Any]
    violations: list[Violation]
    divergence: Divergence | None
    eval: dict[str, dict] | None = None

    @property
    def within_tolerance(self) -> bool:
        return not self.violations

    def to_dict(self) -> dict:
        """The JSON report (``gslog diff --json``)."""
        out = {**self.sections, "divergence": None if self.divergence is None else self.divergence.to_dict(),
               "tolerances": self.tolerances.given(), "violations": [v.to_dict() for v in self.violations],
               "within_tolerance": self.within_tolerance}
        if self.eval is not None:
            out["eval"] = self.eval
        return out
