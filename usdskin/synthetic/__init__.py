"""Synthetic ground-truth shots: skin sliding over a finger, forearm, hand or eye region.

:func:`make_shot` writes, under ``out_dir``::

    shot/shot.usda                 the shot layer (SHOT_FORMAT.md)
    shot/plates/<name>.####.exr    plates (or .png), frame number = time code
    shot/textures/<name>_albedo.png the reference texture atlas (sRGB)
    truth/                         ground truth in the benchmark's format

Everything is deterministic from the parameters (the seed included): the same call
writes byte-identical files. The plates are ray cast (:mod:`.render`) or path traced by
Mitsuba 3 (:mod:`.mitsuba_render`), never made by the tracker's own rasterise-and-warp,
so they test it from outside. Named presets (:mod:`.presets`) are the accuracy scenes.
"""

from __future__ import annotations

import dataclasses
import glob
import os
import time
from dataclasses import dataclass

from usdskin.errors import OutputError, UsageError
from usdskin.synthetic.presets import PRESETS, preset_params
from usdskin.synthetic.render import PlateRenderer, write_plate, write_stmap
from usdskin.synthetic.scene import SCENES, Scene, SceneParams, make_scene
from usdskin.synthetic.skin_texture import make_skin_texture, write_texture
from usdskin.synthetic.truth import Truth, compute_truth, frames_record, write_truth

__all__ = ["PRESETS", "SCENES", "Scene", "SceneParams", "ShotFiles", "Truth", "make_scene",
           "make_shot", "preset_params"]

_DESCRIPTIONS = {
    "finger": "A finger-like tapered, slightly flat tube with rounded ends that flexes at a "
              "joint, twists a little and moves, while its skin slides towards the tip over "
              "the joint and lags the twist (a few mm). Body and skin share a transformed "
              "parent prim.",
    "forearm": "A forearm-like tapered tube that pronates (twists towards the wrist) and bends "
               "gently at the elbow, while its skin lags the twist and slides along it "
               "(a few mm). Body and skin share a transformed parent prim.",
    "finger-flexing": "A finger-like tapered, flattened tube with rounded ends that flexes at "
                      "three joints (knuckle, middle and end joint), seen from the back of the "
                      "hand; its dorsal skin slides towards the knuckles (a few mm), lags a small "
                      "twist and drifts around the tube. Body and skin share a transformed parent "
                      "prim.",
    "hand-grasping": "A flatter, longer hand-and-finger tube that curls strongly at three joints "
                     "as in a grasp, twists and moves, seen by an orbiting, dollying camera; "
                     "its dorsal skin slides towards the knuckles (about 5 mm). Body and skin "
                     "share a transformed parent prim.",
    "eye-region": "A fixed height-field body: a skull-like surround (brow ridge, cheek, nose "
                  "side, orbit socket) with a spherical globe in the socket. The eyelid skin "
                  "slides over the globe in a blink: the upper lid down by about 2 mm, the "
                  "lower lid up by under 1 mm. Body and skin share a transformed parent prim.",
}

_RAYCAST_RECORD = dict(
    renderer="usdskin.synthetic ray caster (trimesh + embree, hits re-solved in float64)",
    sampling="jittered stratified, K x K per pixel, box filter",
    shading="Lambert, one directional light fixed in world + ambient; albedo from the "
            "sRGB atlas converted to linear, bilinear at the slid material coordinates",
)


@dataclass(frozen=True)
class ShotFiles:
    """What :func:`make_shot` wrote (absolute paths) and how long rendering took."""

    root: str
    shot: str
    truth: str
    plates: tuple[str, ...]
    texture: str
    seconds_per_frame: float
    mm_per_px: float | None = None


def _params(params: dict) -> SceneParams:
    known = {f.name for f in dataclasses.fields(SceneParams)}
    unknown = sorted(set(params) - known)
    if unknown:
        raise UsageError(f"unknown shot parameter(s): {', '.join(unknown)}")
    for key, cast in (("aperture_offset", float), ("body_resolution", int), ("reference_offset", float)):
        if params.get(key) is not None:
            params = dict(params, **{key: tuple(cast(v) for v in params[key])})
    return SceneParams(**params)


def _check_color_space(name: str) -> None:
    from usdskin.errors import ShotError
    from usdskin.media.colour import resolve

    try:
        resolve(name, "plates colour space", "usdskin.synthetic")
    except ShotError as exc:
        raise UsageError(str(exc)) from None


def make_shot(out_dir: str | os.PathLike, **params: object) -> ShotFiles:
    """Generate a synthetic shot with its truth under ``out_dir``; see :class:`SceneParams`.

    ``preset=NAME`` starts from a named preset (:data:`PRESETS`); the other parameters
    override its values. Raises :class:`~usdskin.errors.UsageError` for a bad parameter
    or a missing optional package (Mitsuba, scikit-image) and
    :class:`~usdskin.errors.OutputError` when ``out_dir`` cannot be written.
    """
    preset = params.pop("preset", None)
    if preset is not None:
        params = preset_params(str(preset), **params)
    p = _params(params)
    scene = make_scene(p)
    if p.renderer == "mitsuba":
        from usdskin.synthetic.mitsuba_render import import_mitsuba

        import_mitsuba(p.mitsuba_variant)  # fail before writing anything
    if p.plates_color_space is not None:
        _check_color_space(p.plates_color_space)  # fail before writing anything
    root = os.path.abspath(os.fspath(out_dir))
    shot_dir, truth_dir = os.path.join(root, "shot"), os.path.join(root, "truth")
    plate_dir, tex_dir = os.path.join(shot_dir, "plates"), os.path.join(shot_dir, "textures")
    try:
        for d in (plate_dir, tex_dir, truth_dir):
            os.makedirs(d, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create {root}: {exc.strerror}") from exc
    ext = p.plate_format
    for stale in glob.glob(os.path.join(plate_dir, f"{glob.escape(p.name)}.*.{ext}")):
        os.remove(stale)
    make = make_skin_texture
    if p.texture_source == "photo":
        from usdskin.synthetic.photo_texture import make_photo_skin_texture as make
    texture = make(scene.texture_width, scene.texture_height, scene.texels_per_cm, p.seed,
                   scene.patch_rows, scene.patch_columns)
    tex_name = f"{p.name}_albedo.png"
    write_texture(os.path.join(tex_dir, tex_name), texture)

    if p.renderer == "mitsuba":
        from usdskin.synthetic.mitsuba_render import MitsubaRenderer, describe

        renderer = MitsubaRenderer(scene, texture, p.mitsuba_variant, p.spp)
        render = describe(p.spp, p.mitsuba_variant)
    else:
        renderer = PlateRenderer(scene, texture)
        render = dict(
            renderer=_RAYCAST_RECORD["renderer"], supersample=p.supersample,
            sampling=_RAYCAST_RECORD["sampling"], shading=_RAYCAST_RECORD["shading"],
            noise="per channel N(0, s^2), s^2 = (0.004 I)^2 + 1.2e-5 I + 0.0006^2, times "
                  f"{p.noise}; then 12-bit quantisation of scene-linear values",
            adc_bits=12, background="dark smooth gradient",
        )
    if p.texture_source == "photo":
        render["texture"] = ("skin tone, pores, freckles and ink lines procedural; detail from "
                             "scikit-image's gravel and grass photographs (CC0)")
    plates = []
    start = time.perf_counter()
    for k, tc in enumerate(scene.time_codes):
        path = os.path.join(plate_dir, f"{p.name}.{tc:04d}.{ext}")
        write_plate(path, renderer.render(k), ext, p.exr_compression, p.plates_color_space)
        plates.append(path)
    seconds = (time.perf_counter() - start) / p.frames

    from usdskin.synthetic.shot_writer import prim_paths, write_shot  # the only pxr user

    shot_path = os.path.join(shot_dir, "shot.usda")
    plates_rel = f"./plates/{p.name}.####.{ext}"
    stmap_rel = None
    if p.lens_stmap:
        from usdskin.synthetic.render import stmap

        stmap_rel = f"./lens/{p.name}_stmap.exr"
        write_stmap(os.path.join(shot_dir, stmap_rel), stmap(scene))
    write_shot(shot_path, scene, plates_rel, f"./textures/{tex_name}", stmap_rel)
    truth = compute_truth(scene)
    rel = dict(shot_layer="../shot/shot.usda", plates=f"../shot/plates/{p.name}.####.{ext}",
               texture=f"../shot/textures/{tex_name}")
    description = _DESCRIPTIONS[p.scene]
    if p.lid_slide_mm is not None:
        description += (f" This blink is fast: the upper lid's slide window spans the globe from "
                        f"cheek to brow and carries the skin down by up to {p.lid_slide_mm:g} mm.")
    record = frames_record(scene, truth, rel, description, render, prim_paths(scene))
    write_truth(truth_dir, truth, record)
    if p.scene == "eye-region":
        from usdskin.synthetic.eyelid_margins import write_margin_truth

        write_margin_truth(truth_dir, scene.margin_vertices, truth.uv_px, truth.skin_world,
                           truth.visibility, scene.time_codes, scene.skin_material)
    return ShotFiles(root=root, shot=shot_path, truth=truth_dir, plates=tuple(plates),
                     texture=os.path.join(tex_dir, tex_name), seconds_per_frame=seconds,
                     mm_per_px=record.get("mm_per_px"))
