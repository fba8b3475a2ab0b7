"""A synthetic shot's scene, deterministic from its parameters: body, skin, camera, motion.

Everything here is numpy (no ``pxr``). World space is the shot's: the body and the skin
sit under one parent Xform whose static transform (a translation, then a rotation about
+Y) is :attr:`Scene.parent_matrix`; both prims carry no transform of their own, so
their points are in the parent's space. Matrices are 4 x 4, column-vector convention
(``X_world = M @ X``). Lengths are cm (``metersPerUnit = 0.01``), angles rad unless
named ``*_deg``. Frame ``k`` (0-based) is time code ``start_time_code + k``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..camera import PinholeCamera
from ..errors import UsageError
from .slide import SkinSlide
from .tube import BodyPose, TubeShape, body_vertices, surface_points

SCENES = ("finger", "forearm")
PLATE_FORMATS = ("exr", "png")
ST_INTERPOLATIONS = ("vertex", "faceVarying")

# Per scene: rest shape, motion at its end, slide, skin patch, parent transform, framing.
_PRESETS: dict[str, dict] = {
    "finger": dict(
        shape=dict(length=8.0, radius_base=1.0, radius_tip=0.8, flatness=0.12,
                   cap_base=0.7, cap_tip=0.9, n_around=64, n_along=96),
        joint=3.6, bend_half_width=1.3, bend=(np.radians(8.0), np.radians(50.0)),
        twist=np.radians(14.0), yaw=np.radians(6.0), translate=(0.25, 0.35, 0.1),
        lag=0.5, swirl=0.11, swirl_width=1.6, window=(0.6, 6.6), stretch=0.24, skew=0.4,
        patch_alpha=np.radians(65.0), patch_sigma=(1.3, 6.0), cell=0.22,
        parent_translate=(1.5, 4.0, -2.0), parent_rotate_y_deg=25.0,
        camera_azimuth_deg=-8.0, camera_elevation_deg=18.0, fit=1.12, margin=1.2,
        texels_per_cm=90.0,
    ),
    "forearm": dict(
        shape=dict(length=26.0, radius_base=3.6, radius_tip=2.5, flatness=0.16,
                   cap_base=1.6, cap_tip=1.8, n_around=72, n_along=112),
        joint=4.5, bend_half_width=3.0, bend=(np.radians(4.0), np.radians(18.0)),
        twist=np.radians(42.0), yaw=np.radians(4.0), translate=(0.5, 0.8, 0.3),
        lag=0.14, swirl=0.03, swirl_width=5.0, window=(3.0, 23.0), stretch=0.1, skew=0.5,
        patch_alpha=np.radians(60.0), patch_sigma=(5.0, 21.0), cell=0.6,
        parent_translate=(0.0, 2.0, -3.0), parent_rotate_y_deg=20.0,
        camera_azimuth_deg=-6.0, camera_elevation_deg=22.0, fit=1.1, margin=3.0,
        texels_per_cm=28.0,
    ),
}


@dataclass(frozen=True)
class SceneParams:
    """Every argument of a synthetic shot, validated once.

    scene: one of :data:`SCENES`. seed: drives every random choice (shape and motion
    jitter, skin mesh, texture, sample positions, sensor noise). width, height: plate
    size in pixels (any aspect). frames: number of frames (>= 2). slide_scale: factor on
    the slide amplitude (0 = skin glued to the body). body_motion_scale: factor on the
    body's motion from its first pose (0 = a still body). supersample: rays per pixel side.
    plate_format: ``exr`` (scene-linear half float) or ``png`` (8-bit sRGB).
    exr_compression: OpenEXR compression name. camera_motion: orbit and dolly the camera
    over the shot (time-sampled transform). aperture_offset: ``(o_h, o_v)`` in lens units
    (mm). noise: factor on the sensor noise (0 = none). st_interpolation: interpolation
    of the skin's ``primvars:st``. texture_width: atlas width in texels (default from the
    scene's texel density). body_resolution: ``(around, along)`` grid cells of the body
    mesh (default the scene's; the truth lies on this mesh whatever its resolution).
    patch_angle_deg: half-angle of the reference skin patch around the tube (default the
    scene's; beyond ~65 degrees some of it is out of view).
    name: file-name stem of plates and texture (default the scene name).
    """

    scene: str = "finger"
    seed: int = 0
    width: int = 256
    height: int = 256
    frames: int = 16
    start_time_code: int = 1001
    fps: float = 24.0
    slide_scale: float = 1.0
    body_motion_scale: float = 1.0
    supersample: int = 3
    plate_format: str = "exr"
    exr_compression: str = "zip"
    camera_motion: bool = False
    aperture_offset: tuple[float, float] = (0.0, 0.0)
    noise: float = 1.0
    st_interpolation: str = "vertex"
    texture_width: int | None = None
    body_resolution: tuple[int, int] | None = None
    patch_angle_deg: float | None = None
    name: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        checks = [
            (self.scene in SCENES, f"scene {self.scene!r} is not one of {', '.join(SCENES)}"),
            (self.width >= 16 and self.height >= 16,
             f"plate size must be at least 16 x 16, got {self.width} x {self.height}"),
            (self.frames >= 2, f"frames must be >= 2, got {self.frames}"),
            (0.0 <= self.slide_scale <= 2.0,
             f"slide scale must be in [0, 2], got {self.slide_scale}"),
            (0.0 <= self.body_motion_scale <= 2.0,
             f"body motion scale must be in [0, 2], got {self.body_motion_scale}"),
            (1 <= self.supersample <= 8, f"supersample must be in 1..8, got {self.supersample}"),
            (self.plate_format in PLATE_FORMATS,
             f"plate format {self.plate_format!r} is not one of {', '.join(PLATE_FORMATS)}"),
            (self.noise >= 0.0, f"noise must be >= 0, got {self.noise}"),
            (self.st_interpolation in ST_INTERPOLATIONS,
             f"st interpolation {self.st_interpolation!r} is not one of "
             f"{', '.join(ST_INTERPOLATIONS)}"),
            (self.texture_width is None or 64 <= self.texture_width <= 8192,
             f"texture width must be in 64..8192, got {self.texture_width}"),
            (self.fps > 0, f"fps must be > 0, got {self.fps}"),
            (self.body_resolution is None
             or (len(self.body_resolution) == 2 and min(self.body_resolution) >= 8),
             f"body resolution must be two cell counts >= 8, got {self.body_resolution}"),
            (self.patch_angle_deg is None or 5.0 <= self.patch_angle_deg <= 175.0,
             f"patch angle must be in [5, 175] degrees, got {self.patch_angle_deg}"),
        ]
        for ok, message in checks:
            if not ok:
                raise UsageError(message)
        if not self.name:
            object.__setattr__(self, "name", self.scene)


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


class Scene:
    """The numpy scene of :class:`SceneParams`: body per frame, skin mesh, slide, cameras."""

    focal_length = 50.0
    horizontal_aperture = 36.0

    def __init__(self, params: SceneParams) -> None:
        self.params = params
        pre = _PRESETS[params.scene]
        rng = np.random.default_rng([params.seed, 11])

        def jit(x: float, rel: float = 0.08) -> float:
            return float(x) * (1.0 + rel * rng.uniform(-1.0, 1.0))

        sh = dict(pre["shape"])
        for key in ("length", "radius_base", "radius_tip", "flatness"):
            sh[key] = jit(sh[key], 0.04)
        if params.body_resolution is not None:
            sh["n_around"], sh["n_along"] = (int(v) for v in params.body_resolution)
        self.shape = TubeShape(**sh)
        self.joint = jit(pre["joint"], 0.04)
        self.bend = (jit(pre["bend"][0]), jit(pre["bend"][1]))
        self.twist, self.yaw = jit(pre["twist"]), jit(pre["yaw"])
        self.translate = tuple(jit(v) for v in pre["translate"])
        self.bend_half_width = pre["bend_half_width"]
        sc = params.slide_scale
        self.slide = SkinSlide(
            length=self.shape.length, tip_twist=self.twist, lag=jit(pre["lag"]) * sc,
            swirl=jit(pre["swirl"]) * sc * (1.0 if rng.uniform() < 0.5 else -1.0),
            swirl_centre=self.joint, swirl_width=pre["swirl_width"],
            s_lo=pre["window"][0], s_hi=pre["window"][1], stretch=jit(pre["stretch"]) * sc,
            skew=jit(pre["skew"]),
        )
        self.patch_alpha = (pre["patch_alpha"] if params.patch_angle_deg is None
                            else math.radians(params.patch_angle_deg))
        self.patch_sigma = pre["patch_sigma"]
        self.parent_translate = tuple(float(v) for v in pre["parent_translate"])
        self.parent_rotate_y_deg = float(pre["parent_rotate_y_deg"])
        self._pre = pre
        self._build_skin(rng, pre["cell"])
        self.texture_width = params.texture_width or int(
            8 * round(2 * np.pi * 0.5 * (sh["radius_base"] + sh["radius_tip"])
                      * pre["texels_per_cm"] / 8)
        )
        self.texture_height = int(
            8 * round(self.texture_width * self.shape.length
                      / (np.pi * (sh["radius_base"] + sh["radius_tip"])) / 8)
        )
        self._vertex_cache: dict[int, np.ndarray] = {}
        self._place_camera()

    @property
    def texels_per_cm(self) -> float:
        """Atlas texels per cm around the tube at its mean radius."""
        return self.texture_width / (np.pi * (self.shape.radius_base + self.shape.radius_tip))

    @property
    def patch_rows(self) -> tuple[float, float]:
        """Fraction range of atlas rows (top = 0) that the reference skin patch covers."""
        lo, hi = self.patch_sigma
        return 1.0 - hi / self.shape.length, 1.0 - lo / self.shape.length

    # ---------------------------------------------------------------- time
    @property
    def time_codes(self) -> list[int]:
        """Time code of each frame."""
        return [self.params.start_time_code + k for k in range(self.params.frames)]

    def motion(self, k: int) -> float:
        """Body motion weight of frame ``k``: 0 first, ``body_motion_scale`` at the last frame."""
        return float(ease(k / (self.params.frames - 1))) * self.params.body_motion_scale

    def slide_weight(self, k: int) -> float:
        """Slide weight of frame ``k`` in ``[0, 1]``: 0 at the first frame, lagging the body."""
        x = k / (self.params.frames - 1)
        return float(ease(x) ** 1.3)

    def pose(self, k: int) -> BodyPose:
        """The body's pose at frame ``k``."""
        m = self.motion(k)
        return BodyPose(
            twist=self.twist * m, bend=self.bend[0] + (self.bend[1] - self.bend[0]) * m,
            joint=self.joint, bend_half_width=self.bend_half_width, yaw=self.yaw * m,
            translate=tuple(m * v for v in self.translate),
        )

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

    def body_local(self, k: int) -> np.ndarray:
        """Body mesh vertices at frame ``k`` in parent space, ``(V, 3)`` (float32 values)."""
        if k not in self._vertex_cache:
            self._vertex_cache[k] = body_vertices(self.shape, self.pose(k))
        return self._vertex_cache[k]

    def body_world(self, k: int) -> np.ndarray:
        """Body mesh vertices at frame ``k`` in world space, ``(V, 3)``."""
        return self.to_world(self.body_local(k))

    # ---------------------------------------------------------------- skin
    def _build_skin(self, rng: np.random.Generator, cell: float) -> None:
        r_mid = float(self.shape.radius(np.array(np.mean(self.patch_sigma))))
        na = max(2, int(round(2 * self.patch_alpha * r_mid / cell)))
        ns = max(2, int(round((self.patch_sigma[1] - self.patch_sigma[0]) / cell)))
        p, q = np.meshgrid(np.arange(na + 1), np.arange(ns + 1))
        fp = p + np.where((p > 0) & (p < na), rng.uniform(-0.3, 0.3, p.shape), 0.0)
        fq = q + np.where((q > 0) & (q < ns), rng.uniform(-0.3, 0.3, q.shape), 0.0)
        alpha = -self.patch_alpha + 2 * self.patch_alpha * fp / na
        sigma = self.patch_sigma[0] + (self.patch_sigma[1] - self.patch_sigma[0]) * fq / ns
        self.skin_material = np.stack([alpha.ravel(), sigma.ravel()], axis=1)
        counts, indices = [], []
        kind = rng.integers(0, 3, size=(ns, na))
        for qq in range(ns):
            for pp in range(na):
                v00 = qq * (na + 1) + pp
                v01, v10, v11 = v00 + 1, v00 + na + 1, v00 + na + 2
                if kind[qq, pp] == 0:
                    counts.append(4)
                    indices += [v00, v10, v11, v01]
                elif kind[qq, pp] == 1:
                    counts += [3, 3]
                    indices += [v00, v10, v11, v00, v11, v01]
                else:
                    counts += [3, 3]
                    indices += [v00, v10, v01, v10, v11, v01]
        self.skin_face_counts = np.asarray(counts, np.int32)
        self.skin_face_indices = np.asarray(indices, np.int32)

    def material_to_st(self, alpha: np.ndarray, sigma: np.ndarray) -> np.ndarray:
        """Atlas ``st (N, 2)`` of material coordinates: ``((alpha + pi) / 2 pi, sigma / L)``.

        ``st`` follows USD: ``t`` grows upwards, so texel row ``(1 - t) * texture_height``.
        """
        return np.stack([(np.asarray(alpha) + np.pi) / (2 * np.pi),
                         np.asarray(sigma) / self.shape.length], axis=1)

    @property
    def skin_st(self) -> np.ndarray:
        """Atlas coordinates ``(N, 2)`` of the skin vertices, float32 values as USD stores them."""
        st = self.material_to_st(self.skin_material[:, 0], self.skin_material[:, 1])
        return st.astype(np.float32).astype(np.float64)

    def skin_params(self, k: int) -> np.ndarray:
        """Body parameters ``(a, s)`` of every skin vertex at frame ``k``, ``(N, 2)``."""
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

    # ---------------------------------------------------------------- camera
    @property
    def vertical_aperture(self) -> float:
        """Vertical aperture (mm), float32-exact, matching the plate aspect."""
        return float(np.float32(self.horizontal_aperture * self.params.height / self.params.width))

    def _place_camera(self) -> None:
        ks = sorted({0, self.params.frames // 2, self.params.frames - 1})
        s_v = self.shape.vertex_params()[:, 1]
        near = np.abs(s_v - 0.5 * sum(self.patch_sigma)) <= 0.5 * (
            self.patch_sigma[1] - self.patch_sigma[0]) + self._pre["margin"]
        pts = np.concatenate([self.body_local(k)[near] for k in ks])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        target = 0.5 * (lo + hi)
        ext_x, ext_y = hi[0] - lo[0], hi[1] - lo[1]
        pre = self._pre
        fit = pre["fit"]
        dist = fit * self.focal_length * max(ext_x / self.horizontal_aperture,
                                             ext_y / self.vertical_aperture)
        self._target_local = target
        self._distance = dist

    def camera_to_world(self, k: int) -> np.ndarray:
        """Camera-to-world 4 x 4 at frame ``k``."""
        pre = self._pre
        az = math.radians(pre["camera_azimuth_deg"])
        el = math.radians(pre["camera_elevation_deg"])
        dist = self._distance
        if self.params.camera_motion:
            m = float(ease(k / (self.params.frames - 1)))
            az += math.radians(10.0) * m
            el -= math.radians(5.0) * m
            dist *= 1.0 - 0.08 * m
        d = np.array([math.sin(az) * math.cos(el), math.sin(el), math.cos(az) * math.cos(el)])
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
