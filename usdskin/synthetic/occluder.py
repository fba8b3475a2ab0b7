"""A skin-coloured sphere (a thumb tip) that passes between the camera and the skin.

The occluder of :class:`~.params.SceneParams` ``occluder``: a sphere whose radius on the
plate is 0.19 of the skin patch's length, so that over the patch's middle it hides
about a third of the skin. It crosses the patch across its long axis, in front of the
skin nearest the camera, between 24 % and 80 % of the shot (:data:`CROSSING`), and
waits beside the patch before and after. Its size and path are fixed by the skin's first
frame as the camera sees it, so every frame's plate, truth and shot layer agree.

Numpy only: the renderer, the truth and the shot writer read :meth:`Occluder.world`.
"""

from __future__ import annotations

import numpy as np
import trimesh

from usdskin.geometry.camera import PinholeCamera

#: The crossing's span as fractions of the shot: the sphere moves over the skin between
#: these, beside it before and after.
CROSSING = (0.24, 0.8)
#: Radius of the sphere on the plate, as a fraction of the skin patch's length there.
RADIUS_OF_LENGTH = 0.19
#: Clearance between the sphere and the skin nearest the camera, in scene units (cm).
GAP_CM = 0.3
#: Subdivisions of the icosphere (642 vertices).
SUBDIVISIONS = 3


class Occluder:
    """The sphere's path for a scene; ``world(k)`` gives its mesh at frame ``k``.

    Parameters
    ----------
    skin_world : (N, 3) float
        The skin vertices at the first frame, world space.
    camera : PinholeCamera
        The first frame's camera (the occluder scenes' camera does not move).
    frames : int
        Frames in the shot.
    """

    def __init__(self, skin_world: np.ndarray, camera: PinholeCamera, frames: int) -> None:
        uv, depth = camera.project(skin_world)
        ok = (depth > 0) & camera.in_frame(uv)
        uv, pts = uv[ok], skin_world[ok]
        centre = uv.mean(axis=0)
        _, _, axes = np.linalg.svd(uv - centre, full_matrices=False)
        along, across = axes[0], axes[1]
        length = float(np.ptp((uv - centre) @ along))
        width = float(np.ptp((uv - centre) @ across))
        radius_px = RADIUS_OF_LENGTH * length
        fx = camera.pixel_scale()[0]
        nearest = float(np.min(np.linalg.norm(pts - camera.center, axis=1)))
        angle = radius_px / fx  # the sphere's angular radius (small-angle)
        self.distance = (nearest - GAP_CM) / (1.0 + angle)
        self.radius = angle * self.distance
        reach = 0.5 * width + radius_px * 1.3  # beside the patch: no skin behind the sphere
        self._camera = camera
        self._centre, self._across, self._reach = centre, across, reach
        self._frames = frames
        sphere = trimesh.creation.icosphere(subdivisions=SUBDIVISIONS, radius=1.0)
        self.unit_vertices = np.asarray(sphere.vertices, np.float64)
        self.faces = np.asarray(sphere.faces, np.int64)

    def offset(self, k: int) -> float:
        """Where the sphere is across the patch at frame ``k``: -1 and 1 beside it, 0 over its axis."""
        t = k / max(self._frames - 1, 1)
        lo, hi = CROSSING
        return float(np.clip(2.0 * (t - lo) / (hi - lo) - 1.0, -1.0, 1.0))

    def centre(self, k: int) -> np.ndarray:
        """World centre ``(3,)`` at frame ``k``."""
        px = self._centre + self.offset(k) * self._reach * self._across
        o, d = self._camera.rays(px[None])
        return o[0] + self.distance * d[0]

    def world(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The sphere's mesh at frame ``k``: world vertices ``(V, 3)``, triangles ``(F, 3)``
        (counter-clockwise seen from outside)."""
        return self.centre(k) + self.radius * self.unit_vertices, self.faces
