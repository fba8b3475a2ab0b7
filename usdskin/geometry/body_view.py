"""The body as one camera sees it: the front-most body triangle at every plate pixel.

Each frame the tracker asks two things of the body for tens of thousands of skin
vertices: is anything in front of this vertex (visibility), and where does the camera
ray through this pixel first meet the body (the lift of a point the walk of
:meth:`~usdskin.geometry.body_surface.BodySurface.raycast_near` did not land). Both are ray
queries from the camera centre, so they can be answered from the body rasterised into
the plate with a z-buffer (the paper's body map ``M_t`` as an image), without a BVH:
the triangles front-most at the pixel centres around a ray are walked over the mesh to
the triangle the ray passes through, and that exact float64 hit decides.

A ray is answered here only when the answer is certain at pixel resolution: a
candidate's walk that neither lands nor leaves the mesh over a border (the ray passes
beside that surface, or the walk is blocked) leaves the ray *undecided*, and undecided
rays go to embree (:class:`~usdskin.geometry.body_surface.BodySurface`, whose BVH is then built
for that frame). What the view can miss is a body part smaller than a pixel that is
front-most at none of the nine pixel centres around the ray: it would not be seen on
the plate either. The exact float64 walk also finds rays that graze a surface (tangent
to it, entering and leaving within a hair) that embree's float32 traversal slips past.
A frame whose body reaches behind the camera is answered by embree alone.

Measured on the benchmark shot, hand-grasping and ``public_forearm``: the same
visibility for every vertex and frame as embree, points equal to float32 rounding, and
no BVH built in any of those 90 frames.
"""

from __future__ import annotations

import weakref

import numba
import numpy as np

from usdskin.geometry.body_surface import BARY_SLACK, MAX_HOPS, BodySurface, RayHits, walk_to_ray
from usdskin.geometry.camera import PinholeCamera
from usdskin.geometry.raster import rasterize_mesh

#: Query states of the compiled kernels.
_CLEAR, _HIT, _UNDECIDED = 0, 1, 2


class BodyView:
    """``body`` rasterised for ``camera``; build it with :func:`body_view` (once per frame)."""

    def __init__(self, body: BodySurface, camera: PinholeCamera) -> None:
        # The body's memo holds this view, so a strong reference back would make a cycle: each
        # frame's body, its BVH and its rasters would then wait for Python's full collections,
        # and a long shot's memory grew by ~20 % before they came (docs/farm.md).
        self._body = weakref.ref(body)
        self.camera = camera
        uv, depth = camera.project(body.vertices)
        in_front = depth > 0
        tri_front = in_front[body.triangles].all(axis=1)
        #: every triangle is in front of the camera, so the z-buffer holds the first hits
        self.complete = bool(tri_front.all())
        self.raster = rasterize_mesh(uv, depth, body.triangles, (camera.width, camera.height), tri_front,
                                     barycentric=False)
        #: how many queries were left to embree (undecided here)
        self.fallbacks = 0

    @property
    def body(self) -> BodySurface:
        """The surface this view is of (held weakly: its memo holds the view)."""
        body = self._body()
        if body is None:
            raise RuntimeError("the body this view was made of is gone")
        return body

    def occluded(self, targets: np.ndarray, tolerance: float, uv: np.ndarray | None = None) -> np.ndarray:
        """:meth:`BodySurface.occluded` from the camera centre, ``(N,)`` bool.

        ``uv (N, 2)``: the targets' pixels (``camera.project``), when the caller has them."""
        t = np.ascontiguousarray(np.asarray(targets, np.float64).reshape(-1, 3))
        state = np.full(len(t), _UNDECIDED, np.int8)
        if self.complete and len(t):
            if uv is None:
                uv, _ = self.camera.project(t)
            _occlusion(self.camera.center, t, np.ascontiguousarray(uv), *self._kernel_args(), tolerance,
                       state)
        out = state == _HIT
        rest = np.flatnonzero(state == _UNDECIDED)
        self.fallbacks += rest.size
        if rest.size:
            out[rest] = self.body.occluded(self.camera.center, t[rest], tolerance)
        return out

    def first_hits(self, uv: np.ndarray) -> RayHits:
        """:meth:`BodySurface.raycast` of the camera rays through pixels ``uv (N, 2)``."""
        uv = np.ascontiguousarray(np.asarray(uv, np.float64).reshape(-1, 2))
        origins, dirs = self.camera.rays(uv)
        n = len(uv)
        state = np.full(n, _UNDECIDED, np.int8)
        tri = np.full(n, -1, np.int64)
        bary = np.full((n, 3), np.nan)
        dist = np.full(n, np.inf)
        if self.complete and n:
            _first_hits(self.camera.center, dirs, uv, *self._kernel_args(), state, tri, bary, dist)
        rest = np.flatnonzero(state == _UNDECIDED)
        self.fallbacks += rest.size
        if rest.size:
            cast = self.body.raycast(origins[rest], dirs[rest])
            tri[rest], bary[rest], dist[rest] = cast.triangle, cast.barycentric, cast.distance
        hit = tri >= 0
        pts = origins + np.where(hit, dist, np.nan)[:, None] * dirs
        return RayHits(triangle=tri, barycentric=np.where(hit[:, None], bary, np.nan), points=pts,
                       distance=np.where(hit, dist, np.inf))

    def _kernel_args(self) -> tuple:
        r, b = self.raster, self.body
        return (r.window_triangle, r.origin[0], r.origin[1], self.camera.width, self.camera.height,
                b.vertices, b.triangles, b.edge_neighbors)


def body_view(body: BodySurface, camera: PinholeCamera) -> BodyView:
    """The :class:`BodyView` of ``body`` for ``camera``, built once per frame and camera."""
    return body.memo(("body_view", camera.key), lambda: BodyView(body, camera))


@numba.njit(cache=True, nogil=True)
def _candidates(window_tri, oy, ox, width, height, u, v, out):  # pragma: no cover - compiled
    """The distinct front-most triangles at the 3×3 pixel centres around ``(u, v)`` into
    ``out (9,)``; returns how many, or -1 when the block is not all on the plate."""
    if not (np.isfinite(u) and np.isfinite(v)):
        return -1
    cx, cy = int(np.floor(u)), int(np.floor(v))
    if cx < 1 or cy < 1 or cx > width - 2 or cy > height - 2:
        return -1
    h, w = window_tri.shape
    n = 0
    for y in range(cy - 1 - oy, cy + 2 - oy):
        for x in range(cx - 1 - ox, cx + 2 - ox):
            if y < 0 or x < 0 or y >= h or x >= w:
                continue
            t = window_tri[y, x]
            if t < 0:
                continue
            seen = False
            for k in range(n):
                if out[k] == t:
                    seen = True
            if not seen:
                out[n] = t
                n += 1
    return n


@numba.njit(cache=True, nogil=True)
def _nearest_corner(center, d, vertices, corners):  # pragma: no cover - compiled
    """The smallest ray parameter ``(v - center)·d`` over a triangle's corners: a lower
    bound of where the ray ``center + s d`` (unit ``d``) can cross the triangle."""
    lo = np.inf
    for k in range(3):
        v = vertices[corners[k]]
        lo = min(lo, (v[0] - center[0]) * d[0] + (v[1] - center[1]) * d[1] + (v[2] - center[2]) * d[2])
    return lo


@numba.njit(cache=True, nogil=True)
def _occlusion(center, targets, uv, window_tri, oy, ox, width, height, vertices, triangles, neighbors,
               tolerance, state):  # pragma: no cover - compiled
    """Per target: ``_HIT`` when a surface crosses the segment from ``center`` before
    ``1 - tolerance`` of its length, ``_CLEAR`` when no candidate can, else ``_UNDECIDED``."""
    cand = np.empty(9, np.int64)
    bary = np.empty(3)
    d = np.empty(3)
    for i in range(targets.shape[0]):
        length = 0.0
        for c in range(3):
            d[c] = targets[i, c] - center[c]
            length += d[c] * d[c]
        length = np.sqrt(length)
        if not (np.isfinite(length) and length > 0):
            state[i] = _HIT  # as BodySurface.occluded: a non-finite target reads as occluded
            continue
        for c in range(3):
            d[c] /= length
        n = _candidates(window_tri, oy, ox, width, height, uv[i, 0], uv[i, 1], cand)
        if n < 0:
            continue  # undecided
        reach = length * (1.0 - tolerance)
        result = _CLEAR
        for k in range(n):
            # a triangle none of whose corners comes nearer along the ray than `reach` cannot
            # cross it before: the target's own surface, nearly always
            if _nearest_corner(center, d, vertices, triangles[cand[k]]) >= reach:
                continue
            t, s, worst, border = walk_to_ray(center, d, cand[k], vertices, triangles, neighbors, BARY_SLACK,
                                              MAX_HOPS, bary, False)
            if worst <= BARY_SLACK:
                if 0.0 <= s < reach:
                    result = _HIT
                    break
            elif not border:
                result = _UNDECIDED
        state[i] = result


@numba.njit(cache=True, nogil=True)
def _first_hits(center, dirs, uv, window_tri, oy, ox, width, height, vertices, triangles, neighbors, state,
                tri, bary, dist):  # pragma: no cover - compiled
    """Per ray: the nearest landed hit among the candidates (``_HIT``), ``_CLEAR`` (a miss)
    when no body triangle is front-most around it, else ``_UNDECIDED``."""
    cand = np.empty(9, np.int64)
    b = np.empty(3)
    for i in range(dirs.shape[0]):
        n = _candidates(window_tri, oy, ox, width, height, uv[i, 0], uv[i, 1], cand)
        if n < 0:
            continue
        if n == 0:
            state[i] = _CLEAR
            continue
        best = np.inf
        unsure = np.inf  # the nearest a surface the walk could not settle may come
        for k in range(n):
            bound = _nearest_corner(center, dirs[i], vertices, triangles[cand[k]])
            if bound >= best:
                continue  # cannot hold a nearer hit
            t, s, worst, border = walk_to_ray(center, dirs[i], cand[k], vertices, triangles, neighbors,
                                              BARY_SLACK, MAX_HOPS, b, False)
            if worst <= BARY_SLACK:
                if s < 0.0:
                    unsure = min(unsure, bound)
                elif s < best:
                    best = s
                    tri[i] = t
                    bary[i, 0], bary[i, 1], bary[i, 2] = b[0], b[1], b[2]
            elif not border:
                unsure = min(unsure, bound)  # that surface may hold a nearer hit the walk missed
        if unsure < best or not np.isfinite(best):
            tri[i] = -1
            continue
        state[i] = _HIT
        dist[i] = best
