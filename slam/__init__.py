"""2DGS-SLAM as a plain library: splats, renderer, tracking, mapping, loop closure, pose graph.

It knows nothing of MCAP or the CLI: it takes frames (numpy arrays) and emits events.
"""
