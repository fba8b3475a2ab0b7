"""Progress for people and for farm logs: a live bar on a terminal, plain lines elsewhere."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    """Reports frames done, frame rate and ETA on ``stream`` (stderr by default)."""

    def __init__(self, total: int, label: str = "", stream: TextIO | None = None,
                 every_s: float = 10.0, enabled: bool = True) -> None:
        self.total = max(1, total)
        self.label = label
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every_s = every_s
        self.enabled = enabled
        self.start = time.perf_counter()
        self._last = 0.0
        self.done = 0
        #: the first update's time and count: the rate is measured from there (the first
        #: frame, the rest pose, costs nothing, so counting it from ``start`` reads nonsense)
        self._first: tuple[float, int] | None = None

    def update(self, done: int, note: str = "") -> None:
        self.done = done
        if not self.enabled:
            return
        now = time.perf_counter()
        if self._first is None:
            self._first = (now, done)
        t0, d0 = self._first
        rate = (done - d0) / (now - t0) if now > t0 and done > d0 else float("nan")
        eta = (self.total - done) / rate if rate > 0 else float("nan")
        fps = "  --" if rate != rate else f"{rate:5.2f}"
        text = f"{self.label} {done}/{self.total} frames  {fps} fps  ETA {_fmt(eta)}"
        if note:
            text += f"  {note}"
        if self.tty:
            width = 24
            filled = int(width * done / self.total)
            self.stream.write("\r[" + "#" * filled + "." * (width - filled) + "] " + text + "\x1b[K")
            if done >= self.total:
                self.stream.write("\n")
            self.stream.flush()
        elif done >= self.total or done == 1 or now - self._last >= self.every_s:
            self._last = now
            self.stream.write(text + "\n")
            self.stream.flush()


def _fmt(seconds: float) -> str:
    if seconds != seconds:  # NaN
        return "--:--"
    m, s = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"
