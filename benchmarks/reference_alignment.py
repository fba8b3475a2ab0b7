"""What each stage of the registration step buys, on a shot whose reference is off the body.

    python benchmarks/reference_alignment.py SHOT.usda TRUTH_DIR [--slide MM ...]

Runs the two stages of :mod:`usdskin.registration.reference_alignment` on the first frame of the shot's
first request, as ``usdskin track`` does, and prints the reference's error against the truth
(3D RMSE and worst over all vertices, mm; 2D RMSE by the shot camera, px) as authored, after
the rigid 3D stage and after the plate stage. Each ``--slide MM`` adds a row pair: the 3D fit
slid MM mm along the body's long axis and put back on the body (what a body shape that leaves
the slide free would leave), then the plate stage from there. docs/studio-shots.md quotes it.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from usdskin.evaluation.scoring import Truth
from usdskin.geometry.body_surface import BodySurface
from usdskin.geometry.refine import refine_skin
from usdskin.media.texture import load_texture
from usdskin.registration.reference_alignment import align_in_plate, align_to_body, slide_reach_px
from usdskin.runs.run_record import flow_backend, read_requests
from usdskin.tracking.tracker import FrameInput, SkinMesh, body_coordinates


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("shot")
    ap.add_argument("truth")
    ap.add_argument("--slide", type=float, action="append", default=[], metavar="MM")
    args = ap.parse_args(argv)
    reader, requests = read_requests(args.shot)
    req = requests[0]
    truth = Truth.load(args.truth)
    true = truth.skin[0]
    mm = truth.mm_per_unit
    size = req.plates.check()
    first = req.frames[0]
    cam = reader.camera(req.camera_path, first, size)
    rest = reader.skin_world_points(req, first)
    body = BodySurface(reader.body_points(req, first), req.body_triangles)
    texture = load_texture(req.texture_asset.absolute, req.texture_space)
    fin = FrameInput(first, cam, body, req.plates.read(first))
    backend = flow_backend(req.config.at_plate_size(*size))
    off_body = float(body_coordinates(body, rest)[2].max())
    extent = float(np.ptp(rest, axis=0).max())

    def row(name: str, points: np.ndarray, seconds: float | None = None) -> None:
        d = np.linalg.norm(points[:len(true)] - true, axis=1) * mm
        px = np.linalg.norm(cam.project(points[:len(true)])[0] - cam.project(true)[0], axis=1)
        took = f"  ({seconds:.1f} s)" if seconds is not None else ""
        rms_mm, rms_px = np.sqrt(np.mean(d**2)), np.sqrt(np.mean(px**2))
        print(f"| {name} | {rms_mm:.4f} / {d.max():.4f} | {rms_px:.3f} |{took}")

    def plate(points: np.ndarray, label: str, reach_mm: float) -> None:
        fine = refine_skin(points, req.skin.triangulation.triangles, texture.st_to_texel(req.skin.corner_st),
                           cam.project(points)[0], body, req.config.refine_edge)
        uv = cam.project(fine.points)[0]
        skin = SkinMesh(fine.points, fine.triangles, fine.corner_texel, uv)
        t = time.perf_counter()
        fit = align_in_plate(req.config, skin, texture.image, fin, backend,
                             slide_reach_px(reach_mm / mm, extent, uv))
        kept = "kept" if fit.kept else "not kept: the 3D fit stays"
        row(f"{label} (agreement {fit.start_agreement:.3f} -> {fit.agreement:.3f}, {kept})", fit.points,
            time.perf_counter() - t)

    print("| reference at the first frame | 3D RMSE / worst (mm) | 2D RMSE (px) |")
    print("| --- | --- | --- |")
    row(f"as authored (worst vertex {off_body * mm:.2f} mm off the body)", rest)
    t = time.perf_counter()
    fit = align_to_body(rest, body)
    row(f"after the 3D stage ({fit.passes} ICP passes; residual {fit.residual * mm:.2g} mm)", fit.points,
        time.perf_counter() - t)
    plate(fit.points, "after the plate stage too", off_body * mm)
    v = body.vertices - body.vertices.mean(axis=0)
    axis = np.linalg.eigh(v.T @ v)[1][:, -1]
    for slide in args.slide:
        tri, bary, _ = body_coordinates(body, fit.points + axis * slide / mm)
        slid = body.points_at(tri, bary)
        row(f"the 3D fit slid {slide:g} mm along the body's axis", slid)
        plate(slid, "... after the plate stage", off_body * mm + abs(slide))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
