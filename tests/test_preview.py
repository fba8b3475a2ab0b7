"""``usdskin preview``: one QC image per frame and a contact sheet, read back through
OpenImageIO and checked against the plates and an independent projection (``Gf.Camera``)."""

from __future__ import annotations

import os

import cv2
import numpy as np
import OpenImageIO as oiio
from conftest import CAMERA, FIRST_FRAME, LAST_FRAME, SHOT_PARAMS, TRACKED, Cli, Tracked
from pxr import Gf, Usd, UsdGeom

from usdskin.errors import EXIT_OK, EXIT_SHOT
from usdskin.evaluation.preview import write_preview

FRAMES = list(range(FIRST_FRAME, LAST_FRAME + 1))
#: Plates up to 512 px are drawn at twice their size (documented in usdskin.evaluation.preview).
SCALE = 2
NAME = TRACKED.strip("/").replace("/", "_")


def read(path: str) -> np.ndarray:
    inp = oiio.ImageInput.open(path)
    assert inp is not None, oiio.geterror()
    try:
        spec = inp.spec()
        px = inp.read_image(0, 0, 0, spec.nchannels, oiio.FLOAT)
    finally:
        inp.close()
    return np.asarray(px, np.float32).reshape(spec.height, spec.width, spec.nchannels)


def plate_grey(path: str) -> np.ndarray:
    """A scene-linear EXR plate as display-encoded (sRGB) Rec. 709 luma, (H, W)."""
    lin = np.clip(read(path)[..., :3], 0.0, 1.0)
    srgb = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * np.power(lin, 1 / 2.4) - 0.055)
    return (srgb @ np.array([0.2126, 0.7152, 0.0722])).astype(np.float32)


def projected(stage: Usd.Stage, frame: int, size: tuple[int, int]) -> np.ndarray:
    """Tracked vertices on the plate, pixels (u, v) from the top-left, by Gf's own camera."""
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(TRACKED))
    world = mesh.ComputeLocalToWorldTransform(frame)
    frustum = UsdGeom.Camera(stage.GetPrimAtPath(CAMERA)).GetCamera(frame).frustum
    to_ndc = frustum.ComputeViewMatrix() * frustum.ComputeProjectionMatrix()
    w, h = size
    uv = []
    for p in mesh.GetPointsAttr().Get(frame):
        ndc = to_ndc.Transform(world.Transform(Gf.Vec3d(p)))
        uv.append(((ndc[0] + 1) / 2 * w, (1 - ndc[1]) / 2 * h))
    return np.array(uv)


def chroma(img: np.ndarray) -> np.ndarray:
    """max - min over RGB: 0 on a grey plate, large on the coloured overlay."""
    return img[..., :3].max(axis=2) - img[..., :3].min(axis=2)


def test_preview_writes_a_png_per_frame_and_a_contact_sheet(cli: Cli, tracked: Tracked, tmp_path) -> None:
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    runs = [cli.inproc("preview", tracked.output, "-o", a),
            cli.run_script("preview", tracked.output, "-o", b)]
    for r, folder in zip(runs, (a, b), strict=True):
        assert r.code == EXIT_OK, r.err
        sheet = os.path.join(folder, "contact_sheet.png")
        assert r.out == f"wrote previews to {folder} (contact sheet {sheet})\n"
    names = sorted([f"{NAME}.{f:04d}.png" for f in FRAMES] + ["contact_sheet.png"])
    assert sorted(os.listdir(a)) == sorted(os.listdir(b)) == names
    size = (SHOT_PARAMS["width"] * SCALE, SHOT_PARAMS["height"] * SCALE)
    for f in FRAMES:
        img = read(os.path.join(a, f"{NAME}.{f:04d}.png"))
        assert img.shape == (size[1], size[0], 3), f
        assert np.array_equal(img, read(os.path.join(b, f"{NAME}.{f:04d}.png"))), f  # deterministic
    sheet = read(os.path.join(a, "contact_sheet.png"))
    assert sheet.ndim == 3 and sheet.shape[2] == 3 and min(sheet.shape[:2]) >= 64
    assert (chroma(sheet) > 0.2).any(), "the contact sheet shows the overlay"


def test_overlay_at_the_tracked_vertices_and_the_plate_elsewhere(tracked: Tracked, tmp_path) -> None:
    write_preview(tracked.output, str(tmp_path))
    stage = Usd.Stage.Open(tracked.output)
    w, h = SHOT_PARAMS["width"], SHOT_PARAMS["height"]
    for k, f in enumerate(FRAMES):
        img = read(str(tmp_path / f"{NAME}.{f:04d}.png"))
        c = chroma(img)
        uv = projected(stage, f, (w, h)) * SCALE
        inner = (uv >= 2).all(axis=1) & (uv < [w * SCALE - 2, h * SCALE - 2]).all(axis=1)
        on = np.isfinite(uv).all(axis=1) & inner
        assert on.mean() > 0.9, f
        cols, rows = np.floor(uv[on]).astype(int).T
        near = np.array([c[r - 2:r + 3, q - 2:q + 3].max() for q, r in zip(cols, rows, strict=True)])
        missing = np.mean(near <= 0.2)
        assert missing < 0.05, f"frame {f}: no overlay at {missing:.0%} of the vertices"
        # far from every vertex: the plate itself, display-encoded grey, resized like the preview
        seeds = np.full(c.shape, 255, np.uint8)
        seeds[rows, cols] = 0
        far = cv2.distanceTransform(seeds, cv2.DIST_L2, 5) > 12 * SCALE
        assert far.mean() > 0.3, f
        assert c[far].max() < 0.03, f"frame {f}: colour far from the mesh"
        plate = cv2.resize(plate_grey(tracked.shot.plates[k]), (w * SCALE, h * SCALE),
                           interpolation=cv2.INTER_LINEAR)
        diff = np.abs(img[..., 1] - plate)
        assert diff[far].mean() < 0.02, f
        assert diff[~far].mean() > 5 * diff[far].mean(), f  # and differs from it near the mesh


def test_every_nth_frame(tracked: Tracked, tmp_path) -> None:
    sheet = write_preview(tracked.output, str(tmp_path), every=2)
    assert sheet == str(tmp_path / "contact_sheet.png")
    assert sorted(os.listdir(tmp_path)) == sorted(
        [f"{NAME}.{f:04d}.png" for f in FRAMES[::2]] + ["contact_sheet.png"])


def test_a_layer_without_a_tracked_prim(cli: Cli, tracked: Tracked, tmp_path) -> None:
    runs = cli.both("preview", tracked.shot.shot, "-o", tmp_path / "p")
    for r in runs:
        assert r.code == EXIT_SHOT, r.err
        assert r.message.startswith("usdskin: error: ") and "no tracked skin prim" in r.message, r.err
        assert tracked.shot.shot in r.message
        assert "Traceback" not in r.err
    assert runs[0].message == runs[1].message
