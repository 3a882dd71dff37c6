"""The private internals of ``mcap`` that gslog relies on, in one place.

``mcap``'s Writer closes chunks only by size and offers no public way to close the open chunk now;
gslog needs it to flush twice a second so a killed recording keeps its data. An upgrade may rename
it; tests/test_library_internals.py checks it still does its job, and pyproject.toml pins the
version :data:`KNOWN_GOOD` names. Everything else goes through public APIs (CDR: rosbags'
typestore in :mod:`gslog.cdr`; reading: ``mcap_ros2.decoder``).
"""
from __future__ import annotations

from mcap.writer import Writer

KNOWN_GOOD = {"mcap": "1.6"}  # the minor version this was checked with

__all__ = ["KNOWN_GOOD", "finalize_chunk"]


def finalize_chunk(writer: Writer) -> None:
    """Write out ``writer``'s open chunk (if any) now."""
    writer._Writer__finalize_chunk()
