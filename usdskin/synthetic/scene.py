"""The tube scenes, deterministic from their parameters: body, skin, camera, motion.

``finger`` and ``forearm`` bend at one joint and are viewed from the side; their numbers
are frozen (the committed example depends on them bit for bit). ``finger-flexing`` and
``hand-grasping`` flex at three joints (knuckle, middle and end joint) and are viewed
from the back of the hand, where the dorsal skin slides towards the knuckles.

Everything here is numpy (no ``pxr``); conventions are :mod:`.scene_base`'s. The chart is
the tube's ``(a, s)`` (:mod:`.tube`).
"""

from __future__ import annotations

import math

import numpy as np

from usdskin.synthetic.params import PLATE_FORMATS, SCENES, ST_INTERPOLATIONS, SceneParams
from usdskin.synthetic.scene_base import SceneBase, ease, grid_skin, look_at, skin_grid_size
from usdskin.synthetic.slide import SkinSlide, wrap_angle
from usdskin.synthetic.tube import BodyPose, TubeShape, body_vertices

__all__ = ["PLATE_FORMATS", "SCENES", "ST_INTERPOLATIONS", "Scene", "SceneParams", "ease",
           "look_at", "make_scene"]

_R = np.radians

# Per scene: rest shape, motion at its end, slide, skin patch, parent transform, framing.
# Optional keys (new scenes only): joints = more (position, bend first, bend last,
# half-width) per joint; patch_centre (rad) around the tube; skew_phase (rad);
# camera_orbit = (d_azimuth_deg, -d_elevation_deg, dolly) with camera motion;
# fit_in_view = frame the body as the camera sees it.
_PRESETS: dict[str, dict] = {
    "finger": dict(
        shape=dict(length=8.0, radius_base=1.0, radius_tip=0.8, flatness=0.12,
                   cap_base=0.7, cap_tip=0.9, n_around=64, n_along=96),
        joint=3.6, bend_half_width=1.3, bend=(_R(8.0), _R(50.0)),
        twist=_R(14.0), yaw=_R(6.0), translate=(0.25, 0.35, 0.1),
        lag=0.5, swirl=0.11, swirl_width=1.6, window=(0.6, 6.6), stretch=0.24, skew=0.4,
        patch_alpha=_R(65.0), patch_sigma=(1.3, 6.0), cell=0.22,
        parent_translate=(1.5, 4.0, -2.0), parent_rotate_y_deg=25.0,
        camera_azimuth_deg=-8.0, camera_elevation_deg=18.0, fit=1.12, margin=1.2,
        texels_per_cm=90.0,
    ),
    "forearm": dict(
        shape=dict(length=26.0, radius_base=3.6, radius_tip=2.5, flatness=0.16,
                   cap_base=1.6, cap_tip=1.8, n_around=72, n_along=112),
        joint=4.5, bend_half_width=3.0, bend=(_R(4.0), _R(18.0)),
        twist=_R(42.0), yaw=_R(4.0), translate=(0.5, 0.8, 0.3),
        lag=0.14, swirl=0.03, swirl_width=5.0, window=(3.0, 23.0), stretch=0.1, skew=0.5,
        patch_alpha=_R(60.0), patch_sigma=(5.0, 21.0), cell=0.6,
        parent_translate=(0.0, 2.0, -3.0), parent_rotate_y_deg=20.0,
        camera_azimuth_deg=-6.0, camera_elevation_deg=22.0, fit=1.1, margin=3.0,
        texels_per_cm=28.0,
    ),
    "finger-flexing": dict(  # an 8 cm finger (plus knuckle) flexing at three joints
        shape=dict(length=9.0, radius_base=1.0, radius_tip=0.78, flatness=0.18,
                   cap_base=0.8, cap_tip=0.8, n_around=96, n_along=144),
        joint=5.0, bend_half_width=0.8, bend=(_R(5.0), _R(40.0)),
        joints=((1.8, 0.0, _R(22.0), 1.0), (7.3, 0.0, _R(25.0), 0.6)),
        twist=_R(5.0), yaw=_R(3.0), translate=(0.1, 0.12, 0.05),
        lag=0.3, swirl=0.04, swirl_width=1.5, window=(0.9, 8.3), stretch=-0.12, skew=0.5,
        skew_phase=_R(90.0),
        patch_alpha=_R(50.0), patch_centre=_R(55.0), patch_sigma=(1.2, 8.0), cell=0.15,
        parent_translate=(0.0, 3.0, -1.0), parent_rotate_y_deg=15.0,
        camera_azimuth_deg=8.0, camera_elevation_deg=42.0, fit=1.18, margin=0.3,
        fit_in_view=True, texels_per_cm=170.0,
    ),
    "hand-grasping": dict(  # a flatter, longer hand-and-finger tube curling strongly
        shape=dict(length=12.0, radius_base=1.6, radius_tip=0.85, flatness=0.32,
                   cap_base=1.0, cap_tip=0.9, n_around=96, n_along=160),
        joint=7.6, bend_half_width=0.9, bend=(0.0, _R(55.0)),
        joints=((4.2, 0.0, _R(40.0), 1.2), (10.1, 0.0, _R(28.0), 0.7)),
        twist=_R(14.0), yaw=_R(8.0), translate=(0.4, 0.5, 0.2),
        lag=0.4, swirl=0.07, swirl_width=1.8, window=(2.0, 10.6), stretch=-0.17, skew=0.5,
        skew_phase=_R(90.0),
        patch_alpha=_R(50.0), patch_centre=_R(50.0), patch_sigma=(2.4, 10.2), cell=0.2,
        parent_translate=(0.5, 3.5, -2.0), parent_rotate_y_deg=-10.0,
        camera_azimuth_deg=-12.0, camera_elevation_deg=40.0, fit=1.08, margin=0.4,
        camera_orbit=(36.0, 8.0, 0.1), fit_in_view=True, texels_per_cm=130.0,
    ),
}


class Scene(SceneBase):
    """A tube scene of :class:`SceneParams`: body per frame, skin mesh, slide, cameras."""

    chart_description = ("skin_chart.npy: body parameters (a [rad] around the axis, a = 0 facing "
                         "the parent's +Z; s [cm] along the rest axis) under each skin vertex "
                         "per frame")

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
        self.extra_joints = tuple((jit(j, 0.03), jit(b0), jit(b1), hw)
                                  for j, b0, b1, hw in pre.get("joints", ()))
        sc = params.slide_scale
        self.slide = SkinSlide(
            length=self.shape.length, tip_twist=self.twist, lag=jit(pre["lag"]) * sc,
            swirl=jit(pre["swirl"]) * sc * (1.0 if rng.uniform() < 0.5 else -1.0),
            swirl_centre=self.joint, swirl_width=pre["swirl_width"],
            s_lo=pre["window"][0], s_hi=pre["window"][1], stretch=jit(pre["stretch"]) * sc,
            skew=jit(pre["skew"]), skew_phase=pre.get("skew_phase", 0.0),
        )
        self.patch_alpha = (pre["patch_alpha"] if params.patch_angle_deg is None
                            else math.radians(params.patch_angle_deg))
        self.patch_centre = float(pre.get("patch_centre", 0.0))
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

    @property
    def patch_columns(self) -> float:
        """Atlas column fraction (left = 0) at the centre of the reference skin patch."""
        return (self.patch_centre + np.pi) / (2 * np.pi)

    def generator_extras(self) -> dict:
        """What frames.json's ``generator`` records beside the parameters."""
        return dict(texture_width=self.texture_width,
                    body_resolution=[self.shape.n_around, self.shape.n_along],
                    patch_angle_deg=float(np.degrees(self.patch_alpha)))

    # ---------------------------------------------------------------- time
    def _phase(self, k: int) -> np.ndarray:
        """Motion phase in ``[0, 1]``: one cosine ramp, or ``motion_cycles`` flex-and-return."""
        x = k / (self.params.frames - 1)
        n = self.params.motion_cycles
        if n is None:
            return ease(x)
        return 0.5 - 0.5 * np.cos(2.0 * np.pi * n * np.float64(x))

    def motion(self, k: int) -> float:
        """Body motion weight of frame ``k``: 0 first, ``body_motion_scale`` at full motion."""
        return float(self._phase(k)) * self.params.body_motion_scale

    def slide_weight(self, k: int) -> float:
        """Slide weight of frame ``k`` in ``[0, 1]``: 0 at the first frame, lagging the body."""
        return float(self._phase(k) ** 1.3)

    def pose(self, k: int) -> BodyPose:
        """The body's pose at frame ``k``."""
        m = self.motion(k)
        return BodyPose(
            twist=self.twist * m, bend=self.bend[0] + (self.bend[1] - self.bend[0]) * m,
            joint=self.joint, bend_half_width=self.bend_half_width, yaw=self.yaw * m,
            translate=tuple(m * v for v in self.translate),
            extra_bends=tuple((j, b0 + (b1 - b0) * m, hw) for j, b0, b1, hw in self.extra_joints),
        )

    # ---------------------------------------------------------------- body
    def body_local(self, k: int) -> np.ndarray:
        """Body mesh vertices at frame ``k`` in parent space, ``(V, 3)`` (float32 values)."""
        if k not in self._vertex_cache:
            self._vertex_cache[k] = body_vertices(self.shape, self.pose(k))
        return self._vertex_cache[k]

    # ---------------------------------------------------------------- skin
    def _build_skin(self, rng: np.random.Generator, cell: float) -> None:
        r_mid = float(self.shape.radius(np.array(np.mean(self.patch_sigma))))
        s_span = self.patch_sigma[1] - self.patch_sigma[0]
        a_span = 2 * self.patch_alpha * r_mid
        na, ns, _ = skin_grid_size(a_span * s_span, (a_span, s_span), cell,
                                   self.params.skin_vertices)
        c = self.patch_centre
        a_range = (c - self.patch_alpha, c + self.patch_alpha) if c else (-self.patch_alpha,
                                                                           self.patch_alpha)
        self.skin_material, self.skin_face_counts, self.skin_face_indices = grid_skin(
            rng, na, ns, a_range, self.patch_sigma)

    def material_to_st(self, alpha: np.ndarray, sigma: np.ndarray) -> np.ndarray:
        """Atlas ``st (N, 2)`` of material coordinates: ``((alpha + pi) / 2 pi, sigma / L)``.

        ``st`` follows USD: ``t`` grows upwards, so texel row ``(1 - t) * texture_height``.
        """
        return np.stack([(np.asarray(alpha) + np.pi) / (2 * np.pi),
                         np.asarray(sigma) / self.shape.length], axis=1)

    def hit_material(self, params: np.ndarray, weight: float) -> tuple[np.ndarray, np.ndarray]:
        """Material ``(alpha, sigma)`` of chart points ``params (N, 2)`` (``a`` may pass ``pi``)."""
        return self.slide.inverse(wrap_angle(params[:, 0]), params[:, 1], weight)

    def _material_axes(self, refine: int) -> tuple[np.ndarray, np.ndarray]:
        n_a, n_s = refine * self.shape.n_around, refine * self.shape.n_along
        a = -np.pi + 2.0 * np.pi * np.arange(n_a + 1) / n_a  # the seam column twice
        return a, self.shape.length * np.arange(n_s + 1) / n_s

    # ---------------------------------------------------------------- camera
    def _place_camera(self) -> None:
        ks = sorted({0, self.params.frames // 2, self.params.frames - 1})
        if self.params.motion_cycles is not None:  # the fullest flex of the first cycle
            ks = sorted(set(ks) | {min(self.params.frames - 1, round(
                (self.params.frames - 1) / (2 * self.params.motion_cycles)))})
        s_v = self.shape.vertex_params()[:, 1]
        near = np.abs(s_v - 0.5 * sum(self.patch_sigma)) <= 0.5 * (
            self.patch_sigma[1] - self.patch_sigma[0]) + self._pre["margin"]
        pts = np.concatenate([self.body_local(k)[near] for k in ks])
        if self._pre.get("fit_in_view"):
            self._fit_in_view(pts)
            return
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        target = 0.5 * (lo + hi)
        ext_x, ext_y = hi[0] - lo[0], hi[1] - lo[1]
        pre = self._pre
        fit = pre["fit"]
        dist = fit * self.focal_length * max(ext_x / self.horizontal_aperture,
                                             ext_y / self.vertical_aperture)
        self._target_local = target
        self._distance = dist


def make_scene(params: SceneParams) -> SceneBase:
    """The scene object of ``params``: a tube :class:`Scene` or the eye region's."""
    if params.scene == "eye-region":
        from usdskin.synthetic.eye import EyeScene

        return EyeScene(params)
    return Scene(params)
