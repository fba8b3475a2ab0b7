"""Split the skin's triangles until the atlas warp can follow the curved body.

``I*_t`` is the atlas warped affinely over each skin triangle (:mod:`usdskin.geometry.raster`).
The plate shows the skin on a curved body in perspective, which is affine only over a
small patch: with triangles 30 px wide the warped atlas is off by a fraction of a pixel
inside every triangle, and the registration reads that as slide. The tracker therefore
works on a finer copy of the skin: 1-to-4 midpoint splits until the median edge is at
most ``max_edge_px`` on the first plate, every new vertex put back on the body. The
original vertices keep their indices (``0 .. N-1``), so the result is the first ``N``
rows; the atlas positions of new corners are their parents' midpoints, exact for the
atlas's piecewise-affine parametrisation, so the texture maps as before.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from usdskin.geometry.body_surface import BodySurface
from usdskin.tracking.tracker import body_coordinates

#: At most this many vertices after refining: a mesh already that dense is left alone.
MAX_VERTICES = 200_000


@dataclass(frozen=True)
class RefinedSkin:
    """The skin the tracker works on; its first ``original`` vertices are the reference's."""

    points: np.ndarray  # (M, 3) world space, on the body
    triangles: np.ndarray  # (F, 3)
    corner_texel: np.ndarray  # (F, 3, 2) atlas positions, texture pixels
    original: int
    levels: int


def subdivide(
    points: np.ndarray, triangles: np.ndarray, corner_values: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One 1-to-4 midpoint split: ``(points (N + E, C), triangles (4F, 3), corner values (4F, 3, K))``.

    New points (one per edge, shared by the triangles on both sides) are appended after
    the old ones; per-corner values (atlas positions, with seams) are split per triangle.
    """
    tris = np.asarray(triangles, np.int64)
    e = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    uniq, inverse = np.unique(e, axis=0, return_inverse=True)
    mid = len(points) + inverse.reshape(3, -1).T  # (F, 3): midpoints of edges 01, 12, 20
    pts = np.concatenate([points, 0.5 * (points[uniq[:, 0]] + points[uniq[:, 1]])])
    a, b, c = tris.T
    m01, m12, m20 = mid.T
    new = np.concatenate([np.stack([a, m01, m20], 1), np.stack([m01, b, m12], 1),
                          np.stack([m20, m12, c], 1), np.stack([m01, m12, m20], 1)])
    cv = np.asarray(corner_values, np.float64)
    va, vb, vc = cv[:, 0], cv[:, 1], cv[:, 2]
    h01, h12, h20 = 0.5 * (va + vb), 0.5 * (vb + vc), 0.5 * (vc + va)
    corners = np.concatenate([np.stack([va, h01, h20], 1), np.stack([h01, vb, h12], 1),
                              np.stack([h20, h12, vc], 1), np.stack([h01, h12, h20], 1)])
    return pts, new, corners


def refine_skin(
    points: np.ndarray, triangles: np.ndarray, corner_texel: np.ndarray, uv: np.ndarray,
    body: BodySurface, max_edge_px: float,
) -> RefinedSkin:
    """Split until the median edge is at most ``max_edge_px`` plate pixels (0: never).

    ``points (N, 3)`` world space on ``body``, ``uv (N, 2)`` their pixels on the first plate.
    """
    pts = np.asarray(points, np.float64)
    tris = np.asarray(triangles, np.int64)
    texel = np.asarray(corner_texel, np.float64)
    px = np.asarray(uv, np.float64)
    n = len(pts)
    levels = 0
    while max_edge_px > 0 and len(tris):
        corners = px[tris]
        edge = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2)
        edge = edge[np.all(np.isfinite(edge), axis=1)]
        if edge.size == 0 or float(np.median(edge)) <= max_edge_px:
            break
        if len(pts) + 1.5 * len(tris) > MAX_VERTICES:  # one more split adds about 1.5 F vertices
            break
        new_pts, new_tris, texel = subdivide(np.concatenate([pts, px], axis=1), tris, texel)
        pts, px, tris = new_pts[:, :3], new_pts[:, 3:], new_tris
        levels += 1
    if levels:  # midpoints of chords lie inside a curved body: put them back on it
        tri, bary, _ = body_coordinates(body, pts[n:])
        pts[n:] = body.points_at(tri, bary)
    pts, tris, texel = _plate_order(pts, tris, texel, px, n)
    return RefinedSkin(pts, tris, texel, n, levels)


#: Height in first-plate pixels of the bands that :func:`_plate_order` sorts triangles in.
_ORDER_BAND_PX = 8.0


def _plate_order(points: np.ndarray, triangles: np.ndarray, corner_texel: np.ndarray, uv: np.ndarray,
                 n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The same skin with its triangles in the order a raster meets them on the first plate
    (bands of rows, left to right) and the added vertices (index ``n`` on) in the order
    those triangles first use them; the first ``n`` vertices keep their indices.

    Every per-pixel pass reads the triangle and vertex data of the pixel it is at; with
    1-to-4 splits the triangles of one image neighbourhood are scattered over the arrays,
    and those reads miss the cache (a 128k-pixel barycentric mix took 6 ms in that order,
    1 ms in this one). Nothing else depends on the order.
    """
    centre = np.nan_to_num(np.asarray(uv, np.float64)[triangles].mean(axis=1), nan=0.0, posinf=0.0,
                           neginf=0.0)
    band = np.floor(centre[:, 1] / _ORDER_BAND_PX)
    order = np.lexsort((centre[:, 0], band))
    tris, texel = triangles[order], corner_texel[order]
    if len(points) > n:  # added vertices in first-use order
        flat = tris.ravel()
        added = flat[flat >= n]
        used, first = np.unique(added, return_index=True)
        new_order = used[np.argsort(first)]
        rank = np.arange(len(points))
        rank[new_order] = n + np.arange(len(new_order))
        unused = np.setdiff1d(np.arange(n, len(points)), new_order)  # none after a split; kept anyway
        rank[unused] = n + len(new_order) + np.arange(len(unused))
        reordered = np.empty_like(points)
        reordered[rank] = points
        points, tris = reordered, rank[tris]
    return points, tris, texel
