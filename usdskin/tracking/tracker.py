"""Algorithm 1 on plain arrays: one call per frame, state carried between frames.

Skin is kept in reduced coordinates: each vertex is a 2D point ``u_t`` on the plate,
lifted to 3D through the body. Every vertex also keeps its *body-surface coordinates*
(a body triangle and barycentrics), refreshed whenever it is tracked; a vertex that is
off the plate, back-facing or occluded (by the body, or by the shot's occluder meshes) is
not registered (there is nothing to see) but moves over the body with the slide of the
visible skin around it (:mod:`usdskin.tracking.hidden_skin`), so it stays on the body and is
picked up where the skin around it has carried it when it comes back into view.

Nothing here imports ``pxr``: the pipeline hands in cameras, body surfaces and plates.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from functools import cached_property
from typing import Protocol

import cv2
import numba
import numpy as np

from usdskin.config import TrackingConfig
from usdskin.flow import FlowBackend
from usdskin.geometry.body_map import lift
from usdskin.geometry.body_surface import BodySurface
from usdskin.geometry.body_view import body_view
from usdskin.geometry.camera import PinholeCamera, world_jacobian
from usdskin.geometry.raster import facing_triangles
from usdskin.registration.mesh_registration import Fit, MeshRegistrar, MeshRegistration
from usdskin.runs.timing import StageTimes
from usdskin.tracking.drift_correction import corrective_flow, synthesize
from usdskin.tracking.hidden_skin import SlideFill
from usdskin.tracking.plate_motion import AGREEMENT_MARGIN, PlateMotion, lost
from usdskin.tracking.reconstruct import solve_eq5

#: A vertex whose surface is seen more obliquely than this (cosine of the angle between
#: the body normal and the view ray) is treated as not visible: flow is meaningless there.
MIN_VIEW_COSINE = 0.05
#: Keep tracked points this many pixels inside the plate.
PLATE_MARGIN_PX = 1.0
#: A surface nearer the camera than the vertex by more than this fraction of its distance occludes it.
OCCLUSION_TOLERANCE = 0.01
#: Skin behind the body or an occluder takes its slide from visible skin seen at least this
#: face-on (cosine of the angle between the body normal and the view ray):
#: :meth:`SkinTracker._fill_hidden`.
FILL_MIN_COSINE = 0.3
#: A lifted point may differ in depth from its last body-surface point by this many times the
#: slide its pixel motion stands for, beyond ``2 × OCCLUSION_TOLERANCE`` (``_consistent``).
SLIDE_DEPTH_SLACK = 2.0


class PointConstraint(Protocol):
    """Moves tracked plate points ``uv (N, 2)`` px given the frame (its plate, camera and
    body) and ``visible (N,)``; returns the moved ``(N, 2)``."""

    def apply(self, fin: FrameInput, uv: np.ndarray, visible: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class SkinMesh:
    """The reference skin mesh, as the tracker needs it.

    rest_points:
        ``(N, 3)`` world-space points at the first tracked frame (``x̃_0 = 𝕏``).
    triangles:
        ``(F, 3)`` vertex indices (front faces counter-clockwise).
    corner_texel:
        ``(F, 3, 2)`` atlas position of each triangle corner, in texture pixels.
    rest_uv:
        ``(N, 2)`` pixels of the rest points on the first plate, when known: the mesh
        registration sizes its unknowns from them once, so a resumed run solves exactly
        as an uninterrupted one.
    """

    rest_points: np.ndarray
    triangles: np.ndarray
    corner_texel: np.ndarray
    rest_uv: np.ndarray | None = None


@dataclass(frozen=True)
class FrameInput:
    """What one frame brings: its number, camera, body and plate (grey float32 ``(H, W)``),
    and the shot's other meshes that may hide the skin (``skinTracking:occluders``, all in
    one surface), or ``None``."""

    frame: int
    camera: PinholeCamera
    body: BodySurface
    plate: np.ndarray
    occluders: BodySurface | None = None


@dataclass(frozen=True)
class FrameResult:
    """One tracked frame.

    points: ``(N, 3)`` world-space skin points ``x_t``; uv: ``(N, 2)`` pixels ``u_t``;
    visible: ``(N,)`` tracked from the plate this frame (else following the body);
    correction: ``(N,)`` magnitude of ``w_c`` in pixels (0 where not applied).
    """

    frame: int
    points: np.ndarray
    uv: np.ndarray
    visible: np.ndarray
    correction: np.ndarray

    def head(self, n: int) -> FrameResult:
        """The result for the first ``n`` vertices (the reference's, on a refined skin)."""
        if n == len(self.points):
            return self
        return FrameResult(self.frame, self.points[:n], self.uv[:n], self.visible[:n], self.correction[:n])

    @property
    def mean_correction(self) -> float:
        c = self.correction[self.visible]
        return float(c.mean()) if c.size else 0.0

    @property
    def max_correction(self) -> float:
        c = self.correction[self.visible]
        return float(c.max()) if c.size else 0.0


class SkinTracker:
    """Runs Algorithm 1 frame by frame; ``start`` with the first frame, then ``step``."""

    def __init__(
        self, config: TrackingConfig, skin: SkinMesh, texture: np.ndarray, flow: FlowBackend,
        times: StageTimes | None = None,
    ) -> None:
        self.times = times if times is not None else StageTimes()
        #: "gauss-newton" (batched, default) or "bfgs" (the paper's per-vertex quasi-Newton).
        self.eq5_solver = "gauss-newton"
        self.config = config
        self.skin = skin
        self.texture = np.asarray(texture, np.float32)
        self.flow = flow
        self._uv: np.ndarray | None = None
        self._visible: np.ndarray | None = None
        self._anchor_tri: np.ndarray | None = None
        self._anchor_bary: np.ndarray | None = None
        self._prev_plate: np.ndarray | None = None
        self._reduced_texture: np.ndarray | None = None
        self._registrar = MeshRegistrar(skin.triangles, len(skin.rest_points), skin.corner_texel)
        #: the start from the plate's own motion where the skin outruns the body (plate_motion.py)
        self.plate_motion = PlateMotion()
        #: the last registered frame's fit agreement: a drop below it says the body's start lost
        #: the skin (``None``: unknown, as on the first frame or a resumed run's first)
        self.last_agreement: float | None = None
        #: Optional per-frame hook on the tracked points before they are lifted (the eyelid
        #: margins, :class:`usdskin.landmarks.constraint.MarginConstraint`); ``None``: off.
        self.constraint: PointConstraint | None = None
        #: How well the last :meth:`step`'s skin matches its plate, as the mesh registration
        #: measured it on its last pass (:class:`~usdskin.registration.mesh_registration.Fit`); ``None``
        #: when no registration ran or something moved the points after it (a constraint).
        self.last_fit: Fit | None = None

    # ------------------------------------------------------------------ frames
    def start(self, first: FrameInput) -> FrameResult:
        """Initialise: ``u_0 = P(x̃_0)``, ``I_0``, and each vertex's body-surface coordinates."""
        self._for_plates(first.camera)
        x0 = self.skin.rest_points
        tri, bary = self._anchor_rest(first.body, x0)
        self._anchor_tri, self._anchor_bary = tri, bary
        visible = self._visibility(first.camera, first.body, occluders=first.occluders)
        uv, _ = first.camera.project(x0)
        self._uv, self._visible = uv, visible
        self.last_agreement = None
        self._prev_plate = first.plate
        return FrameResult(first.frame, x0.copy(), uv, visible, np.zeros(len(x0)))

    def step(self, fin: FrameInput) -> FrameResult:
        """Track one more frame (Algorithm 1, lines 3-9)."""
        assert self._uv is not None and self._visible is not None, "call start() first"
        cam, body, plate = fin.camera, fin.body, fin.plate
        self._for_plates(cam)  # a resumed run skips start()
        times = self.times
        self.last_fit = None
        with times("body map"):
            anchor_pts = body.points_at(self._anchor_tri, self._anchor_bary)
            anchor_uv, anchor_depth = cam.project(anchor_pts)
            behind = np.zeros(len(anchor_pts), bool)  # hidden by the body or an occluder: filled below
            visible = self._visibility(cam, body, anchor_pts, (anchor_uv, anchor_depth), fin.occluders,
                                       behind)

        # line 4: predictive flow w_p from I_{t-1} to I_t, at u_{t-1}
        tracked = visible & self._visible
        uv_star = anchor_uv.copy()
        if tracked.any() and self.config.prediction == "flow":
            with times("predictive flow"):
                wp, ok = self.flow.flow_at(self._prev_plate, plate, self._uv[tracked])
            idx = np.flatnonzero(tracked)
            good = ok & np.all(np.isfinite(wp), axis=1)
            uv_star[idx[good]] = self._uv[idx[good]] + wp[good]
        # a second start where the skin outran the body (a blink's lid over a still eye): below
        second_start = tracked.any() and self.config.prediction == "body"
        last_agreement, self.last_agreement = self.last_agreement, None

        # lines 5-8: warp the atlas to u*_t, corrective flow w_c, u_t = u*_t + w_c
        uv_t = uv_star
        correction = np.zeros(len(uv_t))
        if self.config.drift_correction and visible.any() and self.config.correction == "mesh":
            settings = MeshRegistration(smoothness=self.config.smoothness, grid_px=self.config.grid_spacing,
                                        significance=self.config.significance,
                                        border=self.config.flow_scale == 1.0)
            # at a reduced resolution the plate, camera and atlas are scaled alike (flow_scale)
            rcam, rplate, texture, px_scale = self._at_flow_scale(cam, plate)
            jac = self._tangent_jacobian(rcam, body, anchor_pts, visible)

            def warp(u: np.ndarray):
                with times("warp"):
                    return self._synthesize(rcam, body, u, visible, anchor_pts, texture, anchor_depth,
                                            fin.occluders)

            def correct(u: np.ndarray, iterations: int) -> tuple[np.ndarray, np.ndarray, Fit | None]:
                moved, fit = np.zeros(len(u)), None
                for _ in range(iterations):
                    start, warped = time.perf_counter(), times.total("warp")
                    uv_new, _ = self._registrar.register(warp, rplate, u * px_scale, visible, settings, jac)
                    uv_new = uv_new / px_scale
                    # the registration's own time, without the warps it asked for
                    times.add("corrective flow", time.perf_counter() - start - (times.total("warp") - warped))
                    moved += np.linalg.norm(uv_new - u, axis=1)
                    u, fit = uv_new, self._registrar.last_fit
                return u, moved, fit

            iterations = self.config.correction_iterations
            body_try = correct(uv_t, 1)
            flow_start = None
            if second_start and lost(last_agreement, body_try[2]):  # the plate's own motion
                with times("predictive flow"):
                    flow_start = self.plate_motion.start(self._prev_plate, plate, self._uv, uv_star, tracked)
            uv_t, correction, self.last_fit = body_try
            if flow_start is not None:  # the one that fits the plate clearly better goes on
                flow_try = correct(flow_start, 1)
                if flow_try[2] is not None and (body_try[2] is None or flow_try[2].agreement
                                                > body_try[2].agreement + AGREEMENT_MARGIN):
                    uv_t, correction, self.last_fit = flow_try
            if iterations > 1:
                uv_t, more, self.last_fit = correct(uv_t, iterations - 1)
                correction = correction + more
            if self.last_fit is not None:
                self.last_agreement = self.last_fit.agreement
        elif self.config.drift_correction and visible.any():
            for _ in range(self.config.correction_iterations):
                with times("warp"):
                    synth = self._synthesize(cam, body, uv_t, visible, anchor_pts, occluders=fin.occluders)
                with times("corrective flow"):
                    wc, applied = corrective_flow(self.flow, synth, plate, uv_t)
                applied &= visible
                uv_t = uv_t + np.where(applied[:, None], wc, 0.0)
                correction += np.where(applied, np.linalg.norm(wc, axis=1), 0.0)

        if self.constraint is not None:  # bound vertices follow their landmarks (docs/landmarks.md)
            uv_t = self.constraint.apply(fin, uv_t, visible)
            self.last_fit = None  # the registration's fit no longer describes these points

        # line 9: lift through the body map and solve Eq. 5
        visible &= cam.in_frame(uv_t, PLATE_MARGIN_PX)
        points = anchor_pts.copy()
        uv_out = anchor_uv.copy()
        if visible.any():
            idx = np.flatnonzero(visible)
            with times("body map"):
                # each point's own surface, walked to from its last triangle (a cast where that fails)
                uv_lift = uv_t[idx]
                view = body_view(body, cam)
                ray = body.raycast_near(*cam.rays(uv_lift), self._anchor_tri[idx],
                                        cast=lambda rows: view.first_hits(uv_lift[rows]))
                near = self._consistent(cam, ray.points, anchor_pts[idx],
                                        np.linalg.norm(uv_lift - anchor_uv[idx], axis=1)) & ray.hit
                if self.config.body_map == "raycast":
                    m, mvalid = ray.points, ray.hit
                else:
                    other = lift(self.config.body_map, cam, body, uv_t[idx])
                    m, mvalid = other.points, other.valid
            ok = near & mvalid
            lifted = idx[ok]
            with times("eq5"):
                x = solve_eq5(cam, uv_t[lifted], m[ok], self.config.lambda_, solver=self.eq5_solver)
            visible = np.zeros_like(visible)
            _keep_lifted(lifted, np.flatnonzero(ok), x, uv_t, ray.triangle, ray.barycentric,
                         points, uv_out, self._anchor_tri, self._anchor_bary, visible)
            if behind.any():
                with times("body map"):  # the fill works on the body surface too
                    self._fill_hidden(cam, body, anchor_pts, visible, behind, points, uv_out)

        self._uv, self._visible, self._prev_plate = uv_out, visible, plate
        correction = np.where(visible, correction, 0.0)
        return FrameResult(fin.frame, points, uv_out, visible, correction)

    # ------------------------------------------------------------------ helpers
    @cached_property
    def _slide_fill(self) -> SlideFill:
        """The skin's membrane fill, built on first use: skin that is always seen never needs it."""
        return SlideFill(self.skin.triangles, len(self.skin.rest_points))

    def _fill_hidden(self, cam: PinholeCamera, body: BodySurface, anchor_pts: np.ndarray, visible: np.ndarray,
                     hidden: np.ndarray, points: np.ndarray, uv_out: np.ndarray) -> None:
        """Move the ``hidden`` vertices (those the body's own surface or an occluder's mesh
        hides) by the slide the ``visible`` (tracked and lifted) skin made around them this
        frame, where that skin faces the camera at a cosine of :data:`FILL_MIN_COSINE` or more
        (:mod:`usdskin.tracking.hidden_skin`), in place: ``points``, ``uv_out`` and their body-surface
        coordinates. Skin facing away or off the plate is not filled: it leaves the view at a
        silhouette or the plate's edge, where the skin beside it is seen on one side only and
        slides more than it does (the fill measured worse than keeping the body-surface point
        there: docs/occlusion.md). Neither is a vertex the plate showed whose registration left
        the plate or whose lift failed: it keeps its body-surface point (its registration said
        nothing the body agrees with).

        Each hidden vertex's filled slide is taken into its body tangent plane, added to its
        body-surface point and put back on the body by a ray along the body normal (walked
        from its triangle, cast where the walk does not land); a vertex whose ray meets no
        surface within twice its step keeps its point."""
        # the slide is known where the plate measured it well: the skin seen at a grazing angle
        # near a silhouette registers worst, and spread into the skin beyond it, it misleads
        normals = body.face_normals[self._anchor_tri]
        view = cam.center - anchor_pts
        cosine = np.einsum("nd,nd->n", normals, view) / np.linalg.norm(view, axis=1)
        known = visible & (cosine >= FILL_MIN_COSINE)
        if not known.any():
            return
        slide = np.where(known[:, None], points - anchor_pts, 0.0)
        filled = self._slide_fill.fill(known, slide)
        hidden = np.flatnonzero(hidden)
        s = filled[hidden]
        normal = body.face_normals[self._anchor_tri[hidden]]
        s -= np.einsum("nd,nd->n", s, normal)[:, None] * normal
        length = np.linalg.norm(s, axis=1)
        move = length > 0
        if not move.any():
            return
        hidden, s, normal, length = hidden[move], s[move], normal[move], length[move]
        lift = 2.0 * length  # start the ray above the surface by twice the step: a bend's sag fits
        origins = anchor_pts[hidden] + s + lift[:, None] * normal
        ray = body.raycast_near(origins, -normal, self._anchor_tri[hidden])  # a walk, else a cast
        ok = ray.hit & (ray.distance < 2.0 * lift) & np.all(np.isfinite(ray.points), axis=1)
        if not ok.any():
            return
        rows = hidden[ok]
        points[rows] = ray.points[ok]
        self._anchor_tri[rows] = ray.triangle[ok]
        self._anchor_bary[rows] = ray.barycentric[ok]
        uv_out[rows] = cam.project(points[rows])[0]

    def _for_plates(self, cam: PinholeCamera) -> None:
        """What the plate size decides, once: an automatic flow scale, and the registration's
        lattice. Its spacing is in pixels of the image registered (the plate at the flow scale):
        at half resolution a lattice of 10 plate pixels was twice as fine for the image it
        fits, and measured worse and slower at 2K, 3K and 4K (docs/speed.md)."""
        self.config = self.config.at_plate_size(cam.width, cam.height)
        if self.skin.rest_uv is not None and self.config.correction == "mesh":
            self._registrar.control_grid(self.skin.rest_uv, self.config.grid_spacing / self.config.flow_scale)

    def _anchor_points(self, body: BodySurface, anchor_pts: np.ndarray | None) -> np.ndarray:
        """The vertices' body-surface points on ``body``; ``step`` computes them once per frame."""
        return anchor_pts if anchor_pts is not None else body.points_at(self._anchor_tri, self._anchor_bary)

    def _at_flow_scale(self, cam: PinholeCamera, plate: np.ndarray
                       ) -> tuple[PinholeCamera, np.ndarray, np.ndarray, np.ndarray]:
        """Camera, plate and atlas for the corrective step at ``config.flow_scale``.

        Returns ``(camera, plate, texture, (2,) reduced pixels per plate pixel)``; the
        camera's image size is scaled (the contract's projection scales with it), the
        plate is area-averaged, and the atlas is blurred so that the warp does not alias.
        """
        s = self.config.flow_scale
        if s >= 1.0:
            return cam, plate, self.texture, np.ones(2)
        size = (max(8, round(cam.width * s)), max(8, round(cam.height * s)))
        small = cv2.resize(plate, size, interpolation=cv2.INTER_AREA)
        if self._reduced_texture is None:
            self._reduced_texture = cv2.GaussianBlur(self.texture, (0, 0), 0.5 / s)
        rcam = dataclasses.replace(cam, width=size[0], height=size[1])
        return rcam, small, self._reduced_texture, np.array([size[0] / cam.width, size[1] / cam.height])

    def _synthesize(self, cam: PinholeCamera, body: BodySurface, uv: np.ndarray, visible: np.ndarray,
                    anchor_pts: np.ndarray | None = None, texture: np.ndarray | None = None,
                    depth: np.ndarray | None = None, occluders: BodySurface | None = None):
        if depth is None:  # the z-buffer's depth: the vertices' body-surface points
            _, depth = cam.project(self._anchor_points(body, anchor_pts))
        tris = self.skin.triangles
        enabled = facing_triangles(uv, tris, visible)  # seen from behind or folded over: no paint
        atlas = self.texture if texture is None else texture
        occluder = None
        if occluders is not None:  # in the same z-buffer: I* is not painted where they are in front
            occluder = (*cam.project(occluders.vertices), occluders.triangles)
        synth = synthesize(uv, depth, tris, self.skin.corner_texel, atlas, (cam.width, cam.height),
                           enabled=enabled, occluder=occluder)
        return synth

    def _tangent_jacobian(self, cam: PinholeCamera, body: BodySurface, anchor_pts: np.ndarray | None = None,
                          visible: np.ndarray | None = None) -> np.ndarray:
        """``(N, 2, 2)``: pixels per scene unit of slide along two tangent directions of the body.

        The frames come from one axis for the frame (:func:`tangent_axis` of the ``visible``
        vertices' normals), projected on each vertex's tangent plane."""
        pts = np.ascontiguousarray(self._anchor_points(body, anchor_pts), np.float64)
        normals = np.ascontiguousarray(body.face_normals[self._anchor_tri], np.float64)
        out = np.empty((len(pts), 2, 2))
        seen = normals if visible is None or not visible.any() else normals[visible]
        w2c = np.ascontiguousarray(cam.world_to_camera, np.float64)
        _tangent_jacobian(w2c, *cam.pixel_scale()[:2], pts, normals, tangent_axis(seen), out)
        return out

    def _visibility(self, cam: PinholeCamera, body: BodySurface, anchor_pts: np.ndarray | None = None,
                    projected: tuple[np.ndarray, np.ndarray] | None = None,
                    occluders: BodySurface | None = None, behind: np.ndarray | None = None) -> np.ndarray:
        """Vertices whose body-surface point is on the plate, facing the camera and unoccluded
        (by the body, or by the ``occluders``' meshes when the shot names some).

        ``projected``: ``cam.project`` of the body-surface points, when the caller has it.
        ``behind (N,)``: set in place to the vertices on the plate and facing the camera that
        the body's own surface or an occluder's mesh hides (the skin the fill moves)."""
        pts = np.ascontiguousarray(self._anchor_points(body, anchor_pts), np.float64)
        uv, depth = projected if projected is not None else cam.project(pts)
        facing = np.empty(len(pts), bool)
        _facing(cam.center, pts, body.face_normals, np.ascontiguousarray(self._anchor_tri, np.int64),
                MIN_VIEW_COSINE, facing)
        vis = (depth > 0) & cam.in_frame(uv, PLATE_MARGIN_PX) & facing
        if behind is not None:
            behind[:] = False
        if vis.any():
            idx = np.flatnonzero(vis)
            hidden = body_view(body, cam).occluded(pts[idx], OCCLUSION_TOLERANCE, uv[idx])
            vis[idx] = ~hidden
            if behind is not None:
                behind[idx] = hidden
        if occluders is not None and vis.any():
            idx = np.flatnonzero(vis)
            hidden = occluders.occluded(cam.center, pts[idx], OCCLUSION_TOLERANCE)
            vis[idx] = ~hidden
            if behind is not None:
                behind[idx] = hidden
        return vis

    @staticmethod
    def _consistent(cam: PinholeCamera, hit_pts: np.ndarray, anchor_pts: np.ndarray,
                    moved_px: np.ndarray) -> np.ndarray:
        """A lifted point must be the vertex's own surface, not an occluder or a far side: its
        distance from the camera within ``2 × OCCLUSION_TOLERANCE`` of its body-surface point's,
        widened by :data:`SLIDE_DEPTH_SLACK` times the slide its ``moved_px (M,)`` pixels from
        there stand for at that distance (a fast slide over a curved body, a lid's skin into
        the socket, changes the depth by about as much as it moves)."""
        out = np.empty(len(hit_pts), bool)
        su, sv = cam.pixel_scale()[:2]
        per_px = SLIDE_DEPTH_SLACK / min(abs(su), abs(sv))  # scene units per pixel at unit distance
        _same_distance(cam.center, np.ascontiguousarray(hit_pts, np.float64),
                       np.ascontiguousarray(anchor_pts, np.float64), OCCLUSION_TOLERANCE * 2.0,
                       np.ascontiguousarray(moved_px, np.float64) * per_px, out)
        return out

    @staticmethod
    def _anchor_rest(body: BodySurface, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tri, bary, _ = body_coordinates(body, points)
        return tri, bary

    # ------------------------------------------ state, confidence and fallback
    #: Everything ``step`` carries from one frame to the next, besides the previous plate.
    STATE_ARRAYS = ("uv", "visible", "anchor_tri", "anchor_bary")

    def export_state(self) -> dict[str, np.ndarray]:
        """Copies of the state carried between frames (for checkpoints and fallbacks).

        ``uv (N, 2)`` pixels ``u_{t-1}``; ``visible (N,)`` bool; ``anchor_tri (N,)``
        body triangles and ``anchor_bary (N, 3)`` barycentrics of each vertex's
        body-surface coordinates; ``last_agreement`` (0-d, NaN while unknown) the last
        registered frame's fit agreement. The previous plate is not included: it is a plate on
        disk (:meth:`previous_plate` gives it).
        """
        assert self._uv is not None, "call start() first"
        return {
            "uv": np.array(self._uv),
            "visible": np.array(self._visible),
            "anchor_tri": np.array(self._anchor_tri),
            "anchor_bary": np.array(self._anchor_bary),
            # 0-d, NaN while unknown: the plate-motion start's gate (plate_motion.lost)
            "last_agreement": np.array(np.nan if self.last_agreement is None else self.last_agreement),
        }

    def import_state(self, state: dict[str, np.ndarray], prev_plate: np.ndarray) -> None:
        """Continue from :meth:`export_state`'s arrays and the plate of their frame.

        Raises ``ValueError`` when the arrays do not fit this skin.
        """
        n = len(self.skin.rest_points)
        shapes = {"uv": (n, 2), "visible": (n,), "anchor_tri": (n,), "anchor_bary": (n, 3)}
        for key, shape in shapes.items():
            if key not in state or np.shape(state[key]) != shape:
                raise ValueError(f"tracker state {key!r} must have shape {shape}")
        # the dtypes as exported: a resumed run must compute bit for bit as before
        self._uv = np.array(state["uv"])
        self._visible = np.array(state["visible"], bool)
        self._anchor_tri = np.array(state["anchor_tri"])
        self._anchor_bary = np.array(state["anchor_bary"])
        agreement = float(state["last_agreement"]) if "last_agreement" in state else np.nan
        self.last_agreement = agreement if np.isfinite(agreement) else None
        self._prev_plate = prev_plate

    def previous_plate(self) -> np.ndarray:
        """The image the next frame's predictive flow starts from (``I_{t-1}``)."""
        assert self._prev_plate is not None, "call start() first"
        return self._prev_plate

    def synthesized(self, fin: FrameInput, uv: np.ndarray, visible: np.ndarray):
        """``I*`` at ``uv (N, 2)`` for the vertices ``visible (N,)`` on ``fin``'s plate."""
        return self._synthesize(fin.camera, fin.body, uv, visible, occluders=fin.occluders)

    def follow_body(self, fin: FrameInput) -> FrameResult:
        """Take nothing from this frame's plate: every vertex follows its body-surface point.

        The result marks no vertex as tracked; the next :meth:`step` starts from these
        positions with the body-surface coordinates (and so the slide) found so far.
        """
        assert self._anchor_tri is not None, "call start() first"
        points = fin.body.points_at(self._anchor_tri, self._anchor_bary)
        uv, _ = fin.camera.project(points)
        none = np.zeros(len(points), bool)
        self._uv, self._visible, self._prev_plate = uv, none, fin.plate
        self.last_agreement = None
        return FrameResult(fin.frame, points, uv, none.copy(), np.zeros(len(points)))


def body_coordinates(
    body: BodySurface, points: np.ndarray, candidates: int = 8,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest body-surface coordinates of world points ``(N, 3)``.

    Returns ``(triangle (N,), barycentric (N, 3), distance (N,))``. The contract puts the
    reference skin on the body at the first frame, so the distance is ~0 there; the
    ``candidates`` nearest triangle centroids are searched exactly.
    """
    from scipy.spatial import cKDTree
    from trimesh.triangles import closest_point, points_to_barycentric

    corners = body.vertices[body.triangles]
    tree = cKDTree(corners.mean(axis=1))
    k = min(candidates, len(corners))
    _, cand = tree.query(points, k=k)
    cand = np.asarray(cand).reshape(len(points), k)
    rep = np.repeat(points, k, axis=0)
    closest = closest_point(corners[cand.ravel()], rep)
    dist = np.linalg.norm(closest - rep, axis=1).reshape(len(points), k)
    best = np.argmin(dist, axis=1)
    tri = cand[np.arange(len(points)), best]
    pts = closest.reshape(len(points), k, 3)[np.arange(len(points)), best]
    bary = points_to_barycentric(corners[tri], pts)
    bary = np.clip(bary, 0.0, 1.0)
    bary /= bary.sum(axis=1, keepdims=True)
    return tri.astype(np.int64), bary, dist[np.arange(len(points)), best]


def tangent_axis(normals: np.ndarray) -> np.ndarray:
    """The direction that :func:`_tangent_jacobian` projects on every tangent plane: the one
    least aligned with ``normals (N, 3)`` (the eigenvector of ``Σ n nᵀ``'s smallest eigenvalue).

    Why one axis, and why this one: the registration's lattice shares each node's slide
    between the vertices around it and its smoothness compares neighbours' slides, both in
    the vertices' own tangent frames, so the frames must turn as little as possible over the
    skin. A projected fixed axis turns smoothly except near the normals parallel to it,
    where it spins; this axis keeps those normals rare (on a limb, it is the limb's axis,
    along which the frame does not turn at all). A frame ``n × x̂`` that switches to ``n × ŷ``
    where ``|n_x|`` passes 0.9 turns by 90° between neighbours at the switch: the skin of the
    eye-region scene's socket, whose normals cross it, cannot slide with it
    (docs/accuracy.md, "Tangent frames from one axis per frame").
    """
    normals = np.asarray(normals, np.float64).reshape(-1, 3)
    if len(normals) == 0:
        return np.array([1.0, 0.0, 0.0])
    _, vectors = np.linalg.eigh(normals.T @ normals)
    return np.ascontiguousarray(vectors[:, 0])


@numba.njit(cache=True, nogil=True)
def _tangent_jacobian(w2c, su, sv, pts, normals, axis, out):  # pragma: no cover - compiled
    """Per point: the tangent frame ``e1`` = ``axis`` projected on the plane of its body normal
    ``n`` (``a - (a·n) n``, normalised), ``e2 = n × e1``, and ``d(u, v)/d(world) · [e1 e2]``.

    Where ``n`` is parallel to ``axis`` any frame will do (``n × x̂``, or ``n × ŷ`` for ``n``
    near ``x̂``); :func:`tangent_axis` makes that the rarest normal of the frame. One compiled
    pass instead of a dozen (N, 3) temporaries a frame.
    """
    j = np.empty((2, 3))
    rx, ry, rz = axis[0], axis[1], axis[2]
    for i in range(pts.shape[0]):
        nx, ny, nz = normals[i, 0], normals[i, 1], normals[i, 2]
        dot = rx * nx + ry * ny + rz * nz
        ax, ay, az = rx - dot * nx, ry - dot * ny, rz - dot * nz
        norm = np.sqrt(ax * ax + ay * ay + az * az)
        if norm < 1e-9:  # n along the axis
            if abs(nx) < 0.9:  # n × (1, 0, 0)
                ax, ay, az = 0.0, nz, -ny
            else:  # n × (0, 1, 0)
                ax, ay, az = -nz, 0.0, nx
            norm = np.sqrt(ax * ax + ay * ay + az * az)
        ax, ay, az = ax / norm, ay / norm, az / norm
        bx, by, bz = ny * az - nz * ay, nz * ax - nx * az, nx * ay - ny * ax
        world_jacobian(w2c, su, sv, pts[i, 0], pts[i, 1], pts[i, 2], j)
        for r in range(2):
            out[i, r, 0] = j[r, 0] * ax + j[r, 1] * ay + j[r, 2] * az
            out[i, r, 1] = j[r, 0] * bx + j[r, 1] * by + j[r, 2] * bz


@numba.njit(cache=True, nogil=True)
def _keep_lifted(vertex, row, x, uv, tri, bary, points, uv_out, anchor_tri, anchor_bary,
                 visible):  # pragma: no cover - compiled
    """Per lifted vertex ``vertex[k]``, whose Eq. 5 point ``x[k]`` is finite: its point, its
    pixel ``uv``, the body coordinates of ray ``row[k]`` as its new anchor, and ``visible``.

    One pass instead of a dozen fancy-indexed copies of ``(N, 3)`` arrays (~5 ms a frame
    on a 48k-vertex skin, as much as Eq. 5 itself)."""
    for k in range(vertex.shape[0]):
        if not (np.isfinite(x[k, 0]) and np.isfinite(x[k, 1]) and np.isfinite(x[k, 2])):
            continue
        i, r = vertex[k], row[k]
        for c in range(3):
            points[i, c] = x[k, c]
            anchor_bary[i, c] = bary[r, c]
        uv_out[i, 0], uv_out[i, 1] = uv[i, 0], uv[i, 1]
        anchor_tri[i] = tri[r]
        visible[i] = True


@numba.njit(cache=True, nogil=True)
def _facing(center, pts, face_normals, tri, min_cos, out):  # pragma: no cover - compiled
    """Per point: whether its body triangle's normal faces the camera at a cosine above
    ``min_cos`` (``n · (c - p) > min_cos |c - p|``); one pass instead of four (N, 3) temporaries."""
    for i in range(pts.shape[0]):
        tx, ty, tz = center[0] - pts[i, 0], center[1] - pts[i, 1], center[2] - pts[i, 2]
        dist = np.sqrt(tx * tx + ty * ty + tz * tz)
        n = face_normals[tri[i]]
        out[i] = n[0] * tx + n[1] * ty + n[2] * tz > min_cos * dist


@numba.njit(cache=True, nogil=True)
def _same_distance(center, hit_pts, anchor_pts, tolerance, slack, out):  # pragma: no cover - compiled
    """Per point: ``| |hit - c| - |anchor - c| | <= (tolerance + slack) |anchor - c|`` (false for NaN)."""
    for i in range(hit_pts.shape[0]):
        hx, hy, hz = hit_pts[i, 0] - center[0], hit_pts[i, 1] - center[1], hit_pts[i, 2] - center[2]
        ax, ay, az = anchor_pts[i, 0] - center[0], anchor_pts[i, 1] - center[1], anchor_pts[i, 2] - center[2]
        d_hit = np.sqrt(hx * hx + hy * hy + hz * hz)
        d_anchor = np.sqrt(ax * ax + ay * ay + az * az)
        out[i] = abs(d_hit - d_anchor) <= d_anchor * (tolerance + slack[i])
