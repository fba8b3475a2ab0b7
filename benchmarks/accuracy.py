"""Accuracy of tracking configurations side by side, on any shot with a truth folder.

    python benchmarks/accuracy.py SHOT.usda TRUTH_DIR [--config NAME ...] [--markdown]

Runs ``usdskin track`` with each configuration on the same shot in one process and
prints, per configuration: the mean over all frames (the first included, where both
are exact) of the 2D RMSE (px) and 3D RMSE (mm)
over truth-visible vertices, the worst frame's, the last frame's, the ratio of the mean
3D RMSE to the body-attached baseline's, and seconds per frame. The truth folder uses
the benchmark layout read by :class:`usdskin.evaluation.scoring.Truth`.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

import numpy as np

from usdskin.config import PRESETS
from usdskin.evaluation.scoring import evaluate_layer
from usdskin.pipeline import track_shot

#: A frame counts as worse than the baseline only beyond float32 round-off of the points.
WORSE_TOLERANCE_MM = 1e-3

CONFIGS: dict[str, dict[str, object]] = {
    "default": {},
    "no-drift-correction": {"drift_correction": False},
    "paper (dis flow + flow correction)": {"prediction": "flow", "correction": "flow", "refine_edge": 0.0,
                                           "correction_iterations": 1},
    "paper, deepflow": {"prediction": "flow", "correction": "flow", "flow": "deepflow", "refine_edge": 0.0,
                        "correction_iterations": 1},
    "flow prediction + mesh correction": {"prediction": "flow"},
    "body prediction + flow correction": {"correction": "flow"},
    "smoothness 5": {"smoothness": 5.0},
    "smoothness 50": {"smoothness": 50.0},
    "significance 3 (the fast preset's)": {"significance": 3.0},
    "significance 0 (every pass kept)": {"significance": 0.0},
    "1 correction iteration": {"correction_iterations": 1},
    "linear body map": {"body_map": "linear"},
    "no refinement (reference mesh as it is)": {"refine_edge": 0.0},
    "per-vertex unknowns (no lattice)": {"grid_spacing": 0.0},
    "flow scale 0.5": {"flow_scale": 0.5},
    "fast preset": dict(PRESETS["fast"]),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("shot")
    ap.add_argument("truth")
    ap.add_argument("--config", action="append", choices=sorted(CONFIGS), help="run only these")
    ap.add_argument("--markdown", action="store_true", help="print a Markdown table")
    args = ap.parse_args(argv)
    names = args.config or list(CONFIGS)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, name in enumerate(names):
            out = os.path.join(tmp, f"run{i}.usda")
            summary = track_shot(args.shot, out, overrides=CONFIGS[name] or None)
            fr = evaluate_layer(out, args.truth)
            px = np.array([r.px_rmse for r in fr])
            mm = np.array([r.mm_rmse for r in fr])
            base = np.array([r.baseline_mm_rmse for r in fr])
            worse = [r.frame for r in fr if r.mm_rmse > r.baseline_mm_rmse + WORSE_TOLERANCE_MM]
            rows.append(
                (
                    name,
                    px.mean(),
                    px.max(),
                    px[-1],
                    mm.mean(),
                    mm.max(),
                    mm.mean() / base.mean(),
                    summary.seconds / summary.frames,
                    worse,
                )
            )
            print(f"done: {name}", file=sys.stderr)
    base_px = np.mean([r.baseline_px_rmse for r in fr])
    base_mm = np.mean([r.baseline_mm_rmse for r in fr])
    head = (
        "configuration",
        "px mean",
        "px worst",
        "px last",
        "mm mean",
        "mm worst",
        "mm / baseline",
        "s/frame",
        "frames worse than baseline",
    )
    if args.markdown:
        print("| " + " | ".join(head) + " |")
        print("|" + "---|" * len(head))
        for r in rows:
            print(
                f"| {r[0]} | {r[1]:.3f} | {r[2]:.3f} | {r[3]:.3f} | {r[4]:.3f} | {r[5]:.3f} | {r[6]:.3f} "
                f"| {r[7]:.3f} | {', '.join(map(str, r[8])) or 'none'} |"
            )
        print(f"| body-attached baseline | {base_px:.3f} | | | {base_mm:.3f} | | 1.000 | | |")
    else:
        for r in rows:
            print(
                f"{r[0]:40s} px {r[1]:.3f}/{r[2]:.3f}/{r[3]:.3f}  mm {r[4]:.3f}/{r[5]:.3f}  "
                f"ratio {r[6]:.3f}  {r[7]:.3f} s/frame  worse at {r[8] or 'none'}"
            )
        print(f"{'body-attached baseline':40s} px {base_px:.3f}  mm {base_mm:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
