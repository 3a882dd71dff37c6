"""The SLAM system: front-end in the caller's process, back-end in a process of its own, exchanging messages.

    with SlamPipeline(config, intrinsics) as slam:
        for frame in frames:
            events = slam.process(frame)
        events = slam.finish()        # slam.backend_map: the back-end's final map

Deterministic mode (default): the back-end answers keyframes in order, each answer ending in a
map sync. After sending keyframe k the front-end waits for the answer to keyframe k − ``sync_lag``
(for the first keyframe: its own), applies it and nothing newer, and tracks on; so the back-end maps
keyframe k while the front-end tracks the next frames, and every frame is tracked against a map
fixed by the input and config alone (docs/architecture.md, "Sync rule"). Realtime mode: frames
are paced by their stamps, the back-end answers (and keeps refining) when it can, and frames that
arrive while tracking lags behind the clock are dropped.
The back-end's process forks from a fork server on Linux and is spawned elsewhere (slam/process_start.py).
``config.backend_process = False`` runs the same back-end code in the caller's process (it then
works only when a message arrives, so realtime mode has no idle refinement there).
"""
from __future__ import annotations

import queue
import time

import torch.multiprocessing  # noqa: F401  (torch's reductions for tensors sent through the queues)

from slam import process_start
from slam.backend import BackEnd, KeyframeMessage, Reply, StopMessage, backend_main, configure_process
from slam.config import Config
from slam.events import DroppedFrame, MapDelta, PoseGraphResult, SplatArrays
from slam.frontend import FrontEnd
from slam.types import Frame, Intrinsics


class _InProcessLink:
    """The back-end called directly (same code, no process); answers are queued in order."""

    def __init__(self, cfg: Config, K: Intrinsics):
        self._backend = BackEnd(cfg, K)
        self._replies: list[Reply] = []

    def send(self, msg) -> None:
        self._replies.append(self._backend.handle(msg))

    def recv(self, block: bool) -> Reply | None:
        return self._replies.pop(0) if self._replies else None

    def close(self) -> None:
        self._replies.clear()


class _ProcessLink:
    """The back-end in a process of its own (``slam.process_start``), talking through two queues."""

    def __init__(self, cfg: Config, K: Intrinsics):
        ctx = process_start.context()
        self._requests = ctx.Queue()
        self._replies = ctx.Queue()
        self._proc = ctx.Process(target=backend_main, args=(cfg.to_dict(), K, self._requests, self._replies),
                                 name="slam-backend", daemon=True)
        self._proc.start()

    def send(self, msg) -> None:
        self._requests.put(msg)

    def recv(self, block: bool) -> Reply | None:
        while True:
            try:
                return self._replies.get(timeout=1.0) if block else self._replies.get_nowait()
            except queue.Empty:
                if not block:
                    return None
                if not self._proc.is_alive():
                    raise RuntimeError(f"SLAM back-end process exited with code {self._proc.exitcode}") from None

    def close(self) -> None:
        if self._proc.is_alive():
            self._proc.terminate()
        self._proc.join(timeout=10)
        # requests the back-end never read stay in the pipe: without this, exiting would wait forever to flush them
        self._requests.cancel_join_thread()
        self._requests.close()
        self._replies.close()


class SlamPipeline:
    def __init__(self, config: Config, intrinsics: Intrinsics):
        config.validate()
        self.config = config.for_camera(intrinsics)
        self.intrinsics = intrinsics
        configure_process(config)
        self.frontend = FrontEnd(config, intrinsics)
        self._link = _ProcessLink(config, intrinsics) if config.backend_process else _InProcessLink(config, intrinsics)
        self._realtime = config.mode == "realtime"
        self._outstanding = 0  # keyframe messages not yet answered
        self._answered = 0  # keyframe answers applied
        self._clock0: tuple[float, int] | None = None  # (wall time, stamp_ns) of the first frame
        self.backend_map: SplatArrays | None = None
        self.backend_cpu_s: float | None = None  # CPU seconds of the back-end's process (None in-process)
        self._finished = False

    def __enter__(self) -> "SlamPipeline":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def backend_pid(self) -> int | None:
        """The back-end process's pid; None when it runs in this process."""
        return self._link._proc.pid if isinstance(self._link, _ProcessLink) else None

    @property
    def frontend_map(self) -> SplatArrays:
        """The map the front-end tracks against (the last sync)."""
        return self.frontend.map

    def process(self, frame: Frame) -> list:
        """Track one frame; returns the events it caused, back-end answers included."""
        if self._finished:
            raise RuntimeError("SlamPipeline.process after finish")
        if (frame.intrinsics.width, frame.intrinsics.height) != (self.intrinsics.width, self.intrinsics.height):
            raise ValueError(f"frame {frame.index} is {frame.intrinsics.width}x{frame.intrinsics.height}, "
                             f"the pipeline was made for {self.intrinsics.width}x{self.intrinsics.height}")
        events: list = []
        if self._realtime:
            if self._pace(frame):
                return [DroppedFrame(frame.stamp_ns, frame.index)]
            events += self._drain(block=False)
        tracked, decision = self.frontend.track(frame)
        events += tracked
        if decision.is_keyframe:
            self._link.send(KeyframeMessage(decision.keyframe_id, frame.index, frame.stamp_ns,
                                            frame.color, frame.depth, tracked[0].T_wc, self._answered,
                                            frame.loop_color, frame.loop_depth))
            self._outstanding += 1
            if not self.frontend.has_map:
                events += self._drain(block=True)
            elif not self._realtime:
                events += self._drain(block=True, keep=self.config.sync_lag)
        return events

    def finish(self) -> list:
        """Stop the back-end after it answered everything; keeps its final map in ``backend_map``."""
        if self._finished:
            return []
        events = self._drain(block=True) if self._outstanding else []
        self._link.send(StopMessage())
        while True:
            reply = self._recv(block=True)
            for e in reply.events:  # the run's last delta (slam.publish: the held rows), so frontend_map is the run's final map
                if isinstance(e, MapDelta):
                    self.frontend.apply(e)
            events += reply.events
            if reply.final_map is not None:
                self.backend_map, self.backend_cpu_s = reply.final_map, reply.cpu_s
                break
        self._finished = True
        self.close()
        return events

    def close(self) -> None:
        self._link.close()

    # --- internals ---------------------------------------------------------------------------

    def _recv(self, block: bool) -> Reply | None:
        reply = self._link.recv(block)
        if reply is not None and reply.error is not None:
            raise RuntimeError(f"SLAM back-end failed:\n{reply.error}")
        return reply

    def _drain(self, block: bool, keep: int = 0) -> list:
        """Apply the back-end's answers. Blocking: until at most ``keep`` keyframe messages are unanswered
        (answers come in order, so which ones are applied depends on the input alone)."""
        events: list = []
        while True:
            if block and self._outstanding <= keep:
                break
            reply = self._recv(block)
            if reply is None:
                break
            for e in reply.events:
                if isinstance(e, MapDelta):
                    self.frontend.apply(e)
                elif isinstance(e, PoseGraphResult):
                    self.frontend.correct(e)
            if reply.answers_keyframe:
                self._outstanding -= 1
                self._answered += 1
            events += reply.events
        return events

    def _pace(self, frame: Frame) -> bool:
        """Realtime: wait until the frame is due; True when it is too late and must be dropped."""
        now = time.monotonic()
        if self._clock0 is None:
            self._clock0 = (now, frame.stamp_ns)
            return False
        due = self._clock0[0] + (frame.stamp_ns - self._clock0[1]) * 1e-9
        if now < due:
            time.sleep(due - now)
            return False
        return now - due > self.config.realtime.max_lag_s
