"""Seconds per tracked frame, taken from ``track_shot``'s per-frame callback (shared by the benchmarks)."""

from __future__ import annotations

import time
from collections import defaultdict

from usdskin.runs.timing import StageTimes


class FrameClock:
    """An ``on_frame`` callback keeping the wall time between consecutive frames.

    The first frame (the rest pose, no tracking) only starts the clock, so ``seconds`` holds
    one interval per tracked frame. Given the run's :class:`~usdskin.runs.timing.StageTimes`, it
    also keeps each stage's seconds within each of those intervals (``stages``), so that a
    stage's median per frame can be read however many times a frame uses it (the default
    warps twice a frame). The read-ahead thread's plate decode is counted in the interval it
    finished in.
    """

    def __init__(self, times: StageTimes | None = None) -> None:
        self.seconds: list[float] = []
        self.stages: dict[str, list[float]] = defaultdict(list)
        self._times = times
        self._last = time.perf_counter()
        self._used: dict[str, int] = {}  # per stage, how many of its entries earlier frames took

    def __call__(self, prim: str, done: int, total: int, res: object) -> None:  # noqa: ARG002
        now = time.perf_counter()
        new = {} if self._times is None else {
            stage: entries[self._used.get(stage, 0):] for stage, entries in list(self._times.seconds.items())}
        if done > 1:
            self.seconds.append(now - self._last)
            for stage, entries in new.items():
                kept = self.stages[stage]
                kept.extend([0.0] * (len(self.seconds) - 1 - len(kept)))  # a stage first used now
                kept.append(float(sum(entries)))
        for stage, entries in new.items():
            self._used[stage] = self._used.get(stage, 0) + len(entries)
        self._last = now
