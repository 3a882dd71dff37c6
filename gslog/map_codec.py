"""Lossless coding of map deltas against the map before them (run format versions 2 to 6).

Mapping nudges many splats it sees at every keyframe, so a delta's ``updated`` rows are much of
the map, each a little different from its previous value. They are recorded as residuals against
their *prediction*: the row's value before the delta; after a loop correction, which moves every
splat rigidly with its anchor keyframe t_c, that value moved by the keyframe's correction
ΔT = T_after · T_before⁻¹ (and back onto the grids), with the code that moved the published map
(``slam.publish.follow``). The delta message carries the ΔT per keyframe, so it is decoded from the
map before it alone. Decoding puts the residual back onto the same prediction: the map is rebuilt
bit-exactly, whatever the prediction computed.

Version 4 (:func:`encode_update`). The back-end re-publishes a parameter of a row only when it moved
past a deadband (``slam.publish``), so in most rows most parameters equal their prediction. Per
field, a row mask (packed bits) says which rows differ from the prediction, and only those rows carry
anything: a float on a grid (``MapDelta.grid_bits``) the whole number of grid quanta k from the
prediction, an integer the difference, a bool nothing (it flipped). Steps are zigzag-coded and packed
two to a byte (a move of a few quanta is four bits, and a byte of two such steps is a symbol zstd's
Huffman coder codes near its entropy, where a byte per step costs at least one bit even for a zero),
15 standing for a larger step kept whole in ``escapes``. A float's steps are written along its
*trend*, the sign of its last move in the run (negated when that was down): Adam's momentum keeps
most values moving the way they last moved, so the steps come out mostly positive, which the
Huffman coder codes in fewer bits (the reader keeps the same trend, :class:`MapCoder`). A float's
``_fix`` field holds the bits of the new value XOR those of prediction + k quanta (without grids: XOR
those of the prediction), all zero, so empty, for a map on its grids: the coding stays exact for any
value.

Version 3 (:func:`encode_update_v3`, still read) recorded every updated row of every field: k as
zigzag int64 byte planes, ``_fix`` likewise. Version 2 (no grids) recorded each field as the bits of
the new values XOR those of their prediction, split into byte planes (all first bytes, then all
second bytes, ...), so the high bytes that did not change became long runs of zeros.

Version 5 (:func:`encode_added`) codes a delta's added splats too, when the map is on grids: each
float as its whole grid quanta q, as zigzag int64 byte planes; centres and d_c as q minus the previous
row's (a keyframe's splats are added in pixel order, so neighbours lie close), the other floats as q
itself (neighbours' rotations and colours differ about as much as they vary: measured, q alone
compresses best), integers as the difference from the previous row, ``_fix`` fields as above. On the
sample at 320×240 the added rows took 223 KB as plain arrays and 152 KB so (zstd level 19). Before
version 5, and without grids, they are plain typed arrays (a ROS 2 tool reads those without gslog).
Ids of updated (and added) rows are written as steps (the first id, then the differences), which are
small: since version 3 as uint64 byte planes, so the seven high planes are zero runs.

Version 6 (:func:`encode_update_v6`). Version 5's ids and per-field row masks were a third of a run,
and close to their entropy taken alone: whether a row is re-sent is a coin with p ≈ 2/3 for most
active rows. But it is far from random given the row's history: a row whose centre moved at the last
sync likely moves again, a row untouched for a while or inactive likely not. The coder keeps, per
row, the fields its last update changed and how many deltas ago that was (:class:`MapCoder`), and
writes the bits grouped by them: a stable sort of the rows by a key of that history (and, for a
field's bit, of the row's bits of the fields before it), then packed. The reader knows the same
history, sorts the same way and puts the bits back. Grouped, zstd's byte coder sees long runs of
near-certain bits and bytes of bits with one probability, so it codes them near their entropy given
the history; no entropy coder of gslog's own is needed. "Updated" is a bit per map row, so no ids are
written. A changed row's three centre (colour) steps or four rotation steps are one byte, the
digits of their zigzag values each capped at 5 (3), the capped ones' excess four bits each: the
byte's Huffman code then learns how a row's steps go together, which four-bit pairs of steps from
different rows could not. Added rows write a splat's second extent as its quanta minus the first's
(99 % of the splats are round), and a delta's removed, activated and deactivated ids are id steps.
On the loop-closure test's tour: 3.262 MB in version 5 → 2.976 MB, the same events.
"""
from __future__ import annotations

import json
from typing import Callable

import numpy as np

from slam.events import MapDelta, PoseGraphResult, SplatArrays, apply_map_delta
from slam.publish import correction_of, follow

RESIDUAL_FIELDS = ("means", "quats", "scales", "colors", "opacities", "active", "t_c", "d_c", "t_l")
GRIDS = ("means", "quats", "scales", "colors", "opacities", "d_c")  # float fields coded in quanta, in the order of MapDelta.grid_bits
RELATIVE = ("scales",)  # grids of significant bits (the others: multiples of 2^-bits)
_UINT = {1: np.uint8, 4: np.uint32, 8: np.uint64}
TrendOf = Callable[[np.ndarray], dict[str, np.ndarray]]  # ids -> per float field, the sign of each value's last move


def _bits(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    return a.view(_UINT[a.dtype.itemsize])


def residual(value: np.ndarray, predicted: np.ndarray) -> np.ndarray:
    """uint8 byte planes of bits(value) XOR bits(predicted); empty when they are equal."""
    x = _bits(value) ^ _bits(predicted)
    if not x.any():
        return np.zeros(0, np.uint8)
    size = value.dtype.itemsize
    return np.ascontiguousarray(x.reshape(-1).view(np.uint8).reshape(-1, size).T).reshape(-1)


def apply_residual(planes: np.ndarray, predicted: np.ndarray) -> np.ndarray:
    """The value whose :func:`residual` against ``predicted`` is ``planes``."""
    if len(planes) == 0:
        return predicted.copy()
    size = predicted.dtype.itemsize
    if len(planes) != predicted.size * size:
        raise ValueError(f"residual of {len(planes)} bytes for {predicted.size} values of {size} bytes")
    x = np.ascontiguousarray(np.asarray(planes, np.uint8).reshape(size, -1).T).view(_UINT[size]).reshape(predicted.shape)
    return (_bits(predicted) ^ x).view(predicted.dtype)


def predict(rows: SplatArrays, correction: dict[int, np.ndarray] | None,
            grids: dict[str, int] | None = None) -> SplatArrays:
    """The rows' predicted new values: as they were, moved with their anchor keyframe's ΔT when
    ``correction`` has it, back on the grids when there are (``slam.publish.follow``, the code that
    moves the published map)."""
    if not grids:
        return follow(rows, correction)
    return follow(rows, correction, grids["means"], grids["quats"])


def _zigzag(k: np.ndarray) -> np.ndarray:
    """int64 0, -1, 1, -2, ... as uint64 0, 1, 2, 3, ..."""
    k = k.astype(np.int64)
    return ((k << 1) ^ (k >> 63)).view(np.uint64)


def _unzigzag(z: np.ndarray) -> np.ndarray:
    return ((z >> np.uint64(1)) ^ (np.uint64(0) - (z & np.uint64(1)))).view(np.int64)


def _zigzag_planes(k: np.ndarray) -> np.ndarray:
    """uint8 byte planes of zigzag-coded int64 ``k`` (0, -1, 1, -2, ... -> 0, 1, 2, 3, ...); empty when all zero."""
    if not k.any():
        return np.zeros(0, np.uint8)
    return np.ascontiguousarray(_zigzag(k.reshape(-1)).view(np.uint8).reshape(-1, 8).T).reshape(-1)


def _zigzag_values(planes: np.ndarray, shape: tuple) -> np.ndarray:
    n = int(np.prod(shape))
    if len(planes) == 0:
        return np.zeros(shape, np.int64)
    if len(planes) != n * 8:
        raise ValueError(f"quantum steps of {len(planes)} bytes for {n} values")
    return _unzigzag(np.ascontiguousarray(np.asarray(planes, np.uint8).reshape(8, -1).T).view(np.uint64).reshape(shape))


def quantum_steps(value: np.ndarray, predicted: np.ndarray, bits: int, relative: bool) -> np.ndarray:
    """k (int64) with :func:`from_steps` (predicted, k) closest to ``value`` on the grid of ``bits``."""
    if relative:  # significant bits: steps of the lowest kept mantissa bit (monotonic across exponents)
        v, p = (a.view(np.uint32).astype(np.int64) for a in (value, predicted))
        return (v - p) >> (23 - bits)
    d = (value.astype(np.float64) - predicted) * 2.0 ** bits
    return np.rint(np.clip(np.where(np.isfinite(d), d, 0.0), -2.0 ** 62, 2.0 ** 62)).astype(np.int64)


def from_steps(predicted: np.ndarray, k: np.ndarray, bits: int, relative: bool) -> np.ndarray:
    """predicted + k quanta (float32; exact when both lie on the grid)."""
    if relative:
        b = predicted.view(np.uint32).astype(np.int64) + (k << (23 - bits))
        return (b & 0xFFFFFFFF).astype(np.uint32).view(np.float32)
    with np.errstate(over="ignore", invalid="ignore"):
        return (predicted.astype(np.float64) + k * 2.0 ** -bits).astype(np.float32)


def _positions(state: SplatArrays, ids: np.ndarray, sequence: int) -> np.ndarray:
    """The rows of ``state`` that hold the sorted ``ids``."""
    pos = np.searchsorted(state.ids, ids)
    if np.any(pos >= len(state)) or not np.array_equal(state.ids[np.minimum(pos, max(len(state) - 1, 0))], ids):
        raise ValueError(f"map delta {sequence} updates ids that are not in the map")
    return pos


def _rows(state: SplatArrays, ids: np.ndarray, sequence: int) -> SplatArrays:
    return state.take(_positions(state, ids, sequence))


def _planes(x: np.ndarray) -> np.ndarray:
    """uint8 byte planes of uint64 values (every value's first byte, then every second byte, ...)."""
    return np.ascontiguousarray(x.astype(np.uint64).view(np.uint8).reshape(-1, 8).T).reshape(-1)


def id_steps(ids: np.ndarray) -> np.ndarray:
    """Sorted ids as steps (the first id, then the differences, mostly 1) in byte planes."""
    return _planes(np.diff(ids, prepend=np.int64(0)).astype(np.uint64))


def ids_of(steps: np.ndarray) -> np.ndarray:
    steps = np.asarray(steps)
    if steps.dtype == np.uint8:  # versions 3 and 4: uint64 byte planes (version 2: plain int64)
        if len(steps) % 8:
            raise ValueError(f"id steps of {len(steps)} bytes")
        steps = np.ascontiguousarray(steps.reshape(8, -1).T).view(np.uint64).reshape(-1).view(np.int64)
    return np.cumsum(steps.astype(np.int64))


# --- version 4 --------------------------------------------------------------------------------
FLAGS = ("active",)  # bool fields: a changed row's value is its prediction's negation, nothing else is written
ESCAPE = 15  # a four-bit step of 15: the step is the next of ``escapes``


def _step_grid(name: str, grids: dict[str, int] | None) -> tuple[int, bool] | None:
    """(bits, relative) of the quanta field ``name`` is coded in (None: no grid). A relative grid of b
    significant bits has steps of the mantissa's (b-1)th fraction bit, the leading bit being one of
    the b (``slam.publish.to_significant_bits``); format 3 coded them in half steps."""
    if not grids or name not in GRIDS:
        return None
    return (grids[name] - 1, True) if name in RELATIVE else (grids[name], False)


def _differs(value: np.ndarray, predicted: np.ndarray) -> np.ndarray:
    """Per row: some value's bits differ from the prediction's (so -0.0 differs from 0.0)."""
    d = _bits(value) != _bits(predicted)
    return d.reshape(len(d), int(np.prod(d.shape[1:]))).any(axis=1)


def _pack(z: np.ndarray, escapes: list[np.ndarray]) -> np.ndarray:
    """uint64 values ``z`` two to a byte (the first in the high four bits), the ones of :data:`ESCAPE`
    or more as ESCAPE with their value appended to ``escapes``; empty when all zero."""
    z = z.reshape(-1)
    if not z.any():
        return np.zeros(0, np.uint8)
    escapes.append(z[z >= ESCAPE])
    four = np.minimum(z, ESCAPE).astype(np.uint8)
    if len(four) % 2:
        four = np.append(four, np.uint8(0))
    return (four[0::2] << 4) | four[1::2]


def _unpack(packed: np.ndarray, n: int, escapes: np.ndarray, used: int) -> tuple[np.ndarray, int]:
    """(``n`` uint64 values, escapes used so far) of :func:`_pack` bytes."""
    if len(packed) == 0:
        return np.zeros(n, np.uint64), used
    packed = np.asarray(packed, np.uint8)
    if len(packed) != (n + 1) // 2:
        raise ValueError(f"steps of {len(packed)} bytes for {n} values")
    four = np.stack([packed >> 4, packed & 15], axis=1).reshape(-1)[:n]
    z = four.astype(np.uint64)
    big = np.flatnonzero(four == ESCAPE)
    if used + len(big) > len(escapes):
        raise ValueError(f"{used + len(big)} escaped steps, {len(escapes)} in the message")
    z[big] = escapes[used:used + len(big)]
    return z, used + len(big)


def _nibbles(k: np.ndarray, escapes: list[np.ndarray]) -> np.ndarray:
    """Zigzag-coded int64 steps ``k`` (row-major), :func:`_pack`-ed."""
    return _pack(_zigzag(k.reshape(-1)), escapes)


def _steps(packed: np.ndarray, n: int, escapes: np.ndarray, used: int) -> tuple[np.ndarray, int]:
    """(int64 steps, escapes used so far) of :func:`_nibbles` bytes holding ``n`` steps."""
    z, used = _unpack(packed, n, escapes, used)
    return _unzigzag(z), used


def encode_update(state: SplatArrays, updated: SplatArrays, correction: dict[int, np.ndarray] | None,
                  sequence: int, grids: dict[str, int] | None = None, trend_of: TrendOf | None = None) -> dict:
    """Version 4 gslog_msgs/SplatUpdate of ``updated`` (rows of ``state``) against their prediction
    (module docstring): per field the rows that differ from it, and only their steps and fix-ups;
    ``trend_of``: the trend of rows by id (:meth:`MapCoder.trend_of`; None: none)."""
    predicted = predict(_rows(state, updated.ids, sequence), correction, grids)
    trend = trend_of(updated.ids) if trend_of else None
    msg, masks, escapes = {"id_steps": id_steps(updated.ids)}, [], []
    for name in RESIDUAL_FIELDS:
        value, pred = getattr(updated, name), getattr(predicted, name)
        rows = _differs(value, pred)
        masks.append(np.packbits(rows))
        value, pred = value[rows], pred[rows]
        if name in FLAGS:
            continue
        if value.dtype.kind == "i":  # keyframe ids: the difference (int64 arithmetic wraps: mod 2^64)
            msg[name] = _nibbles(value - pred, escapes)
            continue
        steps, msg[name + "_fix"] = _float_steps(name, value, pred, rows, grids, trend)
        msg[name] = _nibbles(steps, escapes)
    changed = np.concatenate(masks)
    msg["changed"] = changed if changed.any() else np.zeros(0, np.uint8)
    msg["escapes"] = _planes(np.concatenate(escapes)) if escapes else np.zeros(0, np.uint8)
    return msg


def _float_steps(name: str, value: np.ndarray, pred: np.ndarray, rows: np.ndarray, grids: dict[str, int] | None,
                 trend: dict[str, np.ndarray] | None) -> tuple[np.ndarray, np.ndarray]:
    """(steps along the trend, fix-up XOR planes) of the changed ``rows``' float ``value`` from ``pred``."""
    grid = _step_grid(name, grids)
    k = quantum_steps(value, pred, *grid) if grid else np.zeros(pred.shape, np.int64)
    return _along(k, trend, name, rows), residual(value, from_steps(pred, k, *grid) if grid else pred)


def _along(k: np.ndarray, trend: dict[str, np.ndarray] | None, name: str, rows: np.ndarray) -> np.ndarray:
    """Steps ``k`` of the ``rows`` of a field negated where the value's trend is down (its own inverse)."""
    if trend is None or name not in trend:
        return k
    return np.where(trend[name][rows].reshape(k.shape) < 0, -k, k)


def _escapes(msg) -> np.ndarray:
    """The message's escaped zigzag steps (uint64)."""
    escaped = np.asarray(msg.escapes, np.uint8)
    if len(escaped) % 8:
        raise ValueError(f"escaped steps of {len(escaped)} bytes")
    return np.ascontiguousarray(escaped.reshape(8, -1).T).view(np.uint64).reshape(-1)


def _new_values(name: str, pred: np.ndarray, rows: np.ndarray, k: np.ndarray | None, msg,
                grids: dict[str, int] | None) -> np.ndarray:
    """A field's values after a delta: the prediction, but in ``rows`` negated (a flag), plus the
    differences ``k`` (an integer), or ``k`` quanta on and the fix-ups (a float)."""
    out = pred.copy()
    if name in FLAGS:
        out[rows] = ~pred[rows]
    elif pred.dtype.kind == "i":
        out[rows] = pred[rows] + k
    else:
        grid = _step_grid(name, grids)
        out[rows] = apply_residual(getattr(msg, name + "_fix"), from_steps(pred[rows], k, *grid) if grid else pred[rows])
    return out


def _decode_update_v4(predicted: SplatArrays, msg, grids: dict[str, int] | None,
                      trend: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Each field's values: the prediction, but in the rows ``changed`` marks, plus their steps and fix-ups."""
    n = len(predicted)
    size = (n + 7) // 8
    changed = np.asarray(msg.changed, np.uint8)
    if len(changed) not in (0, size * len(RESIDUAL_FIELDS)):
        raise ValueError(f"row masks of {len(changed)} bytes for {n} rows")
    escapes, values, used = _escapes(msg), {}, 0
    for i, name in enumerate(RESIDUAL_FIELDS):
        pred = getattr(predicted, name)
        rows = np.unpackbits(changed[i * size:(i + 1) * size], count=n).astype(bool) if len(changed) else np.zeros(n, bool)
        k = None
        if name not in FLAGS:
            shape = pred[rows].shape
            k, used = _steps(getattr(msg, name), int(np.prod(shape)), escapes, used)
            k = _along(k.reshape(shape), trend, name, rows)
        values[name] = _new_values(name, pred, rows, k, msg, grids)
    if used != len(escapes):
        raise ValueError(f"{len(escapes)} escaped steps, {used} of them used")
    return values


# --- versions 2 and 3 ---------------------------------------------------------------------------
def encode_update_v3(state: SplatArrays, updated: SplatArrays, correction: dict[int, np.ndarray] | None,
                     sequence: int, grids: dict[str, int] | None = None, trend_of: TrendOf | None = None) -> dict:
    """Version 3 gslog_msgs/SplatUpdate (every row of every field; without grids: version 2's
    coding, plus empty ``_fix`` fields; no trend), for writing files of that version to compare with
    (tests, benchmarks/run_size.py)."""
    predicted = predict(_rows(state, updated.ids, sequence), correction, grids)
    msg = {"id_steps": id_steps(updated.ids)}
    for name in RESIDUAL_FIELDS:
        value, pred = getattr(updated, name), getattr(predicted, name)
        if grids and name in GRIDS:
            bits, rel = grids[name], name in RELATIVE
            k = quantum_steps(value, pred, bits, rel)
            msg[name], msg[name + "_fix"] = _zigzag_planes(k), residual(value, from_steps(pred, k, bits, rel))
        else:
            msg[name] = residual(value, pred)
            if name in GRIDS:
                msg[name + "_fix"] = np.zeros(0, np.uint8)
    return msg


def _decode_update_v3(predicted: SplatArrays, msg, grids: dict[str, int] | None) -> dict[str, np.ndarray]:
    """Each field's values from every row's residual (versions 2 and 3)."""
    values = {}
    for name in RESIDUAL_FIELDS:
        pred = getattr(predicted, name)
        if grids and name in GRIDS:
            bits, rel = grids[name], name in RELATIVE
            approx = from_steps(pred, _zigzag_values(getattr(msg, name), pred.shape), bits, rel)
            values[name] = apply_residual(getattr(msg, name + "_fix"), approx)
        else:
            values[name] = apply_residual(getattr(msg, name), pred)
    return values


def decode_update(state: SplatArrays, msg, correction: dict[int, np.ndarray] | None, sequence: int,
                  grids: dict[str, int] | None = None, trend_of: TrendOf | None = None) -> SplatArrays:
    """The updated rows of a decoded gslog_msgs/SplatUpdate (of any version: a version 4 one has
    ``changed``), given the map before the delta (and for version 4 the trend its encoder had)."""
    ids = ids_of(msg.id_steps)
    predicted = predict(_rows(state, ids, sequence), correction, grids)
    if hasattr(msg, "changed"):
        values = _decode_update_v4(predicted, msg, grids, trend_of(ids) if trend_of else None)
    else:
        values = _decode_update_v3(predicted, msg, grids)
    return SplatArrays(ids=ids, **values)


# --- version 5: added rows --------------------------------------------------------------------
ROW_DELTA = ("means", "d_c")  # floats coded as their quanta minus the previous row's (the others: quanta)
ROW_INTS = ("t_c", "t_l")


def _along_rows(k: np.ndarray) -> np.ndarray:
    return np.diff(k, axis=0, prepend=np.zeros((1,) + k.shape[1:], np.int64))


def _paired(q: np.ndarray) -> np.ndarray:
    return np.stack([q[:, 0], q[:, 1] - q[:, 0]], axis=1)


def _unpaired(k: np.ndarray) -> np.ndarray:
    return np.stack([k[:, 0], k[:, 1] + k[:, 0]], axis=1)


def encode_added(added: SplatArrays, grids: dict[str, int], version: str = "6") -> dict:
    """gslog_msgs/SplatRows of ``added`` as format ``version`` (5 or 6: :data:`PAIRED`) codes them
    (module docstring); all fields empty for no rows."""
    if len(added) == 0:
        return {name: np.zeros(0, np.uint8) for name in ("id_steps", *GRIDS, *(g + "_fix" for g in GRIDS), *ROW_INTS)} \
            | {"active": np.zeros(0, bool)}
    msg = {"id_steps": id_steps(added.ids), "active": added.active}
    for name in GRIDS:
        value = getattr(added, name)
        zero = np.zeros_like(value)
        grid = _step_grid(name, grids)
        q = quantum_steps(value, zero, *grid)
        k = _along_rows(q) if name in ROW_DELTA else _paired(q) if name in PAIRED and version == "6" else q
        msg[name] = _zigzag_planes(k)
        msg[name + "_fix"] = residual(value, from_steps(zero, q, *grid))
    for name in ROW_INTS:
        msg[name] = _zigzag_planes(_along_rows(getattr(added, name)))
    return msg


def decode_added(msg, grids: dict[str, int], version: str = "6") -> SplatArrays:
    """The added splats of a decoded gslog_msgs/SplatRows of format ``version`` (5 or 6)."""
    if not grids:
        raise ValueError("added rows in grid quanta without the delta's grid_bits")
    ids = ids_of(msg.id_steps)
    n = len(ids)
    values = {"ids": ids, "active": np.asarray(msg.active, bool)}
    for name in GRIDS:
        shape = (n,) + getattr(SplatArrays.empty(), name).shape[1:]
        k = _zigzag_values(getattr(msg, name), shape)
        q = np.cumsum(k, axis=0) if name in ROW_DELTA else _unpaired(k) if name in PAIRED and version == "6" else k
        zero = np.zeros(shape, np.float32)
        values[name] = apply_residual(getattr(msg, name + "_fix"), from_steps(zero, q, *_step_grid(name, grids)))
    for name in ROW_INTS:
        values[name] = np.cumsum(_zigzag_values(getattr(msg, name), (n,)))
    return SplatArrays(**values)


# --- version 6: the rows' bits grouped by what the coder knows of them, a row's steps in one byte --
AGES = 8  # a row's age: deltas since its last update or its addition, capped at AGES - 1
NEVER = -1  # a row's last fields when it was not updated since it was added
JOINT = {"means": 6, "quats": 4, "colors": 6}  # base b: a changed row's steps of the field in one byte
PAIRED = ("scales",)  # added rows: the second extent's quanta minus the first's (most splats are isotropic)


def _update_keys(last: np.ndarray, age: np.ndarray, active: np.ndarray) -> np.ndarray:
    """Per map row, the group its "updated" bit is written in: the fields its last update changed
    (or none since added), whether it is active, its age."""
    return ((last.astype(np.int64) + 1) * 2 + active) * AGES + age


def _field_keys(j: int, last: np.ndarray, age: np.ndarray, chain: np.ndarray) -> np.ndarray:
    """Per updated row, the group its bit of field ``j`` is written in: that bit in the row's last
    update (2: none since added), the row's bits of the fields before ``j``, its age."""
    before = np.where(last == NEVER, 2, (last >> j) & 1)
    return ((before << j) + chain) * AGES + age


def _grouped(bits: np.ndarray, keys: np.ndarray) -> np.ndarray:
    return bits[np.argsort(keys, kind="stable")]


def _ungrouped(grouped: np.ndarray, keys: np.ndarray) -> np.ndarray:
    out = np.empty(len(keys), bool)
    out[np.argsort(keys, kind="stable")] = grouped
    return out


def _joint(k: np.ndarray, base: int, escapes: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(a byte per row: its steps' zigzag values z, each capped at base - 1, as the digits of a number
    in ``base``, first step lowest; the capped ones' z - (base - 1), row-major, :func:`_pack`-ed)."""
    z = _zigzag(k)
    if not z.any():
        return np.zeros(0, np.uint8), np.zeros(0, np.uint8)
    top = np.uint64(base - 1)
    digits = np.minimum(z, top)
    joint = (digits * np.uint64(base) ** np.arange(z.shape[1], dtype=np.uint64)).sum(axis=1).astype(np.uint8)
    return joint, _pack(z[z >= top] - top, escapes)


def _unjoint(joint: np.ndarray, more: np.ndarray, shape: tuple, base: int, escapes: np.ndarray,
             used: int) -> tuple[np.ndarray, int]:
    """(int64 steps of ``shape``, escapes used so far) of :func:`_joint`'s two fields."""
    if len(joint) == 0:
        return np.zeros(shape, np.int64), used
    if len(joint) != shape[0]:
        raise ValueError(f"joint steps of {len(joint)} bytes for {shape[0]} rows")
    top = np.uint64(base - 1)
    z = (np.asarray(joint, np.uint64)[:, None] // np.uint64(base) ** np.arange(shape[1], dtype=np.uint64)) % np.uint64(base)
    capped = z == top
    extra, used = _unpack(more, int(capped.sum()), escapes, used)
    z[capped] += extra
    return _unzigzag(z), used


def encode_update_v6(state: SplatArrays, updated: SplatArrays, correction: dict[int, np.ndarray] | None,
                     sequence: int, grids: dict[str, int] | None, trend_of: TrendOf | None,
                     last: np.ndarray, age: np.ndarray) -> tuple[dict, np.ndarray]:
    """Version 6 gslog_msgs/SplatUpdate of ``updated`` (rows of ``state``; ``last`` and ``age`` per
    row of ``state``: :class:`MapCoder`), and each updated row's fields (bit i: RESIDUAL_FIELDS[i]
    differs from its prediction)."""
    pos = _positions(state, updated.ids, sequence)
    predicted = predict(state.take(pos), correction, grids)
    trend = trend_of(updated.ids) if trend_of else None
    upd = np.zeros(len(state), bool)
    upd[pos] = True
    groups, chain, escapes, msg = [_grouped(upd, _update_keys(last, age, state.active))], np.zeros(len(pos), np.int64), [], {}
    for j, name in enumerate(RESIDUAL_FIELDS):
        value, pred = getattr(updated, name), getattr(predicted, name)
        rows = _differs(value, pred)
        groups.append(_grouped(rows, _field_keys(j, last[pos], age[pos], chain)))
        chain |= rows.astype(np.int64) << j
        if name in FLAGS:
            continue
        value, pred = value[rows], pred[rows]
        if value.dtype.kind == "i":
            msg[name] = _nibbles(value - pred, escapes)
            continue
        steps, msg[name + "_fix"] = _float_steps(name, value, pred, rows, grids, trend)
        if name in JOINT:
            msg[name], msg[name + "_more"] = _joint(steps, JOINT[name], escapes)
        else:
            msg[name] = _nibbles(steps, escapes)
    msg["rows"] = np.packbits(np.concatenate(groups)) if len(pos) else np.zeros(0, np.uint8)
    msg["escapes"] = _planes(np.concatenate(escapes)) if escapes else np.zeros(0, np.uint8)
    return msg, chain


def decode_update_v6(state: SplatArrays, msg, correction: dict[int, np.ndarray] | None, sequence: int,
                     grids: dict[str, int] | None, trend_of: TrendOf | None,
                     last: np.ndarray, age: np.ndarray) -> tuple[SplatArrays, np.ndarray]:
    """The updated rows of a version 6 gslog_msgs/SplatUpdate and their fields (:func:`encode_update_v6`)."""
    packed = np.asarray(msg.rows, np.uint8)
    if not len(packed):
        return SplatArrays.empty(), np.zeros(0, np.int64)
    bits = np.unpackbits(packed).astype(bool)
    m = len(state)
    upd = _ungrouped(bits[:m], _update_keys(last, age, state.active)) if len(bits) >= m else None
    n = int(upd.sum()) if upd is not None else 0
    if upd is None or len(packed) != (m + len(RESIDUAL_FIELDS) * n + 7) // 8:
        raise ValueError(f"map delta {sequence} does not fit the map before it ({len(packed)} bytes of row bits "
                         f"for {m} rows)")
    pos = np.flatnonzero(upd)
    ids = state.ids[pos]
    predicted = predict(state.take(pos), correction, grids)
    trend = trend_of(ids) if trend_of else None
    escapes, values, used, chain = _escapes(msg), {}, 0, np.zeros(n, np.int64)
    for j, name in enumerate(RESIDUAL_FIELDS):
        rows = _ungrouped(bits[m + j * n:m + (j + 1) * n], _field_keys(j, last[pos], age[pos], chain))
        chain |= rows.astype(np.int64) << j
        pred = getattr(predicted, name)
        k = None
        if name not in FLAGS:
            shape = pred[rows].shape
            if name in JOINT:
                k, used = _unjoint(getattr(msg, name), getattr(msg, name + "_more"), shape, JOINT[name], escapes, used)
            else:
                k, used = _steps(getattr(msg, name), int(np.prod(shape)), escapes, used)
            k = _along(k.reshape(shape), trend, name, rows)
        values[name] = _new_values(name, pred, rows, k, msg, grids)
    if used != len(escapes):
        raise ValueError(f"{len(escapes)} escaped steps, {used} of them used")
    return SplatArrays(ids=ids, **values), chain


def grid_fields(grids: dict[str, int] | None) -> dict:
    """MapDelta.grid_bits of the grids the map is published on (empty: full precision)."""
    return {"grid_bits": np.array([grids[g] for g in GRIDS] if grids else [], np.uint8)}


def grids_from(msg) -> dict[str, int] | None:
    bits = np.asarray(getattr(msg, "grid_bits", []), np.int64)  # version 2 messages have none
    return dict(zip(GRIDS, bits.tolist())) if len(bits) else None


def grids_of_config(config: dict[str, str] | None) -> dict[str, int] | None:
    """The publication grids of a run's ``gslog.config`` record (dotted keys, JSON values), or None
    when the map is published at full precision (or the record does not say)."""
    if not config or json.loads(config.get("publish.enabled", "false")) is not True:
        return None
    return {g: int(json.loads(config[f"publish.{g}_bits"])) for g in GRIDS}


def correction_fields(correction: dict[int, np.ndarray] | None) -> dict:
    keys = sorted(correction or {})
    return {"correction_keyframes": np.array(keys, np.int32),
            "correction": np.array([correction[k] for k in keys], np.float64).reshape(-1)}


def correction_from(msg) -> dict[int, np.ndarray] | None:
    keys = np.asarray(msg.correction_keyframes, np.int64)
    if not len(keys):
        return None
    return dict(zip(keys.tolist(), np.asarray(msg.correction, np.float64).reshape(-1, 4, 4)))


def _by_id(ids: np.ndarray, values: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """The rows of ``values`` (one per sorted id of ``ids``) of ids ``wanted``; zeros for ids not there."""
    pos = np.minimum(np.searchsorted(ids, wanted), max(len(ids) - 1, 0))
    known = ids[pos] == wanted if len(ids) else np.zeros(len(wanted), bool)
    out = np.zeros((len(wanted), *values.shape[1:]), values.dtype)
    out[known] = values[pos[known]]
    return out


class MapCoder:
    """The map as the run's deltas leave it, for coding the next delta against it (recorder and
    reader keep one each, fed the same deltas in sequence order)."""

    def __init__(self, grids: dict[str, int] | None = None, version: str = "6") -> None:
        self.state = SplatArrays.empty()
        self.grids = grids  # the recorder's: the grids the back-end publishes on (None: full precision)
        self.version = version  # of the deltas written; "3" to "5": to write files to compare with
        self.code_added = version in ("5", "6") and bool(grids)  # added rows as SplatRows (else plain)
        self.correction: dict[int, np.ndarray] | None = None  # of the last applied pose graph, for the next delta
        # per id of row_ids (the map's ids as the last delta left them): the sign of each value's last
        # move (0: none yet), per float field, int8 like its values; the fields the row's last update
        # changed (NEVER: none since added; version 6 deltas keep it); the number of deltas before the
        # one that last updated or added it
        self.row_ids = np.zeros(0, np.int64)
        self.trend = {g: np.zeros(getattr(self.state, g).shape, np.int8) for g in GRIDS}
        self.last, self.changed_at = np.zeros(0, np.int64), np.zeros(0, np.int64)
        self.deltas = 0

    def pose_graph(self, result: PoseGraphResult) -> None:
        if result.applied:
            self.correction = correction_of(result)

    def trend_of(self, ids: np.ndarray) -> dict[str, np.ndarray]:
        """The trend of rows ``ids``."""
        return {g: _by_id(self.row_ids, t, ids) for g, t in self.trend.items()}

    def _history(self) -> tuple[np.ndarray, np.ndarray]:
        """(last fields, age) per row of the map."""
        last = _by_id(self.row_ids, self.last + 1, self.state.ids) - 1
        return last, np.minimum(self.deltas - 1 - _by_id(self.row_ids, self.changed_at, self.state.ids), AGES - 1)

    def _advance(self, delta: MapDelta, fields: np.ndarray | None = None) -> None:
        """On to the map after ``delta``; the trend of its updated values that moved is the sign of
        new minus old value (after a loop correction, that of the correction's move); ``fields``: of
        its updated rows (:func:`encode_update_v6`), when known."""
        state = apply_map_delta(self.state, delta)
        trend = self.trend_of(state.ids)  # removed rows leave, added rows have none yet
        rows = np.searchsorted(state.ids, delta.updated.ids)
        old = _rows(self.state, delta.updated.ids, delta.sequence)
        for g in GRIDS:
            new, was = getattr(delta.updated, g), getattr(old, g)
            sign = (new > was).astype(np.int8) - (new < was).astype(np.int8)  # NaN: no move
            trend[g][rows] = np.where(sign != 0, sign, trend[g][rows])
        last = _by_id(self.row_ids, self.last + 1, state.ids) - 1  # added rows: NEVER
        at = _by_id(self.row_ids, self.changed_at + 1, state.ids) - 1
        at[at < 0] = self.deltas
        if fields is not None:
            last[rows], at[rows] = fields, self.deltas
        self.state, self.row_ids, self.trend = state, state.ids, trend
        self.last, self.changed_at, self.deltas = last, at, self.deltas + 1

    def encode(self, delta: MapDelta) -> tuple[dict, dict]:
        """(SplatUpdate message, correction and grid fields) of ``delta``; then moves on to the map after it."""
        correction, self.correction = self.correction, None
        fields = None
        if self.version == "6":
            update, fields = encode_update_v6(self.state, delta.updated, correction, delta.sequence, self.grids,
                                              self.trend_of, *self._history())
        else:
            code = encode_update_v3 if self.version == "3" else encode_update
            update = code(self.state, delta.updated, correction, delta.sequence, self.grids, self.trend_of)
        self._advance(delta, fields)
        return update, {**correction_fields(correction), **grid_fields(self.grids)}

    def decode(self, delta: MapDelta, update_msg, correction: dict[int, np.ndarray] | None,
               grids: dict[str, int] | None = None) -> MapDelta:
        """``delta`` (everything but its updated rows decoded) with its updated rows; moves on."""
        fields = None
        if hasattr(update_msg, "rows"):
            delta.updated, fields = decode_update_v6(self.state, update_msg, correction, delta.sequence, grids,
                                                     self.trend_of, *self._history())
        else:
            delta.updated = decode_update(self.state, update_msg, correction, delta.sequence, grids, self.trend_of)
        self._advance(delta, fields)
        return delta
