"""Split the skin's triangles until the atlas warp can follow the curved body.

``I*_t`` is the atlas warped affinely over each skin triangle (:mod:`usdskin.raster`).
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

from .body_surface import BodySurface
from .tracker import body_coordinates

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
    return RefinedSkin(pts, tris, texel, n, levels)
