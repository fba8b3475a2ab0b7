"""The reference atlas ``𝕀``: loaded (single file or ``<UDIM>`` tiles) or baked from a plate.

Atlas coordinates ``st`` have their origin at the bottom-left (USD); texture pixels at the
top-left. UDIM tiles are laid out in one mosaic so that the map from ``st`` to texels stays
affine: tile ``1001 + u + 10 v`` occupies columns ``u`` and row ``rows - 1 - v``.
"""

from __future__ import annotations

import glob
import os
import re
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from usdskin.errors import MediaError
from usdskin.geometry.raster import interpolate, rasterize, sample_image
from usdskin.media.image_io import read_grey

if TYPE_CHECKING:
    from usdskin.media.colour import ColourSpace

_UDIM = re.compile(r"<UDIM>", re.IGNORECASE)


@dataclass(frozen=True)
class Texture:
    """A grey atlas ``image (Ht, Wt)`` float32 and the size of one ``st`` unit in texels."""

    image: np.ndarray
    tile_width: int
    tile_height: int
    rows: int = 1

    def st_to_texel(self, st: np.ndarray) -> np.ndarray:
        """Atlas coordinates ``(..., 2)`` to texel positions ``(..., 2)`` (top-left origin)."""
        st = np.asarray(st, np.float64)
        x = st[..., 0] * self.tile_width
        y = (self.rows - st[..., 1]) * self.tile_height
        return np.stack([x, y], axis=-1)


def load_texture(path: str, space: ColourSpace | None = None) -> Texture:
    """Read the atlas at ``path`` (``<UDIM>`` allowed) as display-encoded grey; ``space``:
    its colour space when one was named (:mod:`usdskin.media.colour`)."""
    if not _UDIM.search(path):
        img = read_grey(path, "texture", space)
        return Texture(img, img.shape[1], img.shape[0], 1)
    tiles: dict[tuple[int, int], np.ndarray] = {}
    pattern = _UDIM.sub("[1-9][0-9][0-9][0-9]", path)
    for f in sorted(glob.glob(pattern)):
        m = re.search(r"(\d{4})(?!.*\d{4})", os.path.basename(f))
        if not m:
            continue
        n = int(m.group(1)) - 1001
        tiles[(n % 10, n // 10)] = read_grey(f, "texture tile", space)
    if not tiles:
        raise MediaError(f"texture not found: no UDIM tiles match {path}")
    shapes = {t.shape for t in tiles.values()}
    if len(shapes) != 1:
        raise MediaError(f"texture UDIM tiles of {path} differ in size: {sorted(shapes)}")
    th, tw = shapes.pop()
    cols = max(u for u, _ in tiles) + 1
    rows = max(v for _, v in tiles) + 1
    mosaic = np.zeros((rows * th, cols * tw), np.float32)
    for (u, v), img in tiles.items():
        r = rows - 1 - v
        mosaic[r * th:(r + 1) * th, u * tw:(u + 1) * tw] = img
    return Texture(mosaic, tw, th, rows)


def bake_texture(
    corner_st: np.ndarray, corner_uv: np.ndarray, corner_depth: np.ndarray, plate: np.ndarray,
    size: tuple[int, int], enabled: np.ndarray | None = None,
) -> Texture:
    """Bake an atlas by projecting ``plate`` onto the skin's charts.

    Parameters
    ----------
    corner_st : (F, 3, 2)
        Atlas coordinates of each triangle corner.
    corner_uv : (F, 3, 2)
        Each corner's position on the plate, pixels.
    corner_depth : (F, 3)
        Unused for the atlas raster (charts do not overlap) but keeps hidden triangles out.
    plate : (H, W) float32
        The plate to bake from (display-encoded grey).
    size : (width, height)
        Atlas size in texels.
    enabled : (F,) bool, optional
        Triangles visible on the plate; the others get the nearest baked texel.
    """
    from scipy.ndimage import distance_transform_edt

    tw, th = int(size[0]), int(size[1])
    tex = Texture(np.zeros((th, tw), np.float32), tw, th, 1)
    xy = tex.st_to_texel(corner_st)
    raster = rasterize(xy, np.zeros(corner_st.shape[:2]), (tw, th), enabled=enabled)
    uv, pix = interpolate(raster, corner_uv)
    img = np.zeros(th * tw, np.float32)
    known = np.zeros(th * tw, bool)
    if pix.size:
        img[pix] = sample_image(plate, uv)
        known[pix] = True
    if not known.any():
        raise MediaError("cannot bake a texture: no skin triangle is visible on the first plate")
    img, known = img.reshape(th, tw), known.reshape(th, tw)
    _, (ri, ci) = distance_transform_edt(~known, return_indices=True)
    img = img[ri, ci]
    return Texture(img, tw, th, 1)
