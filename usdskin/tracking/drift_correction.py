"""Drift correction (Algorithm 1, lines 5-7): re-register the tracked points to the texture.

Optical flow from plate to plate accumulates error. Each frame, the reference atlas is
warped to the predicted points ``u*_t`` (``I*_t``), and a corrective flow ``w_c`` between
``I*_t`` and the plate pulls every point back onto the skin it belongs to.

Direction. ``I*_t`` shows vertex ``i``'s texture at ``u*_t[i]``; the plate shows it at its
true position. The flow *from* ``I*_t`` *to* ``I_t`` (``I*_t(x) ≈ I_t(x + w_c(x))``),
sampled at ``u*_t``, is therefore exactly the step to the true position, and
``u_t = u*_t + w_c(u*_t)``. This is the field the paper calls the corrective flow "from
``I_t`` to ``I*_t``" in the backward-warping sense (the field that warps ``I_t`` onto
``I*_t``'s grid); ``tests/test_drift_correction.py`` proves the sign.

Photometry. The atlas is albedo, the plate is lit, so both images are locally
normalised (zero mean, unit contrast over a Gaussian window) before the flow, which
removes smooth shading and leaves the skin's detail to register.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from usdskin.flow import FlowBackend
from usdskin.geometry.raster import Raster, crop_window, rasterize_mesh, warp_window


@dataclass(frozen=True)
class Synthesized:
    """``I*_t`` over the raster's window, and where it is defined.

    ``image`` and ``covered`` (eroded by ``erode_px``: safely inside the warped skin) are
    full-size, made on first use; the registration reads only the window (:meth:`crop`).
    """

    window_image: np.ndarray  # (h, w) float32 over raster.window
    raster: Raster
    erode_px: int = 2

    @cached_property
    def image(self) -> np.ndarray:
        """``(H, W)`` float32, 0 where nothing is covered."""
        out = np.zeros(self.raster.shape, np.float32)
        out[self.raster.window] = self.window_image
        return out

    @cached_property
    def covered(self) -> np.ndarray:
        """``(H, W)`` bool."""
        covered = self.raster.covered
        if self.erode_px > 0:
            kernel = np.ones((2 * self.erode_px + 1, 2 * self.erode_px + 1), np.uint8)
            covered = cv2.erode(covered.astype(np.uint8), kernel).astype(bool)
        return covered

    def crop(self, r0: int, r1: int, c0: int, c1: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(image, triangle, barycentric)`` over rows ``r0:r1`` and columns ``c0:c1``,
        built from the window alone (no full-size image)."""
        tri, bary = self.raster.crop(r0, r1, c0, c1)
        return crop_window(self.window_image, self.raster.origin, r0, r1, c0, c1, 0.0), tri, bary


def synthesize(
    uv: np.ndarray, depth: np.ndarray, triangles: np.ndarray, corner_texel: np.ndarray,
    texture: np.ndarray, size: tuple[int, int], enabled: np.ndarray | None = None,
    erode_px: int = 2, occluder: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> Synthesized:
    """Warp the atlas to vertex positions ``uv (N, 2)`` (depths ``(N,)``) as ``I*``.

    ``occluder``: ``(uv (P, 2), depth (P,), triangles (G, 3))`` of other meshes in front
    of the skin; they share the skin's z-buffer, and where they are front-most ``I*`` is
    not defined (the plate shows them, not skin)."""
    if occluder is None:
        raster = rasterize_mesh(uv, depth, triangles, size, enabled=enabled)
    else:
        o_uv, o_depth, o_tris = occluder
        f = len(triangles)
        ok = np.ones(f, bool) if enabled is None else np.asarray(enabled, bool)
        raster = rasterize_mesh(np.concatenate([uv, o_uv]), np.concatenate([depth, o_depth]),
                                np.concatenate([triangles, np.asarray(o_tris) + len(uv)]), size,
                                enabled=np.concatenate([ok, (np.asarray(o_depth)[o_tris] > 0).all(axis=1)]))
        hidden = raster.window_triangle >= f
        raster.window_triangle[hidden] = -1
        raster.window_barycentric[hidden] = 0.0
    return Synthesized(warp_window(raster, corner_texel, texture), raster, erode_px)


def local_normalize(image: np.ndarray, sigma: float = 6.0) -> np.ndarray:
    """Remove smooth shading: ``(I - G*I) / sqrt(G*(I - G*I)^2)``, mapped back into [0, 1].

    ``sigma`` in pixels; the output is float32, mid-grey where the image is flat.
    """
    img = np.asarray(image, np.float32)
    mean = cv2.GaussianBlur(img, (0, 0), sigma)
    d = img - mean
    std = np.sqrt(cv2.GaussianBlur(d * d, (0, 0), sigma)) + 1e-3
    return np.clip(0.5 + 0.15 * d / std, 0.0, 1.0).astype(np.float32)


def masked_normalize(image: np.ndarray, mask: np.ndarray, sigma: float = 6.0,
                     weight: np.ndarray | None = None) -> np.ndarray:
    """``local_normalize`` with statistics taken only where ``mask`` holds.

    The warped atlas ends at the skin's border while the plate goes on; normalising each
    over the skin alone keeps that border from looking like an edge to register.
    Outside the mask the result is mid-grey. ``weight``: :func:`mask_weight` of this
    ``mask`` and ``sigma``, when the caller normalises several images over one mask.
    """
    m = mask.astype(np.float32)
    if weight is None:
        weight = mask_weight(mask, sigma)
    img = np.asarray(image, np.float32)
    mean = _smooth(img * m, sigma) / weight
    d = (img - mean) * m
    var = _smooth(d * d, sigma) / weight
    out = 0.5 + 0.15 * d / (np.sqrt(var) + 1e-3)
    np.minimum(np.maximum(out, 0.0, out=out), 1.0, out=out)  # np.clip is ~10x slower here
    np.copyto(out, 0.5, where=~mask)
    return out.astype(np.float32, copy=False)


def mask_weight(mask: np.ndarray, sigma: float) -> np.ndarray:
    """The Gaussian share of masked pixels around each pixel: :func:`masked_normalize`'s
    denominator, the same for every image normalised over ``mask``."""
    return _smooth(mask.astype(np.float32), sigma) + 1e-6


#: From this σ (pixels) on, the local statistics are smoothed at half resolution.
_HALF_RES_SIGMA = 4.0


def _smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing of ``x (H, W)`` float32, at half resolution when ``sigma`` is wide.

    The statistics are smooth over ``sigma`` pixels, so at ``sigma >= 4`` they are computed
    on 2×2 means (zero-padded to even size: every caller smooths masked values and the mask
    alike, so padding adds nothing to either) with ``sigma / 2`` and bilinearly upsampled:
    ~5× cheaper; at the registration's ``sigma`` of 8 the normalised images move by under
    0.003 (their spread is ~0.14).
    """
    if sigma < _HALF_RES_SIGMA:
        return cv2.GaussianBlur(x, (0, 0), sigma)
    h, w = x.shape
    if h % 2 or w % 2:
        x = np.pad(x, ((0, h % 2), (0, w % 2)))
    half = cv2.resize(x, (x.shape[1] // 2, x.shape[0] // 2), interpolation=cv2.INTER_AREA)
    half = cv2.GaussianBlur(half, (0, 0), sigma / 2)
    full = cv2.resize(half, (x.shape[1], x.shape[0]), interpolation=cv2.INTER_LINEAR)
    return full[:h, :w]


def correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Normalised cross-correlation in ``[-1, 1]`` of two equally long sets of values.

    0 when either is flat (or the values are not finite): a black plate agrees with nothing.
    """
    a = np.asarray(a, np.float64).ravel()
    b = np.asarray(b, np.float64).ravel()
    if a.size == 0:
        return 0.0
    a, b = a - a.mean(), b - b.mean()
    den = float(np.sqrt(np.sum(a * a) * np.sum(b * b)))
    if not np.isfinite(den) or den < 1e-9 * a.size:
        return 0.0
    value = float(np.sum(a * b) / den)
    return value if np.isfinite(value) else 0.0


def composite(synth: Synthesized, plate: np.ndarray) -> np.ndarray:
    """``I*`` where the skin was warped, the plate elsewhere: the flow sees no false edge there."""
    return np.where(synth.raster.covered, synth.image, plate).astype(np.float32)


def corrective_flow(
    backend: FlowBackend, synth: Synthesized, plate: np.ndarray, points: np.ndarray,
    *, normalize: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """``w_c`` at ``points (N, 2)`` = ``u*_t``: flow from ``I*_t`` to the plate.

    Returns ``(w_c (N, 2), applied (N,) bool)``; ``w_c`` is zero where it was not applied
    (the point is outside the warped skin, or the backend lost it).
    """
    ref = composite(synth, plate)
    mov = plate
    if normalize:
        ref, mov = local_normalize(ref), local_normalize(mov)
    disp, valid = backend.flow_at(ref, mov, points)
    h, w = synth.covered.shape
    c = np.floor(points[:, 0]).astype(np.int64)
    r = np.floor(points[:, 1]).astype(np.int64)
    inside = (c >= 0) & (c < w) & (r >= 0) & (r < h)
    applied = valid & inside
    applied[inside] &= synth.covered[r[inside], c[inside]]
    applied &= np.all(np.isfinite(disp), axis=1)
    return np.where(applied[:, None], disp, 0.0), applied
