"""The speed benchmark's own bookkeeping: per-frame stage seconds and the share outside the
flow calls, on a real (tiny) tracking run, so the README's benchmark command cannot rot."""

from __future__ import annotations

import importlib
import shutil
import sys
from pathlib import Path

import pytest

from usdskin.runs.timing import StageTimes

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture(scope="module")
def bench():
    sys.path.insert(0, str(BENCHMARKS))
    try:
        yield importlib.import_module("frame_clock"), importlib.import_module("speed")
    finally:
        sys.path.remove(str(BENCHMARKS))


def test_the_clock_splits_each_stage_by_frame(bench):
    frame_clock, _ = bench
    times = StageTimes()
    clock = frame_clock.FrameClock(times)
    clock("/p", 1, 4, None)  # the rest pose: starts the clock only
    times.add("warp", 1.0)
    times.add("warp", 2.0)  # two warps in one frame
    clock("/p", 2, 4, None)
    times.add("warp", 0.5)
    times.add("eq5", 0.25)  # a stage first used on the second tracked frame
    clock("/p", 3, 4, None)
    clock("/p", 4, 4, None)  # a frame that used neither
    assert len(clock.seconds) == 3
    assert clock.stages["warp"] == [3.0, 0.5, 0.0]
    assert clock.stages["eq5"] == [0.0, 0.25, 0.0]


def test_a_run_reports_medians_and_the_share_outside_the_flow_calls(bench, shot, tmp_path):
    _, speed = bench
    root = tmp_path / "shot"
    shutil.copytree(shot.root, root)
    r = speed.run_one(str(Path(root) / "shot" / "shot.usda"), "fast", None)
    assert r["frames"] == 5
    assert r["end_to_end"] > 0 and r["peak_rss_mb"] > 0
    # the flow calls are the corrective flow's and, on frames where the skin outran the body, the
    # plate-motion start's (timed as predictive flow): frame by frame at least the corrective's
    assert 0.0 < r["stages"]["corrective flow"] <= r["flow_calls"] < r["end_to_end"]
    assert 0.0 < r["outside_flow"] < 1.0
    assert {"plate decode", "body map", "warp", "eq5", "usd write"} <= set(r["stages"])
