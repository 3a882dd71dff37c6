"""CDR (little-endian) encoding of ROS 2 messages from their ros2msg definitions, by rosbags' public typestore.

A message goes in as a dict (nested messages as dicts, sequences of messages as lists of dicts,
primitive arrays as anything numpy turns into an array, ``uint8[]`` also as bytes) and comes out as the typestore's
dataclass (attributes per field, primitive arrays as numpy arrays). rosbags generates a
serialiser per type that moves typed arrays as whole arrays: the same bytes mcap_ros2 writes
(tests/test_run_format.py checks this), about ten times faster than a field-by-field encoder on a
map of thousands of splats.
"""
from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np
from rosbags.interfaces import Nodetype
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

_NUMPY = {"bool": np.bool_, "byte": np.uint8, "char": np.uint8, "uint8": np.uint8, "int8": np.int8,
          "int16": np.int16, "uint16": np.uint16, "int32": np.int32, "uint32": np.uint32, "int64": np.int64,
          "uint64": np.uint64, "float32": np.float32, "float64": np.float64}


class Codec:
    """Encoder and decoder of one type defined by a concatenated ros2msg text (rosbag2 / MCAP schema layout)."""

    def __init__(self, name: str, text: str):
        self.name = name
        self._store = get_typestore(Stores.EMPTY)
        self._store.register(get_types_from_msg(text, name))
        self._builders: dict[str, Any] = {}

    def _builder(self, typename: str):
        """A function making the typestore's dataclass of ``typename`` from a message dict."""
        if typename in self._builders:
            return self._builders[typename]
        cls = self._store.types[typename]
        convert = [(fname, self._field(ftype, fname, typename)) for fname, ftype in self._store.fielddefs[typename][1]]

        def build(msg: dict):
            try:
                return cls(**{f: c(msg[f]) for f, c in convert})
            except KeyError as e:
                raise ValueError(f"{typename}: field {e.args[0]} missing") from None

        self._builders[typename] = build
        return build

    def _field(self, ftype, fname: str, typename: str):
        kind, rest = ftype
        if kind == Nodetype.NAME:
            return lambda v, b=rest: self._builder(b)(v)
        if kind == Nodetype.BASE:
            base = rest[0]
            return (lambda v: v) if base == "string" else (lambda v, t=_NUMPY[base]: t(v).item())
        (elem_kind, elem), count = rest
        fixed = kind == Nodetype.ARRAY
        if elem_kind == Nodetype.NAME:
            def conv(v, t=elem):
                return [self._builder(t)(x) for x in _count(v, len(v), count, fixed, fname, typename)]
            return conv
        if elem[0] == "string":
            return lambda v: list(_count(v, len(v), count, fixed, fname, typename))

        def array(v, t=_NUMPY[elem[0]]):
            if isinstance(v, (bytes, bytearray, memoryview)):  # image data as bytes
                v = np.frombuffer(v, np.uint8)
            a = np.ascontiguousarray(v, dtype=t).reshape(-1)
            return _count(a, a.size, count, fixed, fname, typename)
        return array

    def encode(self, msg: dict) -> bytes:
        return bytes(self._store.serialize_cdr(self._builder(self.name)(msg), self.name))

    def decode(self, data: bytes):
        if bytes(data[:2]) != b"\x00\x01":
            raise ValueError(f"{self.name}: not little-endian CDR")
        return self._store.deserialize_cdr(bytearray(data), self.name)  # writable arrays, own buffer


def _count(values, n: int, count: int, fixed: bool, fname: str, typename: str):
    if fixed and n != count:
        raise ValueError(f"{typename}: field {fname}: {n} values, the definition fixes {count}")
    if not fixed and count and n > count:
        raise ValueError(f"{typename}: field {fname}: {n} values, at most {count} allowed")
    return values


@lru_cache(maxsize=None)
def codec(name: str, text: str) -> Codec:
    return Codec(name, text)


def encode(name: str, msg: dict, text: str) -> bytes:
    """CDR bytes of ``msg`` (every field given) as type ``name`` of definition ``text``."""
    return codec(name, text).encode(msg)


def decode(name: str, data: bytes, text: str):
    """The message in CDR ``data``: attributes per field, primitive arrays as numpy arrays."""
    return codec(name, text).decode(data)
