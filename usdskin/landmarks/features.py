"""Eye-region crops as feature vectors, the regressor's input.

A crop is the eye's box ``(x, y, w, h)`` (plate px, top-left origin) cut from the
display-encoded grey plate (``usdskin.media.image_io.read_grey``: the tracker's own plate),
reduced with area averaging to ``feature_width`` columns (rows in proportion), then
standardised (zero mean, unit standard deviation) so that a change of exposure does
not move the prediction. Numpy and OpenCV only.
"""

from __future__ import annotations

import cv2
import numpy as np

from usdskin.errors import MediaError


def feature_shape(crop: tuple[int, int, int, int], feature_width: int) -> tuple[int, int]:
    """``(columns, rows)`` a crop is reduced to: ``feature_width`` columns, rows in proportion."""
    w, h = crop[2], crop[3]
    cols = min(feature_width, w)
    return cols, max(4, int(round(h * cols / w)))


def crop_features(plate: np.ndarray, crop: tuple[int, int, int, int], feature_width: int,
                  where: str = "plate") -> np.ndarray:
    """Feature vector ``(rows * columns,)`` float32 of ``plate (H, W)`` inside ``crop``.

    Raises :class:`MediaError` naming ``where`` when the crop does not fit the plate.
    """
    x, y, w, h = crop
    ph, pw = plate.shape[:2]
    if x < 0 or y < 0 or x + w > pw or y + h > ph:
        raise MediaError(f"{where}: the eye crop {list(crop)} does not fit the {pw} x {ph} plate")
    patch = np.ascontiguousarray(plate[y:y + h, x:x + w], np.float32)
    small = cv2.resize(patch, feature_shape(crop, feature_width), interpolation=cv2.INTER_AREA)
    v = small.ravel().astype(np.float64)
    v = (v - v.mean()) / max(float(v.std()), 1e-6)
    return v.astype(np.float32)
