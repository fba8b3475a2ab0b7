"""How fast and how far the skin slides in the image, measured from a shot's truth.

The tracker's hard cases are measured in plate pixels, not in mm: how far the visible
skin moves between two frames relative to where the body alone would carry it (the
*step*, what a registration must capture), how far it has moved from there in all (the
*accumulated slide*, what the body-attached baseline misses) and how often it goes there
and back (the *cycles*, over which a bias would accumulate). Each is computed from the
truth arrays: ``uv_px`` against the contract projection of ``body_attached_world`` by the
same frame's camera. Numpy only.

``python -m usdskin.synthetic.slide_stats TRUTH_DIR`` prints them for a truth folder.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SlideStats:
    """Per-frame image-space slide of the visible skin (px); frame 0 is the reference.

    step_max_px ``(T,)``: largest change of the slide since the previous frame over the
    vertices visible in both (0 at frame 0). motion_max_px ``(T,)``: largest image motion
    ``|uv[k] - uv[k-1]|`` of those vertices (the step plus what the body and camera add).
    slide_max_px, slide_rms_px ``(T,)``: largest and RMS slide over the vertices visible
    at the frame (the body-attached baseline's ∞-norm and RMSE). cycles: how many times
    the RMS slide rises through half its largest value (one per blink or flex).
    """

    step_max_px: np.ndarray
    motion_max_px: np.ndarray
    slide_max_px: np.ndarray
    slide_rms_px: np.ndarray
    cycles: int

    def lines(self) -> list[str]:
        """A short text report (what ``SLIDE.txt`` and the command print)."""
        k_step, k_far = int(np.argmax(self.step_max_px)), int(np.argmax(self.slide_max_px))
        return [
            f"max per-frame slide step: {self.step_max_px[k_step]:.2f} px (frame {k_step + 1})",
            f"max per-frame image motion: {self.motion_max_px.max():.2f} px",
            f"max accumulated slide: {self.slide_max_px[k_far]:.2f} px (frame {k_far + 1})",
            f"max RMS accumulated slide: {self.slide_rms_px.max():.2f} px "
            f"(frame {int(np.argmax(self.slide_rms_px)) + 1})",
            f"cycles: {self.cycles}",
        ]


def count_cycles(signal: np.ndarray) -> int:
    """Upward crossings of half of ``signal``'s largest value (``signal`` starts at 0)."""
    s = np.asarray(signal, np.float64)
    if s.size < 2 or s.max() <= 0:
        return 0
    above = s > 0.5 * s.max()
    return int(np.count_nonzero(above[1:] & ~above[:-1]) + int(above[0]))


def slide_stats(uv: np.ndarray, uv_body: np.ndarray, visible: np.ndarray) -> SlideStats:
    """:class:`SlideStats` of true ``uv (T, N, 2)``, body-attached ``uv_body (T, N, 2)`` (px)
    and ``visible (T, N)``."""
    slide = np.asarray(uv, np.float64) - np.asarray(uv_body, np.float64)
    vis = np.asarray(visible, bool)
    dist = np.linalg.norm(slide, axis=2)
    t = len(dist)
    step, motion = np.zeros(t), np.zeros(t)
    far, rms = np.zeros(t), np.zeros(t)
    for k in range(t):
        if vis[k].any():
            far[k] = dist[k, vis[k]].max()
            rms[k] = float(np.sqrt(np.mean(dist[k, vis[k]] ** 2)))
        both = vis[k] & vis[k - 1] if k else np.zeros_like(vis[k])
        if both.any():
            step[k] = np.linalg.norm(slide[k, both] - slide[k - 1, both], axis=1).max()
            motion[k] = np.linalg.norm(uv[k, both] - uv[k - 1, both], axis=1).max()
    return SlideStats(step, motion, far, rms, count_cycles(rms))


def slide_stats_of_folder(truth_dir: str) -> SlideStats:
    """:func:`slide_stats` of a truth folder (its cameras project the body-attached points)."""
    from usdskin.evaluation.scoring import Truth

    truth = Truth.load(truth_dir)
    uv_body = np.stack([cam.project(g)[0] for cam, g in zip(truth.cameras, truth.body_attached,
                                                              strict=True)])
    return slide_stats(truth.uv, uv_body, truth.visible)


def main(argv: list[str] | None = None) -> int:
    """Print the slide statistics of each truth folder named on the command line."""
    from usdskin.errors import UsdSkinError

    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        print("usage: python -m usdskin.synthetic.slide_stats TRUTH_DIR...", file=sys.stderr)
        return 2
    for folder in argv:
        try:
            stats = slide_stats_of_folder(folder)
        except UsdSkinError as exc:
            print(f"slide_stats: error: {exc}", file=sys.stderr)
            return exc.exit_code
        print(folder)
        print("\n".join("  " + line for line in stats.lines()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
