"""What every synthetic scene shares: time, the parent transform, the camera, the skin grid.

A scene (:class:`~.scene.Scene` for the tubes, :class:`~.eye.EyeScene` for the eye region)
has a body surface parametrised by ``(a, s)`` (its *chart*), a body mesh that is the
regular grid of that chart, and a reference skin with fixed *material coordinates*
``(alpha, sigma)`` that a slide maps to chart coordinates per frame. Numpy only.

World space is the shot's: body and skin sit under one parent Xform whose static
transform (a translation, then a rotation about +Y) is :attr:`SceneBase.parent_matrix`.
Matrices are 4 x 4, column-vector convention (``X_world = M @ X``). Lengths are cm
(``metersPerUnit = 0.01``), angles rad unless named ``*_deg``. Frame ``k`` (0-based) is
time code ``start_time_code + k``.
"""

from __future__ import annotations

import math
from functools import cached_property

import numpy as np

from usdskin.geometry.camera import PinholeCamera
from usdskin.synthetic.params import SceneParams
from usdskin.synthetic.tube import surface_points, vertex_normals


def ease(x: np.ndarray | float) -> np.ndarray:
    """Smooth ramp 0 -> 1 on ``[0, 1]`` (cosine), clamped outside."""
    return 0.5 - 0.5 * np.cos(np.pi * np.clip(x, 0.0, 1.0))


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Camera-to-world 4 x 4 of a camera at ``eye`` looking at ``target`` (-Z forward, +Y up)."""
    back = eye - target
    back = back / np.linalg.norm(back)
    right = np.cross(up, back)
    right /= np.linalg.norm(right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, np.cross(back, right), back, eye
    return m


def grid_skin(rng: np.random.Generator, na: int, ns: int, a_range: tuple[float, float],
              s_range: tuple[float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A jittered ``na x ns`` cell grid of material coordinates, split into tris and quads.

    Interior grid nodes are jittered by up to 0.3 cell; each cell becomes a quad or one of
    two triangle pairs at random. Returns ``material (N, 2)`` (``alpha, sigma``), face
    vertex counts ``(F,)`` and face vertex indices ``(sum counts,)``, int32.
    """
    p, q = np.meshgrid(np.arange(na + 1), np.arange(ns + 1))
    fp = p + np.where((p > 0) & (p < na), rng.uniform(-0.3, 0.3, p.shape), 0.0)
    fq = q + np.where((q > 0) & (q < ns), rng.uniform(-0.3, 0.3, q.shape), 0.0)
    alpha = a_range[0] + (a_range[1] - a_range[0]) * fp / na
    sigma = s_range[0] + (s_range[1] - s_range[0]) * fq / ns
    material = np.stack([alpha.ravel(), sigma.ravel()], axis=1)
    kind = rng.integers(0, 3, size=(ns, na))
    qq, pp = np.meshgrid(np.arange(ns), np.arange(na), indexing="ij")
    v00 = (qq * (na + 1) + pp).ravel()
    v01, v10, v11 = v00 + 1, v00 + na + 1, v00 + na + 2
    kind = kind.ravel()[:, None]
    quad = np.stack([v00, v10, v11, v01, -np.ones_like(v00), -np.ones_like(v00)], axis=1)
    tri1 = np.stack([v00, v10, v11, v00, v11, v01], axis=1)
    tri2 = np.stack([v00, v10, v01, v10, v11, v01], axis=1)
    cells = np.where(kind == 0, quad, np.where(kind == 1, tri1, tri2)).ravel()
    counts = np.where(kind == 0, np.array([[4, 0]]), np.array([[3, 3]])).ravel()
    counts, flat = counts[counts > 0], cells[cells >= 0]
    return material, counts.astype(np.int32), flat.astype(np.int32)


def skin_grid_size(area_cm2: float, extent: tuple[float, float], cell: float,
                   vertices: int | None) -> tuple[int, int, float]:
    """Cells ``(n_a, n_s)`` of a skin grid over ``extent`` (cm along ``a`` and ``s``).

    ``cell`` (cm) is the scene's default cell; ``vertices`` asks for about that many
    vertices instead (the cell becomes ``sqrt(area / vertices)``). Returns the counts and
    the cell used.
    """
    if vertices is not None:
        cell = math.sqrt(area_cm2 / vertices)
    return (max(2, int(round(extent[0] / cell))), max(2, int(round(extent[1] / cell))), cell)


class SceneBase:
    """Time, parent transform, camera and skin queries shared by every scene.

    A subclass sets ``params``, ``shape`` (with ``faces()``, ``face_corner_params()``,
    ``locate()``, ``vertex_params()``), ``slide`` (``forward``/``inverse``),
    ``skin_material``, ``skin_face_counts``, ``skin_face_indices``, ``parent_translate``,
    ``parent_rotate_y_deg``, ``texture_width``, ``texture_height``, ``_pre`` (its preset),
    ``_target_local`` and ``_distance``; and defines :meth:`body_local`,
    :meth:`slide_weight` and :meth:`material_to_st`.
    """

    focal_length = 50.0
    horizontal_aperture = 36.0
    params: SceneParams

    # ---------------------------------------------------------------- time
    @property
    def time_codes(self) -> list[int]:
        """Time code of each frame."""
        return [self.params.start_time_code + k for k in range(self.params.frames)]

    def body_local(self, k: int) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def slide_weight(self, k: int) -> float:  # pragma: no cover - abstract
        raise NotImplementedError

    def material_to_st(self, alpha: np.ndarray, sigma: np.ndarray) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def overlay_albedo(self, k: int, alpha: np.ndarray, sigma: np.ndarray,
                       albedo: np.ndarray) -> np.ndarray:
        """Linear ``albedo (N, 3)`` at material ``(alpha, sigma)`` as frame ``k`` shows it.

        The atlas's albedo unchanged; a scene with something drawn over the skin that the
        atlas does not hold (the eye's lashes) overrides it. Used by the ray caster.
        """
        return albedo

    def hit_material(self, params: np.ndarray, weight: float) -> tuple[np.ndarray, np.ndarray]:
        """Material ``(alpha, sigma)`` of chart points ``params (N, 2)`` at slide ``weight``."""
        return self.slide.inverse(params[:, 0], params[:, 1], weight)

    # ---------------------------------------------------------------- body
    @property
    def parent_matrix(self) -> np.ndarray:
        """Parent Xform's local-to-world 4 x 4: ``translate @ rotateY``."""
        t = math.radians(self.parent_rotate_y_deg)
        m = np.eye(4)
        c, s = math.cos(t), math.sin(t)
        m[:3, :3] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
        m[:3, 3] = self.parent_translate
        return m

    def to_world(self, points: np.ndarray) -> np.ndarray:
        """Parent-space points ``(N, 3)`` to world ``(N, 3)``."""
        m = self.parent_matrix
        return points @ m[:3, :3].T + m[:3, 3]

    def body_world(self, k: int) -> np.ndarray:
        """Body mesh vertices at frame ``k`` in world space, ``(V, 3)``."""
        return self.to_world(self.body_local(k))

    @cached_property
    def occluder(self):
        """The :class:`~.occluder.Occluder` of ``params.occluder``, else ``None``."""
        if not self.params.occluder:
            return None
        from usdskin.synthetic.occluder import Occluder

        return Occluder(self.skin_world(0)[0], self.camera(0), self.params.frames)

    def occluder_world(self, k: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The occluder's world vertices ``(V, 3)`` and triangles at frame ``k``, or ``None``."""
        return None if self.occluder is None else self.occluder.world(k)

    # ---------------------------------------------------------------- skin
    @property
    def skin_st(self) -> np.ndarray:
        """Atlas coordinates ``(N, 2)`` of the skin vertices, float32 values as USD stores them."""
        st = self.material_to_st(self.skin_material[:, 0], self.skin_material[:, 1])
        return st.astype(np.float32).astype(np.float64)

    def skin_params(self, k: int) -> np.ndarray:
        """Chart coordinates ``(a, s)`` of every skin vertex at frame ``k``, ``(N, 2)``."""
        a, s = self.slide.forward(self.skin_material[:, 0], self.skin_material[:, 1],
                                  self.slide_weight(k))
        return np.stack([a, s], axis=1)

    def skin_world(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """True skin vertices at frame ``k``, world ``(N, 3)``, and their body faces ``(N,)``."""
        p = self.skin_params(k)
        pts, face = surface_points(self.shape, self.body_local(k), p[:, 0], p[:, 1])
        return self.to_world(pts), face

    def body_attached_world(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Skin vertices glued to the body at frame 0, world ``(N, 3)``, and faces ``(N,)``."""
        p = self.skin_params(0)
        pts, face = surface_points(self.shape, self.body_local(k), p[:, 0], p[:, 1])
        return self.to_world(pts), face

    def material_grid(self, refine: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A material-coordinate grid over the whole body, ``refine`` cells per body cell.

        Returns ``material (M, 2)``, triangles ``(F, 3)`` (counter-clockwise seen from
        outside, like the body's) and the grid shape ``(rows, cols)``. Subclasses with a
        periodic chart repeat the seam column so that ``st`` does not wrap inside a face.
        """
        a_nodes, s_nodes = self._material_axes(refine)
        aa, ss = np.meshgrid(a_nodes, s_nodes)
        rows, cols = aa.shape
        i, j = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing="ij")
        v00 = (i * cols + j).ravel()
        v01, v10, v11 = v00 + 1, v00 + cols, v00 + cols + 1
        tris = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])
        return np.stack([aa.ravel(), ss.ravel()], axis=1), tris.astype(np.int64), (rows, cols)

    def _material_axes(self, refine: int) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover
        raise NotImplementedError

    def true_surface(self, k: int, refine: int = 3) -> dict[str, np.ndarray]:
        """The true skin surface at frame ``k`` as a textured triangle mesh, world space.

        The body surface at the slid chart coordinates of a dense material grid: ``points
        (M, 3)`` lie on the body mesh, ``normals (M, 3)`` are the body's smooth vertex
        normals interpolated there, ``st (M, 2)`` are the material's atlas coordinates
        (USD convention, ``t`` up) and ``triangles (F, 3)``. Rendering it shows the atlas
        carried by the slide, without inverting the slide per ray.
        """
        material, tris, _ = self.material_grid(refine)
        a, s = self.slide.forward(material[:, 0], material[:, 1], self.slide_weight(k))
        verts = self.body_local(k)
        face, corners, w = self.shape.locate(a, s)
        pts = np.einsum("nk,nkd->nd", w, verts[corners])
        vn = vertex_normals(verts, self.shape.faces())
        n = np.einsum("nk,nkd->nd", w, vn[corners])
        rot = self.parent_matrix[:3, :3]
        n = n @ rot.T
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        st = self.material_to_st(material[:, 0], material[:, 1])
        return dict(points=self.to_world(pts), normals=n, st=st, triangles=tris)

    # ---------------------------------------------------------------- camera
    @property
    def vertical_aperture(self) -> float:
        """Vertical aperture (mm), float32-exact, matching the plate aspect."""
        return float(np.float32(self.horizontal_aperture * self.params.height / self.params.width))

    def _view_direction(self, az: float, el: float) -> np.ndarray:
        return np.array([math.sin(az) * math.cos(el), math.sin(el), math.cos(az) * math.cos(el)])

    def _fit_in_view(self, pts: np.ndarray) -> None:
        """Aim at the centre of ``pts (N, 3)`` (parent space) from the first camera's
        direction and back off until they fill ``fit`` times the frame."""
        pre = self._pre
        d = self._view_direction(math.radians(pre["camera_azimuth_deg"]),
                                 math.radians(pre["camera_elevation_deg"]))
        rot = self.parent_matrix[:3, :3]
        frame = look_at(rot @ d, np.zeros(3), np.array([0.0, 1.0, 0.0]))[:3, :3]
        local = pts @ rot.T @ frame  # parent -> world rotation, then into the camera axes
        lo, hi = local.min(axis=0), local.max(axis=0)
        centre = 0.5 * (lo + hi)
        self._target_local = rot.T @ (frame @ centre)
        ext_x, ext_y = hi[0] - lo[0], hi[1] - lo[1]
        self._distance = 0.5 * (hi[2] - lo[2]) + pre["fit"] * self.focal_length * max(
            ext_x / self.horizontal_aperture, ext_y / self.vertical_aperture)

    def camera_to_world(self, k: int) -> np.ndarray:
        """Camera-to-world 4 x 4 at frame ``k``."""
        pre = self._pre
        az = math.radians(pre["camera_azimuth_deg"])
        el = math.radians(pre["camera_elevation_deg"])
        dist = self._distance * self.params.view_scale
        if self.params.camera_motion:
            d_az, d_el, dolly = pre.get("camera_orbit", (10.0, 5.0, 0.08))
            m = float(ease(k / (self.params.frames - 1)))
            az += math.radians(d_az) * m
            el -= math.radians(d_el) * m
            dist *= 1.0 - dolly * m
        d = self._view_direction(az, el)
        eye_local = self._target_local + dist * d
        mp = self.parent_matrix
        eye = mp[:3, :3] @ eye_local + mp[:3, 3]
        target = mp[:3, :3] @ self._target_local + mp[:3, 3]
        return look_at(eye, target, np.array([0.0, 1.0, 0.0]))

    def camera(self, k: int) -> PinholeCamera:
        """The shot camera at frame ``k`` with the plate size."""
        oh, ov = (float(np.float32(v)) for v in self.params.aperture_offset)
        return PinholeCamera(
            camera_to_world=self.camera_to_world(k), focal_length=self.focal_length,
            horizontal_aperture=self.horizontal_aperture,
            vertical_aperture=self.vertical_aperture,
            horizontal_aperture_offset=oh, vertical_aperture_offset=ov,
            width=self.params.width, height=self.params.height,
        )
