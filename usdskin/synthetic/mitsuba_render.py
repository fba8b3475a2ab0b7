"""Plates path traced by Mitsuba 3 (PyPI ``mitsuba``), an outside renderer with real shading.

Per frame the *true skin surface* is built (:meth:`~.scene_base.SceneBase.true_surface`):
a dense material-coordinate grid carried by the slide onto the body mesh, with the
atlas coordinates of each material point, so the atlas is drawn where the skin truly is
without the tracker's warp or the ray caster's per-ray slide inversion. Mitsuba renders
it with a rough dielectric-coated diffuse BSDF (``roughplastic``: GGX, alpha 0.35, IOR
1.4, the atlas as its bilinear ``bitmap`` diffuse reflectance, linear values) under one
rectangular area light above and left of the first camera plus a dim constant ambient,
path traced (``path``, max depth 3, emitters hidden so the background is black), with a
box pixel filter (pixel ``i`` integrates ``[i, i + 1)``, as the contract says). The
usdskin sensor model (:func:`~.render.sensor`: seeded gain, shot and read noise, 12-bit
quantisation) follows.

Camera: the USD camera's local frame looks down -Z with +X right; Mitsuba's looks down
+Z with +X to the left of the image, so ``to_world = cam_to_world @ diag(-1, 1, -1, 1)``.
The field of view is ``2 atan(A_h / 2 f)`` along x; aperture offsets become Mitsuba's
principal-point offsets ``(o_h / A_h, -o_v / A_v)`` (fractions of the film; Mitsuba's
film y runs down). Mitsuba samples a bitmap with ``v`` running down its rows, so a
vertex's ``st`` is given to it as ``(s, 1 - t)``. ``tests/test_scenes.py`` renders an
``st`` ramp atlas unshaded and finds, around each vertex's ``uv_px``, the sub-pixel
position whose rendered ``st`` is the vertex's own: they agree to well under 0.05 px.

``scalar_rgb`` runs on any CPU; ``llvm_ad_rgb`` is vectorised but Dr.Jit must load a
libLLVM >= 16 (``DRJIT_LIBLLVM_PATH``): with Debian 12's libLLVM 15 it aborts the
process on AVX-512 machines.
"""

from __future__ import annotations

import math

import numpy as np

from usdskin.errors import UsageError
from usdskin.synthetic.render import light_direction, sensor
from usdskin.synthetic.scene_base import SceneBase
from usdskin.synthetic.skin_texture import srgb_to_linear

#: BSDF and lights (scene-linear): area light radiance, its half-size and distance as
#: fractions of the camera distance, ambient radiance.
ROUGHNESS, IOR = 0.35, 1.4
LIGHT_RADIANCE, LIGHT_HALF_SIZE, AMBIENT = 8.3, 0.3, 0.28
MAX_DEPTH = 3
#: Material grid cells per body cell for the true skin surface.
REFINE = 3
_FLIP = np.diag([-1.0, 1.0, -1.0, 1.0])


def import_mitsuba(variant: str):
    """The ``mitsuba`` module with ``variant`` set; a :class:`UsageError` if unavailable."""
    try:
        import mitsuba as mi
    except ImportError:
        raise UsageError("the mitsuba renderer needs the mitsuba package: "
                         "pip install 'usdskin[synthetic]' (or use --renderer raycast)") from None
    if variant not in mi.variants():
        raise UsageError(f"Mitsuba variant {variant} is not available; have {', '.join(mi.variants())}")
    mi.set_variant(variant)
    return mi


def sampler_name(spp: int) -> str:
    """``multijitter`` for a square sample count (stratified, low variance), else ``independent``."""
    return "multijitter" if math.isqrt(spp) ** 2 == spp else "independent"


def describe(spp: int, variant: str) -> dict:
    """frames.json's ``render`` record for plates made here."""
    import mitsuba as mi

    return dict(
        renderer=f"Mitsuba {mi.MI_VERSION}", variant=variant, spp=spp,
        integrator=dict(type="path", max_depth=MAX_DEPTH, hide_emitters=True),
        surface=f"true skin surface: the material grid ({REFINE} cells per body cell) carried "
                "by the slide onto the body mesh, st per vertex",
        bsdf=dict(type="roughplastic", distribution="ggx", alpha=ROUGHNESS, int_ior=IOR,
                  diffuse="the sRGB atlas converted to linear, bilinear"),
        lights=dict(area=f"rectangle, half-size {LIGHT_HALF_SIZE} x camera distance, radiance "
                         f"{LIGHT_RADIANCE}, above-left of the first camera", ambient=AMBIENT),
        pixel_filter="box", sampler=sampler_name(spp),
        noise="per channel N(0, s^2), s^2 = (0.004 I)^2 + 1.2e-5 I + 0.0006^2, times the noise "
              "factor; then 12-bit quantisation of scene-linear values",
        adc_bits=12, background="black (emitters hidden)",
    )


class MitsubaRenderer:
    """Renders the plates of one scene with Mitsuba.

    texture: the sRGB uint8 atlas ``(Ht, Wt, 3)``, or a float array taken as linear
    values. integrator: ``path`` for plates, or ``albedo`` (the atlas value at the first
    hit, unshaded: for checking geometry).
    """

    def __init__(self, scene: SceneBase, texture: np.ndarray, variant: str = "scalar_rgb",
                 spp: int = 32, integrator: str = "path") -> None:
        self.mi = import_mitsuba(variant)
        self.scene, self.spp, self.integrator = scene, spp, integrator
        self.sampler = sampler_name(spp)
        if texture.dtype == np.uint8:
            linear = srgb_to_linear(texture.astype(np.float64) / 255.0).astype(np.float32)
        else:
            linear = np.asarray(texture, np.float32)
        self.bitmap = self.mi.Bitmap(np.ascontiguousarray(linear))
        self.light = light_direction(scene)

    def _mesh(self, k: int):
        mi = self.mi
        surf = self.scene.true_surface(k, REFINE)
        st = surf["st"]
        uv = np.stack([st[:, 0], 1.0 - st[:, 1]], axis=1)  # Mitsuba's v runs down the bitmap
        bsdf = mi.load_dict({
            "type": "roughplastic", "distribution": "ggx", "alpha": ROUGHNESS, "int_ior": IOR,
            "diffuse_reflectance": {"type": "bitmap", "bitmap": self.bitmap, "raw": True,
                                    "filter_type": "bilinear", "wrap_mode": "repeat"},
        })
        props = mi.Properties()
        props["bsdf"] = bsdf
        tris = surf["triangles"]
        mesh = mi.Mesh("skin", len(surf["points"]), len(tris), props=props,
                       has_vertex_normals=True, has_vertex_texcoords=True)
        params = mi.traverse(mesh)
        for key, value, dtype in (("vertex_positions", surf["points"], np.float32),
                                  ("vertex_normals", surf["normals"], np.float32),
                                  ("vertex_texcoords", uv, np.float32),
                                  ("faces", tris, np.uint32)):
            params[key] = type(params[key])(np.ascontiguousarray(value, dtype).ravel())
        params.update()
        return mesh

    def _sensor(self, k: int) -> dict:
        mi = self.mi
        cam = self.scene.camera(k)
        fov = math.degrees(2.0 * math.atan(cam.horizontal_aperture / (2.0 * cam.focal_length)))
        return {
            "type": "perspective", "fov": fov, "fov_axis": "x",
            "principal_point_offset_x": cam.horizontal_aperture_offset / cam.horizontal_aperture,
            "principal_point_offset_y": -cam.vertical_aperture_offset / cam.vertical_aperture,
            "near_clip": 0.05, "far_clip": 1.0e5,
            "to_world": mi.ScalarTransform4f((cam.camera_to_world @ _FLIP).tolist()),
            "film": {"type": "hdrfilm", "width": cam.width, "height": cam.height,
                     "rfilter": {"type": "box"}, "pixel_format": "rgb",
                     "component_format": "float32"},
            "sampler": {"type": self.sampler, "sample_count": self.spp},
        }

    def _lights(self) -> dict:
        mi = self.mi
        cam0 = self.scene.camera(0)
        target = self.scene.body_world(0).mean(axis=0)
        dist = float(np.linalg.norm(cam0.center - target))
        pos = target + dist * self.light
        half = LIGHT_HALF_SIZE * dist
        up = cam0.camera_to_world[:3, 1]
        to_world = mi.ScalarTransform4f.look_at(origin=pos.tolist(), target=target.tolist(),
                                                up=up.tolist()) @ mi.ScalarTransform4f.scale(
            [half, half, 1.0])
        return {
            "light": {"type": "rectangle", "to_world": to_world,
                      "emitter": {"type": "area", "radiance": {"type": "rgb",
                                                               "value": [LIGHT_RADIANCE] * 3}}},
            "ambient": {"type": "constant", "radiance": {"type": "rgb", "value": [AMBIENT] * 3}},
        }

    def radiance(self, k: int) -> np.ndarray:
        """Noise-free (but Monte Carlo) scene-linear image ``(H, W, 3)`` float64 of frame ``k``."""
        mi = self.mi
        if self.integrator == "albedo":
            integrator = {"type": "aov", "aovs": "albedo:albedo"}
            lights = {}
        else:
            integrator = {"type": "path", "max_depth": MAX_DEPTH, "hide_emitters": True}
            lights = self._lights()
        scene = mi.load_dict({"type": "scene", "integrator": integrator, "sensor": self._sensor(k),
                              "skin": self._mesh(k), **lights})
        seed = (self.scene.params.seed * 100_003 + k) % (1 << 31)
        img = np.array(mi.render(scene, spp=self.spp, seed=seed), dtype=np.float64)
        return img[..., :3]

    def render(self, k: int) -> np.ndarray:
        """Frame ``k`` as written, ``(H, W, 3)`` float32: radiance, seeded sensor noise, 12 bits."""
        p = self.scene.params
        return sensor(self.radiance(k), p.noise, [p.seed, 41, k])
