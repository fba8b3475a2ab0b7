"""The body map ``M_t``: lift image points of one frame onto the body surface.

``P`` (the camera with the body's depth) is invertible on the visible body; ``M_t`` is
that inverse. Three ways to build it, named as in ``skinTracking:bodyMap``:

``raycast`` (default)
    Exact: the first hit of the camera ray through each pixel, with the body-surface
    coordinates (triangle, barycentric) the tracker uses to carry an occluded point
    along with the body.
``linear``
    The paper's fast alternative: project the *visible* body vertices (front-facing and
    not occluded) to ``ũ_t`` and interpolate their 3D positions piecewise-linearly over
    a Delaunay triangulation of ``ũ_t``.
``natural``
    The paper's choice: Sibson natural-neighbour interpolation of the same samples.

Both interpolants extrapolate by the nearest sample outside the convex hull of ``ũ_t``,
as the paper did. They interpolate in the image, not perspective-correctly, so their
lifts lie on the body's flat pieces but reproject a little off the query pixel; that
error is the paper's, kept for comparison. Pixels are ``(u, v)`` from the top-left of
the plate; points are world space in scene units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import Delaunay, QhullError, cKDTree

from usdskin.config import BODY_MAPS
from usdskin.errors import UsageError
from usdskin.geometry.body_surface import BodySurface
from usdskin.geometry.camera import PinholeCamera

#: Default relative slack of the occlusion test: a vertex is hidden only by a surface
#: nearer the camera than ``(1 - tolerance)`` times its own distance.
OCCLUSION_TOLERANCE = 1e-6
#: A query this close to a sample (relative to the mean sample spacing) takes its value.
_SNAP = 1e-8


@dataclass(frozen=True)
class BodyLift:
    """Image points lifted to the body, one row per query pixel.

    Attributes
    ----------
    points : (N, 3) float64
        World points on (or, for the interpolants, near) the body; ``NaN`` where not valid.
    valid : (N,) bool
        Whether the row was lifted: a ray hit for ``raycast``; a finite pixel and at
        least one visible sample for the interpolants.
    triangle : (N,) int64 or None
        ``raycast`` only: the body triangle hit, ``-1`` where not valid.
    barycentric : (N, 3) float64 or None
        ``raycast`` only: weights of that triangle's vertices, ``NaN`` where not valid.
    extrapolated : (N,) bool
        Interpolants only: the pixel is outside the hull of ``ũ_t`` and took its nearest
        sample's point. Always false for ``raycast``.
    """

    points: np.ndarray
    valid: np.ndarray
    triangle: np.ndarray | None = None
    barycentric: np.ndarray | None = None
    extrapolated: np.ndarray | None = None


@dataclass(frozen=True)
class ImageSamples:
    """Scattered data ``values`` known at image points ``uv``, ready to interpolate.

    Attributes
    ----------
    uv : (M, 2) float64
        Sample positions in pixels (``ũ_t`` for the body map).
    values : (M, D) float64
        Data at the samples (the 3D body points for the body map).
    vertex : (M,) int64
        Which body vertex each sample is, or ``arange(M)`` for plain data.
    simplices, neighbors : (T, 3) int64
        Delaunay triangles of ``uv``, counter-clockwise in ``(u, v)``, and the triangle
        opposite each corner (``-1`` on the hull). Empty with fewer than three samples
        or all of them collinear (then every query takes its nearest sample).
    centers : (T, 2) float64, radius2 : (T,) float64
        Circumcentres and squared circumradii of the triangles.
    start : (M,) int64
        A triangle at each sample, where the point-location walk starts.
    tree : scipy.spatial.cKDTree
        Nearest-sample lookup, for extrapolation and the walk's start.
    spacing : float
        Mean sample spacing in pixels, the scale of the snapping tolerance.
    """

    uv: np.ndarray
    values: np.ndarray
    vertex: np.ndarray
    simplices: np.ndarray
    neighbors: np.ndarray
    centers: np.ndarray
    radius2: np.ndarray
    start: np.ndarray
    tree: cKDTree
    spacing: float

    @classmethod
    def build(
        cls, uv: np.ndarray, values: np.ndarray, vertex: np.ndarray | None = None
    ) -> ImageSamples:
        """Triangulate samples ``uv`` ``(M, 2)`` carrying ``values`` ``(M, D)``."""
        uv = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 2)
        values = np.asarray(values, dtype=np.float64)
        values = values[:, None] if values.ndim == 1 else values
        if values.shape[0] != len(uv) or values.ndim != 2:
            raise ValueError(f"{len(uv)} samples but values of shape {values.shape}")
        vertex = np.arange(len(uv)) if vertex is None else np.asarray(vertex, np.int64)
        simp = np.zeros((0, 3), np.int64)
        nbr = np.zeros((0, 3), np.int64)
        start = np.zeros(len(uv), np.int64)
        if len(uv) >= 3:
            try:
                tri = Delaunay(uv)
            except QhullError:  # all collinear: nearest neighbour only
                tri = None
            if tri is not None:
                simp = tri.simplices.astype(np.int64)
                nbr = tri.neighbors.astype(np.int64)
                p = uv[simp]
                flip = _cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]) < 0
                simp[flip] = simp[flip][:, [0, 2, 1]]
                nbr[flip] = nbr[flip][:, [0, 2, 1]]
                start[simp.reshape(-1)] = np.arange(len(simp)).repeat(3)
                # duplicate samples are left out of the triangulation: start at their twin
                start[tri.coplanar[:, 0]] = tri.coplanar[:, 1]
        centers, radius2 = _circumcircles(uv[simp])
        extent = np.ptp(uv, axis=0) if len(uv) else np.zeros(2)
        area = max(extent[0] * extent[1], extent.max() ** 2 * 1e-6, 1e-300)
        spacing = float(np.sqrt(area / max(len(uv), 1)))
        return cls(uv, values, vertex, simp, nbr, centers, radius2, start, cKDTree(uv), spacing)

    def interpolate(self, method: str, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Values ``(N, D)`` at pixels ``(N, 2)`` by ``"linear"`` or ``"natural"``.

        Returns the values (``NaN`` for a non-finite pixel or when there are no samples)
        and which rows were extrapolated by the nearest sample (outside the hull).
        """
        if method not in ("linear", "natural"):
            raise UsageError(f"interpolation {method!r} is not one of linear, natural")
        q = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        out = np.full((len(q), self.values.shape[1]), np.nan)
        outside = np.zeros(len(q), dtype=bool)
        rows = np.flatnonzero(np.isfinite(q).all(axis=1))
        if len(self.uv) == 0 or len(rows) == 0:
            return out, outside
        dist, nearest = self.tree.query(q[rows])
        simplex, bary = self._locate(q[rows], nearest)
        inside = simplex >= 0
        out[rows[~inside]] = self.values[nearest[~inside]]
        outside[rows[~inside]] = True
        if method == "linear":
            val = self._linear(simplex[inside], bary[inside])
        else:
            val = self._natural(q[rows[inside]], simplex[inside], bary[inside])
        snap = dist[inside] <= _SNAP * self.spacing
        val[snap] = self.values[nearest[inside][snap]]
        out[rows[inside]] = val
        return out, outside

    def _locate(self, q: np.ndarray, nearest: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Triangle holding each query (``-1`` outside the hull) and its barycentrics.

        A visibility walk from a triangle at the nearest sample: on a Delaunay
        triangulation it ends, in a step or two, in the triangle holding the query or
        across a hull edge (which puts the query outside the convex hull).
        """
        tri = np.full(len(q), -1, np.int64)
        bary = np.full((len(q), 3), np.nan)
        if len(self.simplices) == 0:
            return tri, bary
        cur = self.start[nearest].copy()
        todo = np.arange(len(q))
        for _ in range(4 * int(np.sqrt(len(self.simplices))) + 16):
            p = self.uv[self.simplices[cur]] - q[todo, None, :]
            lam = _cross(np.roll(p, -1, axis=1), np.roll(p, -2, axis=1))  # 2 * sub-areas
            total = lam.sum(axis=1)
            worst = lam.argmin(axis=1)
            done = lam[np.arange(len(cur)), worst] >= -1e-13 * total
            tri[todo[done]] = cur[done]
            bary[todo[done]] = lam[done] / total[done, None]
            nxt = self.neighbors[cur[~done], worst[~done]]
            todo, cur = todo[~done][nxt >= 0], nxt[nxt >= 0]
            if len(todo) == 0:
                break
        return tri, bary

    def _linear(self, simplex: np.ndarray, bary: np.ndarray) -> np.ndarray:
        return np.einsum("nk,nkd->nd", bary, self.values[self.simplices[simplex]])

    def _natural(self, q: np.ndarray, simplex: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """Sibson interpolation, Watson's circumcentre method, vectorised over queries."""
        if len(q) == 0:
            return np.zeros((0, self.values.shape[1]))
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            out = self._sibson(q, simplex)
        # On the hull itself the cell is unbounded: Sibson's limit there is linear.
        bad = ~np.isfinite(out).all(axis=1)
        out[bad] = self._linear(simplex[bad], bary[bad])
        return out

    def _sibson(self, q: np.ndarray, simplex: np.ndarray) -> np.ndarray:
        """Sibson interpolants at queries inside the hull; non-finite where ill-posed.

        Inserting query ``x`` destroys the Delaunay triangles whose circumcircle holds it
        (its Bowyer–Watson cavity); sample ``v``'s weight is the area of its Voronoi cell
        that ``x``'s new cell takes. That area is the polygon ``g0, c1, ..., cm, gm``:
        the circumcentres ``c`` of the cavity triangles at ``v`` and the new Voronoi
        vertices ``g = circumcentre(x, v, w)`` on the two cavity-border edges at ``v``.
        Its shoelace sum, with the collinear edge midpoints inserted, splits into terms
        local to one triangle or one border edge, so it vectorises over all queries, and
        never uses ``g`` of an inner edge, which is infinite when ``x`` lies on it.
        """
        qi, ti = self._cavities(q, simplex)
        nt = len(self.simplices)
        member = np.sort(qi * nt + ti)
        corners = self.simplices[ti]  # (P, 3), counter-clockwise
        x = q[qi]
        p = self.uv[corners] - x[:, None, :]  # origin at the query, for precision
        c = self.centers[ti] - x
        # Inner pieces: for corner v with next corner n1 and previous n2, the path
        # mid(v, n1) -> circumcentre -> mid(v, n2) along v's old Voronoi edges.
        p1, p2 = np.roll(p, -1, axis=1), np.roll(p, -2, axis=1)
        m1, m2 = 0.5 * (p + p1), 0.5 * (p + p2)
        area = 0.5 * (_cross(m1, c[:, None]) + _cross(c[:, None], m2))  # (P, 3)
        owner = corners
        # Cavity border edges (opposite corner k, from corner k+1 to k+2): the new
        # Voronoi vertex g = circumcentre(x, u, w) closes the stolen polygons of u and
        # w along the bisector of x and each, through mid(x, u) and mid(x, w).
        nb = self.neighbors[ti]
        key = qi[:, None] * nt + nb
        pos = np.clip(np.searchsorted(member, key), 0, len(member) - 1)
        border = (nb < 0) | (member[pos] != key)
        pr, kr = np.nonzero(border)
        u, w = p1[pr, kr], p2[pr, kr]
        g = _circumcircles(np.stack([np.zeros_like(u), u, w], axis=1))[0]
        m = 0.5 * (u + w)
        a_u = 0.5 * (_cross(g, m) + _cross(0.5 * u, g))
        a_w = 0.5 * (_cross(m, g) + _cross(g, 0.5 * w))
        who = np.concatenate([qi.repeat(3), qi[pr], qi[pr]])
        vid = np.concatenate([owner.reshape(-1), np.roll(corners, -1, axis=1)[pr, kr],
                              np.roll(corners, -2, axis=1)[pr, kr]])
        a = np.concatenate([area.reshape(-1), a_u, a_w])
        n = len(q)
        total = np.bincount(who, weights=a, minlength=n)
        dim = self.values.shape[1]
        num = np.stack([np.bincount(who, weights=a * self.values[vid, k], minlength=n)
                        for k in range(dim)], axis=1)
        out = num / total[:, None]
        out[~(total > 0)] = np.nan
        return out

    def _cavities(self, q: np.ndarray, simplex: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bowyer–Watson cavities: pairs (query row, triangle whose circumcircle holds it)."""
        nt = len(self.simplices)
        fq = np.arange(len(q))
        ft = simplex.astype(np.int64)
        seen = np.sort(fq * nt + ft)
        parts_q, parts_t = [fq], [ft]
        while len(fq):
            cq = fq.repeat(3)
            ct = self.neighbors[ft].reshape(-1)
            ok = ct >= 0
            cq, ct = cq[ok], ct[ok]
            d = q[cq] - self.centers[ct]
            ok = np.einsum("nd,nd->n", d, d) < self.radius2[ct]
            key = np.unique(cq[ok] * nt + ct[ok])
            pos = np.clip(np.searchsorted(seen, key), 0, max(len(seen) - 1, 0))
            key = key[seen[pos] != key]
            fq, ft = key // nt, key % nt
            parts_q.append(fq)
            parts_t.append(ft)
            seen = np.sort(np.concatenate([seen, key]))
        return np.concatenate(parts_q), np.concatenate(parts_t)


def visible_vertices(
    camera: PinholeCamera, surface: BodySurface, tolerance: float = OCCLUSION_TOLERANCE
) -> np.ndarray:
    """Indices ``(M,)`` of body vertices the camera sees: in front, front-facing, unoccluded.

    A vertex is occluded when the camera ray towards it first hits the surface nearer
    than ``(1 - tolerance)`` times the vertex's distance from the camera centre.
    """
    v = surface.vertices
    n = surface.vertex_normals
    _, depth = camera.project(v)
    to_cam = camera.center - v
    facing = (np.einsum("nd,nd->n", n, to_cam) > 0) & (depth > 0)
    idx = np.flatnonzero(facing)
    hits = surface.raycast(np.broadcast_to(camera.center, (len(idx), 3)), -to_cam[idx])
    reach = np.linalg.norm(to_cam[idx], axis=1)
    return idx[hits.distance >= reach * (1.0 - tolerance)]


def image_samples(
    camera: PinholeCamera, surface: BodySurface, tolerance: float = OCCLUSION_TOLERANCE
) -> ImageSamples:
    """The visible vertices' ``ũ_t`` and 3D points, triangulated, once per frame and camera."""
    key = ("body_map.image_samples", camera.key, tolerance)

    def build() -> ImageSamples:
        idx = visible_vertices(camera, surface, tolerance)
        uv, _ = camera.project(surface.vertices[idx])
        return ImageSamples.build(uv, surface.vertices[idx], idx)

    return surface.memo(key, build)


def lift(method: str, camera: PinholeCamera, surface: BodySurface, uv: np.ndarray) -> BodyLift:
    """``M_t``: lift pixels ``(N, 2)`` (``(u, v)`` from the top-left) onto the body.

    Parameters
    ----------
    method : {"raycast", "linear", "natural"}
        How ``M_t`` is built (see the module docstring).
    camera : PinholeCamera
        The shot camera at this frame.
    surface : BodySurface
        The body at this frame.
    uv : (N, 2) array_like of float
        Query pixels; non-finite rows come back not valid.

    Raises
    ------
    UsageError
        For an unknown ``method``.
    """
    if method not in BODY_MAPS:
        raise UsageError(f"body map {method!r} is not one of {', '.join(BODY_MAPS)}")
    q = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    finite = np.isfinite(q).all(axis=1)
    if method == "raycast":
        origins, dirs = camera.rays(q[finite])
        hits = surface.raycast(origins, dirs)
        n = len(q)
        tri = np.full(n, -1, np.int64)
        bary = np.full((n, 3), np.nan)
        pts = np.full((n, 3), np.nan)
        tri[finite], bary[finite], pts[finite] = hits.triangle, hits.barycentric, hits.points
        return BodyLift(pts, tri >= 0, tri, bary, np.zeros(n, dtype=bool))
    pts, outside = image_samples(camera, surface).interpolate(method, q)
    return BodyLift(pts, np.isfinite(pts).all(axis=1), extrapolated=outside)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """2D cross product ``a_x b_y - a_y b_x`` over the last axis."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _circumcircles(tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Circumcentres ``(T, 2)`` and squared radii ``(T,)`` of triangles ``(T, 3, 2)``.

    Non-finite for a degenerate (collinear) triangle.
    """
    a = tri[:, 0]
    b = tri[:, 1] - a
    c = tri[:, 2] - a
    d = 2.0 * _cross(b, c)
    bb = np.einsum("nd,nd->n", b, b)
    cc = np.einsum("nd,nd->n", c, c)
    with np.errstate(divide="ignore", invalid="ignore"):
        ux = (c[:, 1] * bb - b[:, 1] * cc) / d
        uy = (b[:, 0] * cc - c[:, 0] * bb) / d
    return a + np.stack([ux, uy], axis=1), ux * ux + uy * uy
