"""Triangle rasterisation with a z-buffer, and the atlas warp ``f`` that synthesises ``I*_t``.

Algorithm 1, line 5: the reference texture is warped onto the plate at the predicted
points ``u*_t`` with barycentric interpolation over the skin triangles. Hidden skin must
not paint over visible skin, so each pixel keeps the nearest triangle (a z-buffer).
Barycentrics are affine in the image, as in the paper; the skin's triangles are a few
pixels wide, where perspective correction is far below a pixel.

Coordinates are pixels ``(x, y)`` from the top-left corner; a pixel is covered when its
centre ``(c + 0.5, r + 0.5)`` lies inside a triangle.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba
import numpy as np


@dataclass(frozen=True)
class Raster:
    """Per-pixel result: ``triangle (H, W)`` int32 (-1 = empty), ``barycentric (H, W, 3)`` float32."""

    triangle: np.ndarray
    barycentric: np.ndarray

    @property
    def covered(self) -> np.ndarray:
        return self.triangle >= 0


def rasterize(
    corner_xy: np.ndarray, corner_depth: np.ndarray, size: tuple[int, int],
    enabled: np.ndarray | None = None,
) -> Raster:
    """Rasterise triangles given per corner.

    Parameters
    ----------
    corner_xy : (F, 3, 2) float
        Corner positions in pixels.
    corner_depth : (F, 3) float
        Corner depths (smaller is nearer); interpolated affinely for the z-test.
    size : (width, height)
        Raster size in pixels.
    enabled : (F,) bool, optional
        Triangles to draw (others are skipped, e.g. back-facing or not visible).
    """
    width, height = int(size[0]), int(size[1])
    xy = np.ascontiguousarray(corner_xy, np.float64)
    z = np.ascontiguousarray(corner_depth, np.float64)
    ok = np.all(np.isfinite(xy), axis=(1, 2)) & np.all(np.isfinite(z), axis=1)
    if enabled is not None:
        ok &= np.asarray(enabled, bool)
    triangle = np.full((height, width), -1, np.int32)
    bary = np.zeros((height, width, 3), np.float32)
    _scan(xy, z, ok, triangle, bary, np.full((height, width), np.inf))
    return Raster(triangle, bary)


@numba.njit(cache=True, nogil=True)
def _scan(xy, z, ok, triangle, bary, zbuf):  # pragma: no cover - compiled
    """Every enabled triangle over the pixel centres in its bounding box, nearest kept.

    Compiled: a production skin has ~100k triangles of a few pixels each, where
    per-triangle work in numpy costs more than the pixels themselves. Ties in depth go
    to the later triangle.
    """
    height, width = zbuf.shape
    for t in range(xy.shape[0]):
        if not ok[t]:
            continue
        ax, ay = xy[t, 0, 0], xy[t, 0, 1]
        bx, by = xy[t, 1, 0], xy[t, 1, 1]
        cx, cy = xy[t, 2, 0], xy[t, 2, 1]
        area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        if abs(area) <= 1e-12:
            continue
        x0 = max(int(np.ceil(min(ax, bx, cx) - 0.5)), 0)
        x1 = min(int(np.floor(max(ax, bx, cx) - 0.5)), width - 1)
        y0 = max(int(np.ceil(min(ay, by, cy) - 0.5)), 0)
        y1 = min(int(np.floor(max(ay, by, cy) - 0.5)), height - 1)
        inv = 1.0 / area
        for py in range(y0, y1 + 1):
            qy = py + 0.5
            for px in range(x0, x1 + 1):
                qx = px + 0.5
                w1 = ((qx - ax) * (cy - ay) - (qy - ay) * (cx - ax)) * inv
                w2 = ((bx - ax) * (qy - ay) - (by - ay) * (qx - ax)) * inv
                w0 = 1.0 - w1 - w2
                if w0 < -1e-9 or w1 < -1e-9 or w2 < -1e-9:
                    continue
                depth = w0 * z[t, 0] + w1 * z[t, 1] + w2 * z[t, 2]
                if depth <= zbuf[py, px]:
                    zbuf[py, px] = depth
                    triangle[py, px] = t
                    bary[py, px, 0] = w0
                    bary[py, px, 1] = w1
                    bary[py, px, 2] = w2


def interpolate(raster: Raster, corner_values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Interpolate per-corner values ``(F, 3, C)`` at the covered pixels.

    Returns ``(values (M, C), flat pixel indices (M,))`` of the ``M`` covered pixels.
    """
    flat_tri = raster.triangle.ravel()
    pix = np.flatnonzero(flat_tri >= 0)
    tri = flat_tri[pix]
    w = raster.barycentric.reshape(-1, 3)[pix].astype(np.float64)
    vals = np.einsum("mk,mkc->mc", w, np.asarray(corner_values, np.float64)[tri])
    return vals, pix


def warp_texture(raster: Raster, corner_texel: np.ndarray, texture: np.ndarray) -> np.ndarray:
    """Synthesise ``I*``: sample ``texture`` at the atlas position of every covered pixel.

    Parameters
    ----------
    raster : Raster
        Coverage of the skin triangles on the plate.
    corner_texel : (F, 3, 2) float
        Each triangle corner's position in the texture, in texture pixels (top-left origin).
    texture : (Ht, Wt) float32
        The reference atlas ``𝕀``, grey.

    Returns
    -------
    (H, W) float32 image; uncovered pixels are 0 (use ``raster.covered``).
    """
    h, w = raster.triangle.shape
    out = np.zeros(h * w, np.float32)
    vals, pix = interpolate(raster, corner_texel)
    if pix.size:
        out[pix] = sample_image(texture, vals)
    return out.reshape(h, w)


def sample_image(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples of a single-channel ``image`` at pixel positions ``xy (M, 2)``.

    Pixel centres are at ``(c + 0.5, r + 0.5)``; borders are clamped. The points are
    laid out in rows for ``cv2.remap``, which refuses maps wider than 32767.
    """
    m = len(xy)
    width = 4096
    rows = -(-m // width)
    pad = rows * width - m
    mx = np.pad(xy[:, 0] - 0.5, (0, pad)).astype(np.float32).reshape(rows, width)
    my = np.pad(xy[:, 1] - 0.5, (0, pad)).astype(np.float32).reshape(rows, width)
    out = cv2.remap(np.asarray(image, np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.ravel()[:m]
