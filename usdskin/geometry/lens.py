"""Lens distortion: plates shot through a real lens, tracked as the ideal pinhole image.

The tracker works in the image the shot's ``UsdGeomCamera`` describes: a pinhole whose
pixels follow SHOT_FORMAT.md's formula. A plate shot through a distorting lens is
resampled into that image once on read (:meth:`LensMap.undistort`), so registration,
flow, the texture bake and the reconstruction run unchanged on undistorted pixels; what
is drawn over the original plates (previews) and the motion vectors written for a
compositor are mapped back to plate pixels (:meth:`LensMap.to_plate`,
:meth:`LensMap.flow_to_plate`).

A :class:`LensMap` is, for each pixel of the undistorted image, its position on the
plate, built from one of

- an OpenCV calibration (:class:`Calibration`): the rational / thin-prism model
  (``k1``-``k6``, ``p1``, ``p2``, ``s1``-``s4``) or the fisheye model (``k1``-``k4``),
  intrinsics in pixels, OpenCV's pixel convention (the centre of the top-left pixel is
  ``(0, 0)``), for an ``image_size``;
- a Nuke-style STMap: per pixel of the undistorted image, its plate position as
  normalised ``(s, t)`` with ``t`` up (``u = s W``, ``v = (1 - t) H`` from the plate's
  top-left corner).

Positions inside this module are OpenCV pixels (the usdskin pixel minus 0.5); the public
point and flow methods take and give usdskin pixels (SHOT_FORMAT.md: the origin at the
plate's top-left corner).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from usdskin.geometry.camera import PinholeCamera

PINHOLE, FISHEYE, STMAP = "opencvPinhole", "opencvFisheye", "stmap"
#: The models' coefficient names, in the order OpenCV takes them.
COEFFICIENTS = {
    PINHOLE: ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4"),
    FISHEYE: ("k1", "k2", "k3", "k4"),
}
#: Most relative disagreement between the calibration's intrinsics and the camera's lens
#: (focal lengths; principal point as a fraction of the image's width or height).
LENS_AGREEMENT = 0.005
#: Fixed-point steps of the inverse map (each multiplies the error by ``|1 - J|``, a tenth
#: or less for lenses a tracker meets).
_INVERSE_STEPS = 16


@dataclass(frozen=True)
class Calibration:
    """An OpenCV lens calibration: ``model`` (:data:`PINHOLE` or :data:`FISHEYE`),
    intrinsics in pixels of an ``image_size`` ``(width, height)`` plate, OpenCV's pixel
    convention, and the model's coefficients by name (:data:`COEFFICIENTS`)."""

    model: str
    fx: float
    fy: float
    cx: float
    cy: float
    coefficients: tuple[tuple[str, float], ...]
    image_size: tuple[int, int]

    def problem(self) -> str | None:
        """What makes this calibration unusable, in words, or None."""
        values = [self.fx, self.fy, self.cx, self.cy, *(v for _, v in self.coefficients)]
        if not all(np.isfinite(values)):
            bad = [n for n, v in (("fx", self.fx), ("fy", self.fy), ("cx", self.cx), ("cy", self.cy),
                                  *self.coefficients) if not np.isfinite(v)]
            return f"{', '.join(bad)} not finite"
        if self.fx <= 0 or self.fy <= 0:
            return f"focal length fx {self.fx:g}, fy {self.fy:g} must be positive"
        if min(self.image_size) <= 0:
            return f"imageSize {self.image_size[0]} x {self.image_size[1]} must be positive"
        return None

    def at_size(self, size: tuple[int, int]) -> Calibration:
        """The same lens on a plate of ``size`` with the calibration's aspect (a scaled plate)."""
        if tuple(size) == tuple(self.image_size):
            return self
        sx, sy = size[0] / self.image_size[0], size[1] / self.image_size[1]
        return Calibration(self.model, self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5,
                           (self.cy + 0.5) * sy - 0.5, self.coefficients, (int(size[0]), int(size[1])))

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def distortion(self) -> np.ndarray:
        return np.array([v for _, v in self.coefficients], np.float64)

    def record(self) -> dict[str, object]:
        """The values as recorded on the output (names as authored)."""
        rec: dict[str, object] = dict(model=self.model, fx=self.fx, fy=self.fy, cx=self.cx, cy=self.cy)
        rec.update(dict(self.coefficients))
        rec["imageSize"] = [int(self.image_size[0]), int(self.image_size[1])]
        return rec


def pinhole_matrix(camera: PinholeCamera) -> np.ndarray:
    """The camera's pixel map as an OpenCV camera matrix (y down, pixel centres at integers)."""
    su, sv, cu, cv = camera.pixel_scale()
    return np.array([[su, 0.0, cu - 0.5], [0.0, -sv, cv - 0.5], [0.0, 0.0, 1.0]])


def lens_disagreement(cal: Calibration, camera: PinholeCamera) -> str | None:
    """Where ``cal`` (at the camera's plate size) and the camera's lens attributes differ by
    more than :data:`LENS_AGREEMENT`, in words, or None."""
    k = pinhole_matrix(camera)
    w, h = camera.width, camera.height
    checks = (("fx", cal.fx, k[0, 0], k[0, 0]), ("fy", cal.fy, k[1, 1], k[1, 1]),
              ("cx", cal.cx, k[0, 2], w), ("cy", cal.cy, k[1, 2], h))
    for name, got, want, scale in checks:
        if abs(got - want) > LENS_AGREEMENT * scale:
            return (f"{name} {got:.6g} px but the camera's focal length and apertures give "
                    f"{want:.6g} px ({abs(got - want) / scale:.2%} apart, at most {LENS_AGREEMENT:.1%})")
    return None


class LensMap:
    """Where each pixel of the undistorted ``(width, height)`` image lies on the plate.

    ``map_x``, ``map_y`` ``(H, W)`` float32 are OpenCV plate positions, as
    ``cv2.remap`` takes them; ``source`` says where they came from (for the record).
    """

    def __init__(self, map_x: np.ndarray, map_y: np.ndarray, source: dict[str, object]) -> None:
        self.map_x = np.ascontiguousarray(map_x, np.float32)
        self.map_y = np.ascontiguousarray(map_y, np.float32)
        self.source = source
        self._inverse: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def size(self) -> tuple[int, int]:
        return self.map_x.shape[1], self.map_x.shape[0]

    @classmethod
    def from_calibration(cls, cal: Calibration, camera: PinholeCamera) -> LensMap:
        """The map into ``camera``'s pinhole image (its plate size) of a plate shot through
        ``cal`` (given at that size: :meth:`Calibration.at_size`)."""
        size = (camera.width, camera.height)
        k_new = pinhole_matrix(camera)
        if cal.model == FISHEYE:
            mx, my = cv2.fisheye.initUndistortRectifyMap(cal.matrix(), cal.distortion(), np.eye(3), k_new,
                                                         size, cv2.CV_32FC1)
        else:
            mx, my = cv2.initUndistortRectifyMap(cal.matrix(), cal.distortion(), None, k_new, size,
                                                 cv2.CV_32FC1)
        return cls(mx, my, cal.record())

    @classmethod
    def from_stmap(cls, st: np.ndarray, plate_size: tuple[int, int], source: dict[str, object]) -> LensMap:
        """The map of an STMap ``st`` ``(H, W, 2)`` (normalised ``s``, ``t`` up) on plates of
        ``plate_size``."""
        w, h = plate_size
        return cls(st[..., 0] * w - 0.5, (1.0 - st[..., 1]) * h - 0.5, source)

    # ------------------------------------------------------------------ images
    def undistort(self, plate: np.ndarray) -> np.ndarray:
        """The plate resampled into the undistorted image (bicubic; OpenCV's remap places
        samples to 1/32 pixel). Outside the plate the edge is repeated."""
        return cv2.remap(plate, self.map_x, self.map_y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)

    # ------------------------------------------------------------------ points
    def to_plate(self, uv: np.ndarray) -> np.ndarray:
        """Undistorted-image pixels ``(N, 2)`` (usdskin convention) to plate pixels; NaN
        farther than a pixel outside the undistorted image."""
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        out = _sample(self.map_x, self.map_y, uv[:, 0] - 0.5, uv[:, 1] - 0.5) + 0.5
        w, h = self.size
        with np.errstate(invalid="ignore"):
            far = ~((uv[:, 0] > -1) & (uv[:, 0] < w + 1) & (uv[:, 1] > -1) & (uv[:, 1] < h + 1))
        out[far] = np.nan
        return out

    def from_plate(self, uv: np.ndarray) -> np.ndarray:
        """Plate pixels ``(N, 2)`` (usdskin convention) to undistorted-image pixels."""
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        ix, iy = self.inverse()
        return _sample(ix, iy, uv[:, 0] - 0.5, uv[:, 1] - 0.5) + 0.5

    def inverse(self) -> tuple[np.ndarray, np.ndarray]:
        """For each plate pixel its undistorted position (OpenCV pixels) ``(H, W)`` twice:
        the map inverted by fixed-point steps ``q += p - D(q)``, ``D`` sampled bilinearly and
        continued past the border with slope 1."""
        if self._inverse is None:
            w, h = self.size
            px, py = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
            qx, qy = px.copy(), py.copy()
            for _ in range(_INVERSE_STEPS):
                dx, dy = self._forward(qx, qy)
                qx += px - dx
                qy += py - dy
            self._inverse = (qx, qy)
        return self._inverse

    def _forward(self, qx: np.ndarray, qy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w, h = self.size
        cx, cy = np.clip(qx, 0, w - 1), np.clip(qy, 0, h - 1)
        dx = cv2.remap(self.map_x, cx, cy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        dy = cv2.remap(self.map_y, cx, cy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return dx + (qx - cx), dy + (qy - cy)

    # -------------------------------------------------------------------- flow
    def flow_to_plate(self, flow: np.ndarray, target: LensMap | None = None) -> np.ndarray:
        """A flow ``(H, W, 2)`` from this lens's undistorted image to ``target``'s (default
        this lens) as the flow between the plates (on the plate's grid, plate pixels):
        ``p -> D'(U(p) + w(U(p))) - p``."""
        ux, uy = self.inverse()
        wx = cv2.remap(flow[..., 0], ux, uy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        wy = cv2.remap(flow[..., 1], ux, uy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        dx, dy = (target or self)._forward(ux + wx, uy + wy)
        h, w = flow.shape[:2]
        px, py = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        return np.stack([dx - px, dy - py], axis=-1).astype(np.float32)

    def flow_from_plate(self, flow: np.ndarray, target: LensMap | None = None) -> np.ndarray:
        """The inverse of :meth:`flow_to_plate`: plate flow as undistorted-image flow,
        ``q -> U'(D(q) + V(D(q))) - q``."""
        mx, my = self.map_x, self.map_y
        vx = cv2.remap(flow[..., 0], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        vy = cv2.remap(flow[..., 1], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        ix, iy = (target or self).inverse()
        w, h = self.size
        tx, ty = mx + vx, my + vy
        cx, cy = np.clip(tx, 0, w - 1), np.clip(ty, 0, h - 1)
        qx = cv2.remap(ix, cx, cy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE) + (tx - cx)
        qy = cv2.remap(iy, cx, cy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE) + (ty - cy)
        gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        return np.stack([qx - gx, qy - gy], axis=-1).astype(np.float32)


def _sample(ax: np.ndarray, ay: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear values of the two maps at OpenCV positions ``x``, ``y`` ``(N,)``, continued
    past the border with slope 1 (``(N, 2)`` float64)."""
    h, w = ax.shape
    out = np.full((len(x), 2), np.nan)
    ok = np.isfinite(x) & np.isfinite(y)
    if not ok.any():
        return out
    xs, ys = x[ok], y[ok]
    cx, cy = np.clip(xs, 0, w - 1), np.clip(ys, 0, h - 1)
    x0 = np.minimum(np.floor(cx).astype(np.int64), max(w - 2, 0))
    y0 = np.minimum(np.floor(cy).astype(np.int64), max(h - 2, 0))
    fx, fy = cx - x0, cy - y0
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    for c, a in enumerate((ax, ay)):
        a = a.astype(np.float64)
        top = a[y0, x0] * (1 - fx) + a[y0, x1] * fx
        bottom = a[y1, x0] * (1 - fx) + a[y1, x1] * fx
        out[ok, c] = top * (1 - fy) + bottom * fy
    out[ok, 0] += xs - cx
    out[ok, 1] += ys - cy
    return out


class PlateLens:
    """The lens of every frame of a request: ``frame -> LensMap``, each map built once per
    distinct lens (a zoom builds one per focal length) and kept.

    ``lenses`` maps each frame to a hashable key; ``build(key)`` makes the map of a key
    (called on the plate reader's thread: it must not touch USD). ``record`` is what the
    output records of the lens.
    """

    def __init__(self, lenses: dict[int, object], build, record: dict[str, object]) -> None:
        self.lenses = lenses
        self._build = build
        self.record = record
        self._maps: dict[object, LensMap] = {}

    def at(self, frame: int) -> LensMap:
        key = self.lenses[frame]
        if key not in self._maps:
            self._maps[key] = self._build(key)
        return self._maps[key]
