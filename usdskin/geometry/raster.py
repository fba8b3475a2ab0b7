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
from functools import cached_property

import cv2
import numba
import numpy as np


@dataclass(frozen=True)
class Raster:
    """Per-pixel result over the window of an image of ``shape (H, W)`` that the triangles cover.

    ``window_triangle (h, w)`` int32 (-1 = empty) and ``window_barycentric (h, w, 3)``
    float32 start at pixel ``origin (row, col)``. A skin fills a fraction of its plate, so
    rasterising into its own window keeps every warp from writing (and every reader from
    scanning) full-size buffers; ``triangle``, ``barycentric`` and ``covered`` are the
    full-size images, made on first use, for callers that want them.
    """

    window_triangle: np.ndarray
    window_barycentric: np.ndarray
    origin: tuple[int, int]
    shape: tuple[int, int]

    @property
    def window(self) -> tuple[slice, slice]:
        """The window's rows and columns in the full image."""
        (r0, c0), (h, w) = self.origin, self.window_triangle.shape
        return slice(r0, r0 + h), slice(c0, c0 + w)

    @cached_property
    def triangle(self) -> np.ndarray:
        return self.crop(0, self.shape[0], 0, self.shape[1])[0]

    @cached_property
    def barycentric(self) -> np.ndarray:
        return self.crop(0, self.shape[0], 0, self.shape[1])[1]

    @property
    def covered(self) -> np.ndarray:
        return self.triangle >= 0

    def crop(self, r0: int, r1: int, c0: int, c1: int) -> tuple[np.ndarray, np.ndarray]:
        """``(triangle, barycentric)`` of rows ``r0:r1`` and columns ``c0:c1`` of the full image."""
        return (crop_window(self.window_triangle, self.origin, r0, r1, c0, c1, -1),
                crop_window(self.window_barycentric, self.origin, r0, r1, c0, c1, 0.0))


def crop_window(window: np.ndarray, origin: tuple[int, int], r0: int, r1: int, c0: int, c1: int,
                fill: float) -> np.ndarray:
    """Rows ``r0:r1``, columns ``c0:c1`` of the full image whose only non-``fill`` part is ``window``."""
    out = np.full((r1 - r0, c1 - c0) + window.shape[2:], fill, window.dtype)
    wr0, wc0 = origin
    ir0, ir1 = max(r0, wr0), min(r1, wr0 + window.shape[0])
    ic0, ic1 = max(c0, wc0), min(c1, wc0 + window.shape[1])
    if ir1 > ir0 and ic1 > ic0:
        out[ir0 - r0:ir1 - r0, ic0 - c0:ic1 - c0] = window[ir0 - wr0:ir1 - wr0, ic0 - wc0:ic1 - wc0]
    return out


def rasterize(
    corner_xy: np.ndarray, corner_depth: np.ndarray, size: tuple[int, int],
    enabled: np.ndarray | None = None,
) -> Raster:
    """Rasterise triangles given per corner, into the window they cover.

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
    xy = np.asarray(corner_xy, np.float64)
    corners = np.arange(3 * len(xy), dtype=np.int64).reshape(-1, 3)
    return rasterize_mesh(xy.reshape(-1, 2), np.asarray(corner_depth, np.float64).ravel(), corners, size,
                          enabled)


def rasterize_mesh(
    xy: np.ndarray, depth: np.ndarray, triangles: np.ndarray, size: tuple[int, int],
    enabled: np.ndarray | None = None, barycentric: bool = True,
) -> Raster:
    """:func:`rasterize` of a mesh given per vertex: ``xy (N, 2)`` pixels, ``depth (N,)``,
    ``triangles (F, 3)`` (the kernels read the corners through the triangles: gathering
    ``(F, 3, 2)`` corners first costs more than the scan on a 100k-triangle skin).
    ``barycentric=False``: only the triangles are kept (the raster's barycentrics are
    then zero), for callers that need no more."""
    width, height = int(size[0]), int(size[1])
    xy = np.ascontiguousarray(xy, np.float64)
    z = np.ascontiguousarray(depth, np.float64)
    tris = np.ascontiguousarray(triangles, np.int64)
    # non-finite corners are skipped in the scan itself
    ok = np.ones(len(tris), bool) if enabled is None else np.ascontiguousarray(enabled, bool)
    extent = np.empty(4, np.int64)
    _extent(xy, z, tris, ok, width, height, extent)
    x0, x1, y0, y1 = (int(v) for v in extent)
    h, w = max(y1 - y0 + 1, 0), max(x1 - x0 + 1, 0)
    triangle = np.full((h, w), -1, np.int32)
    bary = np.zeros((h, w, 3) if barycentric else (1, 1, 3), np.float32)
    if h and w:
        _scan(xy, z, tris, ok, triangle, bary, np.full((h, w), np.inf), y0, x0, barycentric)
    if not barycentric:
        bary = np.broadcast_to(np.zeros(3, np.float32), (h, w, 3))
    return Raster(triangle, bary, (y0, x0) if h and w else (0, 0), (height, width))


def facing_triangles(xy: np.ndarray, triangles: np.ndarray, vertex_ok: np.ndarray) -> np.ndarray:
    """``(F,)`` bool: triangles whose three vertices are ``vertex_ok`` and which wind
    clockwise in y-down pixels ``xy (N, 2)`` (a y-up world's counter-clockwise front face).

    A triangle seen from behind, or folded over in the image, must not paint. One
    compiled pass: gathering the ``(F, 3, 2)`` corners in numpy took 6 ms a warp on a
    100k-triangle skin, a third of the warp."""
    out = np.empty(len(triangles), bool)
    _facing_triangles(np.ascontiguousarray(xy, np.float64), np.ascontiguousarray(triangles, np.int64),
                      np.ascontiguousarray(vertex_ok, bool), out)
    return out


@numba.njit(cache=True, nogil=True)
def _facing_triangles(xy, tris, ok, out):  # pragma: no cover - compiled
    for t in range(tris.shape[0]):
        a, b, c = tris[t, 0], tris[t, 1], tris[t, 2]
        if not (ok[a] and ok[b] and ok[c]):
            out[t] = False
            continue
        signed = (xy[b, 0] - xy[a, 0]) * (xy[c, 1] - xy[a, 1]) - (xy[b, 1] - xy[a, 1]) * (xy[c, 0] - xy[a, 0])
        out[t] = signed < 0


@numba.njit(cache=True, nogil=True)
def _drawable(xy, z, tri):  # pragma: no cover - compiled
    """Whether the triangle of vertices ``tri`` has finite corners, depths and a
    non-degenerate area; and the area."""
    a, b, c = tri[0], tri[1], tri[2]
    area = (xy[b, 0] - xy[a, 0]) * (xy[c, 1] - xy[a, 1]) - (xy[b, 1] - xy[a, 1]) * (xy[c, 0] - xy[a, 0])
    good = np.isfinite(area) and np.isfinite(z[a] + z[b] + z[c]) and abs(area) > 1e-12
    return good, area


@numba.njit(cache=True, nogil=True)
def _extent(xy, z, tris, ok, width, height, out):  # pragma: no cover - compiled
    """``(x0, x1, y0, y1)`` of the pixel centres any drawable triangle's bounding box holds
    (inclusive, clipped to the image; ``x1 < x0`` when there are none)."""
    x0, y0, x1, y1 = width, height, -1, -1
    for t in range(tris.shape[0]):
        if not ok[t] or not _drawable(xy, z, tris[t])[0]:
            continue
        a, b, c = tris[t, 0], tris[t, 1], tris[t, 2]
        x0 = min(x0, max(int(np.ceil(min(xy[a, 0], xy[b, 0], xy[c, 0]) - 0.5)), 0))
        x1 = max(x1, min(int(np.floor(max(xy[a, 0], xy[b, 0], xy[c, 0]) - 0.5)), width - 1))
        y0 = min(y0, max(int(np.ceil(min(xy[a, 1], xy[b, 1], xy[c, 1]) - 0.5)), 0))
        y1 = max(y1, min(int(np.floor(max(xy[a, 1], xy[b, 1], xy[c, 1]) - 0.5)), height - 1))
    out[0], out[1], out[2], out[3] = x0, x1, y0, y1


@numba.njit(cache=True, nogil=True)
def _scan(xy, z, tris, ok, triangle, bary, zbuf, oy, ox, write_bary):  # pragma: no cover - compiled
    """Every enabled triangle over the pixel centres in its bounding box, nearest kept.

    The buffers hold the window of the image from pixel ``(oy, ox)``. Compiled: a
    production skin has ~100k triangles of a few pixels each, where per-triangle work in
    numpy costs more than the pixels themselves. Ties in depth go to the later triangle.
    """
    height, width = zbuf.shape
    for t in range(tris.shape[0]):
        if not ok[t]:
            continue
        good, area = _drawable(xy, z, tris[t])
        if not good:
            continue
        i0, i1, i2 = tris[t, 0], tris[t, 1], tris[t, 2]
        ax, ay = xy[i0, 0] - ox, xy[i0, 1] - oy
        bx, by = xy[i1, 0] - ox, xy[i1, 1] - oy
        cx, cy = xy[i2, 0] - ox, xy[i2, 1] - oy
        z0, z1, z2 = z[i0], z[i1], z[i2]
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
                depth = w0 * z0 + w1 * z1 + w2 * z2
                if depth <= zbuf[py, px]:
                    zbuf[py, px] = depth
                    triangle[py, px] = t
                    if write_bary:
                        bary[py, px, 0] = w0
                        bary[py, px, 1] = w1
                        bary[py, px, 2] = w2


def interpolate(raster: Raster, corner_values: np.ndarray, window: bool = False
                ) -> tuple[np.ndarray, np.ndarray]:
    """Interpolate per-corner values ``(F, 3, C)`` at the covered pixels.

    Returns ``(values (M, C), flat pixel indices (M,))`` of the ``M`` covered pixels, in
    the full image (``window``: in the raster's window).
    """
    flat_tri = raster.window_triangle.ravel()
    pix = np.flatnonzero(flat_tri >= 0)
    cv = np.asarray(corner_values, np.float64)
    flat = np.ascontiguousarray(cv.reshape(cv.shape[0], 3, -1))
    vals = np.empty((len(pix), flat.shape[2]))
    _mix_at(pix, flat_tri, raster.window_barycentric.reshape(-1, 3), flat, vals)
    vals = vals.reshape((len(pix),) + cv.shape[2:])
    if not window and pix.size:
        rows, cols = np.divmod(pix, raster.window_triangle.shape[1])
        pix = (rows + raster.origin[0]) * raster.shape[1] + cols + raster.origin[1]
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
def _mix_at(pix, flat_tri, flat_beta, corner_values, out):  # pragma: no cover - compiled
    """:func:`_mix` at the pixels ``pix`` of flat raster arrays (no gathered copies)."""
    for m in range(pix.shape[0]):
        p = pix[m]
        t = flat_tri[p]
        b0, b1, b2 = np.float64(flat_beta[p, 0]), np.float64(flat_beta[p, 1]), np.float64(flat_beta[p, 2])
        for c in range(out.shape[1]):
            out[m, c] = (b0 * corner_values[t, 0, c] + b1 * corner_values[t, 1, c]
                         + b2 * corner_values[t, 2, c])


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
    out = np.zeros(raster.shape, np.float32)
    out[raster.window] = warp_window(raster, corner_texel, texture)
    return out


def warp_window(raster: Raster, corner_texel: np.ndarray, texture: np.ndarray) -> np.ndarray:
    """:func:`warp_texture` over the raster's window only: ``(h, w)`` float32."""
    h, w = raster.window_triangle.shape
    out = np.zeros(h * w, np.float32)
    vals, pix = interpolate(raster, corner_texel, window=True)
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
