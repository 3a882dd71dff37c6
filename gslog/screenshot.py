"""Headless screenshots of a Rerun recording with the viewer bundled in rerun-sdk (``scripts/screenshot``).

The viewer is driven through its control API (``rerun.Viewer``) rather than ``rerun --screenshot-to``:
that flag paints once after a fixed delay, and the 0.46 viewer loads an .rrd lazily (the chunk
index first, the chunks the time cursor needs afterwards), so on a slow machine it painted a run's
recording before anything had arrived. Here the viewer opens the file, is polled until nothing is
loading, its time cursor is put at a frame (default: the last) and paused, and screenshots are
taken until two in a row agree, so the picture is the settled view of that time.

    python -m gslog.screenshot RECORDING.rrd OUT.png [--view NAME] [--frame N] [--size 1280x800]
"""
from __future__ import annotations

import argparse
import os
import socket
import sys
import time
from pathlib import Path

import numpy as np

FRAME_TIMELINE = "frame"


class ScreenshotError(RuntimeError):
    """The viewer did not show the recording (it failed to load it, or a view reported an error)."""


def colourful_fraction(image: np.ndarray) -> float:
    """Share of saturated, not dark pixels of a BGR image (the empty viewer has ~0.5 %)."""
    import cv2

    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    return float(((hsv[..., 1] > 80) & (hsv[..., 2] > 60)).mean())


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _settled_shot(viewer, path: Path, view_id, timeout_s: float, pause_s: float) -> np.ndarray:
    """Screenshots until two in a row are the same picture (lazily fetched chunks have arrived), for at
    most ``timeout_s``. A screenshot the viewer does not deliver within its own 15 s (a software
    renderer on a loaded machine: seen at load average 10) is asked for again until then."""
    import cv2

    deadline = time.monotonic() + timeout_s
    previous = None
    while True:
        try:
            viewer.save_screenshot(str(path), view_id=view_id)
        except TimeoutError:
            if time.monotonic() > deadline:
                raise ScreenshotError(f"{path}: the viewer painted no screenshot within {timeout_s:.0f} s") from None
            continue
        image = cv2.imread(str(path))
        if image is None:
            raise ScreenshotError(f"{path}: the viewer wrote no readable image")
        if previous is not None and previous.shape == image.shape and np.abs(
                previous.astype(np.int16) - image).mean() < 0.5:
            return image
        previous = image
        if time.monotonic() > deadline:
            return previous
        time.sleep(pause_s)


class HeadlessViewer:
    """The bundled viewer, headless, with one recording loaded; ``shot`` paints it at a frame.

        with HeadlessViewer("run.rrd") as v:
            image = v.shot("end.png")                      # the whole viewer at the last frame
            image = v.shot("kf.png", frame=40, view="3D")  # one view at frame 40
    """

    def __init__(self, rrd: str | Path, size: str = "1280x800", timeout_s: float = 120.0):
        import rerun as rr

        self.rrd, self.timeout_s = Path(rrd).resolve(), timeout_s
        if not self.rrd.is_file():
            raise ScreenshotError(f"{self.rrd}: no such file")
        bundled = Path(sys.executable).parent / "rerun"
        os.environ.setdefault("RUST_LOG", "error")  # the viewer inherits it: no info lines on stderr
        self.viewer = rr.Viewer.spawn(headless=True, port=_free_port(),
                                      executable_path=str(bundled) if bundled.is_file() else None,
                                      extra_args=["--window-size", size])
        try:
            self._load()
        except BaseException:
            self.close()
            raise

    def _load(self) -> None:
        self.viewer.open(str(self.rrd))
        deadline = time.monotonic() + self.timeout_s
        while True:
            state = self.viewer.get_state()
            if not state.loading:
                break
            if time.monotonic() > deadline:
                raise ScreenshotError(f"{self.rrd}: still loading after {self.timeout_s:.0f} s")
            time.sleep(0.2)
        recordings = [r for r in state.recordings if r.timelines]
        if not recordings:
            raise ScreenshotError(f"{self.rrd}: the viewer loaded no recording with data")
        self.timelines = {t.name: t for t in recordings[0].timelines}

    def shot(self, out: str | Path, *, frame: int | None = None, view: str | None = None) -> np.ndarray:
        """Save a screenshot (of the view named ``view``, or all) at ``frame`` (default: the last)
        to ``out`` once it has settled; returns the BGR image. A view reporting an error fails it."""
        if FRAME_TIMELINE in self.timelines:
            at = self.timelines[FRAME_TIMELINE].end if frame is None else frame
            self.viewer.set_time(FRAME_TIMELINE, sequence=int(at), play_state="paused")
        views = self.viewer.get_state().views
        view_id = None
        if view is not None:
            match = [v for v in views if v.name == view]
            if not match:
                raise ScreenshotError(f"{self.rrd}: no view named {view!r} (views: {', '.join(v.name for v in views)})")
            view_id = match[0].view_id
        image = _settled_shot(self.viewer, Path(out).resolve(), view_id, self.timeout_s, pause_s=0.5)
        errors = [f"{v.name}: {r.summary}" for v in self.viewer.get_state().views for r in v.reports
                  if r.severity == "error"]
        if errors:
            raise ScreenshotError(f"{self.rrd}: the viewer reported " + "; ".join(errors))
        return image

    def close(self) -> None:
        self.viewer.quit()

    def __enter__(self) -> "HeadlessViewer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rrd", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--view", help="screenshot only the view of this name")
    ap.add_argument("--frame", type=int, help="time cursor on the frame timeline (default: the last frame)")
    ap.add_argument("--size", default="1280x800", help="viewer window size in points (default 1280x800)")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for loading (default 120)")
    ap.add_argument("--min-colourful", type=float, default=0.02,
                    help="fail when fewer pixels than this share are colourful (default 0.02)")
    args = ap.parse_args(argv)
    try:
        with HeadlessViewer(args.rrd, size=args.size, timeout_s=args.timeout) as v:
            image = v.shot(args.out, frame=args.frame, view=args.view)
    except ScreenshotError as e:
        print(f"screenshot: {e}", file=sys.stderr)
        return 1
    colourful = colourful_fraction(image)
    print(f"{args.out}: {image.shape[1]}x{image.shape[0]}, {100 * colourful:.1f}% colourful pixels")
    if colourful < args.min_colourful:
        print(f"screenshot: {args.out} is blank (only {100 * colourful:.2f}% colourful pixels)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
