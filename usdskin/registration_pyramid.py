"""The coarse levels of the lattice registration: how far a frame's slide can be found.

The mesh registration (:mod:`usdskin.mesh_registration`) linearises the locally normalised
plate about the warped atlas ``I*``. A Gauss-Newton pass sees a motion only as far as the
normalised images' features are wide, a few pixels with the 5 px window; a slide faster than
that between two frames (a blink's lid, 15-30 px a frame on a 1K plate) is never found, as
the prediction (the body, which does not move in a blink) leaves all of it to the correction.

Here the same registration runs first on an image pyramid: the registered pixels, the
template ``I*`` and the plate halved ``k`` times by 2×2 means, coarsest first, each level
starting from the slide the coarser one found. The unknowns are the lattice's nodes in the
atlas (:mod:`usdskin.control_grid`), the slide of the skin's material whatever the image's
resolution, so a level hands the next its node slides as they are; only the pixels, their
gradients and their pixels-per-unit-slide change. At a level halved ``k`` times the same
window reaches ``2^k`` as far. Every level keeps the significance test, so where the plate
shows no motion beyond noise a level moves nothing; and the full-resolution registration
takes the coarse levels' slide as its start only where it lowers the cost there by more than
fitting noise would (:meth:`usdskin.mesh_registration.MeshRegistrar.register`), so still skin
is not moved by the coarse levels' coarser view.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .control_grid import ControlGrid, PixelSamples
from .drift_correction import masked_normalize

#: The coarsest level's image (the registered plate halved) keeps at least this many pixels on
#: its longer side: 1024 px plates get 3 levels (128 px), 2048 px 4, 256 px 1.
COARSEST_PX = 256
#: The plate is cropped around the skin this many pixels of the coarsest level wider, so that
#: a slide of that reach still reads plate; and normalised over the skin's mask dilated by as
#: many pixels of each coarse level, so that it is plate texture, not mid-grey, that a far
#: slide reads there.
REACH_LEVEL_PX = 4

#: Where the coarse levels move no pixel by more than this, the full resolution starts from the
#: prediction alone (it finds such a slide by itself), and runs once, not twice.
NEGLIGIBLE_PX = 0.5
_REACH_KERNEL = np.ones((2 * REACH_LEVEL_PX + 1,) * 2, np.uint8)


def capture_levels(width: int, height: int) -> int:
    """How many coarse levels to register an image of ``width`` × ``height`` pixels on: the
    most halvings that leave :data:`COARSEST_PX` on the longer side (0 below twice that)."""
    side, levels = max(int(width), int(height)), 0
    while side // 2 >= COARSEST_PX:
        side //= 2
        levels += 1
    return levels


def reach_px(levels: int) -> int:
    """Extra pixels (of the image registered) the crop around the skin needs for ``levels``."""
    return REACH_LEVEL_PX * 2**levels if levels > 0 else 0


@dataclass(frozen=True)
class Level:
    """One resolution of the lattice registration's data.

    template: ``(M,)`` normalised ``I*`` at the registered pixels; mov: ``(h, w)`` the
    normalised plate at this resolution; samples: the pixels' lattice cells and weights;
    pixel_jac: ``(M, 2, 2)`` this level's pixels per unit of slide; centres: ``(M, 2)`` the
    pixels' centres (``+0.5``); grad: ``(M, 2)`` the template's gradient in slide units
    (``Jᵀ∇I*``).
    """

    template: np.ndarray
    mov: np.ndarray
    samples: PixelSamples
    pixel_jac: np.ndarray
    centres: np.ndarray
    grad: np.ndarray


def level(grid: ControlGrid, ref: np.ndarray, mov: np.ndarray, pix: np.ndarray, texel: np.ndarray,
          pixel_jac: np.ndarray) -> Level | None:
    """A :class:`Level` from normalised images ``ref``, ``mov (h, w)`` and the registered pixels
    ``pix (M,)`` (flat indices) with their atlas positions ``texel (M, 2)`` and ``pixel_jac``;
    the pixels outside the lattice's cells are dropped. ``None`` when none is left."""
    samples, inside = grid.samples(texel)
    if not inside.any():
        return None
    pix, jac = pix[inside], pixel_jac[inside]
    gx = cv2.Sobel(ref, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8).ravel()[pix].astype(np.float64)
    gy = cv2.Sobel(ref, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8).ravel()[pix].astype(np.float64)
    grad = np.stack([jac[:, 0, 0] * gx + jac[:, 1, 0] * gy, jac[:, 0, 1] * gx + jac[:, 1, 1] * gy], axis=1)
    rows, cols = np.divmod(pix, ref.shape[1])
    centres = np.stack([cols + 0.5, rows + 0.5], axis=1)
    return Level(ref.ravel()[pix].astype(np.float64), mov, samples, jac, centres, grad)


def coarse_levels(
    grid: ControlGrid, image: np.ndarray, plate: np.ndarray, mask: np.ndarray, pix: np.ndarray,
    texel: np.ndarray, pixel_jac: np.ndarray, levels: int, sigma: float,
) -> list[Level]:
    """The registration's data halved 1 to ``levels`` times, coarsest first.

    ``image``, ``plate (h, w)``: the raw ``I*`` and plate crops; ``mask``: the pixels ``I*``
    covers; ``pix (M,)``, ``texel (M, 2)``, ``pixel_jac (M, 2, 2)``: the full-resolution
    registered pixels. A coarse pixel takes part where all four pixels under it do (its atlas
    position and pixels-per-slide are their means: both are smooth over the skin); ``I*`` is
    averaged over the covered pixels only, the plate over all. Each level is normalised with
    the same window ``sigma`` in its own pixels.
    """
    h, w = mask.shape
    # float32 throughout: a mean of four 0/1 flags is exact, and the atlas positions keep ~1e-4 texels
    where = np.zeros(h * w, np.float32)
    where[pix] = 1.0
    texel_img = np.zeros((h * w, 4), np.float32)  # registered, atlas x and y, covered
    texel_img[:, 0] = where
    texel_img[pix, 1:3] = texel
    texel_img[:, 3] = mask.ravel()
    jac_img = np.zeros((h * w, 4), np.float32)
    jac_img[pix] = pixel_jac.reshape(-1, 4)
    shade = np.where(mask, image, 0.0).astype(np.float32)  # I* over the covered pixels only
    grey = np.asarray(plate, np.float32)
    texel_img, jac_img = texel_img.reshape(h, w, 4), jac_img.reshape(h, w, 4)
    out: list[Level] = []
    for k in range(1, levels + 1):
        texel_img, jac_img, shade, grey = (_halve(x) for x in (texel_img, jac_img, shade, grey))
        lh, lw = grey.shape
        flat = texel_img.reshape(-1, 4)
        full = flat[:, 3] > 1.0 - 1e-6  # every pixel under it is skin
        lpix = np.flatnonzero(flat[:, 0] > 1.0 - 1e-6)  # every pixel under it is registered
        if lpix.size == 0:
            break
        lmask = full.reshape(lh, lw)
        img = np.where(lmask, shade, 0.0).astype(np.float32)
        ref = masked_normalize(img, lmask, sigma)
        wide = cv2.dilate(lmask.astype(np.uint8), _REACH_KERNEL).astype(bool)
        mov = masked_normalize(grey, wide, sigma)
        jac = (jac_img.reshape(-1, 4)[lpix].astype(np.float64) / 2.0**k).reshape(-1, 2, 2)
        lev = level(grid, ref, mov, lpix, flat[lpix, 1:3].astype(np.float64), jac)
        if lev is not None:
            out.append(lev)
    return out[::-1]


def _halve(x: np.ndarray) -> np.ndarray:
    """2×2 means of float32 ``x (h, w[, c])`` (an odd last row or column, in the crop's margin
    around the skin, is dropped)."""
    h, w = x.shape[0] // 2 * 2, x.shape[1] // 2 * 2
    return cv2.resize(x[:h, :w], (w // 2, h // 2), interpolation=cv2.INTER_AREA)
