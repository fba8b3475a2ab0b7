"""A skin atlas whose fine detail comes from real photographs, plus procedural pores.

The photographs are two that scikit-image ships inside its wheel (``skimage.data``, no
download): ``gravel`` (CC0, cc0textures.com "Gravel04") and ``grass`` (CC0, DeviantArt
"Grass-01"), both 512 x 512 greyscale. scikit-image's ``skin`` image would be the obvious
choice but is fetched from the network on first use, which a render farm or CI cannot do.
Each photograph is made periodic (the periodic component of Moisan's periodic-plus-smooth
decomposition, so tiles join without seams), high-passed (its own lighting removed),
normalised and tiled at a physical size: gravel as 1.2 cm tiles (grains of 1-2 mm, like
the skin's cell relief), grass as 0.8 cm tiles turned across the tube (blades ~0.1 mm
wide, like fine creases). Together they replace the procedural mid-scale and fine noise of
:func:`~.skin_texture.make_skin_texture`; the skin tone, pores, freckles and ink lines
stay procedural. A whole number of tiles spans the atlas width, so it still wraps around
the tube seamlessly.

scikit-image is an optional dependency (``pip install 'usdskin[synthetic]'``); ``usdskin
track`` never imports this module.
"""

from __future__ import annotations

import cv2
import numpy as np

from usdskin.errors import UsageError
from usdskin.synthetic.skin_texture import make_skin_texture

#: (photograph, tile size in cm, amplitude of its relative brightness modulation, transpose)
PHOTOS = (("gravel", 1.2, 0.085, False), ("grass", 0.8, 0.045, True))


def load_photo(name: str) -> np.ndarray:
    """A greyscale photograph from ``skimage.data`` as float64 ``(H, W)`` in [0, 1]."""
    try:
        from skimage import data
    except ImportError:
        raise UsageError("the photo texture needs scikit-image: pip install 'usdskin[synthetic]' "
                         "(or use --texture procedural)") from None
    img = np.asarray(getattr(data, name)(), np.float64)
    if img.ndim == 3:
        img = img[..., :3] @ np.array([0.2126, 0.7152, 0.0722])
    return img / 255.0


def periodic_component(img: np.ndarray) -> np.ndarray:
    """Moisan's periodic component of ``img (H, W)``: the same picture, tileable."""
    h, w = img.shape
    v = np.zeros_like(img)
    v[0, :] += img[-1, :] - img[0, :]
    v[-1, :] -= img[-1, :] - img[0, :]
    v[:, 0] += img[:, -1] - img[:, 0]
    v[:, -1] -= img[:, -1] - img[:, 0]
    q = np.cos(2 * np.pi * np.arange(h) / h)[:, None]
    r = np.cos(2 * np.pi * np.arange(w) / w)[None, :]
    denom = 2 * q + 2 * r - 4
    denom[0, 0] = 1.0
    s_hat = np.fft.fft2(v) / denom
    s_hat[0, 0] = 0.0
    return img - np.real(np.fft.ifft2(s_hat))


def periodic_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of ``img (H, W)`` with std ``sigma`` pixels, wrapping at the borders."""
    h, w = img.shape
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    kernel = np.exp(-2.0 * (np.pi * sigma) ** 2 * (fx**2 + fy**2))
    return np.fft.irfft2(np.fft.rfft2(img) * kernel, s=img.shape)


def tiled_detail(photo: np.ndarray, shape: tuple[int, int], tile_texels: float,
                 rng: np.random.Generator, transpose: bool) -> np.ndarray:
    """``photo`` made periodic, high-passed, unit std and tiled over ``shape`` (H, W).

    The tile is about ``tile_texels`` wide, adjusted so a whole number spans the width.
    Returns float64 ``(H, W)``.
    """
    p = periodic_component(photo.T if transpose else photo)
    ph, pw = p.shape
    p = p - periodic_blur(p, pw / 10.0)
    p = np.roll(p, (int(rng.integers(ph)), int(rng.integers(pw))), axis=(0, 1))
    h, w = shape
    n_tiles = max(1, int(round(w / tile_texels)))
    scale = pw * n_tiles / w  # photo pixels per atlas texel
    if scale > 1.0:  # prefilter before resampling down
        p = periodic_blur(p, 0.5 * scale)
    cols = (np.arange(w) + 0.5) * scale - 0.5
    rows = (np.arange(h) + 0.5) * scale - 0.5
    map_x = np.broadcast_to(np.mod(cols, pw)[None, :], (h, w)).astype(np.float32)
    map_y = np.broadcast_to(np.mod(rows, ph)[:, None], (h, w)).astype(np.float32)
    out = cv2.remap(p.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_WRAP).astype(np.float64)
    return (out - out.mean()) / (out.std() + 1e-12)


def photo_detail(width: int, height: int, texels_per_cm: float, seed: int) -> np.ndarray:
    """Relative brightness modulation ``(height, width)`` from :data:`PHOTOS`."""
    rng = np.random.default_rng([seed, 29])
    out = np.zeros((height, width))
    for name, tile_cm, amplitude, transpose in PHOTOS:
        out += amplitude * tiled_detail(load_photo(name), (height, width),
                                        tile_cm * texels_per_cm, rng, transpose)
    return out


def make_photo_skin_texture(width: int, height: int, texels_per_cm: float, seed: int,
                            patch_rows: tuple[float, float] = (0.2, 0.8),
                            patch_column: float = 0.5) -> np.ndarray:
    """The atlas as sRGB uint8 ``(height, width, 3)``: photographed detail, procedural marks.

    Arguments as :func:`~.skin_texture.make_skin_texture`.
    """
    detail = photo_detail(width, height, texels_per_cm, seed)
    return make_skin_texture(width, height, texels_per_cm, seed, patch_rows, patch_column,
                             detail=detail)
