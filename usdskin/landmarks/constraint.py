"""Track-time eyelid-margin constraint: bound skin vertices follow the predicted margins.

Called once per frame from :meth:`usdskin.tracker.SkinTracker.step`, after the
corrective step and before the points are lifted through the body, on the tracked
plate positions ``u_t`` (px, ``(x, y)`` from the top-left). The model predicts the
margin control points on the frame's plate; each bound vertex ``b_j`` is moved onto its
control point (``Δ_j = p_j - u_t[b_j]``) and every vertex within ``radius`` px of a bound
vertex moves by a blend of the nearby ``Δ_j``:

    u_i += s(D_i) * sum_j w_ij Δ_j / sum_j w_ij,   w_ij = 1 / (d_ij^2 + ε),
    s(D) = (1 - (D / r)^2)^2 for D < r, else 0,   D_i = min_j d_ij,

where ``d_ij`` is the graph (geodesic) distance along the skin mesh's edges, measured in
pixels of the first tracked frame (the rest pose as the camera saw it), so the blend
does not jump across a gap in the skin and a vertex at a bound vertex gets exactly its
``Δ_j``. The moved points are then lifted through the body map like every other
vertex, so the slide that results stays on the body. Numpy and SciPy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from .model import LandmarkModel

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
    """Moves the tracked points of the vertices bound to margin control points, and their
    neighbours, onto the margins the model predicts on each plate.

    ``vertex_indices (B,)`` give the skin vertex of each control point, in the model's
    order (every eye's points, eyes in the model's order).
    """

    def __init__(self, model: LandmarkModel, vertex_indices: np.ndarray, rest_uv: np.ndarray,
                 triangles: np.ndarray, radius: float) -> None:
        n_points = sum(e.n_points for e in model.eyes)
        self.bound = np.asarray(vertex_indices, np.int64)
        if self.bound.shape != (n_points,):
            raise ValueError(f"{self.bound.size} bound vertices for the model's {n_points} control points")
        self.model, self.radius = model, float(radius)
        self.falloff = graph_falloff(np.asarray(rest_uv, np.float64), np.asarray(triangles), self.bound,
                                     self.radius)
        self.last_prediction: np.ndarray | None = None

    def predict(self, plate: np.ndarray, where: str = "plate") -> np.ndarray:
        """Every control point ``(B, 2)`` px on ``plate (H, W)`` (grey, display-encoded)."""
        pred = self.model.predict(plate, where)
        return np.concatenate([pred[e.name] for e in self.model.eyes])

    def apply(self, plate: np.ndarray, uv: np.ndarray, visible: np.ndarray) -> np.ndarray:
        """``uv (N, 2)`` with the bound vertices on the predicted margins and their
        neighbours blended; only ``visible (N,)`` vertices move (a hidden bound vertex
        gives no pull)."""
        target = self.predict(plate)
        self.last_prediction = target
        ok = visible[self.bound] & np.all(np.isfinite(target), axis=1)
        delta = np.where(ok[:, None], target - uv[self.bound], 0.0)
        w = self.falloff.weights * ok[None, :]
        total = self.falloff.weights.sum(axis=1)
        # renormalise over the bound vertices that pull, keeping s(D) of the full set
        scale = np.divide(total, w.sum(axis=1), out=np.zeros_like(total), where=w.sum(axis=1) > 0)
        move = (w * scale[:, None]) @ delta
        out = uv.copy()
        rows = self.falloff.rows
        vis = visible[rows]
        out[rows[vis]] += move[vis]
        out[self.bound[ok]] = target[ok]
        return out
