"""The back-end: turns keyframe messages into map work and answers with events, ending in a map sync.

It runs in a spawned process (``backend_main``) or in the caller's process (tests); the code is the
same. Every answer's last map delta has ``synced=True``: that is the map the front-end takes.
The deltas carry the *published* map (slam/publish.py: the optimiser's values on stated grids, a row
re-sent only when it moved), not the optimiser's full-precision state: the published map is the map.
"""
from __future__ import annotations

import multiprocessing
import queue
import resource
import time
import traceback
from dataclasses import dataclass

import numpy as np
import torch

from slam.config import Config
from slam.events import MapDelta, MapSnapshot, PoseGraphResult, SplatArrays, Timing, diff_maps
from slam.loop_closing import LoopCloser
from slam.mapping import Keyframe, Mapper, frame_tensors
from slam.parent_watch import exit_with_parent
from slam.publish import Publisher
from slam.repro import configure_threads
from slam.types import Intrinsics


@dataclass
class KeyframeMessage:
    keyframe_id: int
    frame_index: int
    stamp_ns: int
    color: np.ndarray  # (H,W,3) uint8
    depth: np.ndarray  # (H,W) float32 metres
    T_wc: np.ndarray  # (4,4) float64 tracked pose
    answers_applied: int = 0  # keyframe answers the front-end had applied when it tracked this pose
    loop_color: np.ndarray | None = None  # the session-resolution colour for loop features (None: color)
    loop_depth: np.ndarray | None = None  # and depth, that lifts them to 3D (None: depth)


@dataclass
class StopMessage:
    """Finish: answer with the back-end's final map."""


@dataclass
class Reply:
    events: list
    answers_keyframe: bool = False  # the answer to a KeyframeMessage (ends in its map sync)
    final_map: SplatArrays | None = None
    error: str | None = None
    cpu_s: float | None = None  # the back-end process's CPU seconds, in its answer to StopMessage (for benchmarks)


def configure_process(cfg: Config) -> None:
    """Thread counts (slam/repro.py) and seeds; called in each process."""
    configure_threads(cfg.threads)
    torch.manual_seed(cfg.seed)


class BackEnd:
    def __init__(self, cfg: Config, K: Intrinsics):
        self.cfg = cfg
        self.device = torch.device(cfg.torch_device())
        self.mapper = Mapper(cfg, K, self.device)
        self.loop = LoopCloser(cfg, self.mapper) if cfg.loop.enabled else None
        self.publisher = Publisher(cfg.publish)
        self._last = SplatArrays.empty()  # the published map as the last delta left it
        self._sequence = 0
        self._syncs = 0
        self._last_kf: KeyframeMessage | None = None
        self._corrections: list[tuple[int, np.ndarray]] = []  # (keyframe id, ΔT of that keyframe) per applied loop

    def handle(self, msg) -> Reply:
        if isinstance(msg, KeyframeMessage):
            return Reply(self.keyframe(msg), answers_keyframe=True)
        if isinstance(msg, StopMessage):
            return Reply(self._final(), final_map=self._last)
        raise TypeError(f"unknown back-end message {type(msg).__name__}")

    def keyframe(self, msg: KeyframeMessage) -> list:
        t0 = time.perf_counter()
        color, depth = frame_tensors(msg.color, msg.depth, self.device)
        kf = Keyframe(msg.keyframe_id, msg.frame_index, msg.stamp_ns, color, depth, msg.color, msg.depth,
                      self._corrected_pose(msg))
        first = not self.mapper.keyframes
        self._last_kf = msg
        events: list = []
        on_iteration = None
        if self.cfg.record.map_every_iteration:
            def on_iteration(i: int, loss: float) -> None:
                events.append(self._delta(msg, "iteration", False, 1, loss))
        n_iter, loss = self.mapper.integrate(kf, on_iteration)
        mapping_ms = (time.perf_counter() - t0) * 1e3
        if self.cfg.record.map_every_iteration:
            n_iter, loss = 0, float("nan")  # already reported per iteration
        # the keyframe's own work; it is the sync unless a loop correction follows
        work = self._delta(msg, "init" if first else "keyframe", False, n_iter, loss)
        events.append(work)
        loop_events, corrected = [], False
        if self.loop is not None:
            t1 = time.perf_counter()
            loop_events, corrected = self.loop.process(kf, msg.loop_color, msg.loop_depth)
            loop_events.append(Timing(msg.stamp_ns, msg.frame_index, "loop", (time.perf_counter() - t1) * 1e3))
        if corrected:
            applied = [e for e in loop_events if isinstance(e, PoseGraphResult) and e.applied]
            self._corrections += [(msg.keyframe_id, e.poses_after[-1] @ np.linalg.inv(e.poses_before[-1]))
                                  for e in applied]
            for e in applied:  # the published rows follow their keyframes as the optimiser's did
                self.publisher.correct(e)
            events += loop_events
            events += self._sync(msg, "loop", 0, float("nan"))
        else:
            work.synced = True
            events += self._snapshot(msg, work)
            events += loop_events
        events.append(Timing(msg.stamp_ns, msg.frame_index, "mapping", mapping_ms))
        return events

    def _corrected_pose(self, msg: KeyframeMessage) -> np.ndarray:
        """The keyframe's pose in the corrected frame: a pose tracked before the front-end applied a loop
        correction (answer of keyframe j >= ``answers_applied``) moves with keyframe j, as the front-end's
        own pose does when that answer arrives (slam.frontend.FrontEnd.correct)."""
        T = np.asarray(msg.T_wc, dtype=np.float64)
        for j, dT in self._corrections:
            if j >= msg.answers_applied:
                T = dT @ T
        return T

    def refine(self) -> list:
        """Realtime idle work: one more block of iterations on stored keyframes, then a sync."""
        msg = self._last_kf
        t0 = time.perf_counter()
        loss = self.mapper.optimise(self.mapper.iterations)
        events = self._sync(msg, "refine", self.mapper.iterations, loss)
        events.append(Timing(msg.stamp_ns, msg.frame_index, "mapping", (time.perf_counter() - t0) * 1e3))
        return events

    def _sync(self, msg: KeyframeMessage, reason: str, n_iter: int, loss: float) -> list:
        delta = self._delta(msg, reason, True, n_iter, loss)
        return [delta] + self._snapshot(msg, delta)

    def _snapshot(self, msg: KeyframeMessage, synced: MapDelta) -> list:
        """Every ``snapshot_every``-th sync is followed by the whole map (the state right after it)."""
        self._syncs += 1
        every = self.cfg.record.snapshot_every
        if every > 0 and self._syncs % every == 0:
            return [MapSnapshot(msg.stamp_ns, synced.sequence, self._last)]
        return []

    def _final(self) -> list:
        """The run's last delta: the rows the publisher held while inactive, at the optimiser's values
        (none when nothing is held), so the final map is the optimiser's within the grids' deadband."""
        if self._last_kf is None or not self.publisher.holds:
            return []
        delta = self._delta(self._last_kf, "final", True, 0, float("nan"), hold=False)
        return [delta] if len(delta.updated) else []

    def _delta(self, msg: KeyframeMessage, reason: str, synced: bool, n_iter: int, loss: float,
               hold: bool = True) -> MapDelta:
        """The change of the published map since the last delta (the optimiser's state published now)."""
        new = self.publisher.publish(self.mapper.map.export(), hold)
        added, removed, updated, activated, deactivated = diff_maps(self._last, new)
        self._last = new
        d = MapDelta(
            stamp_ns=msg.stamp_ns, frame_index=msg.frame_index, keyframe_id=msg.keyframe_id,
            sequence=self._sequence, synced=synced, reason=reason, added=added, removed_ids=removed,
            updated=updated, activated_ids=activated, deactivated_ids=deactivated,
            n_splats=len(new), n_active=int(new.active.sum()), iterations=n_iter, loss=loss,
        )
        self._sequence += 1
        return d


def _next_request(requests, parent):
    """The next message, or None once the front-end's process is gone (a killed run leaves no back-end behind)."""
    while True:
        try:
            return requests.get(timeout=1.0)
        except queue.Empty:
            if parent is not None and not parent.is_alive():
                return None


def backend_main(cfg_dict: dict, K: Intrinsics, requests, replies) -> None:
    """Entry point of the spawned back-end process."""
    exit_with_parent()  # a killed run leaves no back-end behind, whatever it is doing
    cfg = Config.from_dict(cfg_dict)
    configure_process(cfg)
    backend = BackEnd(cfg, K)
    realtime = cfg.mode == "realtime"
    parent = multiprocessing.parent_process()
    while True:
        try:
            if realtime and backend.mapper.keyframes:
                try:
                    msg = requests.get_nowait()
                except queue.Empty:
                    if parent is not None and not parent.is_alive():
                        return
                    replies.put(Reply(backend.refine()))
                    continue
            else:
                msg = _next_request(requests, parent)
                if msg is None:
                    return
            reply = backend.handle(msg)
        except Exception:  # reported to the front-end, which raises it
            replies.put(Reply([], error=traceback.format_exc()))
            return
        if isinstance(msg, StopMessage):
            usage = resource.getrusage(resource.RUSAGE_SELF)
            reply.cpu_s = usage.ru_utime + usage.ru_stime
            replies.put(reply)
            return
        replies.put(reply)
