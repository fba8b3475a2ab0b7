"""Seconds per tracked frame, taken from ``track_shot``'s per-frame callback (shared by the benchmarks)."""

from __future__ import annotations

import time


class FrameClock:
    """An ``on_frame`` callback keeping the wall time between consecutive frames.

    The first frame (the rest pose, no tracking) only starts the clock, so ``seconds`` holds
    one interval per tracked frame.
    """

    def __init__(self) -> None:
        self.seconds: list[float] = []
        self._last = time.perf_counter()

    def __call__(self, prim: str, done: int, total: int, res: object) -> None:  # noqa: ARG002
        now = time.perf_counter()
        if done > 1:
            self.seconds.append(now - self._last)
        self._last = now
