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
import numpy as np

_BUCKETS = (2, 4, 8, 16, 32, 64, 128)
_MAX_CANDIDATES = 1 << 22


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
    xy = np.asarray(corner_xy, np.float64)
    z = np.asarray(corner_depth, np.float64)
    ok = np.all(np.isfinite(xy), axis=(1, 2)) & np.all(np.isfinite(z), axis=1)
    if enabled is not None:
        ok &= np.asarray(enabled, bool)
    tri_ids = np.flatnonzero(ok)
    xy, z = xy[tri_ids], z[tri_ids]
    x0 = np.ceil(xy[:, :, 0].min(1) - 0.5).astype(np.int64)
    x1 = np.floor(xy[:, :, 0].max(1) - 0.5).astype(np.int64)
    y0 = np.ceil(xy[:, :, 1].min(1) - 0.5).astype(np.int64)
    y1 = np.floor(xy[:, :, 1].max(1) - 0.5).astype(np.int64)
    x0, y0 = np.maximum(x0, 0), np.maximum(y0, 0)
    x1, y1 = np.minimum(x1, width - 1), np.minimum(y1, height - 1)
    e1 = xy[:, 1] - xy[:, 0]
    e2 = xy[:, 2] - xy[:, 0]
    area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    keep = (x1 >= x0) & (y1 >= y0) & (np.abs(area) > 1e-12)
    extent = np.maximum(x1 - x0, y1 - y0) + 1

    zbuf = np.full(width * height, np.inf)
    parts: list[tuple[np.ndarray, ...]] = []
    lower = 0
    for k in (*_BUCKETS, None):
        sel = keep & (extent > lower) & (extent <= k if k is not None else True)
        lower = k if k is not None else lower
        idx = np.flatnonzero(sel)
        if idx.size == 0:
            continue
        if k is None:  # rare huge triangles: one at a time, exact size
            for i in idx:
                kk = int(extent[i])
                parts.extend(_candidates(np.array([i]), kk, xy, z, x0, y0, x1, y1, area, width))
            continue
        chunk = max(1, _MAX_CANDIDATES // (k * k))
        for s in range(0, idx.size, chunk):
            parts.extend(_candidates(idx[s:s + chunk], k, xy, z, x0, y0, x1, y1, area, width))

    triangle = np.full(width * height, -1, np.int32)
    bary = np.zeros((width * height, 3), np.float32)
    if parts:
        pix = np.concatenate([p[0] for p in parts])
        dep = np.concatenate([p[1] for p in parts])
        np.minimum.at(zbuf, pix, dep)
        win = dep <= zbuf[pix]
        pix = pix[win]
        triangle[pix] = tri_ids[np.concatenate([p[2] for p in parts])[win]]
        bary[pix] = np.concatenate([p[3] for p in parts])[win]
    return Raster(triangle.reshape(height, width), bary.reshape(height, width, 3))


def _candidates(idx, k, xy, z, x0, y0, x1, y1, area, width):
    """Covered pixels of triangles ``idx`` whose bounding boxes fit in ``k x k``."""
    oy, ox = np.divmod(np.arange(k * k), k)
    px = x0[idx, None] + ox[None, :]
    py = y0[idx, None] + oy[None, :]
    inbox = (px <= x1[idx, None]) & (py <= y1[idx, None])
    cx, cy = px + 0.5, py + 0.5
    a, b, c = xy[idx, 0], xy[idx, 1], xy[idx, 2]
    inv = 1.0 / area[idx, None]
    w1 = ((cx - a[:, None, 0]) * (c[:, None, 1] - a[:, None, 1])
          - (cy - a[:, None, 1]) * (c[:, None, 0] - a[:, None, 0])) * inv
    w2 = ((b[:, None, 0] - a[:, None, 0]) * (cy - a[:, None, 1])
          - (b[:, None, 1] - a[:, None, 1]) * (cx - a[:, None, 0])) * inv
    w0 = 1.0 - w1 - w2
    eps = -1e-9
    inside = inbox & (w0 >= eps) & (w1 >= eps) & (w2 >= eps)
    rows, cols = np.nonzero(inside)
    if rows.size == 0:
        return []
    w = np.stack([w0[rows, cols], w1[rows, cols], w2[rows, cols]], axis=1)
    tri = idx[rows]
    depth = np.einsum("ij,ij->i", w, z[tri])
    pix = py[rows, cols] * width + px[rows, cols]
    return [(pix, depth, tri, w.astype(np.float32))]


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
