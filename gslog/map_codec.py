"""Lossless coding of map deltas against the map before them (run format versions 2 and 3).

Mapping nudges many splats it sees at every keyframe, so a delta's ``updated`` rows are much of
the map, each a little different from its previous value. They are recorded as residuals against
their *prediction*. Without grids (version 2, or a map published at full precision) a residual is
the bits of each new value XOR the bits of its prediction, split into byte planes (all first bytes,
then all second bytes, ...), so the high bytes that did not change become long runs of zeros that
the MCAP chunk's zstd removes. A field no row changed is an empty array.

When the back-end publishes its map on grids (version 3, ``slam.publish``; the delta states them in
``grid_bits``), a float field is recorded as the whole number of grid quanta k by which each new
value differs from its prediction (zigzag int64 byte planes: a move of a few quanta is one small
byte), plus a ``_fix`` field: the bits of the new value XOR those of prediction + k quanta, all
zero (an empty array) when both are on the grid, so the coding stays exact for any value.

The prediction of a row is its value before the delta; after a loop correction, which moves every
splat rigidly with its anchor keyframe t_c, it is that value moved by the keyframe's correction
ΔT = T_after · T_before⁻¹ (and back onto the grids), with the code that moved the published map
(``slam.publish.follow``). The delta message carries the ΔT per keyframe, so it is decoded from the
map before it alone. Decoding puts the residual back onto the same prediction: the map is rebuilt
bit-exactly, whatever the prediction computed.

Added splats stay plain typed arrays (a ROS 2 tool reads them without gslog); ids of updated rows
are written as steps (the first id, then the differences), which are small: in version 3 as uint64
byte planes too, so the seven high planes are zero runs.
"""
from __future__ import annotations

import json

import numpy as np

from slam.events import MapDelta, PoseGraphResult, SplatArrays, apply_map_delta
from slam.publish import correction_of, follow

RESIDUAL_FIELDS = ("means", "quats", "scales", "colors", "opacities", "active", "t_c", "d_c", "t_l")
GRIDS = ("means", "quats", "scales", "colors", "opacities", "d_c")  # float fields coded in quanta, in the order of MapDelta.grid_bits
RELATIVE = ("scales",)  # grids of significant bits (the others: multiples of 2^-bits)
_UINT = {1: np.uint8, 4: np.uint32, 8: np.uint64}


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


def _zigzag_planes(k: np.ndarray) -> np.ndarray:
    """uint8 byte planes of zigzag-coded int64 ``k`` (0, -1, 1, -2, ... -> 0, 1, 2, 3, ...); empty when all zero."""
    if not k.any():
        return np.zeros(0, np.uint8)
    z = (k.reshape(-1) << 1) ^ (k.reshape(-1) >> 63)
    return np.ascontiguousarray(z.view(np.uint8).reshape(-1, 8).T).reshape(-1)


def _zigzag_values(planes: np.ndarray, shape: tuple) -> np.ndarray:
    n = int(np.prod(shape))
    if len(planes) == 0:
        return np.zeros(shape, np.int64)
    if len(planes) != n * 8:
        raise ValueError(f"quantum steps of {len(planes)} bytes for {n} values")
    z = np.ascontiguousarray(np.asarray(planes, np.uint8).reshape(8, -1).T).view(np.uint64).reshape(shape)
    return ((z >> np.uint64(1)) ^ (np.uint64(0) - (z & np.uint64(1)))).view(np.int64)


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


def _rows(state: SplatArrays, ids: np.ndarray, sequence: int) -> SplatArrays:
    pos = np.searchsorted(state.ids, ids)
    if np.any(pos >= len(state)) or not np.array_equal(state.ids[np.minimum(pos, max(len(state) - 1, 0))], ids):
        raise ValueError(f"map delta {sequence} updates ids that are not in the map")
    return state.take(pos)


def encode_update(state: SplatArrays, updated: SplatArrays, correction: dict[int, np.ndarray] | None,
                  sequence: int, grids: dict[str, int] | None = None) -> dict:
    """gslog_msgs/SplatUpdate of ``updated`` (rows of ``state``) against their prediction."""
    predicted = predict(_rows(state, updated.ids, sequence), correction, grids)
    steps = np.diff(updated.ids, prepend=np.int64(0)).astype(np.uint64)
    msg = {"id_steps": np.ascontiguousarray(steps.view(np.uint8).reshape(-1, 8).T).reshape(-1)}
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


def decode_update(state: SplatArrays, msg, correction: dict[int, np.ndarray] | None, sequence: int,
                  grids: dict[str, int] | None = None) -> SplatArrays:
    """The updated rows of a decoded gslog_msgs/SplatUpdate, given the map before the delta."""
    steps = np.asarray(msg.id_steps)
    if steps.dtype == np.uint8:  # version 3: uint64 byte planes (version 2: plain int64)
        steps = np.ascontiguousarray(steps.reshape(8, -1).T).view(np.uint64).reshape(-1).view(np.int64)
    ids = np.cumsum(steps.astype(np.int64))
    predicted = predict(_rows(state, ids, sequence), correction, grids)
    values = {}
    for name in RESIDUAL_FIELDS:
        pred = getattr(predicted, name)
        if grids and name in GRIDS:
            bits, rel = grids[name], name in RELATIVE
            approx = from_steps(pred, _zigzag_values(getattr(msg, name), pred.shape), bits, rel)
            values[name] = apply_residual(getattr(msg, name + "_fix"), approx)
        else:
            values[name] = apply_residual(getattr(msg, name), pred)
    return SplatArrays(ids=ids, **values)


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


class MapCoder:
    """The map as the run's deltas leave it, for coding the next delta against it (recorder and
    reader keep one each, fed the same deltas in sequence order)."""

    def __init__(self, grids: dict[str, int] | None = None) -> None:
        self.state = SplatArrays.empty()
        self.grids = grids  # the recorder's: the grids the back-end publishes on (None: full precision)
        self.correction: dict[int, np.ndarray] | None = None  # of the last applied pose graph, for the next delta

    def pose_graph(self, result: PoseGraphResult) -> None:
        if result.applied:
            self.correction = correction_of(result)

    def encode(self, delta: MapDelta) -> tuple[dict, dict]:
        """(SplatUpdate message, correction and grid fields) of ``delta``; then moves on to the map after it."""
        correction, self.correction = self.correction, None
        update = encode_update(self.state, delta.updated, correction, delta.sequence, self.grids)
        self.state = apply_map_delta(self.state, delta)
        return update, {**correction_fields(correction), **grid_fields(self.grids)}

    def decode(self, delta: MapDelta, update_msg, correction: dict[int, np.ndarray] | None,
               grids: dict[str, int] | None = None) -> MapDelta:
        """``delta`` (everything but its updated rows decoded) with its updated rows; moves on."""
        delta.updated = decode_update(self.state, update_msg, correction, delta.sequence, grids)
        self.state = apply_map_delta(self.state, delta)
        return delta
