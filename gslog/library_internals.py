"""The private internals of ``mcap`` and ``mcap-ros2-support`` that gslog relies on, in one place.

Neither library offers these publicly: closing the open chunk now (``mcap``'s Writer closes chunks
only by size; gslog flushes twice a second so a killed recording keeps its data), a CDR encoder
built from a ros2msg text, and the ros2msg parser the run codec reads its definitions with. An
upgrade may rename them; tests/test_library_internals.py checks each one still does its job, and
pyproject.toml pins the versions :data:`KNOWN_GOOD` names.
"""
from __future__ import annotations

from mcap.writer import Writer
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2._vendor.rosidl_adapter.parser import MessageSpecification, parse_message_string

KNOWN_GOOD = {"mcap": "1.6", "mcap-ros2-support": "0.6"}  # the minor versions these were checked with

__all__ = ["KNOWN_GOOD", "MessageSpecification", "finalize_chunk", "parse_message_string", "serialize_dynamic"]


def finalize_chunk(writer: Writer) -> None:
    """Write out ``writer``'s open chunk (if any) now."""
    writer._Writer__finalize_chunk()
