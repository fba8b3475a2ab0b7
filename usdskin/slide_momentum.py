"""A motion prior for the slide: each vertex continues last frame's slide, as the body moves.

The default prediction keeps every vertex on its body-surface point (the slide found so far is
kept, the new slide is left to the registration). Where the skin turns away from the camera the
plate shows little of that new slide, and the registration, which is absolute but smooth, may leave
part of it out. With the default registration this prior costs 3D accuracy on every scene
measured (docs/accuracy.md, "A slide prior gated by the body's own motion"), so it is opt-in. Skin
slides *because* the
body moves, so the slide a vertex made last frame is a good guess at this frame's where the body
keeps moving as it did, and a bad one where it stops or turns back. The prediction here is

    x*_t = B_t(a_{t-1}) + gain * r * s̃_{t-1},    r = <m_t, m_{t-1}> / (|m_{t-1}|² + ε²),

with ``B_t(a)`` the body-surface point of the vertex's body coordinates ``a`` on frame ``t``'s
body, ``m_t = B_t(a_{t-1}) - B_{t-1}(a_{t-1})`` the body's own motion at the vertex (so ``r`` is
1 where the body moves on as before, 0 where it stops, negative where it turns back; clipped to
±``R_MAX``), and ``s̃_{t-1}`` the vertex's last slide (the tracked point minus the body-surface
point it was predicted from), averaged over its mesh neighbourhood with weights that favour skin
the camera sees face-on: a grazing vertex's own slide is what the plate measures worst, so it
takes most of its neighbours'. Without that averaging the prior drifts on `long`'s
flex-and-return (docs/accuracy.md measures both). A still body gives ``r = 0``: no prior.

Everything is in world space and unit-free (``ε`` is relative to the skin's size). Nothing here
imports ``pxr``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp

if TYPE_CHECKING:
    from .body_surface import BodySurface
    from .camera import PinholeCamera

#: Neighbourhood averaging passes of the last slide (each reaches one more ring of the mesh).
SPREAD_PASSES = 10
#: The body-motion ratio ``r`` is clipped to ``[-R_MAX, R_MAX]``.
R_MAX = 1.5
#: ``ε`` of the ratio, as a fraction of the skin's rest bounding-box diagonal.
MOTION_EPS = 1e-5
#: The arrays :meth:`SlideMomentum.state` adds to the tracker's state (and a checkpoint's).
STATE_KEYS = ("momentum_points", "momentum_slide", "momentum_motion", "momentum_known")


class SlideMomentum:
    """The prior's memory between frames and its prediction; ``gain`` 0 is off.

    ``triangles (F, 3)`` and ``rest_points (N, 3)`` are the tracked skin's. Call
    :meth:`reset` at a track's first frame (and whenever the slide was not observed),
    :meth:`predict` before a frame's correction, :meth:`observe` after it.
    """

    def __init__(self, triangles: np.ndarray, rest_points: np.ndarray, gain: float) -> None:
        self.gain = float(gain)
        self.n = len(rest_points)
        self._triangles = np.asarray(triangles, np.int64)
        extent = np.ptp(np.asarray(rest_points, np.float64), axis=0) if self.n else np.zeros(3)
        self._eps2 = (MOTION_EPS * float(np.linalg.norm(extent))) ** 2
        self._adjacency: sp.csr_matrix | None = None
        self.points: np.ndarray | None = None  # x_{t-1}, on frame t-1's body
        self.slide: np.ndarray | None = None  # s_{t-1}, zero where it was not observed
        self.motion: np.ndarray | None = None  # m_{t-1}

    @property
    def enabled(self) -> bool:
        return self.gain > 0.0

    # ------------------------------------------------------------------ state
    def reset(self, points: np.ndarray) -> None:
        """Forget the slide: ``points (N, 3)`` are the vertices now, nothing is known of motion."""
        self.points, self.slide, self.motion = np.array(points, np.float64), None, None

    def state(self) -> dict[str, np.ndarray]:
        """Copies of the memory, for :meth:`SkinTracker.export_state` (empty when off)."""
        if not self.enabled or self.points is None:
            return {}
        known = self.slide is not None and self.motion is not None
        zeros = np.zeros((self.n, 3))
        return {"momentum_points": self.points.copy(),
                "momentum_slide": self.slide.copy() if known else zeros,
                "momentum_motion": self.motion.copy() if known else zeros,
                "momentum_known": np.array(known)}

    def load(self, state: dict[str, np.ndarray]) -> None:
        """Restore :meth:`state`'s arrays; without them (a state saved with the prior off) the
        memory is empty: the next frame predicts nothing and starts it again."""
        if STATE_KEYS[0] not in state:
            self.points = self.slide = self.motion = None
            return
        self.points = np.array(state["momentum_points"], np.float64)
        known = bool(state["momentum_known"])
        self.slide = np.array(state["momentum_slide"], np.float64) if known else None
        self.motion = np.array(state["momentum_motion"], np.float64) if known else None

    # ------------------------------------------------------------------ frames
    def predict(self, cam: PinholeCamera, body: BodySurface, anchor_pts: np.ndarray,
                anchor_tri: np.ndarray, observed: np.ndarray) -> np.ndarray | None:
        """World points ``x*_t (N, 3)`` (the module's formula), or ``None`` when there is
        nothing to go on (off, the first frames, or a still body).

        ``anchor_pts (N, 3)``: ``B_t(a_{t-1})``; ``anchor_tri (N,)``: the body triangles of
        ``a_{t-1}``; ``observed (N,)``: vertices tracked on the last frame (the others'
        slides count for nothing in the averaging).
        """
        if not self.enabled or self.slide is None or self.motion is None or self.points is None:
            return None
        now = anchor_pts - self.points
        before = self.motion
        ratio = np.sum(now * before, axis=1) / (np.sum(before * before, axis=1) + self._eps2 + 1e-300)
        np.clip(ratio, -R_MAX, R_MAX, out=ratio)
        if not np.any(ratio):
            return None
        view = cam.center - anchor_pts
        facing = np.abs(np.sum(body.face_normals[anchor_tri] * view, axis=1))
        facing /= np.maximum(np.linalg.norm(view, axis=1), 1e-300)
        weight = np.where(observed, facing, 0.0) ** 2
        step = self.spread(ratio[:, None] * self.slide, weight)
        return anchor_pts + self.gain * step

    def observe(self, points: np.ndarray, predicted_from: np.ndarray, tracked: np.ndarray) -> None:
        """Remember frame ``t``: the vertices ``points (N, 3)``, the body-surface points
        ``predicted_from (N, 3)`` they started the frame at (``B_t(a_{t-1})``, so the body's
        motion ``m_t`` is theirs minus the last frame's points) and the vertices ``tracked
        (N,)`` on this plate."""
        if not self.enabled:
            return
        pts = np.asarray(points, np.float64)
        self.slide = np.where(tracked[:, None], pts - predicted_from, 0.0)
        self.motion = predicted_from - self.points if self.points is not None else np.zeros_like(pts)
        self.points = pts.copy()

    def spread(self, values: np.ndarray, weight: np.ndarray) -> np.ndarray:
        """``values (N, 3)`` averaged over each vertex's mesh neighbourhood, ``weight (N,)``
        per vertex, :data:`SPREAD_PASSES` times (a vertex whose neighbourhood weighs
        nothing gets zero)."""
        a = self._neighbours()
        total = (a @ weight + 1e-300)[:, None]  # the same every pass
        out = values
        for _ in range(SPREAD_PASSES):
            out = (a @ (weight[:, None] * out)) / total
        return out

    def _neighbours(self) -> sp.csr_matrix:
        """The mesh's 1-ring adjacency, each vertex its own neighbour too (built once)."""
        if self._adjacency is None:
            t, n = self._triangles, self.n
            rows = np.concatenate([t[:, 0], t[:, 1], t[:, 2], t[:, 1], t[:, 2], t[:, 0], np.arange(n)])
            cols = np.concatenate([t[:, 1], t[:, 2], t[:, 0], t[:, 0], t[:, 1], t[:, 2], np.arange(n)])
            a = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
            a.data[:] = 1.0  # shared edges counted once
            self._adjacency = a
        return self._adjacency
