"""Faults inside a shot: how far to trust each frame, and what to do when it is bad.

A black or blown-out frame, a cut to another shot, heavy motion blur or a wrong plate
give the corrective step nothing true to register against; left alone it would pull the
skin off its track and every later frame would start from there. :class:`FrameGuard`
wraps :class:`~usdskin.tracking.tracker.SkinTracker` and, after each frame, measures how well the
tracked skin agrees with the plate:

    agreement_t = NCC( N(I*_t), N(I_t) )  over the pixels the warped skin covers

where ``I*_t`` is the atlas warped to the tracked points, ``I_t`` the plate and ``N`` the
local normalisation of :func:`~usdskin.tracking.drift_correction.masked_normalize` (the atlas is
albedo, the plate is lit). With the mesh registration the tracker has it already: the
registration's last pass correlates its normalised ``I*`` with the plate read where the
pass left each pixel (:class:`~usdskin.registration.mesh_registration.Fit`), so a good frame costs no
warp here; it reads a few hundredths higher than a warp would on noisy plates (the plate
read between pixels averages some noise), and a flagged frame is scored again with warps,
so that the tracked and the body-following results are compared alike.

Agreement depends on the shot (plate noise, resolution, lighting), so the *confidence* is
it relative to the best agreement seen so far, which starts with the first frame, where
``u_0 = P(x̃_0)`` is exact::

    confidence_t = clip(agreement_t / max(reference_t, REFERENCE_FLOOR), 0, 1)
    reference_{t+1} = max(reference_t, agreement_t)   (frames that were kept)

Below :data:`WARN_CONFIDENCE` the frame is flagged: the result of simply following the
body from the previous frame (no slide measured on this plate) is scored as well, and
the frame falls back to it when the tracked result is below :data:`FALLBACK_CONFIDENCE`
or agrees no better with the plate. A fallen-back frame is written with the points of
the body-following result (its visibility is still what the camera sees: the frame's
fault is in its confidence), the next frame starts from the body-surface coordinates of
the last good one (so the slide found so far is kept and one bad plate does not throw
the track off) and no flow starts from the bad plate.

A plate whose levels are wrong (black, blown out, :data:`EXPOSURE_RATIO` times darker or
brighter than the warped atlas) and a frame where the forward-backward check rejects more
than :data:`FB_REPORT_FRACTION` of the points are flagged whatever their confidence.

Only a tracker that reads the plates (drift correction on, or the flow predictor) can
be thrown off; with neither, the confidence is still measured and written, but no frame
is flagged or changed.

:class:`ForwardBackwardFlow` wraps a flow backend: a point whose flow back from where it
went does not return to it (within ``1 px + 10 %`` of the displacement) is reported as
not followed, so the tracker lets it follow the body instead.

Nothing here imports ``pxr``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from usdskin.flow import FlowBackend
from usdskin.flow.base import PointFlow
from usdskin.tracking.drift_correction import correlation, mask_weight, masked_normalize
from usdskin.tracking.tracker import FrameInput, FrameResult, SkinTracker

#: A frame below this confidence is flagged with a warning.
WARN_CONFIDENCE = 0.4
#: A flagged frame below this confidence falls back to following the body.
FALLBACK_CONFIDENCE = 0.2
#: The reference agreement is at least this (a first plate that matches nothing).
REFERENCE_FLOOR = 0.05
#: Fewer covered pixels than this and nothing can be measured (agreement 0).
MIN_PIXELS = 64
#: σ in pixels of the local normalisation before the correlation.
NORMALIZE_SIGMA = 8.0
#: A plate whose mean under the skin is this many times darker (or brighter) than the
#: warped texture's is reported (plates are display-encoded, as the atlas is).
EXPOSURE_RATIO = 4.0
#: Display-encoded levels below/above which a plate counts as black/blown out.
BLACK_LEVEL = 0.02
WHITE_LEVEL = 0.98
#: Forward-backward flow tolerance: ``FB_TOLERANCE_PX + FB_TOLERANCE_REL * |w|`` pixels.
FB_TOLERANCE_PX = 1.0
FB_TOLERANCE_REL = 0.1
#: Report a frame when more than this fraction of the followed points fail the check.
FB_REPORT_FRACTION = 0.2


def agreement(synth_image: np.ndarray, covered: np.ndarray, plate: np.ndarray,
              sigma: float = NORMALIZE_SIGMA) -> float:
    """Normalised cross-correlation in ``[-1, 1]`` of warped atlas and plate.

    ``synth_image``, ``plate``: float32 ``(H, W)`` display-encoded grey; ``covered``:
    bool ``(H, W)``, the pixels the warped skin covers. Both images are locally
    normalised over ``covered`` first. Returns 0 when fewer than :data:`MIN_PIXELS` are
    covered or either image is flat there (a black plate has nothing to agree with).
    """
    mask = np.asarray(covered, bool)
    if int(mask.sum()) < MIN_PIXELS:
        return 0.0
    # only the skin's bounding box (and the blur's reach) takes part: crop to it
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    pad = int(np.ceil(3 * sigma)) + 1
    r0, r1 = max(rows[0] - pad, 0), min(rows[-1] + pad + 1, mask.shape[0])
    c0, c1 = max(cols[0] - pad, 0), min(cols[-1] + pad + 1, mask.shape[1])
    mask = mask[r0:r1, c0:c1]
    weight = mask_weight(mask, sigma)
    ref = masked_normalize(synth_image[r0:r1, c0:c1], mask, sigma, weight)[mask]
    mov = masked_normalize(plate[r0:r1, c0:c1], mask, sigma, weight)[mask]
    return correlation(ref, mov)


def plate_problems(synth_image: np.ndarray, covered: np.ndarray, plate: np.ndarray) -> list[str]:
    """Photometric faults of a plate, as short phrases for the warning line.

    Black or blown out (99 % of the plate below :data:`BLACK_LEVEL` / above
    :data:`WHITE_LEVEL`), or under the skin :data:`EXPOSURE_RATIO` times darker or
    brighter than the warped texture; no skin on the plate at all.
    """
    mask = np.asarray(covered, bool)
    pixels = int(mask.sum())
    tex = float(np.mean(synth_image[mask])) if pixels else 0.0
    img = float(np.mean(np.asarray(plate, np.float32)[mask])) if pixels else 0.0
    return level_problems(plate, tex, img, pixels)


def level_problems(plate: np.ndarray, texture_mean: float, plate_mean: float, pixels: int) -> list[str]:
    """:func:`plate_problems` from the plate and the mean levels of the warped texture and
    the plate over the ``pixels`` the skin covers (as the registration's :class:`Fit` has them)."""
    p = np.asarray(plate, np.float32)
    sample = p[::4, ::4]  # levels of a 1-in-16 sample are plenty for black / blown out
    low, high = (float(v) for v in np.percentile(sample, [1, 99]))  # one partition for both
    if high < BLACK_LEVEL:
        return ["plate is black"]
    if low > WHITE_LEVEL:
        return ["plate is blown out"]
    if pixels < MIN_PIXELS:
        return ["no skin on the plate"]
    tex, img = texture_mean, plate_mean
    if tex > 1e-6 and img < tex / EXPOSURE_RATIO:
        return [f"plate is {tex / max(img, 1e-6):.0f}x darker than the texture"]
    if img > 1e-6 and tex < img / EXPOSURE_RATIO:
        return [f"plate is {img / max(tex, 1e-6):.0f}x brighter than the texture"]
    return []


class ForwardBackwardFlow(FlowBackend):
    """A flow backend whose points must survive the forward-backward check.

    Wraps ``inner``: :meth:`flow_at` also computes the flow back from ``moving`` to
    ``reference`` at ``points + w`` and marks invalid the points where ``w + w_back``
    exceeds ``FB_TOLERANCE_PX + FB_TOLERANCE_REL * |w|`` pixels (occlusions, a cut, a
    flow that cannot decide). :attr:`checked` and :attr:`rejected` count points since the
    last :meth:`reset_counts`. It records the inner backend's name and parameters.
    """

    def __init__(self, inner: FlowBackend) -> None:
        super().__init__()
        self.inner = inner
        self.name = inner.name
        self.dense = inner.dense
        self.uses_initial = inner.uses_initial
        self.checked = 0
        self.rejected = 0

    def params(self) -> dict[str, object]:
        return self.inner.params()

    def compute(self, reference: np.ndarray, moving: np.ndarray, initial: np.ndarray | None = None):
        return self.inner.compute(reference, moving, initial)

    def flow_at(self, reference: np.ndarray, moving: np.ndarray, points: np.ndarray,
                initial: np.ndarray | None = None) -> PointFlow:
        disp, valid = self.inner.flow_at(reference, moving, points, initial)
        disp, valid = np.array(disp, np.float64), np.array(valid, bool)
        idx = np.flatnonzero(valid)
        if idx.size:
            back, back_ok = self.inner.flow_at(moving, reference, np.asarray(points)[idx] + disp[idx])
            err = np.linalg.norm(disp[idx] + back, axis=1)
            tol = FB_TOLERANCE_PX + FB_TOLERANCE_REL * np.linalg.norm(disp[idx], axis=1)
            bad = ~(np.asarray(back_ok, bool) & (err <= tol))
            valid[idx[bad]] = False
            disp[idx[bad]] = 0.0
            self.checked += int(idx.size)
            self.rejected += int(bad.sum())
        return PointFlow(disp, valid)

    def reset_counts(self) -> tuple[int, int]:
        """``(checked, rejected)`` since the last call, then zero them."""
        counts = (self.checked, self.rejected)
        self.checked = self.rejected = 0
        return counts


@dataclass
class GuardedFrame:
    """One frame through the guard: the result written, its confidence in ``[0, 1]``,
    the problems found (empty for a good frame) and whether it fell back to the body."""

    result: FrameResult
    confidence: float
    problems: list[str] = field(default_factory=list)
    fell_back: bool = False

    @property
    def flagged(self) -> bool:
        return bool(self.problems)


class FrameGuard:
    """Runs a :class:`SkinTracker` frame by frame, scoring and guarding every frame.

    ``uses_plate``: the tracker takes something from the plates (drift correction or the
    flow predictor); otherwise frames are scored but never flagged or changed.
    ``flow``: the tracker's flow backend when it is a :class:`ForwardBackwardFlow`.
    """

    def __init__(self, tracker: SkinTracker, *, uses_plate: bool,
                 flow: ForwardBackwardFlow | None = None) -> None:
        self.tracker = tracker
        self.uses_plate = uses_plate
        self.flow = flow
        #: best agreement of a kept frame so far (the confidence's denominator)
        self.reference = 0.0

    # ----------------------------------------------------------------- frames
    def start(self, fin: FrameInput) -> GuardedFrame:
        res = self.tracker.start(fin)
        synth = self.tracker.synthesized(fin, res.uv, res.visible)
        a = agreement(synth.image, synth.covered, fin.plate)
        conf = self._confidence(a)
        self.reference = max(self.reference, a)
        problems = plate_problems(synth.image, synth.covered, fin.plate) if self.uses_plate else []
        if self.uses_plate and conf < WARN_CONFIDENCE and not problems:
            problems = ["the first plate does not match the texture at the rest pose"]
        return GuardedFrame(res, conf, problems)

    def step(self, fin: FrameInput) -> GuardedFrame:
        before, before_plate = self.tracker.export_state(), self.tracker.previous_plate()
        if self.flow is not None:
            self.flow.reset_counts()
        res = self.tracker.step(fin)
        fit = self.tracker.last_fit  # the registration measured it: no warp needed
        if fit is not None:
            a = fit.agreement if fit.pixels >= MIN_PIXELS else 0.0
        else:
            synth = self.tracker.synthesized(fin, res.uv, res.visible)
            a = agreement(synth.image, synth.covered, fin.plate)
        conf = self._confidence(a)
        finite = bool(np.all(np.isfinite(res.points)))
        if not self.uses_plate and finite:
            return GuardedFrame(res, conf)
        if fit is not None:
            problems = level_problems(fin.plate, fit.texture_mean, fit.plate_mean, fit.pixels)
        else:
            problems = plate_problems(synth.image, synth.covered, fin.plate)
        if self.flow is not None:
            checked, rejected = self.flow.reset_counts()
            if checked and rejected > FB_REPORT_FRACTION * checked:
                problems.append(f"flow disagrees forward-backward at {rejected} of {checked} points")
        if conf >= WARN_CONFIDENCE and finite:
            self.reference = max(self.reference, a)
            return GuardedFrame(res, conf, problems)
        # flagged: score following the body instead, from the state before this frame
        if fit is not None:  # both scored alike: the tracked result warped as well
            synth = self.tracker.synthesized(fin, res.uv, res.visible)
            a = agreement(synth.image, synth.covered, fin.plate)
            conf = self._confidence(a)
        after = self.tracker.export_state()
        self.tracker.import_state(before, before_plate)
        body = self.tracker.follow_body(fin)
        bsynth = self.tracker.synthesized(fin, body.uv, res.visible)
        b_conf = self._confidence(agreement(bsynth.image, bsynth.covered, fin.plate))
        if not problems:
            problems = ["the skin does not match the plate (track lost, a cut, blur or a wrong plate?)"]
        same = finite and np.array_equal(res.points, body.points)  # nothing was taken from the plate
        if same or (finite and conf >= FALLBACK_CONFIDENCE and conf > b_conf):
            self.tracker.import_state(after, fin.plate)
            self.reference = max(self.reference, a)
            return GuardedFrame(res, conf, problems)
        # written visibility stays what the camera sees; the frame's fault is in its confidence
        shown = FrameResult(body.frame, body.points, body.uv, res.visible.copy(), body.correction)
        return GuardedFrame(shown, b_conf, problems, fell_back=True)

    def _confidence(self, a: float) -> float:
        c = a / max(self.reference, REFERENCE_FLOOR)
        return float(np.clip(c, 0.0, 1.0)) if np.isfinite(c) else 0.0
