"""Progress lines: the frame rate is measured over the frames tracked, not from start-up."""

from __future__ import annotations

import io
import time

from usdskin.runs.progress import Progress


def test_the_rate_starts_with_the_first_reported_frame() -> None:
    out = io.StringIO()  # not a terminal: plain lines, the first and the last always
    prog = Progress(3, "skin", out)
    prog.update(1)  # the rest pose: done at once, no rate yet
    time.sleep(0.02)
    prog.update(3)
    first, last = out.getvalue().splitlines()
    assert first == "skin 1/3 frames    -- fps  ETA --:--"
    rate = float(last.split()[3])
    assert 0 < rate <= 2 / 0.02  # two frames in at least 20 ms
    assert last.endswith("ETA 00:00")
