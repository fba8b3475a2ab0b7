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
    # non-finite corners are skipped in the scan itself
    ok = np.ones(len(xy), bool) if enabled is None else np.ascontiguousarray(enabled, bool)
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
        if not (np.isfinite(area) and np.isfinite(z[t, 0] + z[t, 1] + z[t, 2])) or abs(area) <= 1e-12:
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
    vals = mix_corners(flat_tri[pix], raster.barycentric.reshape(-1, 3)[pix], corner_values)
    return vals, pix


def mix_corners(tri: np.ndarray, beta: np.ndarray, corner_values: np.ndarray) -> np.ndarray:
    """``Σ_k beta[m, k] corner_values[tri[m], k]``: values ``(F, 3, ...)`` given per triangle
    corner, at ``M`` points with triangles ``tri (M,)`` and barycentrics ``beta (M, 3)``.

    Returns ``(M, ...)`` float64 (the trailing shape of ``corner_values``). One compiled
    pass: gathering ``(M, 3, C)`` corners for ``einsum`` costs more than the sum itself
    at the ~10⁵-10⁶ pixels a skin covers.
    """
    cv = np.asarray(corner_values, np.float64)
    tail = cv.shape[2:]
    flat = np.ascontiguousarray(cv.reshape(cv.shape[0], 3, -1))
    out = np.empty((len(tri), flat.shape[2]))
    _mix(np.ascontiguousarray(tri, np.int64), np.ascontiguousarray(beta), flat, out)
    return out.reshape((len(tri),) + tail)


def mix_vertices(tri: np.ndarray, beta: np.ndarray, triangles: np.ndarray, values: np.ndarray) -> np.ndarray:
    """:func:`mix_corners` for values ``(N, ...)`` given per vertex of ``triangles (F, 3)``
    (no ``(F, 3, ...)`` gather of the corners first)."""
    v = np.asarray(values, np.float64)
    tail = v.shape[1:]
    flat = np.ascontiguousarray(v.reshape(v.shape[0], -1))
    out = np.empty((len(tri), flat.shape[1]))
    _mix_vertices(np.ascontiguousarray(tri, np.int64), np.ascontiguousarray(beta),
                  np.ascontiguousarray(triangles, np.int64), flat, out)
    return out.reshape((len(tri),) + tail)


@numba.njit(cache=True, nogil=True)
def _mix_vertices(tri, beta, triangles, values, out):  # pragma: no cover - compiled
    for m in range(tri.shape[0]):
        t = tri[m]
        i0, i1, i2 = triangles[t, 0], triangles[t, 1], triangles[t, 2]
        b0, b1, b2 = np.float64(beta[m, 0]), np.float64(beta[m, 1]), np.float64(beta[m, 2])
        for c in range(out.shape[1]):
            out[m, c] = b0 * values[i0, c] + b1 * values[i1, c] + b2 * values[i2, c]


@numba.njit(cache=True, nogil=True)
def _mix(tri, beta, corner_values, out):  # pragma: no cover - compiled
    for m in range(tri.shape[0]):
        t = tri[m]
        b0, b1, b2 = np.float64(beta[m, 0]), np.float64(beta[m, 1]), np.float64(beta[m, 2])
        for c in range(out.shape[1]):
            out[m, c] = (b0 * corner_values[t, 0, c] + b1 * corner_values[t, 1, c]
                         + b2 * corner_values[t, 2, c])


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
