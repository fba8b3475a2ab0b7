"""Plates by ray casting the body, independent of the tracker's rasterise-and-warp.

For every pixel, ``K x K`` jittered stratified camera rays are cast against the body mesh
(embree through trimesh finds the face, the hit itself is then solved again in float64).
Each hit's body parameters ``(a, s)`` come from barycentric interpolation of its face's
corner parameters, the slide is inverted in closed form to the material coordinates
``(alpha, sigma)`` the skin there has, and the albedo atlas is sampled bilinearly at
those (texels converted from sRGB to linear first). Shading is Lambert under one
directional light fixed in the world plus ambient, so the plate is lit while the atlas is
not; misses see a dark smooth gradient. Seeded sensor noise (gain, shot and read) and a
12-bit quantisation follow; plates are written as scene-linear half-float EXR or 8-bit
sRGB PNG through OpenImageIO.

Pixels are ``(u, v)`` from the top-left corner, pixel ``i`` spans ``[i, i + 1)``; images
are ``(H, W, 3)`` arrays, row ``v``, column ``u``.
"""

from __future__ import annotations

import cv2
import numpy as np
import OpenImageIO as oiio
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector

from usdskin.geometry.camera import PinholeCamera
from usdskin.geometry.lens import PINHOLE, Calibration, LensMap, pinhole_matrix
from usdskin.synthetic.scene_base import SceneBase
from usdskin.synthetic.skin_texture import srgb_to_linear, write_oiio
from usdskin.synthetic.tube import vertex_normals

#: Lighting: ambient and diffuse gains on the linear albedo.
AMBIENT, DIFFUSE = 0.28, 0.95
#: Sensor noise per channel: variance (GAIN I)^2 + SHOT I + READ^2, I scene-linear.
GAIN, SHOT, READ = 0.004, 1.2e-5, 0.0006
ADC_BITS = 12
_RAYS_PER_CHUNK = 1 << 19


def light_direction(scene: SceneBase) -> np.ndarray:
    """Unit world direction towards the light ``(3,)``: above and left of the first camera."""
    m = scene.camera_to_world(0)
    d = m[:3, 2] + 0.6 * m[:3, 1] - 0.45 * m[:3, 0]
    return d / np.linalg.norm(d)


def background(u: np.ndarray, v: np.ndarray, width: int, height: int) -> np.ndarray:
    """Dark smooth gradient, scene-linear ``(N, 3)``, at pixel positions ``u``, ``v`` ``(N,)``."""
    y = v / height
    x = u / width
    level = 0.018 + 0.03 * (1.0 - y) + 0.01 * np.cos(np.pi * (x - 0.3))
    return level[:, None] * np.array([0.85, 0.95, 1.15])


def camera_rays(cam: PinholeCamera, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World ray origins and directions ``(N, 3)`` through pixel positions ``uv (N, 2)``.

    The contract's pixel formula inverted: ``x_ndc = 2 u / W - 1``, ``y_ndc = 1 - 2 v / H``,
    ``X / -Z = (x_ndc A_h / 2 + o_h) / f``, ``Y / -Z = (y_ndc A_v / 2 + o_v) / f``. The
    directions are not normalised (the ray caster normalises them).
    """
    x_ndc = 2.0 * uv[:, 0] / cam.width - 1.0
    y_ndc = 1.0 - 2.0 * uv[:, 1] / cam.height
    x = (x_ndc * cam.horizontal_aperture / 2 + cam.horizontal_aperture_offset) / cam.focal_length
    y = (y_ndc * cam.vertical_aperture / 2 + cam.vertical_aperture_offset) / cam.focal_length
    rot = cam.camera_to_world[:3, :3]
    d = x[:, None] * rot[:, 0] + y[:, None] * rot[:, 1] - rot[:, 2]
    return np.broadcast_to(cam.center, d.shape), d


def lens_calibration(scene: SceneBase) -> Calibration | None:
    """The lens the plates are shot through (``lens_k1``; intrinsics the camera's), or None."""
    p = scene.params
    if p.lens_k1 == 0:
        return None
    k = pinhole_matrix(scene.camera(0))
    coeffs = tuple((n, float(p.lens_k1) if n == "k1" else 0.0)
                   for n in ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4"))
    return Calibration(PINHOLE, float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]), coeffs,
                       (p.width, p.height))


def stmap(scene: SceneBase) -> np.ndarray:
    """The lens as a Nuke STMap ``(H, W, 2)``: per undistorted pixel its normalised plate
    position ``(s, t)``, ``t`` up."""
    cal = lens_calibration(scene)
    assert cal is not None
    m = LensMap.from_calibration(cal, scene.camera(0))
    w, h = cal.image_size
    return np.stack([(m.map_x + 0.5) / w, 1.0 - (m.map_y + 0.5) / h], axis=-1).astype(np.float32)


def plate_to_pinhole(cal: Calibration, camera: PinholeCamera, uv: np.ndarray) -> np.ndarray:
    """Plate positions ``uv (N, 2)`` (top-left corner origin) through the lens ``cal`` to
    the pinhole image of ``camera``: OpenCV's iterative undistortion, run to convergence."""
    pts = (np.asarray(uv, np.float64) - 0.5).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    out = cv2.undistortPoints(pts, cal.matrix(), cal.distortion(), R=None, P=pinhole_matrix(camera),
                              criteria=crit)
    return out.reshape(-1, 2) + 0.5


def _solve_hits(o: np.ndarray, d: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Barycentric weights ``(N, 3)`` of rays ``o + t d`` on triangles ``tri (N, 3, 3)``.

    Solved in float64 (Moller-Trumbore) and clamped into the triangle.
    """
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(d, e2)
    det = np.einsum("nd,nd->n", e1, p)
    det = np.where(np.abs(det) < 1e-300, 1e-300, det)
    tv = o - tri[:, 0]
    b1 = np.einsum("nd,nd->n", tv, p) / det
    q = np.cross(tv, e1)
    b2 = np.einsum("nd,nd->n", d, q) / det
    b1, b2 = np.clip(b1, 0.0, 1.0), np.clip(b2, 0.0, 1.0)
    over = b1 + b2
    scale = np.where(over > 1.0, 1.0 / over, 1.0)
    b1, b2 = b1 * scale, b2 * scale
    return np.stack([1.0 - b1 - b2, b1, b2], axis=1)


def sample_atlas(atlas: np.ndarray, st: np.ndarray) -> np.ndarray:
    """Bilinear lookup of ``atlas (Ht, Wt, C)`` at USD ``st (N, 2)``: ``(N, C)``.

    Texel ``[r, c]`` has its centre at ``st = ((c + 0.5) / Wt, 1 - (r + 0.5) / Ht)``;
    ``s`` wraps (the atlas goes around the tube), ``t`` clamps.
    """
    ht, wt = atlas.shape[:2]
    x = st[:, 0] * wt - 0.5
    y = np.clip((1.0 - st[:, 1]) * ht - 0.5, 0.0, ht - 1.0)
    x0f, y0f = np.floor(x), np.floor(y)
    fx, fy = (x - x0f)[:, None], (y - y0f)[:, None]
    x0 = np.mod(x0f.astype(np.int64), wt)
    x1 = np.mod(x0 + 1, wt)
    y0 = y0f.astype(np.int64)
    y1 = np.minimum(y0 + 1, ht - 1)
    top = atlas[y0, x0] * (1 - fx) + atlas[y0, x1] * fx
    bottom = atlas[y1, x0] * (1 - fx) + atlas[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


class PlateRenderer:
    """Renders the plates of one scene with the albedo atlas ``texture`` (sRGB uint8)."""

    def __init__(self, scene: SceneBase, texture: np.ndarray) -> None:
        self.scene = scene
        self.faces = scene.shape.faces()
        self.corner_params = scene.shape.face_corner_params()
        self.albedo = srgb_to_linear(texture.astype(np.float64) / 255.0).astype(np.float32)
        self.light = light_direction(scene)
        self.lens = lens_calibration(scene)
        self._through_lens: dict[int, np.ndarray] = {}  # row chunk -> its samples' pinhole positions

    def radiance(self, k: int) -> np.ndarray:
        """Noise-free scene-linear image ``(H, W, 3)`` float64 of frame ``k``."""
        sc, p = self.scene, self.scene.params
        w, h, kk = p.width, p.height, p.supersample
        verts = sc.body_world(k)
        normals = vertex_normals(verts, self.faces)
        occluder = sc.occluder_world(k)
        all_verts, all_faces = verts, self.faces
        if occluder is not None:  # one scene: the first hit is the body's or the occluder's
            all_verts = np.concatenate([verts, occluder[0]])
            all_faces = np.concatenate([self.faces, occluder[1] + len(verts)])
        mesh = trimesh.Trimesh(all_verts, all_faces, process=False)
        caster = RayMeshIntersector(mesh)
        cam = sc.camera(k)
        weight = sc.slide_weight(k)
        image = np.zeros((h, w, 3))
        rows_per_chunk = max(1, _RAYS_PER_CHUNK // (w * kk * kk))
        sub = (np.arange(kk) + 0.0) / kk
        for r0 in range(0, h, rows_per_chunk):
            r1 = min(h, r0 + rows_per_chunk)
            rng = np.random.default_rng([p.seed, 37, r0])  # same pattern every frame
            rr, cc, si, sj = np.meshgrid(np.arange(r0, r1), np.arange(w), sub, sub, indexing="ij")
            jitter = rng.uniform(0.0, 1.0 / kk, size=rr.shape + (2,))
            uv = np.stack([cc + sj + jitter[..., 0], rr + si + jitter[..., 1]], -1).reshape(-1, 2)
            ray_uv = uv
            if self.lens is not None:  # the same samples and intrinsics every frame: undistorted once
                if r0 not in self._through_lens:
                    self._through_lens[r0] = plate_to_pinhole(self.lens, cam, uv)
                ray_uv = self._through_lens[r0]
            o, d = camera_rays(cam, ray_uv)
            tri = caster.intersects_first(o, d)
            on_occluder = tri >= len(self.faces)
            hit = (tri >= 0) & ~on_occluder
            colour = np.empty((len(uv), 3))
            miss = tri < 0
            colour[miss] = background(uv[miss, 0], uv[miss, 1], w, h)
            if hit.any():
                colour[hit] = self._shade(o[hit], d[hit], tri[hit], verts, normals, weight, k)
            if on_occluder.any():
                colour[on_occluder] = self._shade_occluder(o[on_occluder], d[on_occluder], k)
            image[r0:r1] = colour.reshape(r1 - r0, w, kk * kk, 3).mean(axis=2)
        return image

    def _shade(self, o: np.ndarray, d: np.ndarray, f: np.ndarray, verts: np.ndarray,
               normals: np.ndarray, weight: float, k: int) -> np.ndarray:
        corners = self.faces[f]
        bary = _solve_hits(o, d, verts[corners])
        params = np.einsum("nk,nkd->nd", bary, self.corner_params[f])
        alpha, sigma = self.scene.hit_material(params, weight)
        albedo = sample_atlas(self.albedo, self.scene.material_to_st(alpha, sigma))
        albedo = self.scene.overlay_albedo(k, alpha, sigma, albedo)
        n = np.einsum("nk,nkd->nd", bary, normals[corners])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        n *= np.where(np.einsum("nd,nd->n", n, d) > 0, -1.0, 1.0)[:, None]
        lambert = np.maximum(n @ self.light, 0.0)
        return albedo * (AMBIENT + DIFFUSE * lambert)[:, None]

    def _shade_occluder(self, o: np.ndarray, d: np.ndarray, k: int) -> np.ndarray:
        """The occluder sphere where rays ``o + t d`` meet it: the atlas's mean albedo (skin
        coloured, without the skin's detail), Lambert shaded by the sphere's exact normal."""
        occ = self.scene.occluder
        c = occ.centre(k)
        oc = o - c
        b = np.einsum("nd,nd->n", oc, d)
        disc = np.maximum(b * b - (np.einsum("nd,nd->n", oc, oc) - occ.radius**2), 0.0)
        p = o + (-b - np.sqrt(disc))[:, None] * d
        n = (p - c) / occ.radius
        lambert = np.maximum(n @ self.light, 0.0)
        return self.albedo.reshape(-1, 3).mean(axis=0)[None] * (AMBIENT + DIFFUSE * lambert)[:, None]

    def render(self, k: int) -> np.ndarray:
        """Frame ``k`` as written, ``(H, W, 3)`` float32: radiance, seeded sensor noise, 12 bits."""
        p = self.scene.params
        return sensor(self.radiance(k), p.noise, [p.seed, 41, k])


def sensor(img: np.ndarray, noise: float, seed: list[int]) -> np.ndarray:
    """Seeded sensor noise and 12-bit quantisation of scene-linear ``img (H, W, 3)``: float32.

    Per channel ``N(0, s^2)``, ``s^2 = (GAIN I)^2 + SHOT I + READ^2``, times ``noise``.
    """
    if noise > 0:
        rng = np.random.default_rng(seed)
        var = (GAIN * img) ** 2 + SHOT * img + READ**2
        img = img + noise * np.sqrt(var) * rng.standard_normal(img.shape)
    step = 1.0 / (1 << ADC_BITS)
    return (np.clip(np.round(img / step), 0, None) * step).astype(np.float32)


def linear_to_srgb(linear: np.ndarray) -> np.ndarray:
    """sRGB transfer function on values clipped to [0, 1]."""
    x = np.clip(np.asarray(linear, np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def write_plate(path: str, image: np.ndarray, fmt: str, compression: str = "zip",
                space: str | None = None) -> None:
    """Write a scene-linear ``(H, W, 3)`` image as half EXR (``fmt="exr"``) or 8-bit sRGB PNG;
    ``space``: the EXR's values in this OpenColorIO space instead (a camera log, ACEScct), tagged
    with its interop ID where it has one."""
    h, w, c = image.shape
    if fmt == "exr":
        spec = oiio.ImageSpec(w, h, c, "half")
        spec.attribute("compression", compression)
        tag = "lin_rec709_scene"
        if space is not None:
            from usdskin.media.colour import from_linear, interop_id

            image, tag = from_linear(image, space), interop_id(space) or ""
        if tag:
            spec.attribute("oiio:ColorSpace", tag)
        spec.attribute("DateTime", "")  # no write time: regenerated plates are byte-identical
        pixels = np.ascontiguousarray(image.astype(np.float16))
    else:
        spec = oiio.ImageSpec(w, h, c, oiio.UINT8)
        spec.attribute("oiio:ColorSpace", "sRGB")
        pixels = np.round(linear_to_srgb(image) * 255.0).astype(np.uint8)
    write_oiio(path, spec, pixels, "plate")


def write_stmap(path: str, st: np.ndarray) -> None:
    """Write an STMap ``(H, W, 2)`` as a float EXR with channels R, G (s, t)."""
    h, w, _ = st.shape
    spec = oiio.ImageSpec(w, h, 2, "float")
    spec.channelnames = ("R", "G")
    spec.attribute("compression", "zip")
    spec.attribute("DateTime", "")
    write_oiio(path, spec, np.asarray(st, np.float32), "STMap")
