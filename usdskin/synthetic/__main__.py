"""``python -m usdskin.synthetic``: write a synthetic ground-truth shot.

Example::

    python -m usdskin.synthetic --scene finger --out studio_examples/finger \\
        --width 256 --height 256 --frames 16 --seed 0
"""

from __future__ import annotations

import argparse
import sys

from ..errors import UsdSkinError
from . import make_shot
from .scene import PLATE_FORMATS, SCENES, ST_INTERPOLATIONS, SceneParams

_DEFAULTS = SceneParams()


def build_parser() -> argparse.ArgumentParser:
    """The command's argument parser."""
    ap = argparse.ArgumentParser(
        prog="python -m usdskin.synthetic",
        description="Write a synthetic skin-tracking shot (shot.usda, plates, texture) and "
                    "its ground truth (truth/) under --out.",
    )
    ap.add_argument("--scene", choices=SCENES, default=_DEFAULTS.scene)
    ap.add_argument("--out", required=True, help="output folder (shot/ and truth/ go in it)")
    ap.add_argument("--width", type=int, default=_DEFAULTS.width, help="plate width, pixels")
    ap.add_argument("--height", type=int, default=_DEFAULTS.height, help="plate height, pixels")
    ap.add_argument("--frames", type=int, default=_DEFAULTS.frames)
    ap.add_argument("--seed", type=int, default=_DEFAULTS.seed)
    ap.add_argument("--format", choices=PLATE_FORMATS, default=_DEFAULTS.plate_format,
                    help="exr: scene-linear half float; png: 8-bit sRGB")
    ap.add_argument("--compression", default=_DEFAULTS.exr_compression,
                    help="OpenEXR compression (zip, piz, dwaa, ...)")
    ap.add_argument("--supersample", type=int, default=_DEFAULTS.supersample,
                    help="K: K x K rays per pixel")
    ap.add_argument("--camera-motion", action="store_true", help="orbit and dolly the camera")
    ap.add_argument("--slide-scale", type=float, default=_DEFAULTS.slide_scale,
                    help="factor on the skin slide (0: glued to the body)")
    ap.add_argument("--body-motion-scale", type=float, default=_DEFAULTS.body_motion_scale,
                    help="factor on the body's motion (0: a still body)")
    ap.add_argument("--noise", type=float, default=_DEFAULTS.noise,
                    help="factor on the sensor noise (0: none)")
    ap.add_argument("--aperture-offset", type=float, nargs=2, metavar=("OH", "OV"),
                    default=_DEFAULTS.aperture_offset, help="lens aperture offsets, mm")
    ap.add_argument("--st-interpolation", choices=ST_INTERPOLATIONS,
                    default=_DEFAULTS.st_interpolation)
    ap.add_argument("--texture-width", type=int, default=None, help="atlas width, texels")
    ap.add_argument("--body-resolution", type=int, nargs=2, metavar=("AROUND", "ALONG"),
                    default=None, help="body mesh grid cells")
    ap.add_argument("--patch-angle", type=float, default=None,
                    help="half-angle of the skin patch around the tube, degrees")
    return ap


def main(argv: list[str] | None = None) -> int:
    """Run the command; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        files = make_shot(
            args.out, scene=args.scene, width=args.width, height=args.height,
            frames=args.frames, seed=args.seed, plate_format=args.format,
            exr_compression=args.compression, supersample=args.supersample,
            camera_motion=args.camera_motion, slide_scale=args.slide_scale, noise=args.noise,
            body_motion_scale=args.body_motion_scale,
            aperture_offset=tuple(args.aperture_offset), st_interpolation=args.st_interpolation,
            texture_width=args.texture_width, body_resolution=args.body_resolution,
            patch_angle_deg=args.patch_angle,
        )
    except UsdSkinError as exc:
        print(f"usdskin.synthetic: error: {exc}", file=sys.stderr)
        return exc.exit_code
    print(f"shot  {files.shot}")
    print(f"truth {files.truth}")
    print(f"{len(files.plates)} plates, {files.seconds_per_frame:.2f} s per frame")
    return 0


if __name__ == "__main__":
    sys.exit(main())
