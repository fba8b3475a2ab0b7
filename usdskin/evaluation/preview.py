"""QC images for people who would rather look than read.

For every drawn frame: the plate, the tracked mesh's edges over it (green where the
vertex was tracked from the plate, orange where it followed the body; through the
plates' lens distortion, so they overlay the plates as shot), and the slide of
a sparse set of vertices as yellow strokes from where the body alone would have carried
them (the first frame's skin glued to the body) to where the tracker put them, so
sliding reads at a glance. One contact sheet tiles a dozen frames of the shot.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from usdskin.errors import OutputError
from usdskin.geometry.body_surface import BodySurface
from usdskin.media.image_io import write_image
from usdskin.tracking.tracker import body_coordinates
from usdskin.usd.shot_reader import ResultReader

_TRACKED = (50, 240, 75)  # RGB, 8-bit: OpenCV draws text on 8-bit images only
_FOLLOWING = (255, 140, 25)
_TRAIL = (255, 230, 25)
_SHEET_TILES = 12


def write_preview(result: str, out_dir: str, every: int = 1) -> str:
    """Draw ``result`` (a layer written by ``usdskin track``) into ``out_dir``; returns the sheet path."""
    reader = ResultReader(result)
    tracked = reader.tracked()  # fails on a layer without a tracked prim, before any folder is made
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create preview folder {out_dir}: {exc.strerror}") from None
    sheet_frames: list[np.ndarray] = []
    for tr in tracked:
        size = tr.plates.check()
        name = tr.prim_path.strip("/").replace("/", "_")
        drawn = [f for i, f in enumerate(tr.frames) if i % max(1, every) == 0]
        tiles = set(np.linspace(0, len(drawn) - 1, min(_SHEET_TILES, len(drawn))).round().astype(int))
        first, _ = reader.points_world(tr.prim_path, tr.frames[0])
        body0 = BodySurface(reader.body_world(tr.body_path, tr.frames[0]), tr.body_triangles)
        anchor_tri, anchor_bary, _ = body_coordinates(body0, first)
        pick = np.random.default_rng(0).choice(len(first), size=min(150, len(first)), replace=False)
        for f in drawn:
            pts, vis = reader.points_world(tr.prim_path, f)
            cam = reader.camera(tr.camera_path, f, size)
            uv, _ = cam.project(pts)
            corners = reader.body_world(tr.body_path, f)[tr.body_triangles[anchor_tri]]
            glued = np.einsum("nk,nkc->nc", anchor_bary, corners)
            glued_uv, _ = cam.project(glued)
            if tr.plates.lens is not None:  # drawn over the plate as shot: re-distorted
                lens = tr.plates.lens.at(f)
                uv, glued_uv = lens.to_plate(uv), lens.to_plate(glued_uv)
            plate = tr.plates.read_original(f)
            img = _draw(plate, uv, vis, tr.edges, glued_uv, pick)
            write_image(os.path.join(out_dir, f"{name}.{f:04d}.png"), img / 255.0)
            if drawn.index(f) in tiles:
                sheet_frames.append(_label(img, str(f)))
    sheet = os.path.join(out_dir, "contact_sheet.png")
    write_image(sheet, _contact_sheet(sheet_frames) / 255.0)
    return sheet


def _draw(plate, uv, vis, edges, glued_uv, pick) -> np.ndarray:
    h, w = plate.shape
    scale = 2 if max(h, w) <= 512 else 1  # small plates drawn at 2x so lines stay legible
    grey = np.clip(np.rint(plate * 255.0), 0, 255).astype(np.uint8)
    img = cv2.resize(np.repeat(grey[..., None], 3, axis=2), (w * scale, h * scale),
                     interpolation=cv2.INTER_LINEAR)
    pts = np.round(uv * scale * 16).astype(np.int64)  # 4 fractional bits for cv2's sub-pixel lines
    ok = np.all(np.isfinite(uv), axis=1)
    vis = np.ones(len(uv), bool) if vis is None else vis
    for colour, mask in ((_FOLLOWING, ~vis), (_TRACKED, vis)):
        sel = edges[ok[edges].all(1) & mask[edges].any(1)]
        lines = [pts[e].reshape(-1, 1, 2).astype(np.int32) for e in sel]
        cv2.polylines(img, lines, False, colour, 1, cv2.LINE_AA, shift=4)
    seg = np.stack([glued_uv[pick], uv[pick]], axis=1)  # (P, 2, 2): body-glued -> tracked
    good = np.all(np.isfinite(seg), axis=(1, 2))
    lines = [np.round(t * scale * 16).astype(np.int32).reshape(-1, 1, 2) for t in seg[good]]
    cv2.polylines(img, lines, False, _TRAIL, 2, cv2.LINE_AA, shift=4)
    for p in np.round(seg[good, 1] * scale * 16).astype(np.int32):
        cv2.circle(img, (int(p[0]), int(p[1])), 2 * 16, _TRAIL, -1, cv2.LINE_AA, shift=4)
    return img


def _label(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    cv2.putText(out, text, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2, cv2.LINE_AA)
    return out


def _contact_sheet(tiles: list[np.ndarray], columns: int = 4, tile_width: int = 320) -> np.ndarray:
    if not tiles:
        return np.zeros((16, 16, 3), np.uint8)
    th = int(round(tiles[0].shape[0] * tile_width / tiles[0].shape[1]))
    small = [cv2.resize(t, (tile_width, th), interpolation=cv2.INTER_AREA) for t in tiles]
    rows = -(-len(small) // columns)
    sheet = np.zeros((rows * th, columns * tile_width, 3), np.uint8)
    for i, t in enumerate(small):
        r, c = divmod(i, columns)
        sheet[r * th:(r + 1) * th, c * tile_width:(c + 1) * tile_width] = t
    return sheet
