"""``python -m usdskin.synthetic``: write a synthetic ground-truth shot.

Examples::

    python -m usdskin.synthetic --scene finger --out studio_examples/finger \\
        --width 256 --height 256 --frames 16 --seed 0
    python -m usdskin.synthetic --preset finger-flexing --out out/finger-flexing
    python -m usdskin.synthetic --preset eye-region --out out/eye --width 320 --height 192 \\
        --frames 6 --fast

Without ``--preset`` every option defaults to :class:`SceneParams`'s value; with one, to
the preset's, and the options given override it.
"""

from __future__ import annotations

import argparse
import sys

from usdskin.errors import UsdSkinError
from usdskin.synthetic import make_shot
from usdskin.synthetic.params import (
    MITSUBA_VARIANTS,
    PLATE_FORMATS,
    RENDERERS,
    SCENES,
    SKINNING_METHODS,
    ST_INTERPOLATIONS,
    TEXTURES,
    SceneParams,
)
from usdskin.synthetic.presets import PRESETS

_DEFAULTS = SceneParams()


def build_parser() -> argparse.ArgumentParser:
    """The command's argument parser (defaults are None: the preset's or SceneParams')."""
    d = _DEFAULTS
    ap = argparse.ArgumentParser(
        prog="python -m usdskin.synthetic",
        description="Write a synthetic skin-tracking shot (shot.usda, plates, texture) and "
                    "its ground truth (truth/) under --out.",
        epilog="presets: " + "; ".join(f"{k}: {v[1]}" for k, v in PRESETS.items()),
    )
    ap.add_argument("--preset", choices=list(PRESETS), help="a named accuracy scene (see below)")
    ap.add_argument("--scene", choices=SCENES, help=f"body and motion (default {d.scene})")
    ap.add_argument("--out", required=True, help="output folder (shot/ and truth/ go in it)")
    ap.add_argument("--width", type=int, help=f"plate width, pixels (default {d.width})")
    ap.add_argument("--height", type=int, help=f"plate height, pixels (default {d.height})")
    ap.add_argument("--frames", type=int, help=f"number of frames (default {d.frames})")
    ap.add_argument("--seed", type=int, help=f"seed of every random choice (default {d.seed})")
    ap.add_argument("--format", dest="plate_format", choices=PLATE_FORMATS,
                    help="exr: scene-linear half float (default); png: 8-bit sRGB")
    ap.add_argument("--compression", dest="exr_compression",
                    help=f"OpenEXR compression (zip, piz, dwaa, ...; default {d.exr_compression})")
    ap.add_argument("--renderer", choices=RENDERERS,
                    help="raycast: usdskin's ray caster (default); mitsuba: Mitsuba 3 path tracer")
    ap.add_argument("--supersample", type=int, help=f"ray caster: K x K rays per pixel (default "
                                                     f"{d.supersample})")
    ap.add_argument("--spp", type=int, help=f"Mitsuba: samples per pixel (default {d.spp})")
    ap.add_argument("--mitsuba-variant", choices=MITSUBA_VARIANTS,
                    help="scalar_rgb (default, any CPU) or llvm_ad_rgb (needs libLLVM >= 16)")
    ap.add_argument("--fast", action="store_true",
                    help="quick look: 1 ray per pixel (ray caster), 4 samples per pixel (Mitsuba)")
    ap.add_argument("--texture", dest="texture_source", choices=TEXTURES,
                    help="procedural (default) or photo (scikit-image photographs + pores)")
    ap.add_argument("--camera-motion", action=argparse.BooleanOptionalAction, default=None,
                    help="orbit and dolly the camera")
    ap.add_argument("--slide-scale", type=float, help="factor on the skin slide (0: glued to the body)")
    ap.add_argument("--body-motion-scale", type=float, help="factor on the body's motion (0: still)")
    ap.add_argument("--motion-cycles", type=float, help="flex-and-return cycles instead of one ramp")
    ap.add_argument("--noise", type=float, help="factor on the sensor noise (0: none)")
    ap.add_argument("--aperture-offset", type=float, nargs=2, metavar=("OH", "OV"),
                    help="lens aperture offsets, mm")
    ap.add_argument("--st-interpolation", choices=ST_INTERPOLATIONS)
    ap.add_argument("--texture-width", type=int, help="atlas width, texels")
    ap.add_argument("--body-resolution", type=int, nargs=2, metavar=("AROUND", "ALONG"),
                    help="body mesh grid cells (x and y cells for eye-region)")
    ap.add_argument("--patch-angle", dest="patch_angle_deg", type=float,
                    help="half-angle of the skin patch around the tube, degrees")
    ap.add_argument("--skin-vertices", type=int,
                    help="about this many reference skin vertices (e.g. 50000 for the speed benchmark)")
    ap.add_argument("--eyelashes", action=argparse.BooleanOptionalAction, default=None,
                    help="eye-region, ray caster: eyelashes over the eyelid margins, re-drawn every frame")
    ap.add_argument("--lens-k1", type=float,
                    help="plates through a lens with this OpenCV radial k1 (negative: barrel), "
                         "the calibration on the camera")
    ap.add_argument("--lens-stmap", action=argparse.BooleanOptionalAction, default=None,
                    help="also write the lens as an STMap, the request's skinTracking:undistortMap")
    ap.add_argument("--skel-body", choices=SKINNING_METHODS,
                    help="write the body as a UsdSkel rig skinned this way instead of a point cache "
                         "(tube scenes)")
    ap.add_argument("--plates-color-space", metavar="NAME",
                    help="exr: plates in this OpenColorIO space ('ARRI LogC3 (EI800)', ACEScct, ...)")
    ap.add_argument("--reference-offset", type=float, nargs=2, metavar=("MM", "DEG"),
                    help="write the reference skin off the body by a rigid motion of MM mm and DEG degrees "
                         "(a scan registered by hand); plates and truth stay those of the skin on the body")
    ap.add_argument("--lid-slide-mm", type=float,
                    help="eye-region: the upper lid's largest slide, mm (a fast blink)")
    ap.add_argument("--view-scale", type=float,
                    help="factor on the camera's distance (1: the scene's framing)")
    ap.add_argument("--occluder", action=argparse.BooleanOptionalAction, default=None,
                    help="a skin-coloured sphere passes in front of the skin mid-shot (tube scenes, "
                         "ray caster), named in the request's skinTracking:occluders")
    ap.add_argument("--name", help="file-name stem of plates and texture (default the scene's)")
    return ap


_KEYS = ("scene", "width", "height", "frames", "seed", "plate_format", "exr_compression", "renderer",
         "supersample", "spp", "mitsuba_variant", "texture_source", "camera_motion", "slide_scale",
         "body_motion_scale", "motion_cycles", "noise", "aperture_offset", "st_interpolation",
         "texture_width", "body_resolution", "patch_angle_deg", "skin_vertices", "eyelashes", "skel_body",
         "name", "plates_color_space", "reference_offset", "lens_k1", "lens_stmap", "lid_slide_mm",
         "view_scale", "occluder")


def main(argv: list[str] | None = None) -> int:
    """Run the command; returns the exit status."""
    args = build_parser().parse_args(argv)
    params = {k: getattr(args, k) for k in _KEYS if getattr(args, k) is not None}
    if args.fast:
        params.setdefault("supersample", 1)
        params.setdefault("spp", 4)
    try:
        files = make_shot(args.out, preset=args.preset, **params)
    except UsdSkinError as exc:
        print(f"usdskin.synthetic: error: {exc}", file=sys.stderr)
        return exc.exit_code
    print(f"shot  {files.shot}")
    print(f"truth {files.truth}")
    scale = f", {files.mm_per_px:.3f} mm per px on the skin" if files.mm_per_px else ""
    print(f"{len(files.plates)} plates, {files.seconds_per_frame:.2f} s per frame{scale}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
