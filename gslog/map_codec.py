"""Lossless coding of map deltas against the map before them (run format version 2).

Mapping nudges nearly every splat it sees at every keyframe, so a delta's ``updated`` rows are
most of the map, each a little different from its previous value. They are recorded as residuals:
the bits of each new value XOR the bits of its *prediction*, split into byte planes (all first
bytes, then all second bytes, ...), so the high bytes that did not change become long runs of zeros
that the MCAP chunk's zstd removes. A field no row changed is an empty array.

The prediction of a row is its value before the delta; after a loop correction, which moves every
splat rigidly with its anchor keyframe t_c, it is that value moved by the keyframe's correction
ΔT = T_after · T_before⁻¹, computed with the back-end's own arithmetic (float32 torch,
``slam.geometry``). The delta message carries the ΔT per keyframe, so it is decoded from the map
before it alone. Decoding XORs the residual back onto the same prediction: the map is rebuilt
bit-exactly, whatever the prediction computed.

Added splats stay plain typed arrays (a ROS 2 tool reads them without gslog); ids of updated rows
are written as steps (the first id, then the differences), which are mostly 1.
"""
from __future__ import annotations

import numpy as np

from slam.events import MapDelta, PoseGraphResult, SplatArrays, apply_map_delta
from slam.publish import correction_of, move_rows

RESIDUAL_FIELDS = ("means", "quats", "scales", "colors", "opacities", "active", "t_c", "d_c", "t_l")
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


def predict(rows: SplatArrays, correction: dict[int, np.ndarray] | None) -> SplatArrays:
    """The rows' predicted new values: as they were, moved with their anchor keyframe's ΔT when
    ``correction`` has it (``slam.publish.move_rows``, the code that moves the published map)."""
    return move_rows(rows, correction)


def _rows(state: SplatArrays, ids: np.ndarray, sequence: int) -> SplatArrays:
    pos = np.searchsorted(state.ids, ids)
    if np.any(pos >= len(state)) or not np.array_equal(state.ids[np.minimum(pos, max(len(state) - 1, 0))], ids):
        raise ValueError(f"map delta {sequence} updates ids that are not in the map")
    return state.take(pos)


def encode_update(state: SplatArrays, updated: SplatArrays, correction: dict[int, np.ndarray] | None,
                  sequence: int) -> dict:
    """gslog_msgs/SplatUpdate of ``updated`` (rows of ``state``) against their prediction."""
    predicted = predict(_rows(state, updated.ids, sequence), correction)
    msg = {"id_steps": np.diff(updated.ids, prepend=np.int64(0))}
    for name in RESIDUAL_FIELDS:
        msg[name] = residual(getattr(updated, name), getattr(predicted, name))
    return msg


def decode_update(state: SplatArrays, msg, correction: dict[int, np.ndarray] | None, sequence: int) -> SplatArrays:
    """The updated rows of a decoded gslog_msgs/SplatUpdate, given the map before the delta."""
    ids = np.cumsum(np.asarray(msg.id_steps, np.int64))
    predicted = predict(_rows(state, ids, sequence), correction)
    values = {name: apply_residual(getattr(msg, name), getattr(predicted, name)) for name in RESIDUAL_FIELDS}
    return SplatArrays(ids=ids, **values)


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

    def __init__(self) -> None:
        self.state = SplatArrays.empty()
        self.correction: dict[int, np.ndarray] | None = None  # of the last applied pose graph, for the next delta

    def pose_graph(self, result: PoseGraphResult) -> None:
        if result.applied:
            self.correction = correction_of(result)

    def encode(self, delta: MapDelta) -> tuple[dict, dict]:
        """(SplatUpdate message, correction fields) of ``delta``; then moves on to the map after it."""
        correction, self.correction = self.correction, None
        update = encode_update(self.state, delta.updated, correction, delta.sequence)
        self.state = apply_map_delta(self.state, delta)
        return update, correction_fields(correction)

    def decode(self, delta: MapDelta, update_msg, correction: dict[int, np.ndarray] | None) -> MapDelta:
        """``delta`` (everything but its updated rows decoded) with its updated rows; moves on."""
        delta.updated = decode_update(self.state, update_msg, correction, delta.sequence)
        self.state = apply_map_delta(self.state, delta)
        return delta
