"""Seconds spent per pipeline stage, for the speed benchmark and the ``-v`` summary.

A :class:`StageTimes` is handed down the pipeline; each stage wraps its work in
``with times("name"):``. It costs two ``perf_counter`` calls per use, so it stays on in
production runs.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager

#: The stages, in pipeline order (the benchmark prints them in this order).
STAGES = ("plate decode", "body map", "predictive flow", "warp", "corrective flow", "eq5", "usd write")


class StageTimes:
    """Per-stage lists of seconds, one entry per frame and stage use."""

    def __init__(self) -> None:
        self.seconds: dict[str, list[float]] = defaultdict(list)

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage].append(time.perf_counter() - start)

    def add(self, stage: str, seconds: float) -> None:
        self.seconds[stage].append(seconds)

    def total(self, stage: str) -> float:
        return float(sum(self.seconds.get(stage, ())))


#: A shared do-nothing-extra instance for callers that do not collect times.
NULL_TIMES = StageTimes()
