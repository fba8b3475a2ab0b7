"""Track-time eyelid-margin constraint: bound skin vertices follow the predicted margins.

Called once per frame from :meth:`usdskin.tracking.tracker.SkinTracker.step`, after the
corrective step and before the points are lifted through the body, on the tracked
plate positions ``u_t`` (px, ``(x, y)`` from the top-left). The model predicts the
margin control points ``p_j`` on the frame's plate. Near the margins the plate cannot
be trusted (lashes hide the skin), so there the positions are rebuilt from the margins'
*slide* rather than corrected: with ``g_i`` the plate position where the body alone
carries vertex ``i`` from the first frame (its rest body-surface point, projected), the
bound vertices' slides are ``σ_j = p_j - g_{b_j}`` and

    u_i <- (1 - s_i) u_i + s_i (g_i + sum_j w_ij σ_j / sum_j w_ij),
    w_ij = 1 / (d_ij^2 + ε),   s_i = (1 - (D_i / r)^2)^2 for D_i < r, else 0,   D_i = min_j d_ij,

where ``d_ij`` is the graph (geodesic) distance along the skin mesh's edges, in pixels
of the first tracked frame (the rest pose as the camera saw it). A bound vertex lands
exactly on its control point (``s = 1``, ``w`` all its own); the slide field is
interpolated smoothly between the control points and fades into the tracked positions
at ``r``. Interpolating the slide rather than adding the bound vertices' corrections to
the neighbours' tracked positions was measured better (docs/landmarks.md): near the
margins the tracked positions are wrong in ways the margins do not predict. The moved
points are then lifted through the body map like every other vertex. Numpy and SciPy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from usdskin.landmarks.model import LandmarkModel

#: Regularises ``w_ij`` at ``d_ij = 0`` (px²).
_EPS = 1e-6


@dataclass(frozen=True)
class Falloff:
    """The blend of :mod:`this module <.constraint>`'s docstring, precomputed.

    ``rows (M,)`` vertices that move; ``weights (M, B)`` the normalised ``w_ij`` times
    ``s(D_i)`` for the ``B`` bound vertices (zero beyond the radius).
    """

    rows: np.ndarray
    weights: np.ndarray


def graph_falloff(rest_uv: np.ndarray, triangles: np.ndarray, bound: np.ndarray, radius: float) -> Falloff:
    """The falloff of vertices ``bound (B,)`` over the mesh ``triangles (F, 3)`` whose rest
    positions are ``rest_uv (N, 2)`` px; distances along edges, cut at ``radius`` px."""
    n = len(rest_uv)
    e = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    length = np.linalg.norm(rest_uv[e[:, 0]] - rest_uv[e[:, 1]], axis=1)
    graph = coo_matrix((np.maximum(length, 1e-9), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    d = dijkstra(graph, directed=False, indices=bound, limit=radius)  # (B, N), inf beyond
    near = np.min(d, axis=0)
    rows = np.flatnonzero(near < radius)
    dj = d[:, rows].T  # (M, B)
    w = np.where(np.isfinite(dj), 1.0 / (dj**2 + _EPS), 0.0)
    w /= w.sum(axis=1, keepdims=True)
    s = (1.0 - (near[rows] / radius) ** 2) ** 2
    return Falloff(rows, w * s[:, None])


class MarginConstraint:
    """Rebuilds the tracked points of the vertices bound to margin control points, and of
    their neighbours, from the margins the model predicts on each plate.

    ``vertex_indices (B,)`` give the skin vertex of each control point, in the model's
    order (every eye's points, eyes in the model's order); ``rest_uv (N, 2)`` the skin's
    first-frame plate positions (px); ``rest_tri (N,)`` and ``rest_bary (N, 3)`` each
    vertex's first-frame body-surface coordinates (:func:`usdskin.tracking.tracker.body_coordinates`).
    """

    def __init__(self, model: LandmarkModel, vertex_indices: np.ndarray, rest_uv: np.ndarray,
                 triangles: np.ndarray, radius: float, rest_tri: np.ndarray,
                 rest_bary: np.ndarray) -> None:
        n_points = sum(e.n_points for e in model.eyes)
        self.bound = np.asarray(vertex_indices, np.int64)
        if self.bound.shape != (n_points,):
            raise ValueError(f"{self.bound.size} bound vertices for the model's {n_points} control points")
        self.model, self.radius = model, float(radius)
        self.falloff = graph_falloff(np.asarray(rest_uv, np.float64), np.asarray(triangles), self.bound,
                                     self.radius)
        rows = self.falloff.rows
        self._tri, self._bary = np.asarray(rest_tri)[rows], np.asarray(rest_bary)[rows]
        #: position of each bound vertex among ``falloff.rows``
        self._bound_row = np.searchsorted(rows, self.bound)
        self.last_prediction: np.ndarray | None = None

    def predict(self, plate: np.ndarray, where: str = "plate") -> np.ndarray:
        """Every control point ``(B, 2)`` px on ``plate (H, W)`` (grey, display-encoded)."""
        pred = self.model.predict(plate, where)
        return np.concatenate([pred[e.name] for e in self.model.eyes])

    def apply(self, fin, uv: np.ndarray, visible: np.ndarray) -> np.ndarray:
        """``uv (N, 2)`` with the margins' neighbourhood rebuilt (see the module docstring).

        ``fin`` is the frame's :class:`usdskin.tracking.tracker.FrameInput` (plate, camera, body).
        Only ``visible (N,)`` vertices move, and a hidden bound vertex gives no pull.
        """
        target = self.predict(fin.plate, f"plate of frame {fin.frame}")
        self.last_prediction = target
        rows = self.falloff.rows
        g, _ = fin.camera.project(fin.body.points_at(self._tri, self._bary))  # (M, 2)
        ok = visible[self.bound] & np.all(np.isfinite(target), axis=1)
        out = uv.copy()
        if not ok.any():
            return out
        slide = np.where(ok[:, None], target - g[self._bound_row], 0.0)
        w = self.falloff.weights * ok[None, :]
        wsum = w.sum(axis=1)
        pulled = wsum > 0
        s = np.where(pulled, self.falloff.weights.sum(axis=1), 0.0)  # s(D) of the full set
        interp = g + np.divide(w, wsum[:, None], out=np.zeros_like(w), where=pulled[:, None]) @ slide
        move = visible[rows] & pulled
        out[rows[move]] = (1.0 - s[move, None]) * uv[rows[move]] + s[move, None] * interp[move]
        out[self.bound[ok]] = target[ok]
        return out
