"""Seconds per frame of each pipeline stage, side by side, on a 1024² shot with a ~50k-vertex skin.

    python benchmarks/speed.py [--frames 100] [--paper-frames 3] [--work DIR] [--markdown]

Makes (once, cached in ``--work``) a synthetic finger shot at 1024×1024 with the project's
own generator, subdivides its reference skin mesh to about 50,000 vertices (new vertices
put back on the body), then runs each configuration in its own subprocess (so each
reports its own peak RSS) and prints, per configuration, the median over the frames of
each stage's seconds in a frame, of the flow calls alone and of the frame end to end; the
median share of a frame's time spent outside the flow calls; and peak RSS:

- ``default``: the shipped defaults;
- ``fast``: ``usdskin track --preset fast`` (no internal refinement, a coarser lattice,
  registration at half resolution);
- ``paper``: the paper-faithful configuration (DeepFlow for both flows, natural-neighbour
  body map, per-vertex quasi-Newton Eq. 5), on ``--paper-frames`` frames only, since it
  takes minutes per frame; its ratio to the default is printed.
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

import numpy as np
from frame_clock import FrameClock

from usdskin.config import PRESETS

#: The configurations timed side by side: the presets of ``usdskin track --preset``.
CONFIGS = PRESETS
TARGET_VERTICES = 50_000


def make_benchmark_shot(work: str, frames: int) -> str:
    """The cached 1024² shot with a dense skin; returns its layer path."""
    from pxr import Usd, UsdGeom, Vt

    from usdskin.geometry.body_surface import BodySurface
    from usdskin.geometry.mesh import triangulate
    from usdskin.geometry.refine import subdivide
    from usdskin.synthetic import make_shot
    from usdskin.tracking.tracker import body_coordinates

    root = os.path.join(work, f"finger1k_{frames}")
    dense = os.path.join(root, "shot", "shot_dense.usda")
    if os.path.exists(dense):
        return dense
    files = make_shot(root, scene="finger", width=1024, height=1024, frames=frames, seed=0, supersample=1)
    stage = Usd.Stage.Open(files.shot)
    skin = next(p for p in stage.Traverse() if p.GetName() == "Skin")
    body = next(p for p in stage.Traverse() if p.GetName() == "Body")
    mesh = UsdGeom.Mesh(skin)
    pts = np.array(mesh.GetPointsAttr().Get(), np.float64)
    st = np.array(UsdGeom.PrimvarsAPI(skin).GetPrimvar("st").Get(), np.float64)
    tris = triangulate(mesh.GetFaceVertexCountsAttr().Get(), mesh.GetFaceVertexIndicesAttr().Get(),
                       len(pts)).triangles
    corner_st = st[tris]  # the generator's st is per vertex
    while len(pts) < TARGET_VERTICES / 2:  # 1-to-4 steps: stop at the level nearest the target
        pts, tris, corner_st = subdivide(pts, tris, corner_st)
    st = np.zeros((len(pts), 2))
    st[tris.ravel()] = corner_st.reshape(-1, 2)  # no seams in the generator's atlas: per vertex again
    # put the new vertices back on the body (world space, first frame) and into skin space
    to_world = np.array(UsdGeom.Xformable(skin).ComputeLocalToWorldTransform(1001)).T
    bmesh = UsdGeom.Mesh(body)
    b2w = np.array(bmesh.ComputeLocalToWorldTransform(1001)).T
    bpts = np.array(bmesh.GetPointsAttr().Get(1001), np.float64) @ b2w[:3, :3].T + b2w[:3, 3]
    btri = triangulate(bmesh.GetFaceVertexCountsAttr().Get(), bmesh.GetFaceVertexIndicesAttr().Get(),
                       len(bpts)).triangles
    surface = BodySurface(bpts, btri)
    world = pts @ to_world[:3, :3].T + to_world[:3, 3]
    t, b, _ = body_coordinates(surface, world)
    on_body = np.einsum("nk,nkc->nc", b, bpts[btri[t]])
    inv = np.linalg.inv(to_world)
    local = on_body @ inv[:3, :3].T + inv[:3, 3]
    mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(local.astype(np.float32)))
    mesh.GetFaceVertexCountsAttr().Set(Vt.IntArray.FromNumpy(np.full(len(tris), 3, np.int32)))
    mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(tris.astype(np.int32).ravel()))
    UsdGeom.PrimvarsAPI(skin).GetPrimvar("st").Set(Vt.Vec2fArray.FromNumpy(st.astype(np.float32)))
    lo, hi = local.min(0), local.max(0)
    mesh.GetExtentAttr().Set(Vt.Vec3fArray.FromNumpy(np.array([lo, hi], np.float32)))
    stage.GetRootLayer().Export(dense)
    return dense


def run_one(shot: str, name: str, frames: int | None) -> dict:
    """Track ``shot`` with configuration ``name`` in this process; per-stage seconds."""
    from usdskin.pipeline import track_shot
    from usdskin.runs.timing import StageTimes

    times = StageTimes()
    overrides = dict(CONFIGS[name])
    if frames is not None:
        overrides["frame_range"] = (1001, 1000 + frames)
    out = os.path.join(os.path.dirname(shot), f"bench_{name}.skin.usdc")
    clock = FrameClock(times)
    track_shot(shot, out, overrides=overrides, on_frame=clock, times=times)
    frame_ends = clock.seconds
    stages = {k: statistics.median(v) for k, v in clock.stages.items()}
    # the read-ahead thread decodes ahead of the frames (all of them, on a two-frame run): its
    # median per plate, not per frame interval
    stages["plate decode"] = statistics.median(times.seconds.get("plate decode", [0.0]))
    zero = [0.0] * len(frame_ends)
    flows = [p + c for p, c in zip(clock.stages.get("predictive flow", zero),
                                   clock.stages.get("corrective flow", zero), strict=True)]
    return dict(
        name=name, frames=len(frame_ends) + 1, end_to_end=statistics.median(frame_ends),
        stages=stages, flow_calls=statistics.median(flows),
        # the "everything but the flow calls", as a share of each frame, then the median
        outside_flow=statistics.median([1.0 - f / s for f, s in zip(flows, frame_ends, strict=True)]),
        peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--paper-frames", type=int, default=3)
    ap.add_argument("--work", default=os.path.join("build", "bench"))
    ap.add_argument("--markdown", action="store_true")
    ap.add_argument("--config", action="append", choices=sorted(CONFIGS))
    ap.add_argument("--run-config", help=argparse.SUPPRESS)
    ap.add_argument("--shot", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.paper_frames < 2:
        ap.error("--paper-frames must be at least 2 (the first frame is the rest pose, not timed)")
    if args.run_config:  # child process
        frames = args.paper_frames if args.run_config == "paper" else None
        print(json.dumps(run_one(args.shot, args.run_config, frames)))
        return 0
    os.makedirs(args.work, exist_ok=True)
    t0 = time.perf_counter()
    shot = make_benchmark_shot(args.work, args.frames)
    print(f"benchmark shot: {shot} ({time.perf_counter() - t0:.0f} s to make or find)", file=sys.stderr)
    results = []
    for name in args.config or list(CONFIGS):
        cmd = [sys.executable, os.path.abspath(__file__), "--run-config", name, "--shot", shot,
               "--paper-frames", str(args.paper_frames)]
        run = subprocess.run(cmd, capture_output=True, text=True)
        if run.returncode:  # the child's own error, not a traceback of this one
            print(run.stderr.strip().splitlines()[-1] if run.stderr.strip() else f"{name} failed",
                  file=sys.stderr)
            return run.returncode
        results.append(json.loads(run.stdout.strip().splitlines()[-1]))
        print(f"done: {name}", file=sys.stderr)
    _print(results, args.markdown)
    return 0


def _print(results: list[dict], markdown: bool) -> None:
    from usdskin.runs.timing import STAGES

    stages = list(STAGES) + ["plate wait"]
    head = ["stage (s/frame, median over the frames)"] + [r["name"] for r in results]
    rows = [[s] + [f"{r['stages'].get(s, 0.0):.4f}" for r in results] for s in stages]
    rows.append(["flow calls alone"] + [f"{r['flow_calls']:.4f}" for r in results])
    rows.append(["end to end"] + [f"{r['end_to_end']:.4f}" for r in results])
    rows.append(["all but the flow calls (share)"] + [f"{100 * r['outside_flow']:.0f} %" for r in results])
    rows.append(["frames timed"] + [str(r["frames"] - 1) for r in results])
    rows.append(["peak RSS (MB)"] + [f"{r['peak_rss_mb']:.0f}" for r in results])
    default = next((r for r in results if r["name"] == "default"), None)
    if default:
        rows.append(["× the paper's 193 s"] + [f"{193.0 / r['end_to_end']:.0f}" for r in results])
        base = default["end_to_end"]
        rows.append(["ratio to default"] + [f"{r['end_to_end'] / base:.2f}" for r in results])
    if markdown:
        print("| " + " | ".join(head) + " |")
        print("|" + "---|" * len(head))
        for row in rows:
            print("| " + " | ".join(row) + " |")
    else:
        for row in [head] + rows:
            print("  ".join(f"{c:>24s}" if i == 0 else f"{c:>12s}" for i, c in enumerate(row)))


if __name__ == "__main__":
    sys.exit(main())
