"""Named ground-truth shots: the accuracy issue's scenes, each a set of :class:`SceneParams`.

``python -m usdskin.synthetic --preset NAME --out DIR`` writes one; any other option on
the command line overrides the preset's value (``--width 128 --frames 5`` for a quick
look). Every preset is deterministic from ``--seed``. docs/scenes.md describes each.
"""

from __future__ import annotations

from usdskin.errors import UsageError

_OUTSIDE = dict(renderer="mitsuba", texture_source="photo", spp=16)

#: name -> (SceneParams values, one-line description)
PRESETS: dict[str, tuple[dict, str]] = {
    "finger-flexing": (
        dict(scene="finger-flexing", width=1024, height=1024, frames=25, **_OUTSIDE),
        "an 8 cm finger flexing at three joints, seen from the back of the hand by a static "
        "camera; the dorsal skin slides ~3 mm towards the knuckles (~0.1 mm per px)",
    ),
    "hand-grasping": (
        dict(scene="hand-grasping", width=1024, height=1024, frames=40, camera_motion=True,
             **_OUTSIDE),
        "a flatter 12 cm hand-and-finger tube curling into a grasp (123 degrees in all) while "
        "the camera orbits 36 degrees and dollies in; the dorsal skin slides ~5 mm",
    ),
    "eye-region": (
        dict(scene="eye-region", width=1024, height=640, frames=40, **_OUTSIDE),
        "a fixed skull-like surround with the globe in its socket; the eyelid skin slides "
        "over the globe in one blink (upper lid ~2 mm down, lower lid up); 1024 x 640 plates",
    ),
    "eye-long": (
        dict(scene="eye-region", width=512, height=320, frames=500, motion_cycles=8,
             renderer="raycast", supersample=2, texture_source="photo", skin_vertices=4000,
             eyelashes=True, name="eye-long"),
        "the eye region over 500 frames and 8 blinks at 512 x 320, ray cast (2 x 2 rays), "
        "a 4000-vertex skin, with a margin line and eyelashes re-drawn every frame over the "
        "eyelid margins (the landmarks issue's scene)",
    ),
    "long": (
        dict(scene="finger-flexing", width=1024, height=1024, frames=240, motion_cycles=4.5,
             name="long", **_OUTSIDE),
        "the finger-flexing scene over 240 frames: four and a half flex-and-return cycles, "
        "to measure drift (frame 25 and the last frame are both near full flexion)",
    ),
    "eye-blink-fast": (
        dict(scene="eye-region", width=1024, height=768, frames=24, lid_slide_mm=9.6,
             view_scale=1.33, name="eye-blink-fast", **_OUTSIDE),
        "the eye region with a fast blink: the upper-lid skin slides 9.6 mm down over the fixed "
        "globe and back within about 18 frames, up to ~18 px a frame at ~0.1 mm per px; 1024 x 768",
    ),
    "finger-far": (
        dict(scene="finger-flexing", width=1024, height=1024, frames=25, slide_scale=2.0,
             name="finger-far", **_OUTSIDE),
        "the finger-flexing scene with twice its slide (~6 mm): the accumulated slide passes "
        "30 px (RMS) by the last frame",
    ),
    "finger-occluded": (
        dict(scene="finger-flexing", width=1024, height=1024, frames=25, occluder=True,
             renderer="raycast", supersample=2, texture_source="photo", name="finger-occluded"),
        "the finger-flexing scene with a skin-coloured sphere (a thumb tip) crossing in front "
        "of the skin mid-shot, hiding up to about a third of it for about 8 frames; ray cast",
    ),
    "oscillation": (
        dict(scene="finger-flexing", width=512, height=512, frames=240, motion_cycles=10,
             body_motion_scale=0.0, slide_scale=1.2, name="oscillation", **_OUTSIDE),
        "the finger-flexing skin sliding ~3 mm back and forth ten times over the still, "
        "straight finger, 240 frames at 512 x 512 (frame 25 and the last are both at rest)",
    ),
}


def preset_params(preset: str, /, **overrides: object) -> dict:
    """The :class:`SceneParams` values of ``preset`` with ``overrides`` applied (``name``
    among them: the file-name stem)."""
    if preset not in PRESETS:
        raise UsageError(f"unknown preset {preset!r}; presets: {', '.join(PRESETS)}")
    values = dict(PRESETS[preset][0])
    values.update({k: v for k, v in overrides.items() if v is not None})
    return values
