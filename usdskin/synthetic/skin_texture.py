"""A procedural skin-like albedo atlas: tone blotches, fine noise, pores, freckles, ink lines.

The atlas covers the whole tube: column ``u`` is the angle around it (periodic, so the
left and right edges join seamlessly), row ``v`` the position along it, top row at the
tip (USD ``st`` has ``t`` growing upwards). Detail exists at every scale a tracker
cares about, and a few tattoo-like dark lines make sliding easy to see by eye.
Values are display-encoded sRGB, 8 bits, written through OpenImageIO.
"""

from __future__ import annotations

import os

import cv2
import numpy as np
import OpenImageIO as oiio

from usdskin.errors import OutputError

#: sRGB-encoded base skin tone, and the colours the marks pull towards.
_BASE = np.array([0.80, 0.60, 0.50])
_REDDER = np.array([0.035, -0.005, -0.012])
_FRECKLE = np.array([0.50, 0.32, 0.22])
_PORE = np.array([0.58, 0.40, 0.33])
_INK = np.array([0.16, 0.20, 0.30])


def _band_noise(rng: np.random.Generator, shape: tuple[int, int], wavelength: float) -> np.ndarray:
    """Periodic band-limited noise ``(H, W)``, unit std, features ``wavelength`` texels wide."""
    h, w = shape
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    f = np.sqrt(fx**2 + fy**2)
    f0 = 1.0 / wavelength
    spectrum = np.exp(-0.5 * ((f - f0) / (0.6 * f0)) ** 2)
    spectrum[0, 0] = 0.0
    white = np.fft.rfft2(rng.standard_normal(shape))
    field = np.fft.irfft2(white * spectrum, s=shape)
    return field / (field.std() + 1e-12)


def _spots(rng: np.random.Generator, shape: tuple[int, int], count: int,
           radius: float) -> np.ndarray:
    """Sum of ``count`` Gaussian spots of ``radius`` texels, periodic, peak ~1, ``(H, W)``."""
    h, w = shape
    impulses = np.zeros(shape)
    rows, cols = rng.integers(0, h, count), rng.integers(0, w, count)
    np.add.at(impulses, (rows, cols), rng.uniform(0.5, 1.0, count))
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    kernel = np.exp(-2.0 * (np.pi * radius) ** 2 * (fx**2 + fy**2))
    return np.fft.irfft2(np.fft.rfft2(impulses) * kernel, s=shape) * (2 * np.pi * radius**2)


def _ink_lines(rng: np.random.Generator, shape: tuple[int, int], texels_per_cm: float,
               rows: tuple[float, float], centre: float = 0.5) -> np.ndarray:
    """Anti-aliased coverage ``(H, W)`` in [0, 1] of a few smooth curves facing the camera.

    ``rows`` is the fraction range of rows (top = 0) the curves stay within; ``centre``
    the column fraction (left = 0) they are drawn around.
    """
    h, w = shape
    scale = 4
    canvas = np.zeros((h * scale, w * scale), np.uint8)
    thickness = max(1, int(round(0.035 * texels_per_cm * scale)))
    for n in range(5):
        t = np.linspace(0.0, 1.0, 200)
        if n == 4:  # a diagonal stroke
            u = centre + rng.uniform(-0.05, 0.05) + 0.2 * (t - 0.5)
            v = rows[0] + (rows[1] - rows[0]) * (0.5 + 0.5 * (t - 0.5) + 0.05 * np.sin(6 * t))
        elif n % 2 == 0:  # a wave running along the tube
            u = centre + rng.uniform(-0.14, 0.14) + 0.03 * np.sin(2 * np.pi * (rng.uniform(1, 3) * t
                                                                             + rng.uniform()))
            v = rows[0] + (rows[1] - rows[0]) * (0.1 + 0.8 * t)
        else:  # an arc running around it
            u = centre + rng.uniform(-0.05, 0.05) + 0.17 * (t - 0.5)
            v = rows[0] + (rows[1] - rows[0]) * (rng.uniform(0.15, 0.85)
                                                 + 0.06 * np.sin(2 * np.pi * 1.5 * t))
        pts = np.stack([u * w * scale, v * h * scale], axis=1)
        cv2.polylines(canvas, [np.round(pts).astype(np.int32)], False, 255, thickness, cv2.LINE_AA)
    small = cv2.resize(canvas, (w, h), interpolation=cv2.INTER_AREA)
    return small.astype(np.float64) / 255.0


def make_skin_texture(width: int, height: int, texels_per_cm: float, seed: int,
                      patch_rows: tuple[float, float] = (0.2, 0.8),
                      patch_column: float = 0.5, detail: np.ndarray | None = None) -> np.ndarray:
    """The atlas as sRGB-encoded uint8 ``(height, width, 3)``.

    texels_per_cm: texel density (texels per scene cm) that sets the physical size of the
    marks (pores ~0.3 mm, freckles ~1 mm, lines ~0.35 mm wide). patch_rows: row fraction
    range (top = 0) where the ink lines are drawn, where the tracked skin is;
    patch_column: the column fraction (left = 0) they are centred on. detail: a relative
    brightness modulation ``(height, width)`` (e.g. from photographs) that replaces the
    procedural mid-scale and fine noise; the tone, pores, freckles and lines stay.
    """
    rng = np.random.default_rng([seed, 23])
    shape = (height, width)
    area_cm2 = width * height / texels_per_cm**2
    tpc = texels_per_cm
    tone = 0.6 * _band_noise(rng, shape, 1.5 * tpc) + 0.4 * _band_noise(rng, shape, 0.7 * tpc)
    if detail is None:
        mid = _band_noise(rng, shape, 0.22 * tpc)
        fine = _band_noise(rng, shape, max(2.0, 0.06 * tpc))
        gain = 1.0 + 0.04 * tone + 0.07 * mid + 0.035 * fine
    else:
        gain = 1.0 + 0.04 * tone + detail
    img = np.broadcast_to(_BASE, shape + (3,)).copy()
    img += _REDDER * tone[..., None]
    img *= gain[..., None]
    pores = np.clip(_spots(rng, shape, int(70 * area_cm2), max(0.7, 0.015 * tpc)), 0, 1)
    img += (_PORE - img) * (0.55 * pores)[..., None]
    freckles = sum(
        _spots(rng, shape, int(n * area_cm2), r * tpc) for n, r in ((3.0, 0.03), (1.2, 0.06))
    )
    img += (_FRECKLE - img) * np.clip(0.8 * freckles, 0, 0.9)[..., None]
    ink = _ink_lines(rng, shape, tpc, patch_rows, patch_column)
    img += (_INK - img) * (0.85 * ink)[..., None]
    return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)


def srgb_to_linear(encoded: np.ndarray) -> np.ndarray:
    """Inverse sRGB transfer function on values in [0, 1]."""
    c = np.asarray(encoded, np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def write_texture(path: str, pixels: np.ndarray) -> None:
    """Write sRGB uint8 ``(H, W, 3)`` pixels to ``path`` (PNG) through OpenImageIO."""
    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, oiio.UINT8)
    spec.attribute("oiio:ColorSpace", "sRGB")
    write_oiio(path, spec, pixels, "texture")


def write_oiio(path: str, spec: oiio.ImageSpec, pixels: np.ndarray, what: str) -> None:
    """Write ``pixels`` to ``path`` as ``spec`` says, creating its folder; every generator
    file goes through here, so a failed write is one :class:`OutputError` naming ``what``."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    out = oiio.ImageOutput.create(path)
    if out is None:
        raise OutputError(f"cannot write {what} {path}: {oiio.geterror()}")
    ok = out.open(path, spec) and out.write_image(np.ascontiguousarray(pixels))
    out.close()
    if not ok:
        raise OutputError(f"cannot write {what} {path}: {out.geterror()}")
