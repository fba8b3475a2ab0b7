"""2K and 4K plates: seconds per frame and accuracy at full and reduced flow resolution.

    python benchmarks/resolution.py [--sizes 2048x1556,4096x3112] [--frames 6] [--slide-scale 0.2]
                                    [--scales auto,1,0.5,0.25] [--work DIR] [--markdown]

For each plate size, makes (once, cached in ``--work``) a short finger shot with the
project's generator and its ray caster (the truth comes with it), then tracks it with
the defaults at each ``--flow-scale`` in its own process, side by side, and prints the
median seconds per frame, the peak RSS, and the 2D / 3D RMSE against the truth over the
frames (``usdskin eval``'s figures), so the speed and the accuracy cost of a reduced
flow resolution are read off one table. ``auto`` is the default's own choice from the
plate size (``usdskin.config.auto_flow_scale``); the table names the scale it chose.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

from frame_clock import FrameClock


def make_shot(work: str, width: int, height: int, frames: int, slide_scale: float) -> str:
    """The cached shot folder for one plate size; returns its root.

    The finger's whole flex happens over ``frames``; ``slide_scale`` keeps the skin's slide
    per frame near a real shot's (a few pixels at 4K) when ``frames`` is short.
    """
    from usdskin.synthetic import make_shot as generate

    root = os.path.join(work, f"finger_{width}x{height}_{frames}_slide{slide_scale:g}")
    if not os.path.exists(os.path.join(root, "shot", "shot.usda")):
        generate(root, scene="finger", width=width, height=height, frames=frames, seed=0, supersample=1,
                 slide_scale=slide_scale)
    return root


def run_one(root: str, scale: float) -> dict:
    """Track ``root``'s shot at ``scale`` (0: automatic) in this process: timings and errors."""
    from pxr import Usd

    from usdskin.evaluation.scoring import evaluate_layer, summary
    from usdskin.pipeline import track_shot

    out = os.path.join(root, f"scale_{scale:g}.skin.usdc")
    clock = FrameClock()
    done = track_shot(os.path.join(root, "shot", "shot.usda"), out, overrides={"flow_scale": scale},
                      on_frame=clock, checkpoint_every=0)
    ends = clock.seconds
    rows = evaluate_layer(out, os.path.join(root, "truth"))
    figures = summary(rows)
    stage = Usd.Stage.Open(out)
    used = stage.GetPrimAtPath(done.requests[0].output_prim)
    return dict(
        scale=scale, used=used.GetAttribute("skinTracking:flowScale").Get(),
        seconds=statistics.median(ends) if ends else 0.0,
        px=figures["px_rmse_mean"], px_last=rows[-1].px.rmse, mm=figures["mm_rmse_mean"],
        peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="2048x1556,4096x3112")
    ap.add_argument("--scales", default="auto,1,0.5,0.25")
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--slide-scale", type=float, default=0.2)
    ap.add_argument("--work", default=os.path.join("build", "bench"))
    ap.add_argument("--markdown", action="store_true")
    ap.add_argument("--run", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.run:  # child process
        print(json.dumps(run_one(args.run[0], float(args.run[1]))))
        return 0
    rows = []
    for size in args.sizes.split(","):
        w, h = (int(v) for v in size.lower().split("x"))
        t0 = time.perf_counter()
        root = make_shot(args.work, w, h, args.frames, args.slide_scale)
        print(f"{size}: {root} ({time.perf_counter() - t0:.0f} s to make or find)", file=sys.stderr)
        for scale in args.scales.split(","):
            arg = "0" if scale == "auto" else scale
            cmd = [sys.executable, os.path.abspath(__file__), "--run", root, arg]
            out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
            r = json.loads(out.strip().splitlines()[-1])
            label = f"auto ({r['used']:g})" if r["scale"] == 0 else f"{r['scale']:g}"
            rows.append([size, label, f"{r['seconds']:.3f}", f"{r['px']:.3f}",
                         f"{r['px_last']:.3f}", f"{r['mm']:.4f}", f"{r['peak_rss_mb']:.0f}"])
            print(f"done: {size} at {scale}", file=sys.stderr)
    head = ["plates", "flow scale", "s/frame (median)", "px mean", "px last", "mm mean", "peak RSS (MB)"]
    if args.markdown:
        print("| " + " | ".join(head) + " |")
        print("|" + "---|" * len(head))
        for row in rows:
            print("| " + " | ".join(row) + " |")
    else:
        for row in [head] + rows:
            print("  ".join(f"{c:>16s}" for c in row))
    return 0


if __name__ == "__main__":
    sys.exit(main())
