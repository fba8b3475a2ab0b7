"""The analytic body: a tapered, elliptic tube that twists, bends at a joint and moves.

The body surface is parametrised by ``(a, s)``: ``a`` is the angle around the tube's axis
in radians, in ``[-pi, pi)``, ``a = 0`` facing local +Z; ``s`` is the distance along the
rest axis in scene units (cm), in ``[0, length]``, local +X pointing from the base
(``s = 0``) to the tip. The *body mesh* is the regular ``(a, s)`` grid of this surface,
deformed per frame and rounded to float32 (what USD stores), split into triangles along
a fixed diagonal; the body surface is that piecewise-linear mesh, so a point given by
``(a, s)`` lies on the mesh exactly, and a ray hit on the mesh maps back to ``(a, s)`` by
barycentric interpolation of its corners' parameters (the map is affine per triangle).

Numpy only; points are in the body prim's local space unless a function says otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TubeShape:
    """Rest shape and tessellation of the tube.

    length: rest length along local +X (cm). radius_base, radius_tip: radii at ``s = 0``
    and ``s = length`` (cm), linear taper in between. flatness: the cross-section is an
    ellipse with half-axes ``r`` (local Z) and ``r * (1 - flatness)`` (local Y).
    cap_base, cap_tip: length of the rounded closure at each end (cm; 0 leaves that end
    open); the radius falls to 0 there like a half ellipse. n_around, n_along: grid cells
    around and along the tube.
    """

    length: float
    radius_base: float
    radius_tip: float
    flatness: float
    cap_base: float
    cap_tip: float
    n_around: int
    n_along: int

    def radius(self, s: np.ndarray) -> np.ndarray:
        """Radius along local Z at axis positions ``s`` (cm), shape of ``s``."""
        s = np.asarray(s, np.float64)
        r = self.radius_base + (self.radius_tip - self.radius_base) * s / self.length
        f = np.ones_like(s)
        if self.cap_tip > 0:
            x = np.clip((s - (self.length - self.cap_tip)) / self.cap_tip, 0.0, 1.0)
            f = f * np.sqrt(1.0 - x**2)
        if self.cap_base > 0:
            x = np.clip((self.cap_base - s) / self.cap_base, 0.0, 1.0)
            f = f * np.sqrt(1.0 - x**2)
        return r * f

    def rest_points(self, a: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Analytic rest surface at parameters ``a`` (rad), ``s`` (cm): points ``(N, 3)``."""
        a, s = np.broadcast_arrays(np.asarray(a, np.float64), np.asarray(s, np.float64))
        r = self.radius(s)
        return np.stack([s, r * (1.0 - self.flatness) * np.sin(a), r * np.cos(a)], axis=-1)

    @property
    def grid_a(self) -> np.ndarray:
        """Angles of the grid columns, ``(n_around,)``, rad, from ``-pi``."""
        return -np.pi + 2.0 * np.pi * np.arange(self.n_around) / self.n_around

    @property
    def grid_s(self) -> np.ndarray:
        """Axis positions of the grid rings, ``(n_along + 1,)``, cm."""
        return self.length * np.arange(self.n_along + 1) / self.n_along

    def vertex_params(self) -> np.ndarray:
        """``(a, s)`` of every mesh vertex, ``(V, 2)``; vertex ``i * n_around + j``."""
        aa, ss = np.meshgrid(self.grid_a, self.grid_s)
        return np.stack([aa.ravel(), ss.ravel()], axis=1)

    def faces(self) -> np.ndarray:
        """Triangles ``(F, 3)`` of vertex indices, counter-clockwise seen from outside.

        Cell ``(i, j)`` (ring ``i``, column ``j``) gives faces ``2 c`` and ``2 c + 1`` with
        ``c = i * n_around + j``: ``(v00, v10, v11)`` where the in-cell fractions satisfy
        ``fs >= fa`` and ``(v00, v11, v01)`` where ``fa > fs``.
        """
        n = self.n_around
        i, j = np.meshgrid(np.arange(self.n_along), np.arange(n), indexing="ij")
        v00 = i * n + j
        v01 = i * n + (j + 1) % n
        v10 = v00 + n
        v11 = v01 + n
        tri_a = np.stack([v00, v10, v11], axis=-1).reshape(-1, 3)
        tri_b = np.stack([v00, v11, v01], axis=-1).reshape(-1, 3)
        return np.stack([tri_a, tri_b], axis=1).reshape(-1, 3).astype(np.int32)

    def face_corner_params(self) -> np.ndarray:
        """``(a, s)`` at each face corner, ``(F, 3, 2)``, with ``a`` unwrapped across the seam.

        Interpolating these with a hit's barycentric coordinates gives the hit's ``(a, s)``;
        ``a`` may then reach ``pi`` and needs wrapping into ``[-pi, pi)``.
        """
        n = self.n_around
        da, ds = 2.0 * np.pi / n, self.length / self.n_along
        i, j = np.meshgrid(np.arange(self.n_along), np.arange(n), indexing="ij")
        a0, s0 = (-np.pi + j * da).ravel(), (i * ds).ravel()
        c00, c01 = np.stack([a0, s0], -1), np.stack([a0 + da, s0], -1)
        c10, c11 = np.stack([a0, s0 + ds], -1), np.stack([a0 + da, s0 + ds], -1)
        tri_a = np.stack([c00, c10, c11], axis=1)
        tri_b = np.stack([c00, c11, c01], axis=1)
        return np.stack([tri_a, tri_b], axis=1).reshape(-1, 3, 2)

    def locate(self, a: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Mesh face, its three vertex indices and barycentric weights of parameters ``(a, s)``.

        Returns ``face (N,)``, ``corners (N, 3)`` vertex indices and ``weights (N, 3)``,
        such that the surface point is ``weights @ vertices[corners]``. ``a`` wraps, ``s`` is
        clamped to ``[0, length]``.
        """
        n = self.n_around
        fj = (np.asarray(a, np.float64) + np.pi) / (2.0 * np.pi) * n
        fj = np.mod(fj, n)
        j = np.minimum(np.floor(fj).astype(np.int64), n - 1)
        fa = fj - j
        fi = np.clip(np.asarray(s, np.float64), 0.0, self.length) / self.length * self.n_along
        i = np.minimum(np.floor(fi).astype(np.int64), self.n_along - 1)
        fs = fi - i
        v00 = i * n + j
        v01 = i * n + (j + 1) % n
        v10, v11 = v00 + n, v01 + n
        lower = fs >= fa
        corners = np.where(
            lower[:, None], np.stack([v00, v10, v11], -1), np.stack([v00, v11, v01], -1)
        )
        weights = np.where(
            lower[:, None],
            np.stack([1.0 - fs, fs - fa, fa], -1),
            np.stack([1.0 - fa, fs, fa - fs], -1),
        )
        face = 2 * (i * n + j) + np.where(lower, 0, 1)
        return face, corners, weights


@dataclass(frozen=True)
class BodyPose:
    """The body's deformation at one frame, applied in this order to rest points.

    twist: twist at the tip (rad) about local +X, growing linearly from 0 at the base.
    bend: bend angle (rad) at the joint, about local +Z, positive flexing the tip towards
    local -Y, spread smoothly over ``[joint - bend_half_width, joint + bend_half_width]``
    along the axis (a circular arc there, so the surface stays smooth).
    yaw: rigid rotation about local +Y through the base (rad). translate: rigid translation
    (cm), shape ``(3,)``. extra_bends: more joints, each ``(joint, bend, bend_half_width)``
    like the first; all bends are applied from the most distal joint to the most proximal,
    so each rigidly carries the segments beyond it (each bend must stay under 90 degrees).
    """

    twist: float
    bend: float
    joint: float
    bend_half_width: float
    yaw: float
    translate: tuple[float, float, float]
    extra_bends: tuple[tuple[float, float, float], ...] = ()


def _bend(x: np.ndarray, y: np.ndarray, joint: float, bend: float,
          half_width: float) -> tuple[np.ndarray, np.ndarray]:
    """One joint's bend of axial ``x`` and ``y`` (cm): a circular arc over the joint's span."""
    lo = joint - half_width
    span = 2.0 * half_width
    big_r = span / bend
    theta = bend * np.clip((x - lo) / span, 0.0, 1.0)
    past = np.maximum(x - (lo + span), 0.0)
    before = x < lo
    nx = lo + (big_r + y) * np.sin(theta) + past * np.cos(theta)
    ny = -big_r + (big_r + y) * np.cos(theta) - past * np.sin(theta)
    return np.where(before, x, nx), np.where(before, y, ny)


def deform(shape: TubeShape, pose: BodyPose, rest: np.ndarray) -> np.ndarray:
    """Apply ``pose`` to rest points ``(N, 3)`` (cm, local): deformed points ``(N, 3)``."""
    x, y, z = rest[:, 0], rest[:, 1], rest[:, 2]
    phi = pose.twist * x / shape.length
    y, z = y * np.cos(phi) - z * np.sin(phi), y * np.sin(phi) + z * np.cos(phi)
    bends = sorted([(pose.joint, pose.bend, pose.bend_half_width), *pose.extra_bends], reverse=True)
    for joint, bend, half_width in bends:
        if abs(bend) > 1e-12:
            x, y = _bend(x, y, joint, bend, half_width)
    c, s_ = np.cos(pose.yaw), np.sin(pose.yaw)
    x, z = c * x + s_ * z, -s_ * x + c * z
    return np.stack([x, y, z], axis=1) + np.asarray(pose.translate, np.float64)


def body_vertices(shape: TubeShape, pose: BodyPose) -> np.ndarray:
    """Body mesh vertices at ``pose``, ``(V, 3)``, local space, as the USD layer stores them.

    Rounded to 1e-4 scene units (a micrometre in cm; it shortens the text of a ``.usda``
    layer by a third) and then to float32 (``point3f``), so the numpy body is exactly the
    body the tracker reads and the truth lies on it.
    """
    p = shape.vertex_params()
    pts = deform(shape, pose, shape.rest_points(p[:, 0], p[:, 1]))
    return np.round(pts, 4).astype(np.float32).astype(np.float64)


def surface_points(
    shape: TubeShape, vertices: np.ndarray, a: np.ndarray, s: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Points ``(N, 3)`` of the body mesh ``vertices`` at parameters ``(a, s)``; faces ``(N,)``."""
    face, corners, w = shape.locate(a, s)
    return np.einsum("nk,nkd->nd", w, vertices[corners]), face


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit outward normals ``(F, 3)``; degenerate faces get zeros."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals ``(V, 3)`` for smooth shading."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    acc = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(acc, faces[:, k], n)
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    return np.divide(acc, norm, out=np.zeros_like(acc), where=norm > 0)
