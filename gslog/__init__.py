"""gslog: session MCAP format, recording, deterministic replay, diff and Rerun view.

Importing it applies the portable reproducibility profile (slam/repro.py) unless GSLOG_PROFILE says
otherwise: numpy and torch read it when they load, so a script imports gslog before them.
"""
from slam import repro as _repro

if _repro.profile() in _repro.PROFILES:  # a bad GSLOG_PROFILE: the CLI says so; a run records it
    _repro.apply_env()

__version__ = "0.1.0"
