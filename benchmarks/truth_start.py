"""Where the registration's error comes from: its objective, or what it carries from frame to frame.

    python benchmarks/truth_start.py SHOT.usda TRUTH_DIR

Tracks the shot twice with the defaults and prints the 2D RMSE (px, over the vertices the
tracker kept) at every frame: as ``usdskin track`` runs, and with the first registration
of every frame started at the truth instead of the prediction. Started at the truth, the
error left is the objective's own (where its minimum lies: shading, noise, the lattice);
the difference between the two rows is what the tracker accumulates because it starts
each frame from the last one's result.

The truth is known at the reference's vertices (``uv_px.npy``); the tracker works on a
refined copy of the skin (:mod:`usdskin.geometry.refine`), whose added vertices get the truth's
slide in pixels, relative to each vertex's body-attached point, interpolated linearly
over the atlas from the reference's vertices (exact where the slide is affine over a
reference triangle). The start is swapped by wrapping two tracker methods for this
process only: the probe changes nothing else the tracker does.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import tempfile
from collections.abc import Iterator

import numpy as np
from scipy.interpolate import LinearNDInterpolator

from usdskin.pipeline import track_shot
from usdskin.registration import mesh_registration
from usdskin.tracking import tracker


def run(shot: str, truth_uv: np.ndarray, out: str) -> np.ndarray:
    """Per-frame 2D RMSE ``(T,)`` of one defaults run of ``shot`` written to ``out``."""
    rmse = np.zeros(len(truth_uv))

    def on_frame(prim: str, k: int, total: int, res: tracker.FrameResult) -> None:
        t = truth_uv[k - 1]
        keep = res.visible & np.all(np.isfinite(t), axis=1)
        rmse[k - 1] = float(np.sqrt(np.mean(np.sum((res.uv[keep] - t[keep]) ** 2, axis=1))))

    track_shot(shot, out, on_frame=on_frame, checkpoint_every=0)
    return rmse


@contextlib.contextmanager
def started_at_truth(truth_uv: np.ndarray) -> Iterator[None]:
    """Within the block, every frame's first registration starts at the truth."""
    state: dict[str, object] = {}
    start, step = tracker.SkinTracker.start, tracker.SkinTracker.step
    register = mesh_registration.MeshRegistrar.register

    def start_(self: tracker.SkinTracker, fin: tracker.FrameInput) -> tracker.FrameResult:
        res = start(self, fin)
        state["rest"] = (self._anchor_tri.copy(), self._anchor_bary.copy())  # the body-attached points
        state["k"] = 0
        return res

    def step_(self: tracker.SkinTracker, fin: tracker.FrameInput) -> tracker.FrameResult:
        state["k"] = int(state["k"]) + 1
        state["fin"], state["first"] = fin, True
        return step(self, fin)

    def register_(self: mesh_registration.MeshRegistrar, synthesize, plate, uv, *args, **kwargs):
        if state.pop("first", False) and self.grid is not None:
            fin = state["fin"]
            tri, bary = state["rest"]
            attached, _ = fin.camera.project(fin.body.points_at(tri, bary))
            n = truth_uv.shape[1]
            slide = truth_uv[int(state["k"])] - attached[:n]
            texel = self.grid.vertex_texel
            moved = attached + LinearNDInterpolator(texel[:n], slide)(texel)
            moved[:n] = truth_uv[int(state["k"])]
            scale = np.array([plate.shape[1] / fin.camera.width, plate.shape[0] / fin.camera.height])
            known = np.all(np.isfinite(moved), axis=1)
            uv = np.where(known[:, None], moved * scale, uv)
        return register(self, synthesize, plate, uv, *args, **kwargs)

    tracker.SkinTracker.start, tracker.SkinTracker.step = start_, step_
    mesh_registration.MeshRegistrar.register = register_
    try:
        yield
    finally:
        tracker.SkinTracker.start, tracker.SkinTracker.step = start, step
        mesh_registration.MeshRegistrar.register = register


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("shot")
    ap.add_argument("truth", help="the shot's truth folder (uv_px.npy)")
    args = ap.parse_args(argv)
    truth_uv = np.load(os.path.join(args.truth, "uv_px.npy"))
    with tempfile.TemporaryDirectory() as tmp:
        tracked = run(args.shot, truth_uv, os.path.join(tmp, "tracked.usda"))
        with started_at_truth(truth_uv):
            at_truth = run(args.shot, truth_uv, os.path.join(tmp, "at_truth.usda"))
    print("frame  tracked px  started at the truth px")
    for k, (a, b) in enumerate(zip(tracked, at_truth, strict=True), start=1):
        print(f"{k:5d}  {a:10.3f}  {b:10.3f}")
    print(f" mean  {tracked.mean():10.3f}  {at_truth.mean():10.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
