"""The private internals of ``mcap`` that gslog relies on, in one place.

``mcap``'s Writer closes chunks only by size and offers no public way to close the open chunk now;
gslog needs it to flush twice a second so a killed recording keeps its data. And it compresses
every chunk with ``zstandard.compress`` at zstd's default level 3, with no way to ask for another;
gslog's finished run files are rewritten at level 19 (about 15 % smaller). An upgrade may rename
either; tests/test_library_internals.py checks they still do their job, and pyproject.toml pins the
version :data:`KNOWN_GOOD` names. Everything else goes through public APIs (CDR: rosbags'
typestore in :mod:`gslog.cdr`; reading: ``mcap_ros2.decoder``).
"""
from __future__ import annotations

import threading
from contextlib import contextmanager

import mcap.writer as _mcap_writer
import zstandard
from mcap.writer import Writer

KNOWN_GOOD = {"mcap": "1.6"}  # the minor version this was checked with

__all__ = ["KNOWN_GOOD", "finalize_chunk", "zstd_level"]

_LEVEL_LOCK = threading.Lock()


class _LevelledZstd:
    """Stands in for the ``zstandard`` module inside mcap.writer: its ``compress`` at one level."""

    def __init__(self, level: int):
        self._compressor = zstandard.ZstdCompressor(level=level)

    def compress(self, data: bytes) -> bytes:
        return self._compressor.compress(data)

    def __getattr__(self, name):  # anything else mcap.writer may use, from the real module
        return getattr(zstandard, name)


@contextmanager
def zstd_level(level: int):
    """Chunks that mcap's Writers compress with zstd inside this block use ``level`` (one block at a time
    in a process: the level is the writer module's, not one writer's)."""
    with _LEVEL_LOCK:
        saved = _mcap_writer.zstandard
        _mcap_writer.zstandard = _LevelledZstd(level)
        try:
            yield
        finally:
            _mcap_writer.zstandard = saved


def finalize_chunk(writer: Writer) -> None:
    """Write out ``writer``'s open chunk (if any) now."""
    writer._Writer__finalize_chunk()
