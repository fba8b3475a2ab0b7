"""Every tracking setting in one frozen dataclass, validated once and recorded as used.

The values come, in increasing priority, from the schema's fallbacks, the request prim's
``skinTracking:*`` attributes and the command line. The output prim's ``SkinTrackingAPI``
records the resolved dataclass, so a result says how it was made.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from .errors import UsageError

BODY_MAPS = ("raycast", "linear", "natural")
INIT_IMAGES = ("plate", "synthesized")
PREDICTIONS = ("body", "flow")
CORRECTIONS = ("mesh", "flow")
#: ``flow_scale`` of 0 (the default) means "from the plate size": :func:`auto_flow_scale`.
AUTO_FLOW_SCALE = 0.0
#: The longest plate side, in pixels, that the automatic flow scale registers at full
#: resolution. Measured in docs/speed.md ("2K and 4K plates"): 2048 px plates track best at
#: full resolution, 2304 px and wider ones at half (at full resolution a frame's slide
#: outruns the registration's reach, which has no coarse-to-fine pyramid).
AUTO_FLOW_PIXELS = 2048

#: Named sets of settings (``usdskin track --preset``); flags given beside one win over it.
#: ``fast`` gives up some accuracy for speed (docs/speed.md and docs/accuracy.md measure
#: both); ``paper`` is the paper's pipeline (its per-vertex quasi-Newton Eq. 5 is the
#: pipeline's ``eq5_solver="bfgs"``).
PRESETS: dict[str, dict[str, object]] = {
    "default": {},
    "fast": {"refine_edge": 0.0, "grid_spacing": 8.0, "flow_scale": 0.5, "correction_iterations": 1,
             "significance": 3.0},
    "paper": {"prediction": "flow", "correction": "flow", "flow": "deepflow", "body_map": "natural",
              "refine_edge": 0.0, "correction_iterations": 1},
}


def preset_eq5_solver(preset: str) -> str:
    """The Eq. 5 solver of ``preset``: the paper's per-vertex quasi-Newton (``bfgs``) for
    ``paper``, Gauss-Newton otherwise. Every command that tracks or fingerprints a run
    (``track``, a farm task, ``assemble``) asks this one function, so a farm job tracks
    exactly as ``usdskin track`` does with the same preset."""
    return "bfgs" if preset == "paper" else "gauss-newton"


@dataclass(frozen=True)
class TrackingConfig:
    """Settings of one tracking run.

    flow:
        Name of the optical-flow backend (``usdskin.flow.available()``) for both the
        predictive flow ``w_p`` and the corrective flow ``w_c``.
    lambda_:
        λ of Eq. 5, weight of the body-surface term against the reprojection term;
        reprojection is in pixels², the body term in scene units². ``>= 0``.
    drift_correction:
        Compute the corrective flow ``w_c`` against the warped texture ``I*_t``.
    body_map:
        How ``M_t`` lifts pixels to the body: ``raycast`` (exact, default), or the
        paper's ``linear`` / ``natural``-neighbour interpolation of projected body vertices.
    frame_range:
        First and last frame, inclusive, or ``None`` for the stage's range.
    init_image:
        ``plate``: ``I_0`` is the first plate. ``synthesized``: ``I_0`` is the texture
        warped to ``u_0`` (the paper's initialisation).
    correction_iterations:
        How many times the warp-and-correct step runs per frame (``>= 1``).
    prediction:
        ``flow``: ``u*_t = u_{t-1} + w_p`` with the flow backend from plate to plate
        (Algorithm 1). ``body``: each vertex follows its body-surface point from ``t-1``
        to ``t`` (the slide so far is kept, the new slide is left to the correction).
    correction:
        ``flow``: ``w_c`` by the flow backend between ``I*_t`` and the plate (the paper).
        ``mesh``: ``w_c`` by registering the atlas to the plate directly on the skin mesh
        (:mod:`usdskin.mesh_registration`).
    smoothness:
        Mesh registration's α, relative to the data weight per unknown (``>= 0``; 15, measured
        against 5-50 in docs/accuracy.md).
    significance:
        The mesh registration keeps a Gauss-Newton pass only when it lowers the cost by more
        than fitting pure noise would, plus this many standard deviations of that (``>= 0``;
        ``0``: every pass is kept). Lower follows the plate more closely, higher holds the skin
        on the body where the plate says little (docs/accuracy.md measures 0, 1 and 3).
    grid_spacing:
        Pixels of the image registered (the plate at ``flow_scale``: twice as many plate
        pixels at 0.5) between the nodes of the atlas lattice that carries the mesh
        registration's unknowns when the skin mesh is denser than that
        (:mod:`usdskin.control_grid`); ``0``: one unknown per vertex whatever the mesh.
    refine_edge:
        The tracker splits the skin's triangles (internally; the output keeps the
        reference's topology) until their median edge on the first plate is at most this
        many pixels, so the affine atlas warp follows the curved body
        (:mod:`usdskin.refine`); ``0``: track the reference mesh as it is.
    flow_scale:
        Resolution, as a fraction of the plate's (``0 < s <= 1``), at which the flows and
        the mesh registration run: 2K and 4K plates can be registered at half or quarter
        size; the points come back in full-resolution pixels. ``0`` (the default): chosen
        from the plate size by :func:`auto_flow_scale` when the shot is read, and recorded
        as chosen (:meth:`at_plate_size`).
    landmarks_model:
        Absolute path of an eyelid-margin model (``usdskin landmarks train``), or ``None``
        (off). With one, the vertices the shot binds to the margin control points follow
        the margins the model predicts on each plate (:mod:`usdskin.landmarks.constraint`).
    landmarks_radius:
        Radius (px of the first plate, along the skin mesh's edges) within which the
        vertices around the bound ones blend towards the margins; ``> 0``.
    slide_momentum:
        Gain in ``[0, 1]`` of a motion prior on the slide (:mod:`usdskin.slide_momentum`):
        each vertex is predicted to continue this fraction of its last frame's slide, as
        far as the body moves on as it did; ``0``: off (the default). Only used when
        ``prediction`` is ``body``. It helps skin that slides fast and turns away from the
        camera, and costs accuracy on noisy plates (docs/accuracy.md measures 0.7).
    """

    flow: str = "dis"
    lambda_: float = 0.1
    drift_correction: bool = True
    body_map: str = "raycast"
    frame_range: tuple[int, int] | None = None
    init_image: str = "plate"
    correction_iterations: int = 2
    prediction: str = "body"
    correction: str = "mesh"
    smoothness: float = 15.0
    significance: float = 1.0
    grid_spacing: float = 10.0
    refine_edge: float = 4.0
    flow_scale: float = AUTO_FLOW_SCALE
    landmarks_model: str | None = None
    landmarks_radius: float = 12.0
    slide_momentum: float = 0.0

    def __post_init__(self) -> None:
        if not (self.lambda_ >= 0.0) or self.lambda_ == float("inf"):
            raise UsageError(f"lambda must be a finite number >= 0, got {self.lambda_}")
        if self.body_map not in BODY_MAPS:
            raise UsageError(f"body map {self.body_map!r} is not one of {', '.join(BODY_MAPS)}")
        if self.init_image not in INIT_IMAGES:
            raise UsageError(f"init image {self.init_image!r} is not one of {', '.join(INIT_IMAGES)}")
        if self.prediction not in PREDICTIONS:
            raise UsageError(f"prediction {self.prediction!r} is not one of {', '.join(PREDICTIONS)}")
        if self.correction not in CORRECTIONS:
            raise UsageError(f"correction {self.correction!r} is not one of {', '.join(CORRECTIONS)}")
        if not (0.0 <= self.smoothness < float("inf")):
            raise UsageError(f"smoothness must be a finite number >= 0, got {self.smoothness}")
        if not (0.0 <= self.significance < float("inf")):
            raise UsageError(f"significance must be a finite number >= 0, got {self.significance}")
        if not (0.0 <= self.grid_spacing < float("inf")):
            raise UsageError(f"grid spacing must be a finite number of pixels >= 0, got {self.grid_spacing}")
        if not (0.0 <= self.refine_edge < float("inf")) or 0.0 < self.refine_edge < 1.0:
            raise UsageError(
                f"refine edge must be 0 (off) or a finite number of pixels >= 1, got {self.refine_edge}")
        if not (0.0 <= self.flow_scale <= 1.0):
            raise UsageError(
                f"flow scale must be 0 (from the plate size) or in (0, 1], got {self.flow_scale}")
        if not (0.0 < self.landmarks_radius < float("inf")):
            raise UsageError(f"landmarks radius must be a finite number of px > 0, "
                             f"got {self.landmarks_radius}")
        if not (0.0 <= self.slide_momentum <= 1.0):
            raise UsageError(f"slide momentum must be in [0, 1], got {self.slide_momentum}")
        if self.correction_iterations < 1:
            raise UsageError(f"correction iterations must be >= 1, got {self.correction_iterations}")
        if self.frame_range is not None:
            a, b = self.frame_range
            if b < a:
                raise UsageError(f"frame range {a}:{b} ends before it starts")

    def at_plate_size(self, width: int, height: int) -> TrackingConfig:
        """This configuration for plates of ``width`` × ``height`` pixels: an automatic flow
        scale (``0``) becomes :func:`auto_flow_scale`'s; anything else is kept."""
        if self.flow_scale != AUTO_FLOW_SCALE:
            return self
        return dataclasses.replace(self, flow_scale=auto_flow_scale(width, height))

    def replace(self, **changes: object) -> TrackingConfig:
        """A copy with ``changes`` applied (``None`` values are ignored), validated again."""
        return dataclasses.replace(self, **{k: v for k, v in changes.items() if v is not None})


def auto_flow_scale(width: int, height: int) -> float:
    """The flow scale for plates of ``width`` × ``height`` when none is given: 1 up to
    :data:`AUTO_FLOW_PIXELS` on the long side, else the largest power-of-two fraction that
    brings it within (0.5 for 4K, 0.25 for 8K). Powers of two keep the area-averaged plate
    an exact mean of whole pixel blocks."""
    scale, side = 1.0, max(int(width), int(height))
    while side * scale > AUTO_FLOW_PIXELS:
        scale *= 0.5
    return scale
