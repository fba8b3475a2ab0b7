"""The plate's own motion as a second start for the registration, where the skin outruns the body.

The default prediction puts each vertex where the body carries it (``u*_t``: its body-surface
point on this frame); the mesh registration (:mod:`usdskin.registration.mesh_registration`) then finds the
slide from there, but only as far as its locally normalised images' features reach, a few
pixels a frame. A blink's lid skin slides 15-20 px a frame over a still eye, and a start from
the body never finds it (``eye-blink-fast``: 62.5 px off at the closed lid, the baseline 66.9).

Here the plate itself says how the skin moved: a dense flow (OpenCV DIS) from the previous
plate to this one, on a crop around the skin, sampled at the vertices' previous pixels
``u_{t-1}``. What makes it usable as a start (measured on ``eye-blink-fast``'s fast frames,
against the truth's own ``u_{t-1}`` and ``u_t``):

- both plates are locally normalised first, with a narrow window (σ 2 px): on the raw plates
  the flow is lost in the shaded parts of the skin, the lid's crease and the orbit's shadow,
  whose still shading edges pull it toward zero (DIS ``medium``, frames 7-10 and 17-19: 2.2-3.6
  px RMS raw; 0.8-1.7 px normalised at σ 5). A wider window keeps more of those edges: over
  frames 6-20, 66 start errors over 3 px at σ 5, none at σ 2 (0.48 -> 0.19 px RMS);
- only flow that the backward flow confirms (forward plus backward under
  :data:`CONSISTENT_PX`) is used; elsewhere the field is filled in from the confirmed flow
  around it; the finest DIS scale is the plate's own pixels (0.18 -> 0.08 px RMS).

Restricting the flow to the skin's outline (the background mid-grey) measured worse on the
blink (0.68 px worst frame against 0.42), so the crop is flowed whole.

The flow costs more than a frame's registration, so it runs only where it is needed: the tracker
asks for it only where the body's start has :func:`lost` the skin (its first registration agrees
with the plate clearly worse than the last frame did); then a cheap check (DIS ``ultrafast``,
forward and backward, the same images) counts the tracked vertices
whose confirmed motion lands farther than :data:`CAPTURE_PX` from the prediction, and only past
:data:`TRIGGER_SHARE` of them is the full flow computed (and must say the same). The start then
moves from the prediction to the flow's only where the two disagree by more than
:data:`BLEND_PX` (a smooth ramp). The tracker registers from both starts and goes on from the
one whose fit agrees with the plate clearly better (:data:`AGREEMENT_MARGIN`): where the flow
is wrong (a silhouette, plate noise), the body's start stays, and with it the result of a
frame without this start, bit for bit.
"""

from __future__ import annotations

import cv2
import numpy as np

from usdskin.flow.sampling import sample_bilinear
from usdskin.tracking.drift_correction import masked_normalize

#: The registration's reach, pixels: a vertex whose plate motion is farther than this from the
#: prediction is beyond what the registration finds from that start (asked only where the body's
#: start :func:`lost` the skin). Measured: at 5 px the check missed the small blink's first 12 px
#: frame and the lid was lost (21.7 px); at 3 px ``finger-far`` kept the flow's start on frames
#: where it was worse (last frame 0.289 -> 0.344 px, ∞ 0.37 -> 0.89 mm); at 4 px neither.
CAPTURE_PX = 4.0
#: The full flow runs when more than this share of the tracked vertices is beyond the reach.
TRIGGER_SHARE = 0.01
#: Forward and backward flow agreeing within this many pixels: the flow is trusted there.
CONSISTENT_PX = 1.0
#: The start blends from the prediction (disagreement below the first) to the flow (above the second).
BLEND_PX = (0.5, 1.5)
#: σ, pixels, of the local normalisation of both plates (narrower than the registration's 5 px:
#: the module docstring).
NORMALIZE_SIGMA = 2.0
#: σ, pixels, of the fill of unconfirmed flow from the confirmed flow around it.
FILL_SIGMA = 8.0
#: The flow's start is kept only where its registration agrees with the plate better than the
#: body's by more than this (correlation): differences below it are the correlation's own noise
#: over the skin's pixels, and a start kept on them moves skin the body predicts well.
AGREEMENT_MARGIN = 0.002
#: The body's start has lost the skin when its first registration's agreement with the plate
#: (correlation) falls by more than this below the last frame's (``finger-far`` drifts by ~0.001 a
#: frame; the small blink's body start fell from 0.93 to 0.15 as the lid went).
AGREEMENT_DROP = 0.01
#: The crop around the tracked vertices, pixels each side: the flow's reach beyond the skin.
PAD_PX = 32


def lost(last_agreement: float | None, fit) -> bool:
    """Whether the body's start may have lost the skin: its registration's :class:`~usdskin.
    mesh_registration.Fit` ``fit`` agrees with the plate more than :data:`AGREEMENT_DROP` worse
    than the last frame's ``last_agreement`` (either unknown: it may have)."""
    return last_agreement is None or fit is None or fit.agreement < last_agreement - AGREEMENT_DROP


class PlateMotion:
    """Proposes the registration's start from the plate's own motion (module docstring).

    One instance per tracker: it holds the two OpenCV DIS solvers, made once.
    """

    def __init__(self) -> None:
        self._check = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST)
        self._full = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        self._full.setFinestScale(0)  # to the plate's own pixels: start error 0.18 -> 0.08 px RMS
        #: whether the last :meth:`start` call ran the full flow (the check found fast motion)
        self.triggered = False

    def start(self, previous: np.ndarray, plate: np.ndarray, uv_prev: np.ndarray,
              uv_pred: np.ndarray, tracked: np.ndarray) -> np.ndarray | None:
        """The registration's start ``(N, 2)`` pixels, or ``None`` where the prediction will do.

        ``previous``, ``plate``: grey float ``(H, W)`` plates ``I_{t-1}`` and ``I_t``;
        ``uv_prev (N, 2)``: the vertices' pixels ``u_{t-1}``; ``uv_pred (N, 2)``: the
        prediction ``u*_t``; ``tracked (N,)``: the vertices seen on both plates (only they move).
        """
        self.triggered = False
        finite = np.all(np.isfinite(uv_prev), axis=1) & np.all(np.isfinite(uv_pred), axis=1)
        idx = np.flatnonzero(tracked & finite)
        if idx.size == 0:
            return None
        pts = uv_prev[idx]
        h, w = plate.shape
        c0, r0 = (max(int(np.floor(v)) - PAD_PX, 0) for v in pts.min(axis=0))
        c1, r1 = (min(int(np.ceil(v)) + PAD_PX + 1, n) for v, n in zip(pts.max(axis=0), (w, h), strict=True))
        if c1 - c0 < 16 or r1 - r0 < 16:
            return None
        a, b = (_normalized8(img[r0:r1, c0:c1]) for img in (previous, plate))
        local = pts - (c0, r0)
        pred = uv_pred[idx]
        # the cheap check: is any of the skin beyond the registration's reach from the prediction?
        if not _beyond_reach(self._check.calc(a, b, None), self._check.calc(b, a, None), local, pts, pred):
            return None
        field = _confirmed(self._full.calc(a, b, None), self._full.calc(b, a, None))
        if not _beyond_reach(field, None, local, pts, pred):  # the full flow does not confirm it
            return None
        self.triggered = True
        moved = pts + sample_bilinear(field, local)
        good = np.all(np.isfinite(moved), axis=1)
        gap = np.linalg.norm(moved - pred, axis=1)
        weight = np.clip((gap - BLEND_PX[0]) / (BLEND_PX[1] - BLEND_PX[0]), 0.0, 1.0)
        weight[~good] = 0.0
        out = np.array(uv_pred, np.float64)
        out[idx] = pred + weight[:, None] * np.where(good[:, None], moved - pred, 0.0)
        return out


def _beyond_reach(forward: np.ndarray, backward: np.ndarray | None, local: np.ndarray, pts: np.ndarray,
                  pred: np.ndarray) -> bool:
    """Whether more than :data:`TRIGGER_SHARE` of the points ``pts (M, 2)`` (``local``: the same
    in the crop) move by ``forward (h, w, 2)`` to farther than :data:`CAPTURE_PX` from ``pred``,
    counting only the points whose motion ``backward`` brings back within :data:`CONSISTENT_PX`
    (plate noise gives isolated, inconsistent vectors; ``None``: ``forward`` is confirmed already)."""
    there = sample_bilinear(forward, local)
    beyond = np.linalg.norm(pts + there - pred, axis=1) > CAPTURE_PX
    if backward is not None:
        back = sample_bilinear(backward, local + there)
        beyond &= np.linalg.norm(there + back, axis=1) < CONSISTENT_PX
    return bool(np.count_nonzero(beyond) > TRIGGER_SHARE * len(pts))


def _normalized8(image: np.ndarray) -> np.ndarray:
    """``image`` locally normalised (:func:`masked_normalize` over all of it) as uint8 for DIS."""
    norm = masked_normalize(image, np.ones(image.shape, bool), NORMALIZE_SIGMA)
    return np.clip(np.rint(norm * 255.0), 0, 255).astype(np.uint8)


def _confirmed(forward: np.ndarray, backward: np.ndarray) -> np.ndarray:
    """``forward (h, w, 2)`` where ``backward`` brings it back within :data:`CONSISTENT_PX`,
    elsewhere the confirmed flow around it (a normalised Gaussian fill); NaN where none is near."""
    h, w = forward.shape[:2]
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    back = cv2.remap(backward, gx + forward[..., 0], gy + forward[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)
    ok = (np.linalg.norm(forward + back, axis=2) < CONSISTENT_PX).astype(np.float32)
    if ok.all():
        return forward
    weight = cv2.GaussianBlur(ok, (0, 0), FILL_SIGMA)
    filled = cv2.GaussianBlur(forward * ok[..., None], (0, 0), FILL_SIGMA)
    with np.errstate(invalid="ignore", divide="ignore"):
        filled = filled / weight[..., None]
    filled[weight < 1e-3] = np.nan
    return np.where(ok[..., None] > 0, forward, filled).astype(np.float32)

