"""What an MCAP file given to gslog is: a session or a run, told by its metadata record (docs/format.md)."""
from __future__ import annotations

import os

from gslog.mcap_io import McapReader
from gslog.run_format import RUN_METADATA
from gslog.session import SESSION_METADATA

SESSION, RUN = "session", "run"


def mcap_kind(path: str | os.PathLike) -> str | None:
    """``"session"``, ``"run"``, or None for an MCAP file that is neither (the reader's InputErrors pass)."""
    with McapReader(path) as r:
        names = set(r.metadata)
    if SESSION_METADATA in names:
        return SESSION
    if RUN_METADATA in names:
        return RUN
    return None
