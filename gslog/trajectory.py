"""A stamped camera trajectory and its TUM text form (``timestamp tx ty tz qx qy qz qw``, as evo reads it).

Stamps are int64 nanoseconds, like every other gslog time, so nothing is lost between MCAP and TUM
files. Metrics that must match evo convert them with :func:`seconds` to float64 seconds, which is
bit-for-bit the value evo gets by parsing the same decimal text (both are the correctly rounded
quotient). Poses are camera-to-world ``T_wc`` (4x4), the project-wide convention.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np

from gslog.errors import InputError

NS_PER_S = 1_000_000_000


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Poses ``T_wc`` (M,4,4) float64 at stamps (M,) int64 nanoseconds, in recorded order."""

    stamps_ns: np.ndarray
    poses: np.ndarray

    def __post_init__(self) -> None:
        stamps = np.asarray(self.stamps_ns)
        poses = np.asarray(self.poses, dtype=np.float64)
        if stamps.ndim != 1 or not np.issubdtype(stamps.dtype, np.integer):
            raise ValueError(f"stamps_ns must be a 1-D integer array, got {stamps.dtype} {stamps.shape}")
        if poses.shape != (stamps.shape[0], 4, 4):
            raise ValueError(f"poses must have shape ({stamps.shape[0]}, 4, 4), got {poses.shape}")
        object.__setattr__(self, "stamps_ns", stamps.astype(np.int64))
        object.__setattr__(self, "poses", poses)

    def __len__(self) -> int:
        return int(self.stamps_ns.shape[0])

    @property
    def positions(self) -> np.ndarray:
        """(M,3) camera centres in the world frame."""
        return self.poses[:, :3, 3]

    @property
    def rotations(self) -> np.ndarray:
        """(M,3,3) camera-to-world rotations."""
        return self.poses[:, :3, :3]

    def seconds(self) -> np.ndarray:
        """Stamps as float64 seconds, correctly rounded (what evo parses from the TUM text)."""
        return seconds(self.stamps_ns)

    def take(self, indices) -> "Trajectory":
        """The poses at ``indices`` (any integer index array), in that order."""
        idx = np.asarray(indices, dtype=np.int64)
        return Trajectory(self.stamps_ns[idx], self.poses[idx])

    @classmethod
    def from_tum_rows(cls, stamps_ns, rows: np.ndarray) -> "Trajectory":
        """From (M,7) rows ``tx ty tz qx qy qz qw`` (quaternions are normalised)."""
        rows = np.asarray(rows, dtype=np.float64).reshape(-1, 7)
        poses = np.tile(np.eye(4), (rows.shape[0], 1, 1))
        poses[:, :3, :3] = quat_xyzw_to_matrix(rows[:, 3:7])
        poses[:, :3, 3] = rows[:, :3]
        return cls(np.asarray(stamps_ns, dtype=np.int64), poses)

    def to_tum_rows(self) -> np.ndarray:
        """(M,7) rows ``tx ty tz qx qy qz qw`` with ``qw >= 0``."""
        return np.concatenate([self.positions, matrix_to_quat_xyzw(self.rotations)], axis=1)


def seconds(stamps_ns) -> np.ndarray:
    """int nanoseconds → float64 seconds, each the correctly rounded quotient (Python int division)."""
    return np.array([int(n) / NS_PER_S for n in np.asarray(stamps_ns).tolist()], dtype=np.float64)


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """(N,4) quaternions ``x y z w`` (any norm > 0) → (N,3,3) rotation matrices."""
    q = np.asarray(q, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm == 0) or not np.all(np.isfinite(norm)):
        raise ValueError("quaternion with zero or non-finite norm")
    x, y, z, w = np.moveaxis(q / norm, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quat_xyzw(r: np.ndarray) -> np.ndarray:
    """(N,3,3) rotation matrices → (N,4) unit quaternions ``x y z w`` with ``w >= 0``.

    Shepperd's method: the largest of the four squared components is taken from the diagonal and
    the other three from the off-diagonal sums, so no branch divides by a small number.
    """
    r = np.asarray(r, dtype=np.float64).reshape(-1, 3, 3)
    tr = np.trace(r, axis1=1, axis2=2)
    d = np.stack([r[:, 0, 0], r[:, 1, 1], r[:, 2, 2], tr], axis=1)
    k = np.argmax(d, axis=1)
    q = np.empty((r.shape[0], 4))
    for case in range(4):
        m = r[k == case]
        if m.shape[0] == 0:
            continue
        if case == 3:
            s = 2.0 * np.sqrt(1.0 + m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2])
            part = [(m[:, 2, 1] - m[:, 1, 2]) / s, (m[:, 0, 2] - m[:, 2, 0]) / s,
                    (m[:, 1, 0] - m[:, 0, 1]) / s, 0.25 * s]
        else:
            i, j, n = case, (case + 1) % 3, (case + 2) % 3
            s = 2.0 * np.sqrt(1.0 + m[:, i, i] - m[:, j, j] - m[:, n, n])
            part = [None] * 4
            part[i] = 0.25 * s
            part[j] = (m[:, j, i] + m[:, i, j]) / s
            part[n] = (m[:, n, i] + m[:, i, n]) / s
            part[3] = (m[:, n, j] - m[:, j, n]) / s
        q[k == case] = np.stack(part, axis=1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q


_FIELD_SPLIT = re.compile(r"[\s,]+")


def seconds_to_ns(text: str) -> int:
    """Decimal seconds text → integer nanoseconds, exactly (rounded half-even below 1 ns); ValueError
    when it is not a finite number. The one conversion of a written time (TUM files, --time)."""
    try:
        value = Decimal(text)
    except InvalidOperation:
        raise ValueError(f"not a time in seconds: {text!r}") from None
    if not value.is_finite():
        raise ValueError(f"not a time in seconds: {text!r}")
    return int((value * NS_PER_S).to_integral_value())


def read_tum(path) -> Trajectory:
    """Read a TUM trajectory file; ``#`` lines and blank lines are skipped, fields split on spaces or commas."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"cannot read as a TUM trajectory text file ({e.__class__.__name__})") from None
    stamps: list[int] = []
    rows: list[list[float]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = [f for f in _FIELD_SPLIT.split(line) if f]
        if len(fields) != 8:
            raise InputError(path, f"line {lineno}: expected 8 values 'timestamp tx ty tz qx qy qz qw', got {len(fields)}")
        try:
            stamps.append(seconds_to_ns(fields[0]))
            row = [float(f) for f in fields[1:]]
        except ValueError:
            raise InputError(path, f"line {lineno}: not a number in {line!r}") from None
        if not all(np.isfinite(row)):
            raise InputError(path, f"line {lineno}: non-finite value in {line!r}")
        if row[3] == row[4] == row[5] == row[6] == 0.0:
            raise InputError(path, f"line {lineno}: zero quaternion")
        rows.append(row)
    if not rows:
        raise InputError(path, "no poses (expected lines 'timestamp tx ty tz qx qy qz qw')")
    return Trajectory.from_tum_rows(np.array(stamps, dtype=np.int64), np.array(rows))


def format_stamp(ns: int) -> str:
    """Nanoseconds → exact decimal seconds, at least 6 decimals (TUM's usual), trailing zeros dropped."""
    sign = "-" if ns < 0 else ""
    whole, frac = divmod(abs(int(ns)), NS_PER_S)
    digits = f"{frac:09d}".rstrip("0")
    return f"{sign}{whole}.{digits.ljust(6, '0')}"


def write_tum(path, trajectory: Trajectory) -> None:
    """Write ``timestamp tx ty tz qx qy qz qw`` lines: exact stamps, and each pose value in the
    shortest positional decimal that reads back to the same float64 (translations round-trip exactly)."""
    rows = trajectory.to_tum_rows()
    lines = [
        format_stamp(ns) + " " + " ".join(np.format_float_positional(v, unique=True, trim="-") for v in row)
        for ns, row in zip(trajectory.stamps_ns.tolist(), rows)
    ]
    Path(path).write_text("# timestamp tx ty tz qx qy qz qw\n" + "\n".join(lines) + "\n", encoding="utf-8")
