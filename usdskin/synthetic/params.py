"""Every argument of a synthetic shot, validated once (:class:`SceneParams`).

Numpy-free and ``pxr``-free. Lengths are cm, angles degrees where a name ends in
``_deg``. Fields listed in :data:`LATER_FIELDS` were added after the first release; a
shot's ``frames.json`` lists them only when they differ from their defaults, so that a
shot made with the original fields is written byte for byte as it was.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from usdskin.errors import UsageError

#: Body and motion kinds. ``finger`` and ``forearm`` are the original tube scenes;
#: ``finger-flexing`` and ``hand-grasping`` are tubes flexing at three joints, viewed from
#: the back (dorsal) side; ``eye-region`` is a fixed skull-like surround with a globe.
SCENES = ("finger", "forearm", "finger-flexing", "hand-grasping", "eye-region")
PLATE_FORMATS = ("exr", "png")
ST_INTERPOLATIONS = ("vertex", "faceVarying")
RENDERERS = ("raycast", "mitsuba")
TEXTURES = ("procedural", "photo")
MITSUBA_VARIANTS = ("scalar_rgb", "llvm_ad_rgb")

#: Fields added after the first release (see the module docstring).
LATER_FIELDS = ("renderer", "spp", "mitsuba_variant", "texture_source", "skin_vertices",
                "motion_cycles", "eyelashes", "skel_body", "plates_color_space", "reference_offset",
                "lens_k1", "lens_stmap", "lid_slide_mm", "view_scale", "occluder")
#: Skinning methods of a body written as a UsdSkel rig (``skel_body``).
SKINNING_METHODS = ("classicLinear", "dualQuaternion")


@dataclass(frozen=True)
class SceneParams:
    """Every argument of a synthetic shot, validated once.

    scene: one of :data:`SCENES`. seed: drives every random choice (shape and motion
    jitter, skin mesh, texture, sample positions, sensor noise). width, height: plate
    size in pixels (any aspect). frames: number of frames (>= 2). slide_scale: factor on
    the slide amplitude (0 = skin glued to the body). body_motion_scale: factor on the
    body's motion from its first pose (0 = a still body). supersample: rays per pixel side
    of the ray caster (1 = fast). plate_format: ``exr`` (scene-linear half float) or
    ``png`` (8-bit sRGB). exr_compression: OpenEXR compression name. camera_motion:
    orbit and dolly the camera over the shot (time-sampled transform). aperture_offset:
    ``(o_h, o_v)`` in lens units (mm). noise: factor on the sensor noise (0 = none).
    st_interpolation: interpolation of the skin's ``primvars:st``. texture_width: atlas
    width in texels (default from the scene's texel density). body_resolution:
    ``(around, along)`` grid cells of the body mesh (default the scene's; the truth lies on
    this mesh whatever its resolution; ``(x, y)`` cells for ``eye-region``).
    patch_angle_deg: half-angle of the reference skin patch around the tube (default the
    scene's; beyond ~65 degrees some of it is out of view; tube scenes only).
    name: file-name stem of plates and texture (default the scene name).

    renderer: ``raycast`` (usdskin's own ray caster, Lambert shading) or ``mitsuba``
    (Mitsuba 3, path traced; needs the ``mitsuba`` package). spp: Mitsuba samples per
    pixel. mitsuba_variant: ``scalar_rgb`` (runs anywhere) or ``llvm_ad_rgb`` (faster;
    needs a libLLVM >= 16 that Dr.Jit can load, see docs/scenes.md). texture_source:
    ``procedural`` or ``photo`` (real photographs shipped with scikit-image, plus
    procedural pores; needs ``scikit-image``). skin_vertices: approximate number of
    reference skin vertices (default the scene's mesh cell). motion_cycles: ``None`` for
    one ramp from the first pose to the last, else this many flex-and-return cycles (a
    half cycle ends flexed; for ``eye-region``, this many blinks). eyelashes:
    ``eye-region`` with the ray caster only: draw a margin line and eyelashes re-drawn at
    random every frame around the eyelid margins (:mod:`.eyelid_margins`). skel_body:
    ``None`` writes the body as a point cache; a skinning method of
    :data:`SKINNING_METHODS` writes it as a UsdSkel rig skinned that way (tube scenes; plates
    and truth are those of the analytic body, which the rig reproduces, :mod:`.rig`).
    plates_color_space: ``exr`` only: write the plates in this OpenColorIO colour space (for
    example ``ARRI LogC3 (EI800)`` or ``ACEScct``), converted from the rendered linear Rec.709
    through OCIO, and name it in ``skinTracking:platesColorSpace`` (:mod:`usdskin.media.colour`).
    reference_offset: ``(mm, degrees)``: the shot layer's reference skin is written off the
    body by this rigid motion, as a scan registered by hand would be (the plates and the truth
    are those of the skin on the body; :func:`.shot_writer.offset_reference`); ``None``: on it.

    lens_k1: the plates are shot through a lens with OpenCV's radial ``k1`` (negative:
    barrel), its intrinsics the camera's, and the calibration is authored on the camera
    (``OmniLensDistortionOpenCvPinholeAPI``); 0: a pinhole. lens_stmap: also write the
    lens as a Nuke-style STMap (``shot/lens/<name>_stmap.exr``) and author it as the
    request's ``skinTracking:undistortMap``. Ray caster only.
    lid_slide_mm: ``eye-region`` only: the upper lid's largest slide on the chart (mm, at
    full closure; ``None`` for the scene's ~1.5 mm). The lid's slide window then spans the
    globe from cheek to brow, so a fast blink of up to 12 mm keeps the skin's compression
    moderate (:mod:`.eye`). view_scale: factor on the camera's distance from what it
    frames (1 = the scene's framing; 1.33 shows about 1.33 times as much, at 1.33 times
    the mm per px). occluder: a skin-coloured sphere (a thumb tip) passes between the
    camera and the skin during the middle of the shot, hiding about a third of the skin
    (:mod:`.occluder`); the shot layer holds it as a time-sampled mesh named in the
    request's ``skinTracking:occluders``, and the truth's visibility counts it. Tube
    scenes, ray caster, static camera.
    """

    scene: str = "finger"
    seed: int = 0
    width: int = 256
    height: int = 256
    frames: int = 16
    start_time_code: int = 1001
    fps: float = 24.0
    slide_scale: float = 1.0
    body_motion_scale: float = 1.0
    supersample: int = 3
    plate_format: str = "exr"
    exr_compression: str = "zip"
    camera_motion: bool = False
    aperture_offset: tuple[float, float] = (0.0, 0.0)
    noise: float = 1.0
    st_interpolation: str = "vertex"
    texture_width: int | None = None
    body_resolution: tuple[int, int] | None = None
    patch_angle_deg: float | None = None
    name: str = field(default="", compare=False)
    renderer: str = "raycast"
    spp: int = 32
    mitsuba_variant: str = "scalar_rgb"
    texture_source: str = "procedural"
    skin_vertices: int | None = None
    motion_cycles: float | None = None
    eyelashes: bool = False
    skel_body: str | None = None
    plates_color_space: str | None = None
    reference_offset: tuple[float, float] | None = None
    lens_k1: float = 0.0
    lens_stmap: bool = False
    lid_slide_mm: float | None = None
    view_scale: float = 1.0
    occluder: bool = False

    def __post_init__(self) -> None:
        checks = [
            (self.scene in SCENES, f"scene {self.scene!r} is not one of {', '.join(SCENES)}"),
            (self.width >= 16 and self.height >= 16,
             f"plate size must be at least 16 x 16, got {self.width} x {self.height}"),
            (self.frames >= 2, f"frames must be >= 2, got {self.frames}"),
            (0.0 <= self.slide_scale <= 2.0,
             f"slide scale must be in [0, 2], got {self.slide_scale}"),
            (0.0 <= self.body_motion_scale <= 2.0,
             f"body motion scale must be in [0, 2], got {self.body_motion_scale}"),
            (1 <= self.supersample <= 8, f"supersample must be in 1..8, got {self.supersample}"),
            (self.plate_format in PLATE_FORMATS,
             f"plate format {self.plate_format!r} is not one of {', '.join(PLATE_FORMATS)}"),
            (self.noise >= 0.0, f"noise must be >= 0, got {self.noise}"),
            (self.st_interpolation in ST_INTERPOLATIONS,
             f"st interpolation {self.st_interpolation!r} is not one of "
             f"{', '.join(ST_INTERPOLATIONS)}"),
            (self.texture_width is None or 64 <= self.texture_width <= 8192,
             f"texture width must be in 64..8192, got {self.texture_width}"),
            (self.fps > 0, f"fps must be > 0, got {self.fps}"),
            (self.body_resolution is None
             or (len(self.body_resolution) == 2 and min(self.body_resolution) >= 8),
             f"body resolution must be two cell counts >= 8, got {self.body_resolution}"),
            (self.patch_angle_deg is None or 5.0 <= self.patch_angle_deg <= 175.0,
             f"patch angle must be in [5, 175] degrees, got {self.patch_angle_deg}"),
            (self.renderer in RENDERERS,
             f"renderer {self.renderer!r} is not one of {', '.join(RENDERERS)}"),
            (1 <= self.spp <= 4096, f"spp must be in 1..4096, got {self.spp}"),
            (self.mitsuba_variant in MITSUBA_VARIANTS,
             f"Mitsuba variant {self.mitsuba_variant!r} is not one of {', '.join(MITSUBA_VARIANTS)}"),
            (self.texture_source in TEXTURES,
             f"texture {self.texture_source!r} is not one of {', '.join(TEXTURES)}"),
            (self.skin_vertices is None or 16 <= self.skin_vertices <= 2_000_000,
             f"skin vertices must be in 16..2000000, got {self.skin_vertices}"),
            (self.motion_cycles is None or 0.5 <= self.motion_cycles <= 1000,
             f"motion cycles must be in [0.5, 1000], got {self.motion_cycles}"),
            (self.skel_body is None or (self.skel_body in SKINNING_METHODS
                                        and self.scene != "eye-region"),
             f"skel body {self.skel_body!r} needs a tube scene and one of "
             f"{', '.join(SKINNING_METHODS)}"),
            (not self.eyelashes or (self.scene == "eye-region" and self.renderer == "raycast"),
             "eyelashes need scene eye-region and renderer raycast"),
            (self.plates_color_space is None or self.plate_format == "exr",
             "a plates colour space needs plate format exr"),
            (self.reference_offset is None
             or (len(self.reference_offset) == 2 and 0.0 <= self.reference_offset[0] <= 100.0
                 and 0.0 <= self.reference_offset[1] <= 180.0),
             f"reference offset must be a distance in [0, 100] mm and an angle in [0, 180] degrees, "
             f"got {self.reference_offset}"),
            (-1.0 <= self.lens_k1 <= 1.0, f"lens k1 must be in [-1, 1], got {self.lens_k1}"),
            ((self.lens_k1 == 0 and not self.lens_stmap) or self.renderer == "raycast",
             "lens distortion needs renderer raycast"),
            (not self.lens_stmap or self.lens_k1 != 0, "an STMap needs a lens k1 other than 0"),
            (self.lid_slide_mm is None or (self.scene == "eye-region" and self.lid_slide_mm > 0
                                           and self.lid_slide_mm * self.slide_scale <= 12.0),
             f"lid slide needs scene eye-region and lid slide x slide scale in (0, 12] mm, got "
             f"{self.lid_slide_mm} mm x {self.slide_scale} for scene {self.scene}"),
            (0.25 <= self.view_scale <= 4.0, f"view scale must be in [0.25, 4], got {self.view_scale}"),
            (not self.occluder or (self.renderer == "raycast" and not self.camera_motion
                                   and self.scene != "eye-region"),
             "an occluder needs a tube scene, renderer raycast and a static camera"),
        ]
        for ok, message in checks:
            if not ok:
                raise UsageError(message)
        if not self.name:
            object.__setattr__(self, "name", self.scene)
