"""Dataset and camera sources that become one session MCAP (one module per source)."""
