"""The shot camera as plain arrays: the contract's pixel formula, its rays and its Jacobian.

Conventions (SHOT_FORMAT.md): world space is USD's ``ComputeLocalToWorldTransform`` of
the camera; the camera looks down its local -Z with +Y up; pixels are ``(u, v)`` with
the origin at the top-left corner of the plate and pixel ``i`` spanning ``[i, i+1)``.
Matrices here use the column-vector convention (``X_world = M @ X_cam``), the transpose
of ``Gf.Matrix4d``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np


@dataclass(frozen=True)
class PinholeCamera:
    """A perspective camera at one frame, with the plate size it is imaged onto.

    Lens values are in any one unit (only their ratios matter): ``focal_length``,
    apertures and aperture offsets as authored on the ``UsdGeomCamera``.
    """

    camera_to_world: np.ndarray
    focal_length: float
    horizontal_aperture: float
    vertical_aperture: float
    horizontal_aperture_offset: float
    vertical_aperture_offset: float
    width: int
    height: int

    @property
    def key(self) -> tuple:
        """A hashable identity of this camera (pose, lens and plate size), for per-frame memos."""
        return (np.asarray(self.camera_to_world, np.float64).tobytes(), self.focal_length,
                self.horizontal_aperture, self.vertical_aperture, self.horizontal_aperture_offset,
                self.vertical_aperture_offset, self.width, self.height)

    @property
    def world_to_camera(self) -> np.ndarray:
        return np.linalg.inv(self.camera_to_world)

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world space, shape ``(3,)``."""
        return np.asarray(self.camera_to_world[:3, 3], dtype=np.float64)

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points ``(N, 3)`` to camera space ``(N, 3)``."""
        m = self.world_to_camera
        return np.asarray(points, np.float64) @ m[:3, :3].T + m[:3, 3]

    def pixel_scale(self) -> tuple[float, float, float, float]:
        """``(su, sv, cu, cv)``: the affine pixel map of the image plane, ``u = su * x/-z + cu``,
        ``v = sv * y/-z + cv`` for camera-space ``(x, y, z)`` (for compiled code that projects)."""
        return self._scale()

    def _scale(self) -> tuple[float, float, float, float]:
        """Affine pixel map of the normalised image plane: ``u = su * x/-z + cu``."""
        su = self.focal_length / (self.horizontal_aperture / 2.0) * self.width / 2.0
        sv = -self.focal_length / (self.vertical_aperture / 2.0) * self.height / 2.0
        cu = (1.0 - self.horizontal_aperture_offset / (self.horizontal_aperture / 2.0)) * self.width / 2.0
        cv = (1.0 + self.vertical_aperture_offset / (self.vertical_aperture / 2.0)) * self.height / 2.0
        return su, sv, cu, cv

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points ``(N, 3)`` to pixels ``(N, 2)`` and depth ``(N,)`` along the view axis.

        Exactly the contract's formula: ``x_ndc = (f X/-Z - o_h) / (A_h/2)``,
        ``u = (x_ndc + 1)/2 W``, ``v = (1 - y_ndc)/2 H``. Points behind the camera
        (depth <= 0) get non-finite pixels; callers mask them by depth.
        """
        pc = self.to_camera(points)
        depth = -pc[:, 2]
        su, sv, cu, cv = self._scale()
        with np.errstate(divide="ignore", invalid="ignore"):
            u = su * pc[:, 0] / depth + cu
            v = sv * pc[:, 1] / depth + cv
        return np.stack([u, v], axis=1), depth

    def jacobian(self, points: np.ndarray) -> np.ndarray:
        """``d(u, v)/d(X_world)`` at each point, shape ``(N, 2, 3)``, pixels per scene unit."""
        pc = self.to_camera(points)
        su, sv, _, _ = self._scale()
        z = -pc[:, 2]
        j_cam = np.zeros((len(pc), 2, 3))
        j_cam[:, 0, 0] = su / z
        j_cam[:, 0, 2] = su * pc[:, 0] / z**2
        j_cam[:, 1, 1] = sv / z
        j_cam[:, 1, 2] = sv * pc[:, 1] / z**2
        return j_cam @ self.world_to_camera[:3, :3]

    def rays(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera rays through pixels ``(N, 2)``: world origins ``(N, 3)``, unit directions ``(N, 3)``."""
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        su, sv, cu, cv = self._scale()
        d_cam = np.stack([(uv[:, 0] - cu) / su, (uv[:, 1] - cv) / sv, -np.ones(len(uv))], axis=1)
        d = d_cam @ self.camera_to_world[:3, :3].T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.broadcast_to(self.center, d.shape).copy(), d

    def in_frame(self, uv: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether pixels ``(N, 2)`` lie on the plate, ``margin`` pixels inside its border."""
        u, v = uv[:, 0], uv[:, 1]
        with np.errstate(invalid="ignore"):
            return (
                np.isfinite(u) & np.isfinite(v)
                & (u >= margin) & (u <= self.width - margin)
                & (v >= margin) & (v <= self.height - margin)
            )


@numba.njit(cache=True, nogil=True)
def world_jacobian(w2c, su, sv, x, y, z, jac):  # pragma: no cover - compiled
    """For compiled per-point loops: the camera-space point of world ``(x, y, z)`` and
    ``d(u, v)/d(world)`` into ``jac (2, 3)``, for ``w2c`` = ``world_to_camera`` and ``(su, sv)``
    of :meth:`PinholeCamera.pixel_scale` (the same formula as :meth:`PinholeCamera.jacobian`).

    Returns ``(px, py, depth)``: ``u = su * px / depth + cu``, ``v = sv * py / depth + cv``.
    """
    px = w2c[0, 0] * x + w2c[0, 1] * y + w2c[0, 2] * z + w2c[0, 3]
    py = w2c[1, 0] * x + w2c[1, 1] * y + w2c[1, 2] * z + w2c[1, 3]
    depth = -(w2c[2, 0] * x + w2c[2, 1] * y + w2c[2, 2] * z + w2c[2, 3])
    a0, a2 = su / depth, su * px / (depth * depth)
    b1, b2 = sv / depth, sv * py / (depth * depth)
    for c in range(3):
        jac[0, c] = a0 * w2c[0, c] + a2 * w2c[2, c]
        jac[1, c] = b1 * w2c[1, c] + b2 * w2c[2, c]
    return px, py, depth
