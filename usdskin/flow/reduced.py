"""Any flow backend at a fraction of the plate's resolution (``skinTracking:flowScale``).

A 4K plate has 16 times the pixels of a 1K one, but skin sliding a fraction of a
millimetre a frame moves about as many *pixels* more: the flow's search range and cost
grow with the resolution while the information it needs does not. Both images are
area-averaged to ``scale`` of their size, the inner backend runs there, and its field is
brought back (bilinear, scaled by ``1 / scale``) to full-resolution pixels.
"""

from __future__ import annotations

import cv2
import numpy as np

from usdskin.flow.base import FlowBackend, PointFlow


class ReducedResolution(FlowBackend):
    """``inner`` run at ``scale`` (``0 < scale < 1``) of the images' size."""

    def __init__(self, inner: FlowBackend, scale: float) -> None:
        super().__init__()
        if not 0.0 < scale <= 1.0:
            raise ValueError(f"flow scale must be in (0, 1], got {scale}")
        self.inner = inner
        self.scale = float(scale)
        self.name = inner.name
        self.dense = inner.dense
        self.uses_initial = inner.uses_initial

    def params(self) -> dict[str, object]:
        """The inner backend's parameters and the scale: a cached field (:mod:`usdskin.flow.cache`)
        computed at another resolution is another field."""
        return {**self.inner.params(), "flowScale": self.scale}

    def _size(self, shape: tuple[int, ...]) -> tuple[int, int]:
        return max(8, round(shape[1] * self.scale)), max(8, round(shape[0] * self.scale))

    def _shrink(self, image: np.ndarray) -> np.ndarray:
        size = self._size(image.shape)
        return cv2.resize(np.asarray(image, np.float32), size, interpolation=cv2.INTER_AREA)

    def compute(self, reference: np.ndarray, moving: np.ndarray, initial: np.ndarray | None = None
                ) -> np.ndarray:
        h, w = reference.shape[:2]
        sw, sh = self._size(reference.shape)
        fx, fy = sw / w, sh / h
        guess = None
        if initial is not None and self.uses_initial:
            guess = cv2.resize(np.asarray(initial, np.float32), (sw, sh), interpolation=cv2.INTER_AREA)
            guess = guess * np.float32([fx, fy])
        small = self.inner.compute(self._shrink(reference), self._shrink(moving), guess)
        # pixel centres: full-resolution x maps to (x + 0.5) * f - 0.5, which cv2.resize does
        field = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
        return (field / np.float32([fx, fy])).astype(np.float32)

    def flow_at(self, reference: np.ndarray, moving: np.ndarray, points: np.ndarray,
                initial: np.ndarray | None = None) -> PointFlow:
        if self.inner.dense:
            return super().flow_at(reference, moving, points, initial)
        h, w = reference.shape[:2]
        sw, sh = self._size(reference.shape)
        f = np.array([sw / w, sh / h])
        disp, valid = self.inner.flow_at(self._shrink(reference), self._shrink(moving),
                                         np.asarray(points, np.float64) * f)
        return PointFlow(np.asarray(disp, np.float64) / f, np.asarray(valid, bool))
