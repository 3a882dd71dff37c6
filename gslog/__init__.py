"""gslog: session MCAP format, recording, deterministic replay, diff and Rerun view."""

__version__ = "0.1.0"
