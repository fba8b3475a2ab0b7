"""One frame of the body mesh as a ray-casting surface: embree's BVH, refined in float64.

Embree traces in float32, which is plenty to find *which* triangle a ray meets first but
leaves hit points about 1e-7 (relative) off the ray and off the triangle. Every hit is
therefore solved again in float64 by Möller–Trumbore on the triangle embree found, and,
where that exact solve lands just outside it (a ray within float32 rounding of an edge),
on the neighbour across that edge. A hit point is then on its ray and on its triangle's
plane to float64 rounding (~1e-15 relative to the scene's size).

Embree is watertight across shared edges but not quite at vertices: a float32 ray within
an ulp of a vertex can slip between the triangles of its fan (about 0.5 % of rays aimed
exactly at vertices of an icosphere) and report the far side. Each ray is therefore cast
a second time, parallel and a few hundred ulps aside; both candidate triangles are
solved for the original ray and the nearer exact hit kept. This doubles embree's share
of the cost (about a fifth of the total) and removes the cracks.

World space is the shot's (scene units). The mesh is already triangulated, each triangle
counter-clockwise seen from outside, so that ``face_normals`` point outwards.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from usdskin.errors import ShotError
from usdskin.geometry.raster import mix_vertices

#: Barycentric slack beyond which a refined hit is moved to the neighbouring triangle.
BARY_SLACK = 1e-12
#: How many edge hops the refinement may take away from embree's triangle.
MAX_HOPS = 8
#: How far (in float32 ulps of the scene's size) the crack-guard ray runs beside each ray.
_ASIDE_ULPS = 256.0
#: Per-surface memo entries kept (e.g. one per camera that looked at this frame).
_MEMO_SIZE = 4


@dataclass(frozen=True)
class RayHits:
    """First hits of ``N`` rays on a :class:`BodySurface`.

    Attributes
    ----------
    triangle : (N,) int64
        Index of the triangle hit, ``-1`` for a miss.
    barycentric : (N, 3) float64
        Weights of the triangle's three vertices (in ``triangles`` order), summing to 1,
        each in ``[0, 1]`` to 1e-12; only a ray that grazes an open border of the mesh
        within float32 rounding keeps embree's triangle a few 1e-7 outside it. ``NaN``
        for a miss.
    points : (N, 3) float64
        Hit points in world space, ``origin + distance * unit(direction)``. ``NaN`` for
        a miss: misses are poison on purpose, so that using one without ``hit`` shows.
    distance : (N,) float64
        Distance from the ray's origin to its hit, in scene units; ``+inf`` for a miss
        (so ``distance < d`` reads "something is closer than ``d``" for every ray).
    """

    triangle: np.ndarray
    barycentric: np.ndarray
    points: np.ndarray
    distance: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        """Which rays hit the surface, ``(N,)`` bool."""
        return self.triangle >= 0


class BodySurface:
    """One frame of the body: a triangle mesh with its BVH, built on the first ray cast.

    Parameters
    ----------
    vertices : (Nb, 3) array_like of float
        Vertex positions in world space (scene units).
    triangles : (Fb, 3) array_like of int
        Vertex indices, counter-clockwise seen from outside (front).
    name : str
        What the surface is, for error messages (e.g. ``"/Body at frame 1001"``).

    Raises
    ------
    ShotError
        When the arrays have the wrong shape, non-finite points, no triangles or
        indices out of range.
    """

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, name: str = "body") -> None:
        v = np.array(vertices, dtype=np.float64)
        f = np.asarray(triangles)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ShotError(f"{name}: points must have shape (N, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
            raise ShotError(f"{name}: triangles must be integers of shape (F, 3), got {f.shape}")
        if len(f) == 0:
            raise ShotError(f"{name}: the mesh has no faces")
        if not np.isfinite(v).all():
            bad = int((~np.isfinite(v)).any(axis=1).sum())
            raise ShotError(f"{name}: {bad} points are not finite")
        if f.min() < 0 or f.max() >= len(v):
            raise ShotError(f"{name}: a face index is outside 0..{len(v) - 1}")
        f = f.astype(np.int64)
        f.flags.writeable = False
        self.triangles = f
        self._neighbors: np.ndarray | None = None
        self._set_vertices(v, name)

    def moved(self, vertices: np.ndarray, name: str | None = None) -> BodySurface:
        """This surface with its vertices at ``vertices (Nb, 3)``: another frame of the body.

        The triangles are not checked again and the topology (:attr:`edge_neighbors`) is
        shared instead of rebuilt: a performance-capture body keeps its topology over the
        shot, and rebuilding it cost ~1 ms a frame. Raises ``ShotError`` when the vertices
        are not finite or not as many as this surface's.
        """
        v = np.array(vertices, dtype=np.float64)
        name = self.name if name is None else name
        if v.shape != self.vertices.shape:
            raise ShotError(f"{name}: points must have shape {self.vertices.shape}, got {v.shape}")
        if not np.isfinite(v).all():
            bad = int((~np.isfinite(v)).any(axis=1).sum())
            raise ShotError(f"{name}: {bad} points are not finite")
        out = BodySurface.__new__(BodySurface)
        out.triangles, out._neighbors = self.triangles, self.edge_neighbors
        out._set_vertices(v, name)
        return out

    def _set_vertices(self, v: np.ndarray, name: str) -> None:
        """The per-frame state: vertices (checked by the caller) and empty caches."""
        v.flags.writeable = False
        self.name = name
        self.vertices = v
        # float32 is relative: trace about the mesh's centre, not the world origin.
        cols = np.ascontiguousarray(v.T)  # numpy's axis-0 min of (N, 3) is ~20x slower
        self._shift = 0.5 * (cols.min(axis=1) + cols.max(axis=1))
        self._extent = float(np.abs(v - self._shift).max()) or 1.0
        self._bvh: rtcore_scene.EmbreeScene | None = None
        self._face_normals: np.ndarray | None = None
        self._vertex_normals: np.ndarray | None = None
        self._memo: dict[Hashable, Any] = {}

    @property
    def _scene(self) -> rtcore_scene.EmbreeScene:
        """Embree's BVH of the surface, built on the first query that needs it: the tracker
        answers most of its queries from the body as the camera sees it
        (:mod:`usdskin.geometry.body_view`), and a frame that never casts skips the build."""
        if self._bvh is None:
            scene = rtcore_scene.EmbreeScene()
            TriangleMesh(
                scene=scene,
                vertices=np.ascontiguousarray(self.vertices - self._shift, dtype=np.float32),
                indices=np.ascontiguousarray(self.triangles, dtype=np.int32),
            )
            # Embree commits lazily on the first query; do it here so the build is timed here.
            scene.run(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32))
            self._bvh = scene
        return self._bvh

    # ------------------------------------------------------------------ geometry

    @property
    def face_normals(self) -> np.ndarray:
        """Unit outward normals ``(Fb, 3)``; zero for a degenerate (zero-area) triangle."""
        if self._face_normals is None:
            n = np.empty((len(self.triangles), 3))
            _unit_normals(self.vertices, self.triangles, n)
            n.flags.writeable = False
            self._face_normals = n
        return self._face_normals

    @property
    def vertex_normals(self) -> np.ndarray:
        """Area-weighted unit vertex normals ``(Nb, 3)``; zero for an unused vertex."""
        if self._vertex_normals is None:
            cross = self._face_cross()  # |cross| = 2 * area: area weighting for free
            n = np.zeros_like(self.vertices)
            for k in range(3):
                np.add.at(n, self.triangles[:, k], cross)
            length = np.linalg.norm(n, axis=1, keepdims=True)
            n = np.divide(n, length, out=np.zeros_like(n), where=length > 0)
            n.flags.writeable = False
            self._vertex_normals = n
        return self._vertex_normals

    @property
    def edge_neighbors(self) -> np.ndarray:
        """``(Fb, 3)`` int64: the triangle across the edge opposite each corner, ``-1`` at a border.

        On a non-manifold edge one of the other triangles is given.
        """
        if self._neighbors is None:
            self._neighbors = _edge_neighbors(self.triangles)
        return self._neighbors

    def points_at(self, triangle: np.ndarray, barycentric: np.ndarray) -> np.ndarray:
        """World points ``(N, 3)`` at barycentric coordinates ``(N, 3)`` on triangles ``(N,)``.

        Rows whose ``triangle`` is negative (a miss) give ``NaN``.
        """
        tri = np.asarray(triangle, dtype=np.int64).reshape(-1)
        bary = np.asarray(barycentric, dtype=np.float64).reshape(-1, 3)
        if len(tri) != len(bary):
            raise ValueError(f"{len(tri)} triangles but {len(bary)} barycentric rows")
        ok = tri >= 0
        if ok.all():  # the tracker's case, every frame: no masked copies
            return mix_vertices(tri, bary, self.triangles, self.vertices)
        out = np.full((len(tri), 3), np.nan)
        out[ok] = mix_vertices(tri[ok], bary[ok], self.triangles, self.vertices)
        return out

    def memo(self, key: Hashable, build: Callable[[], Any]) -> Any:
        """``build()`` once per ``key`` for this frame (a few keys are kept, oldest dropped).

        Lets consumers such as :mod:`usdskin.geometry.body_map` cache per-frame data (the visible
        vertices' Delaunay triangulation for a camera) on the surface they came from.
        """
        if key not in self._memo:
            if len(self._memo) >= _MEMO_SIZE:
                self._memo.pop(next(iter(self._memo)))
            self._memo[key] = build()
        return self._memo[key]

    # ------------------------------------------------------------------ rays

    def raycast(self, origins: np.ndarray, directions: np.ndarray) -> RayHits:
        """First hit of each ray ``origin + s * direction`` with ``s >= 0``.

        Parameters
        ----------
        origins, directions : (N, 3) array_like of float
            World space; directions need not be unit length. A ray with a non-finite
            value or a zero direction is a miss.

        Returns
        -------
        RayHits
            See :class:`RayHits` for what a miss holds.
        """
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        if o.shape != d.shape:
            raise ValueError(f"{len(o)} ray origins but {len(d)} directions")
        n = len(o)
        with np.errstate(invalid="ignore", divide="ignore"):
            d = d / np.linalg.norm(d, axis=1, keepdims=True)
        good = np.flatnonzero(np.isfinite(o).all(axis=1) & np.isfinite(d).all(axis=1))
        tri = np.full(n, -1, dtype=np.int64)
        bary = np.full((n, 3), np.nan)
        dist = np.full(n, np.inf)
        if len(good):
            og, dg = o[good], d[good]
            # Embree is watertight across edges but a float32 ray within an ulp of a
            # vertex can slip between the triangles of its fan. A second ray, parallel
            # and a few hundred ulps aside, cannot slip through the same vertex; each
            # candidate triangle is solved for the original ray and the nearer one kept.
            rel = og - self._shift
            aside = np.cross(dg, np.eye(3)[np.argmin(np.abs(dg), axis=1)])
            aside /= np.linalg.norm(aside, axis=1, keepdims=True)
            scale = np.maximum(np.abs(rel).max(axis=1), self._extent)
            d32 = np.ascontiguousarray(dg, dtype=np.float32)
            first = [
                self._scene.run(np.ascontiguousarray(rel + off * scale[:, None] * aside,
                                                     np.float32), d32).astype(np.int64)
                for off in (0.0, _ASIDE_ULPS * 2.0**-24)
            ]
            t1, b1, s1, w1 = self._refine(og, dg, first[0])
            ok1 = (t1 >= 0) & (w1 <= BARY_SLACK)
            other = np.flatnonzero((first[1] != first[0]) & (first[1] != t1))
            t2, b2, s2, w2 = self._refine(og[other], dg[other], first[1][other])
            take = ((t2 >= 0) & (w2 <= BARY_SLACK)) & (~ok1[other] | (s2 < s1[other]))
            sel = other[take]
            t1[sel], b1[sel], s1[sel] = t2[take], b2[take], s2[take]
            tri[good], bary[good], dist[good] = t1, b1, s1
        pts = np.full((n, 3), np.nan)
        hit = tri >= 0
        pts[hit] = o[hit] + dist[hit, None] * d[hit]
        return RayHits(triangle=tri, barycentric=bary, points=pts, distance=dist)

    def occluded(self, origin: np.ndarray, targets: np.ndarray, tolerance: float) -> np.ndarray:
        """Whether the surface crosses the segment from ``origin (3,)`` to each of ``targets (N, 3)``
        before ``1 - tolerance`` of its length, ``(N,)`` bool.

        The visibility test needs only *whether* something is in front, not where: one
        float32 occlusion query per ray, with none of :meth:`raycast`'s exact refinement or
        crack guard (a relative ``tolerance`` of 1e-3 or more is far above float32's error;
        a ray that slips through a vertex of its fan reads as unoccluded, which at worst
        lets one vertex be tried on the plate, where the lift checks it again).
        Non-finite targets read as occluded.
        """
        t = np.asarray(targets, np.float64).reshape(-1, 3)
        o = np.asarray(origin, np.float64).reshape(3)
        d = t - o
        length = np.linalg.norm(d, axis=1)
        good = np.isfinite(length) & (length > 0)
        out = np.ones(len(t), bool)
        if good.any():
            dg = d[good] / length[good, None]
            og = np.broadcast_to(o - self._shift, dg.shape)
            far = (length[good] * (1.0 - tolerance)).astype(np.float32)
            hit = self._scene.run(np.ascontiguousarray(og, np.float32), np.ascontiguousarray(dg, np.float32),
                                  dists=far, query="OCCLUDED")
            out[good] = np.asarray(hit) >= 0
        return out

    def raycast_near(self, origins: np.ndarray, directions: np.ndarray, start: np.ndarray,
                     cast: Callable[[np.ndarray], RayHits] | None = None) -> RayHits:
        """The hit of each ray on the surface near triangle ``start (N,)``, else its first hit.

        Tracking moves a point a pixel or two a frame, so its ray nearly always meets its
        last triangle or one a few edges away: walking there over the mesh (the same exact
        float64 solve :meth:`raycast` refines with) replaces a BVH traversal. Rays the walk
        does not land (``start`` ``-1``, a border, a jump across the body) are cast:
        ``cast(rows)`` gives the first hits of those rows (default: :meth:`raycast`; the
        tracker answers them from :mod:`usdskin.geometry.body_view`). The walk finds the vertex's
        own surface, not an occluder in front of it: occlusion is for the caller's
        visibility test.
        """
        o = np.ascontiguousarray(np.asarray(origins, dtype=np.float64).reshape(-1, 3))
        d = np.array(directions, dtype=np.float64).reshape(-1, 3)  # normalised in place below
        start = np.ascontiguousarray(np.asarray(start, np.int64).reshape(-1))
        n = len(start)
        t, bary, dist = np.empty(n, np.int64), np.empty((n, 3)), np.empty(n)
        landed = np.empty(n, bool)
        _walk_near(o, d, start, self.vertices, self.triangles, self.edge_neighbors, BARY_SLACK, MAX_HOPS,
                   t, bary, dist, landed)
        rest = np.flatnonzero(~landed)
        if len(rest):
            hits = cast(rest) if cast is not None else self.raycast(o[rest], d[rest])
            t[rest], bary[rest], dist[rest] = hits.triangle, hits.barycentric, hits.distance
        t[~np.isfinite(dist)] = -1
        hit = t >= 0
        pts = o + np.where(hit, dist, np.nan)[:, None] * d  # NaN rows for the misses
        return RayHits(triangle=t, barycentric=np.where(hit[:, None], bary, np.nan), points=pts,
                       distance=np.where(hit, dist, np.inf))

    # ------------------------------------------------------------------ internals

    def _face_cross(self) -> np.ndarray:
        c = self.vertices[self.triangles]
        return np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])

    def _refine(
        self, o: np.ndarray, d: np.ndarray, tri: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Exact float64 hit of rays ``(n, 3)`` on ``tri`` ``(n,)`` (``-1``: none) or near it.

        Each ray is solved on its triangle and, while the solve lies outside it, walked
        across the edge opposite its most negative barycentric (at most ``MAX_HOPS``
        edges, and only while the solve improves). Returns triangle (``-1`` where none
        solves), barycentrics and distance (``NaN`` and ``inf`` there), and how far
        outside its triangle each solve is. One compiled loop per ray: the tracker walks
        every visible skin vertex each frame.
        """
        n = len(tri)
        out_tri = np.asarray(tri, np.int64).copy()
        bary = np.empty((n, 3))
        s = np.empty(n)
        worst = np.empty(n)
        _walk(np.ascontiguousarray(o, np.float64), np.ascontiguousarray(d, np.float64), self.vertices,
              self.triangles, self.edge_neighbors, BARY_SLACK, MAX_HOPS, out_tri, bary, s, worst)
        return out_tri, bary, s, worst


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _solve_on(o, d, vertices, corners):  # pragma: no cover - compiled
    """Möller–Trumbore of one ray on the triangle of vertex indices ``corners``: returns the
    ray parameter (non-finite when parallel) and the three barycentrics."""
    v0, v1, v2 = vertices[corners[0]], vertices[corners[1]], vertices[corners[2]]
    e1x, e1y, e1z = v1[0] - v0[0], v1[1] - v0[1], v1[2] - v0[2]
    e2x, e2y, e2z = v2[0] - v0[0], v2[1] - v0[1], v2[2] - v0[2]
    sx, sy, sz = o[0] - v0[0], o[1] - v0[1], o[2] - v0[2]
    px, py, pz = d[1] * e2z - d[2] * e2y, d[2] * e2x - d[0] * e2z, d[0] * e2y - d[1] * e2x
    qx, qy, qz = sy * e1z - sz * e1y, sz * e1x - sx * e1z, sx * e1y - sy * e1x
    inv = 1.0 / (e1x * px + e1y * py + e1z * pz)
    b1 = (sx * px + sy * py + sz * pz) * inv
    b2 = (d[0] * qx + d[1] * qy + d[2] * qz) * inv
    return (e2x * qx + e2y * qy + e2z * qz) * inv, 1.0 - b1 - b2, b1, b2


@numba.njit(cache=True, nogil=True)
def _outside(s, b0, b1, b2):  # pragma: no cover - compiled
    """How far a solve is outside its triangle (``<= 0`` inside); ``inf`` if non-finite."""
    lo = min(min(b0, b1), b2)
    if not (np.isfinite(s) and np.isfinite(lo)):
        return np.inf
    return max(-lo, 0.0)


@numba.njit(cache=True, nogil=True)
def _lowest(b0, b1, b2):  # pragma: no cover - compiled
    """The corner of the most negative barycentric (a non-finite one first)."""
    corner, low = 0, b0 if np.isfinite(b0) else -np.inf
    v = b1 if np.isfinite(b1) else -np.inf
    if v < low:
        corner, low = 1, v
    v = b2 if np.isfinite(b2) else -np.inf
    if v < low:
        corner = 2
    return corner


@numba.njit(cache=True, nogil=True)
def walk_to_ray(o, d, t, vertices, triangles, neighbors, slack, max_hops, bary,
                strict=True):  # pragma: no cover - compiled
    """For compiled callers: the ray ``o + s d`` solved on triangle ``t`` and walked across
    the edge opposite its most negative barycentric (at most ``max_hops`` edges): while
    that improves the solve (``strict``), or until it lands whatever the solves on the way
    (``strict=False``, for a walk that may have to go round a fold). Writes the barycentrics
    of the best solve to ``bary (3,)``; returns ``(triangle, s, outside, border)``: how far
    outside its triangle the solve is (``<= slack``: landed; ``inf``: no finite solve) and
    whether the walk stopped at the mesh's border. Scalars only: it runs per ray, and a
    small array allocated per call cost as much as the solves.
    """
    s, b0, b1, b2 = _solve_on(o, d, vertices, triangles[t])
    worst = _outside(s, b0, b1, b2)
    at, w_at, a0, a1, a2 = t, worst, b0, b1, b2  # where the walk is (``strict``: the best so far)
    border = False
    for _ in range(max_hops):
        if not w_at > slack:
            break
        nb = neighbors[at, _lowest(a0, a1, a2)]
        if nb < 0:
            border = True
            break
        s2, c0, c1, c2 = _solve_on(o, d, vertices, triangles[nb])
        w2 = _outside(s2, c0, c1, c2)
        if w2 < worst:
            t, s, worst, b0, b1, b2 = nb, s2, w2, c0, c1, c2
        elif strict:
            break
        at, w_at, a0, a1, a2 = nb, w2, c0, c1, c2
    bary[0], bary[1], bary[2] = b0, b1, b2
    return t, s, worst, border


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _walk_near(o, d, start, vertices, triangles, neighbors, slack, max_hops, tri, bary, dist,
               landed):  # pragma: no cover - compiled
    """:meth:`BodySurface.raycast_near`'s walk: per ray, ``d`` normalised in place, then the
    walk from ``start`` (rays with a non-finite origin or direction, or no start, do not
    walk); ``landed`` marks the rays whose walk ended inside a triangle."""
    for i in range(start.shape[0]):
        norm = np.sqrt(d[i, 0] * d[i, 0] + d[i, 1] * d[i, 1] + d[i, 2] * d[i, 2])
        good = start[i] >= 0
        for c in range(3):
            d[i, c] = d[i, c] / norm
            good = good and np.isfinite(o[i, c]) and np.isfinite(d[i, c])
        landed[i] = False
        tri[i], dist[i] = -1, np.inf
        bary[i, 0] = bary[i, 1] = bary[i, 2] = np.nan
        if not good:
            continue
        t, s, worst, _ = walk_to_ray(o[i], d[i], start[i], vertices, triangles, neighbors, slack, max_hops,
                                     bary[i])
        if worst <= slack:
            landed[i] = True
            tri[i], dist[i] = t, max(s, 0.0)


@numba.njit(cache=True, nogil=True)
def _walk(o, d, vertices, triangles, neighbors, slack, max_hops, tri, bary, s,
          worst):  # pragma: no cover - compiled
    """:meth:`BodySurface._refine` per ray (``tri`` is updated in place)."""
    for i in range(tri.shape[0]):
        t = tri[i]
        if t >= 0:
            t, s[i], worst[i], _ = walk_to_ray(o[i], d[i], t, vertices, triangles, neighbors, slack, max_hops,
                                               bary[i])
        if t < 0 or not np.isfinite(worst[i]):
            t, s[i], worst[i] = -1, np.inf, np.inf
            bary[i, 0] = bary[i, 1] = bary[i, 2] = np.nan
        tri[i] = t
        s[i] = max(s[i], 0.0)


@numba.njit(cache=True, nogil=True)
def _unit_normals(vertices, triangles, out):  # pragma: no cover - compiled
    """Per triangle: ``(b - a) × (c - a)``, normalised (zero where its length is zero).
    One compiled pass: numpy's gather, cross and norm took ~2.5 ms a frame on a 28k-triangle
    body."""
    for t in range(triangles.shape[0]):
        a, b, c = vertices[triangles[t, 0]], vertices[triangles[t, 1]], vertices[triangles[t, 2]]
        ux, uy, uz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
        wx, wy, wz = c[0] - a[0], c[1] - a[1], c[2] - a[2]
        nx, ny, nz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
        length = np.sqrt(nx * nx + ny * ny + nz * nz)
        if length > 0:
            out[t, 0], out[t, 1], out[t, 2] = nx / length, ny / length, nz / length
        else:
            out[t, 0] = out[t, 1] = out[t, 2] = 0.0


def _edge_neighbors(triangles: np.ndarray) -> np.ndarray:
    """Triangle across the edge opposite each corner, ``(F, 3)``, ``-1`` on a border."""
    nf = len(triangles)
    # edge opposite corner k joins corners k+1 and k+2
    a = triangles[:, [1, 2, 0]].reshape(-1)
    b = triangles[:, [2, 0, 1]].reshape(-1)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    key = lo * (int(triangles.max()) + 1) + hi
    order = np.argsort(key, kind="stable")
    sk = key[order]
    out = np.full(3 * nf, -1, dtype=np.int64)
    same = np.flatnonzero(sk[1:] == sk[:-1])  # consecutive half-edges of one edge
    first, second = order[same], order[same + 1]
    out[first] = second // 3
    out[second] = first // 3
    return out.reshape(nf, 3)
