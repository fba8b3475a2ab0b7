"""Seconds per plate of the plate decode, plain and converted through OpenColorIO, at 1024².

    python benchmarks/colour.py [--frames 8] [--size 1024] [--work DIR] [--repeat 3] [--plain] [--track]
    python benchmarks/colour.py --ab OTHER_CHECKOUT [--repeat 10]

Makes (once, cached in ``--work``) the same synthetic finger shot three times with the
project's generator: plain (scene-linear half EXR), in ARRI LogC3 (EI800) and in ACEScct
(``usdskin.synthetic --plates-color-space``). For each it reads the request as
``usdskin track`` does and decodes every plate on the read-ahead thread
(``PlateSequence.iter_read_ahead``), ``--repeat`` times, and prints the median seconds of
``plate decode`` per plate, the OCIO processor's build (once per run: the first plate of the
first pass of a converting shot pays it), and how far each shot's grey differs from the
plain shot's. ``--plain``: the plain shot alone (runs on a build without ``usdskin.media.colour``
too, to compare the plain decode with it). ``--track``: also track each shot with the defaults
and print the median seconds per frame end to end and the seconds the tracker waited for plates.
``--ab DIR``: the plain decode of another checkout (``DIR/usdskin``, copied into ``--work`` as a
package of another name) against this one's, in one process, alternating plate by plate, so
that both see the same load.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

SPACES = (None, "ARRI LogC3 (EI800)", "ACEScct")


def make(work: str, frames: int, size: int, space: str | None) -> str:
    from usdskin.synthetic import make_shot

    name = "plain" if space is None else "".join(c for c in space if c.isalnum())
    root = os.path.join(work, f"finger{size}_{frames}_{name}")
    shot = os.path.join(root, "shot", "shot.usda")
    if not os.path.exists(shot):
        params = dict(scene="finger", width=size, height=size, frames=frames, seed=0, supersample=1)
        if space is not None:
            params["plates_color_space"] = space
        make_shot(root, **params)
    return shot


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--work", default=os.path.join("build", "bench"))
    ap.add_argument("--plain", action="store_true", help="the plain shot only")
    ap.add_argument("--track", action="store_true", help="also track each shot with the defaults")
    ap.add_argument("--ab", metavar="DIR", help="A/B the plain decode against the checkout DIR")
    args = ap.parse_args()
    if args.ab:
        ab(args.ab, make(args.work, args.frames, args.size, None), args.work, args.repeat)
        return

    from usdskin.runs.run_record import read_requests
    from usdskin.runs.timing import StageTimes

    rows = []
    plain_grey: list[np.ndarray] = []
    processors: dict = {}
    if not args.plain:
        from usdskin.media import colour

        processors = colour._PROCESSORS
    for space in SPACES[:1] if args.plain else SPACES:
        shot = make(args.work, args.frames, args.size, space)
        processors.clear()  # a fresh run: the processor is built in this one
        start = time.perf_counter()
        _, (req,) = read_requests(shot)
        setup = time.perf_counter() - start
        decode, greys = [], []
        for _ in range(args.repeat):
            times = StageTimes()
            greys = [plate for _, plate in req.plates.iter_read_ahead(times=times)]
            decode.extend(times.seconds["plate decode"])
        if space is None:
            plain_grey = greys
        diff = max(float(np.abs(a - b).max()) for a, b in zip(greys, plain_grey, strict=True))
        tracked = track(shot) if args.track else None
        rows.append((space or "plain (linear EXR)", statistics.median(decode), max(decode), setup, diff,
                     len(processors), tracked))
    print(f"{args.size}x{args.size} half RGB EXR, {args.frames} frames x {args.repeat} passes\n")
    print("| plates | decode s/plate (median) | slowest plate | reading the request | max grey diff "
          "to plain | processors built | tracking s/frame (median) | plate wait s (total) |")
    print("|---|---|---|---|---|---|---|---|")
    for name, med, worst, setup, diff, built, tracked in rows:
        end, wait = tracked or (float("nan"), float("nan"))
        print(f"| {name} | {med:.4f} | {worst:.4f} | {setup:.3f} | {diff:.2e} | {built} | {end:.3f} "
              f"| {wait:.3f} |")


def ab(other: str, shot: str, work: str, repeat: int) -> None:
    """Median ``PlateSequence.read`` seconds of the checkout ``other`` and of this one."""
    import importlib
    import shutil
    import sys

    pkg = os.path.join(work, "ab", "usdskin_ab")
    shutil.rmtree(pkg, ignore_errors=True)
    shutil.copytree(os.path.join(other, "usdskin"), pkg)
    with open(os.path.join(pkg, "__init__.py"), "w") as fh:  # no schema registration: not needed
        fh.write('"""Another checkout\'s usdskin, for an A/B timing."""\n')
    sys.path.insert(0, os.path.dirname(pkg))
    theirs = importlib.import_module("usdskin_ab.plates")
    from usdskin.media import plates as ours
    from usdskin.runs.run_record import read_requests

    _, (req,) = read_requests(shot)
    seqs = {"other": theirs.PlateSequence(req.plates.pattern, req.frames),
            "this": ours.PlateSequence(req.plates.pattern, req.frames)}
    for seq in seqs.values():
        seq.read(req.frames[0])  # load the compiled kernels
    times: dict[str, list[float]] = {k: [] for k in seqs}
    for rep in range(repeat):
        for f in req.frames:
            order = list(seqs) if (rep + f) % 2 else list(seqs)[::-1]
            for k in order:
                start = time.perf_counter()
                seqs[k].read(f)
                times[k].append(time.perf_counter() - start)
    a, b = (statistics.median(times[k]) for k in ("other", "this"))
    print(f"{len(times['this'])} reads each: {other} median {a:.4f} s, this checkout {b:.4f} s, "
          f"ratio {b / a:.3f}")


def track(shot: str) -> tuple[float, float]:
    """Median seconds per frame end to end, and total seconds waiting for plates, of tracking
    ``shot`` with the defaults."""
    from frame_clock import FrameClock

    from usdskin.pipeline import track_shot
    from usdskin.runs.timing import StageTimes

    times = StageTimes()
    clock = FrameClock(times)
    track_shot(shot, os.path.join(os.path.dirname(shot), "bench.skin.usdc"), on_frame=clock, times=times)
    return statistics.median(clock.seconds), times.total("plate wait")


if __name__ == "__main__":
    main()
