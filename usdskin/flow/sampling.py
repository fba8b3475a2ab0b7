"""Reading a per-pixel field at sub-pixel points, with the contract's pixel-centre convention.

Pixels are ``(u, v) = (x, y)`` from the top-left corner of the image; pixel ``i`` spans
``[i, i + 1)``, so array element ``[r, c]`` holds the value at ``(c + 0.5, r + 0.5)``.
A continuous point ``(u, v)`` therefore sits at array coordinates ``(u - 0.5, v - 0.5)``.

The interpolation is plain numpy in float64 rather than ``cv2.remap``: remap quantises its
bilinear weights to 1/32 pixel (``INTER_BITS = 5``), an error of up to ~0.016 of the
field's local step, which is of the order of the sub-pixel flow accuracy being measured.
"""

from __future__ import annotations

import numpy as np

from usdskin.errors import UsageError


def check_points(points: np.ndarray) -> np.ndarray:
    """Points as float64 ``(N, 2)``; :class:`~usdskin.errors.UsageError` for another shape."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise UsageError(f"points must have shape (N, 2), got {pts.shape}")
    return pts


def sample_bilinear(field: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear value of a per-pixel field at sub-pixel points, clamped at the border.

    Parameters
    ----------
    field : np.ndarray
        Shape ``(H, W)`` or ``(H, W, C)``, any real dtype; ``field[r, c]`` is the value
        at the pixel centre ``(c + 0.5, r + 0.5)``.
    points : np.ndarray
        Shape ``(N, 2)``, pixel coordinates ``(u, v)`` from the top-left image corner.

    Returns
    -------
    np.ndarray
        float64, shape ``(N,)`` for a 2-D field, ``(N, C)`` otherwise. Points beyond the
        outermost pixel centres take the value at the nearest border (clamping, so a
        linear field is reproduced exactly only between the centres); a point with a
        non-finite coordinate gives NaN.
    """
    f = np.asarray(field)
    if f.ndim not in (2, 3) or f.shape[0] < 1 or f.shape[1] < 1:
        raise UsageError(f"field must have shape (H, W) or (H, W, C), got {f.shape}")
    pts = check_points(points)
    h, w = f.shape[:2]
    finite = np.isfinite(pts).all(axis=1)
    x = np.clip(np.where(finite, pts[:, 0], 0.5) - 0.5, 0.0, w - 1.0)
    y = np.clip(np.where(finite, pts[:, 1], 0.5) - 0.5, 0.0, h - 1.0)
    # x >= 0 here, so truncation is floor; the last cell is [W-2, W-1] (x = W-1 gives fx = 1)
    x0 = np.minimum(x.astype(np.intp), max(w - 2, 0))
    y0 = np.minimum(y.astype(np.intp), max(h - 2, 0))
    step_x = np.minimum(x0 + 1, w - 1) - x0
    step_y = (np.minimum(y0 + 1, h - 1) - y0) * w
    flat = f.reshape(h * w, -1)
    i00 = y0 * w + x0
    v00 = flat.take(i00, axis=0).astype(np.float64)
    v01 = flat.take(i00 + step_x, axis=0)
    v10 = flat.take(i00 + step_y, axis=0)
    v11 = flat.take(i00 + step_y + step_x, axis=0)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    top = v00 + (v01 - v00) * fx
    bottom = v10 + (v11 - v10) * fx
    out = top + (bottom - top) * fy
    out[~finite] = np.nan
    return out[:, 0] if f.ndim == 2 else out


def inside(points: np.ndarray, shape: tuple[int, ...], margin: float = 0.0) -> np.ndarray:
    """Which points lie on the image, at least ``margin`` pixels in from its edges.

    Parameters
    ----------
    points : np.ndarray
        Shape ``(N, 2)``, pixel coordinates ``(u, v)`` from the top-left image corner.
    shape : tuple of int
        The image's array shape; only ``(H, W)`` = ``shape[:2]`` is used.
    margin : float
        Distance in pixels from the image edges (not from the outer pixel centres).

    Returns
    -------
    np.ndarray
        bool, shape ``(N,)``: ``margin <= u <= W - margin`` and ``margin <= v <= H - margin``;
        False for non-finite points.
    """
    pts = check_points(points)
    h, w = shape[0], shape[1]
    return (
        (pts[:, 0] >= margin)
        & (pts[:, 0] <= w - margin)
        & (pts[:, 1] >= margin)
        & (pts[:, 1] <= h - margin)
    )
