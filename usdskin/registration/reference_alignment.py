"""The paper's registration step (Sec. II-B): a reference skin that does not lie on the body
at the first tracked frame is aligned to it before tracking.

A scan registered to the body by hand is off by a millimetre or two and a few degrees. Two
stages put it back:

1. **On the body, in 3D** (:func:`align_to_body`): a rigid ICP against the body's surface
   (closest points, then the small rotation and translation that best bring the skin onto
   their tangent planes, damped), until the motion a pass adds is negligible. Its residual
   (the worst distance of the rigidly moved skin from the body) says whether the reference
   *can* lie on this body: a reference of another shape, or one ICP pulled into a wrong
   fit, stays far from it.
2. **Along the body, in the first plate** (:func:`align_in_plate`): the body's own shape
   leaves the slide along it undetermined (a limb is nearly a tube: a rigid motion along or
   around its axis keeps the skin on it), so the 3D fit can be off along the surface by
   most of the original offset. The texture decides: the tracker's own registration of the
   atlas against the first plate (:class:`~usdskin.registration.mesh_registration.MeshRegistrar`, the
   corrective step of every frame), started from the 3D-aligned skin and from it shifted by
   the best image translation, coarse to fine over a few plate resolutions for reach, and
   lifted back to the body; the result that agrees best with the plate is kept, unless the
   3D fit agrees better still. Vertices the camera does not see are carried by the rigid
   motion that best fits the seen ones, back on the body.

Nothing here imports ``pxr``; :mod:`usdskin.pipeline` decides when to align and records
what was done.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

from usdskin.config import TrackingConfig
from usdskin.flow import FlowBackend
from usdskin.geometry.body_surface import BodySurface
from usdskin.tracking.drift_correction import local_normalize, masked_normalize
from usdskin.tracking.frame_quality import MIN_PIXELS, agreement
from usdskin.tracking.tracker import FrameInput, SkinMesh, SkinTracker, body_coordinates

#: A reference whose worst vertex is farther from the body than this fraction of the skin's
#: size is not aligned (an error): beyond it ICP can settle in a wrong fit, and the slide left
#: along the body beyond the plate registration's reach.
REACH = 0.1
#: ICP stops when a pass moves no vertex by more than this fraction of the skin's size.
ICP_TOLERANCE = 1e-7
#: At most this many ICP passes.
ICP_PASSES = 100
#: Damping of each ICP pass, relative to the mean curvature of its cost: small enough to leave
#: the fit to the body's shape, large enough to hold the directions that shape leaves free.
ICP_DAMPING = 1e-3
#: The plate stage's resolutions, as fractions of the tracker's own flow scale: coarse first,
#: for reach (a slide of 10 px at full resolution is 2.5 px at a quarter).
PLATE_LEVELS = (0.25, 0.5, 1.0)
#: A level is skipped when it would register on a plate smaller than this (pixels, long side).
MIN_LEVEL_PIXELS = 96
#: At most this many registration steps per level; a level ends sooner when a step moves the
#: seen vertices by less than :data:`PLATE_CONVERGED_PX` (mean, full-resolution pixels).
PLATE_STEPS = 6
PLATE_CONVERGED_PX = 0.02
#: σ in pixels of the local normalisation before the shift search (:func:`best_shift`).
SHIFT_SIGMA = 4.0


@dataclass(frozen=True)
class RigidMotion:
    """``x -> rotation @ x + translation`` (world space, scene units)."""

    rotation: np.ndarray
    translation: np.ndarray

    @classmethod
    def identity(cls) -> RigidMotion:
        return cls(np.eye(3), np.zeros(3))

    def apply(self, points: np.ndarray) -> np.ndarray:
        """The moved points ``(N, 3)``."""
        return np.asarray(points, np.float64) @ self.rotation.T + self.translation

    def then(self, other: RigidMotion) -> RigidMotion:
        """This motion followed by ``other``."""
        rot = other.rotation
        return RigidMotion(rot @ self.rotation, rot @ self.translation + other.translation)

    @property
    def angle_deg(self) -> float:
        """The rotation's angle, degrees."""
        c = (float(np.trace(self.rotation)) - 1.0) / 2.0
        return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))

    def matrix(self) -> np.ndarray:
        """The 4x4 matrix acting on column vectors."""
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = self.rotation, self.translation
        return m


def fit_rigid(source: np.ndarray, target: np.ndarray) -> RigidMotion:
    """The rotation and translation that map ``source (N, 3)`` closest to ``target (N, 3)`` in
    the least-squares sense (Kabsch, a proper rotation)."""
    src, dst = np.asarray(source, np.float64), np.asarray(target, np.float64)
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    u, _, vt = np.linalg.svd((src - cs).T @ (dst - cd))
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return RigidMotion(rot, cd - rot @ cs)


@dataclass(frozen=True)
class BodyFit:
    """The 3D stage's result.

    motion: the rigid motion found; points ``(N, 3)``: the reference moved by it; residual:
    the worst distance of those points from the body (scene units); rms: their RMS distance;
    passes: ICP passes run.
    """

    motion: RigidMotion
    points: np.ndarray
    residual: float
    rms: float
    passes: int


def align_to_body(points: np.ndarray, body: BodySurface) -> BodyFit:
    """Rigid ICP of ``points (N, 3)`` to ``body``'s surface, point to plane.

    Each pass linearises the distance of every point from the tangent plane at its closest
    body point in a small rotation and translation about the skin's centroid and solves for
    them, damped (:data:`ICP_DAMPING`): the directions the surface leaves free (a slide along
    or around a tube) have no curvature to pull on, and the damping keeps them where they
    are instead of letting the solve fling the skin along the body; the plate decides them.
    Point to plane converges in a few passes where point to closest point creeps.
    """
    pts = np.asarray(points, np.float64)
    scale = float(np.ptp(pts, axis=0).max()) or 1.0
    motion = RigidMotion.identity()
    moved = pts
    passes = 0
    for passes in range(1, ICP_PASSES + 1):  # noqa: B007 - the count is reported
        tri, bary, _ = body_coordinates(body, moved)
        target = body.points_at(tri, bary)
        normal = body.face_normals[tri]
        centre = moved.mean(axis=0)
        arm = (moved - centre) / scale  # rotation unknowns in scene units at the skin's size
        jac = np.concatenate([np.cross(arm, normal), normal], axis=1)  # (N, 6): d(distance)/d(w, t)
        res = np.einsum("nd,nd->n", moved - target, normal)
        h = jac.T @ jac
        h += ICP_DAMPING * np.trace(h) / 6.0 * np.eye(6)
        delta = np.linalg.solve(h, -jac.T @ res)
        step = RigidMotion(_rotation(delta[:3] / scale), np.zeros(3))
        step = RigidMotion(step.rotation, centre - step.rotation @ centre + delta[3:])
        after = step.apply(moved)
        shift = float(np.linalg.norm(after - moved, axis=1).max())
        motion, moved = motion.then(step), after
        if shift <= ICP_TOLERANCE * scale:
            break
    _, _, dist = body_coordinates(body, moved)
    return BodyFit(motion, moved, float(dist.max()), float(np.sqrt(np.mean(dist**2))), passes)


def _rotation(w: np.ndarray) -> np.ndarray:
    """The rotation by ``|w|`` radians about ``w (3,)`` (Rodrigues)."""
    a = float(np.linalg.norm(w))
    if a == 0.0:
        return np.eye(3)
    k = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]]) / a
    return np.eye(3) + np.sin(a) * k + (1.0 - np.cos(a)) * (k @ k)


@dataclass(frozen=True)
class PlateFit:
    """The plate stage's result.

    points: ``(N, 3)`` the skin on the body, registered to the first plate; seen: ``(N,)``
    the vertices the camera sees there (the others follow the seen ones' rigid motion);
    slide_px: mean distance (first-plate pixels) the stage moved the seen vertices;
    agreement, start_agreement: correlation of the warped atlas with the plate where the skin
    ends and where it started (the frame guard's measure); kept: whether the registration's
    result was kept (it is not when it agrees less with the plate than the start, which
    ``points`` then is); levels: the flow scales registered at.
    """

    points: np.ndarray
    seen: np.ndarray
    slide_px: float
    agreement: float
    start_agreement: float
    kept: bool
    levels: tuple[float, ...]


def plate_levels(config: TrackingConfig, width: int, height: int) -> tuple[float, ...]:
    """The flow scales of the plate stage, coarse to fine, ending at the tracker's own."""
    final = config.at_plate_size(width, height).flow_scale
    side = max(width, height)
    levels = [final * f for f in PLATE_LEVELS if side * final * f >= MIN_LEVEL_PIXELS or f == 1.0]
    return tuple(levels)


def slide_reach_px(off_body: float, size: float, uv: np.ndarray) -> float:
    """How far (plate pixels) the 3D fit may have left the skin along the body: about the
    offset it started from (``off_body``, scene units, of a skin ``size`` across), at the
    scale the skin's pixels ``uv (N, 2)`` show it, plus 2 px."""
    finite = np.all(np.isfinite(uv), axis=1)
    extent = float(np.ptp(uv[finite], axis=0).max()) if finite.any() else 0.0
    return off_body / size * extent + 2.0


def align_in_plate(config: TrackingConfig, skin: SkinMesh, texture: np.ndarray, first: FrameInput,
                   flow: FlowBackend, reach_px: float) -> PlateFit:
    """Register ``skin`` (its ``rest_points`` on ``first.body``, from :func:`align_to_body`) to
    ``first``'s plate against the atlas ``texture``, and lift it back to the body.

    The registration runs coarse to fine (:func:`plate_levels`): each level is a
    :class:`~usdskin.tracking.tracker.SkinTracker` at that flow scale, started on the first frame and
    stepped on that same frame again: a step predicts from the body (no motion), registers the
    warped atlas against the plate and lifts the result onto the body, exactly as tracking
    will. ``flow`` is only handed to the tracker (the body predicts). It starts twice: from
    the 3D fit, and from the 3D fit with the whole warped atlas shifted to where it matches
    the plate best within ``reach_px`` pixels (:func:`best_shift`), for a slide beyond the
    coarsest level's reach; the start whose result agrees best with the plate wins. When
    neither agrees with the plate better than the 3D fit itself, the 3D fit is kept
    (``kept`` is false).
    """
    cam = first.camera
    cfg = config.replace(prediction="body", correction="mesh")
    cfg = dataclasses.replace(cfg, drift_correction=True, landmarks_model=None, flow_scale=1.0)
    start = np.asarray(skin.rest_points, np.float64)
    uv_start, _ = cam.project(start)
    full = SkinTracker(cfg, skin, texture, flow)
    r0 = full.start(first)
    before = _agreement(full, first, r0.uv, r0.visible)
    levels = plate_levels(config, cam.width, cam.height)
    if not r0.visible.any():
        return PlateFit(start, r0.visible, 0.0, before, before, False, levels)
    starts = [(start, np.zeros(len(start), bool))]
    shifted = _shifted(full, first, r0.uv, r0.visible, start, reach_px)
    if shifted[1].any():
        starts.append(shifted)
    best, after = start, -np.inf
    for points, seen in starts:
        points = _register(cfg, skin, texture, first, flow, levels, start, points, seen)
        done = SkinTracker(cfg, dataclasses.replace(skin, rest_points=points), texture, flow)
        r1 = done.start(first)
        score = _agreement(done, first, r1.uv, r1.visible)
        if score > after:
            best, after = points, score
    kept = after >= before
    points = best if kept else start
    slide = np.linalg.norm(cam.project(points)[0] - uv_start, axis=1)
    return PlateFit(points, r0.visible, float(slide[r0.visible].mean()), after, before, kept, levels)


def _register(cfg: TrackingConfig, skin: SkinMesh, texture: np.ndarray, first: FrameInput, flow: FlowBackend,
              levels: tuple[float, ...], start: np.ndarray, points: np.ndarray, seen: np.ndarray
              ) -> np.ndarray:
    """The skin registered to ``first``'s plate coarse to fine from ``points``; the vertices no
    level saw follow the seen ones' rigid motion from ``start``, on the body."""
    cam = first.camera
    for scale in levels:
        level = dataclasses.replace(skin, rest_points=points, rest_uv=cam.project(points)[0])
        tracker = SkinTracker(dataclasses.replace(cfg, flow_scale=scale), level, texture, flow)
        tracker.start(first)
        for _ in range(PLATE_STEPS):
            last = points
            res = tracker.step(first)
            points, seen = res.points, seen | res.visible
            moved = np.linalg.norm(cam.project(points)[0] - cam.project(last)[0], axis=1)
            if not res.visible.any() or float(moved[res.visible].mean()) < PLATE_CONVERGED_PX:
                break
    if seen.any() and not seen.all():
        points = points.copy()
        points[~seen] = _on_body(first.body, fit_rigid(start[seen], points[seen]).apply(start[~seen]))
    return points


def _on_body(body: BodySurface, points: np.ndarray) -> np.ndarray:
    """The body's closest points to ``points (N, 3)``."""
    tri, bary, _ = body_coordinates(body, points)
    return body.points_at(tri, bary)


def _agreement(tracker: SkinTracker, fin: FrameInput, uv: np.ndarray, visible: np.ndarray) -> float:
    """How well the atlas warped to ``uv`` matches ``fin``'s plate (the frame guard's measure)."""
    if not visible.any():
        return 0.0
    synth = tracker.synthesized(fin, uv, visible)
    return agreement(synth.image, synth.covered, fin.plate)


def best_shift(synth_image: np.ndarray, covered: np.ndarray, plate: np.ndarray, reach_px: float,
               sigma: float = SHIFT_SIGMA) -> tuple[np.ndarray, float]:
    """The image translation ``(2,)`` px, within ``reach_px``, that best matches the warped atlas
    ``synth_image`` (where ``covered``) to ``plate``, and its correlation.

    Both are locally normalised (the atlas over the skin only), and the atlas slid over the
    plate by normalised cross-correlation (``cv2.matchTemplate``); the peak is refined to a
    fraction of a pixel by a parabola through its neighbours.
    """
    mask = np.asarray(covered, bool)
    if int(mask.sum()) < MIN_PIXELS:
        return np.zeros(2), 0.0
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    r = max(1, int(np.ceil(reach_px)))
    h, w = mask.shape
    # the template's box, and the plate box it may move within (kept inside the plate)
    t0, t1, s0, s1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    top, bottom = min(r, t0), min(r, h - t1)
    left, right = min(r, s0), min(r, w - s1)
    tmask = mask[t0:t1, s0:s1]
    tmpl = masked_normalize(synth_image[t0:t1, s0:s1], tmask, sigma) - 0.5
    tmpl[~tmask] = 0.0
    area = local_normalize(plate[t0 - top:t1 + bottom, s0 - left:s1 + right], sigma) - 0.5
    score = cv2.matchTemplate(area.astype(np.float32), tmpl.astype(np.float32), cv2.TM_CCORR_NORMED)
    score = np.nan_to_num(score, nan=-1.0)
    iy, ix = np.unravel_index(int(np.argmax(score)), score.shape)
    sub = [0.0, 0.0]
    for axis, (i, n) in enumerate(((ix, score.shape[1]), (iy, score.shape[0]))):
        if 0 < i < n - 1:
            a, b, c = ((score[iy, i - 1], score[iy, i], score[iy, i + 1]) if axis == 0 else
                       (score[i - 1, ix], score[i, ix], score[i + 1, ix]))
            den = a - 2.0 * b + c
            sub[axis] = float(np.clip(0.5 * (a - c) / den, -0.5, 0.5)) if den < 0 else 0.0
    return np.array([ix - left + sub[0], iy - top + sub[1]]), float(score[iy, ix])


def _shifted(tracker: SkinTracker, fin: FrameInput, uv: np.ndarray, visible: np.ndarray,
             points: np.ndarray, reach_px: float) -> tuple[np.ndarray, np.ndarray]:
    """``points`` with the seen vertices moved by :func:`best_shift` on the plate and lifted
    onto the body (the unseen follow rigidly), and which were moved."""
    moved = np.zeros(len(points), bool)
    if not visible.any() or reach_px <= 0:
        return points, moved
    synth = tracker.synthesized(fin, uv, visible)
    shift, _ = best_shift(synth.image, synth.covered, fin.plate, reach_px)
    if not np.any(shift):
        return points, moved
    idx = np.flatnonzero(visible)
    hits = fin.body.raycast(*fin.camera.rays(uv[idx] + shift))
    out = points.copy()
    out[idx[hits.hit]] = hits.points[hits.hit]
    moved[idx[hits.hit]] = True
    if moved.any() and not moved.all():
        out[~moved] = _on_body(fin.body, fit_rigid(points[moved], out[moved]).apply(points[~moved]))
    return out, moved


@dataclass(frozen=True)
class ReferenceAlignment:
    """What the registration step did to a reference, for the log and the output's record.

    off_body: the reference's worst distance from the body before (scene units); motion: the
    rigid motion from the reference to where it was aligned (world space; fitted to the
    result of both stages); residual: the worst distance from the body after the 3D stage's
    rigid fit; tolerance: the most that residual may be; plate: the plate stage's result
    (``None`` without a texture given: a baked atlas is the first plate itself).
    """

    off_body: float
    motion: RigidMotion
    centroid_shift: np.ndarray
    residual: float
    tolerance: float
    plate: PlateFit | None

    def record(self) -> dict[str, object]:
        """Plain values for the output layer (:class:`usdskin.usd.layer_writer.Provenance`)."""
        out: dict[str, object] = {
            "transform": self.motion.matrix(),
            "rotationDegrees": self.motion.angle_deg,
            "centroidShift": np.asarray(self.centroid_shift, np.float64),
            "offBody": self.off_body,
            "residual": self.residual,
            "tolerance": self.tolerance,
            "stages": "body, plate" if self.plate is not None else "body",
        }
        if self.plate is not None:
            out["plateSlidePixels"] = self.plate.slide_px
            out["plateAgreement"] = self.plate.agreement
            out["plateStartAgreement"] = self.plate.start_agreement
            out["plateKept"] = self.plate.kept
        return out
