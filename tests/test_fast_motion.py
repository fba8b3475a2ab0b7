"""The fast- and far-motion scenes (issue 16's cases): a fast blink, a far slide, an oscillation.

Each preset's promise is checked from its truth, in plate pixels (:mod:`usdskin.synthetic.
slide_stats`): truth needs no rendering, so the blink and the far slide are computed at
their full plate size and frame count on coarse meshes, the oscillation on a small plate
with fewer frames per cycle. One tiny shot is written and read back through its truth folder.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from usdskin.errors import UsageError
from usdskin.synthetic import SceneParams, make_scene, preset_params
from usdskin.synthetic.__main__ import main as synthetic_main
from usdskin.synthetic.slide_stats import count_cycles, main, slide_stats, slide_stats_of_folder
from usdskin.synthetic.truth import compute_truth, skin_mm_per_px


def truth_stats(name: str, **extra):
    """Scene, truth and slide statistics of preset ``name`` (ray caster settings, no plates)."""
    p = dict(preset_params(name), renderer="raycast", texture_source="procedural")
    p.update(extra)
    scene = make_scene(SceneParams(**p))
    t = compute_truth(scene)
    uv_body = np.stack([scene.camera(k).project(t.body_attached_world[k])[0]
                        for k in range(scene.params.frames)])
    return scene, t, slide_stats(t.uv_px, uv_body, t.visibility)


def test_fast_blink_slides_15_to_20_px_a_frame_over_a_still_body():
    scene, t, s = truth_stats("eye-blink-fast", body_resolution=(100, 68), skin_vertices=300)
    p = scene.params
    assert (p.width, p.height, p.frames) == (1024, 768, 24)
    np.testing.assert_array_equal(scene.body_local(0), scene.body_local(p.frames - 1))
    assert 15.0 <= s.step_max_px.max() <= 20.0
    assert np.count_nonzero(s.step_max_px >= 15.0) >= 4  # on the way down and back up
    np.testing.assert_allclose(s.motion_max_px, s.step_max_px, atol=1e-9)  # nothing else moves
    assert s.cycles == 1 and s.slide_max_px[-1] < 1e-9  # one blink, open again
    assert s.slide_max_px.max() > 90.0
    assert 0.09 < np.nanmedian(skin_mm_per_px(scene, t)) < 0.11
    k = int(np.argmax(s.slide_rms_px))  # the closed lid: the chart slide is the one asked for
    down = t.skin_chart[k, :, 1] - t.skin_chart[0, :, 1]
    assert down.max() < 0.0 and down.min() == pytest.approx(-0.96, abs=0.03)  # cm, all down


def test_lid_slide_leaves_the_other_eye_shots_alone_and_is_checked():
    base = dict(preset_params("eye-region"), renderer="raycast", body_resolution=(40, 30),
                skin_vertices=150, frames=3)
    a, b = (make_scene(SceneParams(**dict(base, **extra))) for extra in ({}, dict(lid_slide_mm=1.5)))
    assert a.slide.upper.s_hi - a.slide.upper.s_lo < b.slide.upper.s_hi - b.slide.upper.s_lo
    np.testing.assert_array_equal(a.slide.lower.stretch, b.slide.lower.stretch)  # same draws
    assert a.slide.upper.swirl == b.slide.upper.swirl
    for bad in (dict(scene="finger-flexing", lid_slide_mm=5.0), dict(lid_slide_mm=13.0),
                dict(lid_slide_mm=7.0, slide_scale=2.0), dict(lid_slide_mm=0.0),
                dict(view_scale=0.1), dict(view_scale=5.0)):
        with pytest.raises(UsageError):
            SceneParams(**dict(base, **bad))


def test_view_scale_backs_the_camera_off():
    base = dict(preset_params("eye-region"), renderer="raycast", body_resolution=(60, 40),
                skin_vertices=200, frames=2)
    scales = []
    for v in (1.0, 1.5):
        scene = make_scene(SceneParams(**dict(base, view_scale=v)))
        scales.append(np.nanmedian(skin_mm_per_px(scene, compute_truth(scene))))
    assert scales[1] / scales[0] == pytest.approx(1.5, rel=0.08)


def test_far_finger_slide_accumulates_past_30_px():
    scene, t, s = truth_stats("finger-far", frames=5, body_resolution=(48, 72), skin_vertices=300)
    p = scene.params
    assert (p.width, p.height, p.slide_scale) == (1024, 1024, 2.0) and p.scene == "finger-flexing"
    assert s.slide_rms_px[-1] > 30.0 and s.slide_max_px[-1] > 50.0  # the last frame: fullest
    slide_mm = np.linalg.norm(t.skin_world[-1] - t.body_attached_world[-1], axis=1).max() * 10
    assert 5.0 < slide_mm < 8.0
    assert np.all(np.diff(s.slide_rms_px) >= 0)  # it only grows over the shot
    _, _, plain = truth_stats("finger-flexing", frames=5, body_resolution=(48, 72),
                              skin_vertices=300)
    assert plain.slide_rms_px[-1] < 20.0  # the plain preset stays short of it


def test_oscillation_goes_back_and_forth_ten_times_over_a_still_body():
    p = preset_params("oscillation")
    assert (p["width"], p["height"], p["frames"], p["motion_cycles"]) == (512, 512, 240, 10)
    full = make_scene(SceneParams(**dict(p, renderer="raycast")))
    weights = np.array([full.slide_weight(k) for k in range(240)])
    assert weights[24] < 0.01 and weights[-1] < 1e-12  # frame 25 and the last: at rest
    assert count_cycles(weights) == 10
    # 61 frames (six per cycle) on a 128 px plate: the same cycles, a quarter of the pixels
    scene, t, s = truth_stats("oscillation", frames=61, width=128, height=128,
                              body_resolution=(32, 48), skin_vertices=150)
    np.testing.assert_array_equal(scene.body_local(0), scene.body_local(30))
    assert s.cycles == 10
    slide_mm = np.linalg.norm(t.skin_world - t.body_attached_world, axis=2).max() * 10
    assert 2.5 < slide_mm < 3.5
    assert 2.5 < s.slide_max_px.max() < 5.0  # ~14 px on the 512 px plate
    assert s.slide_max_px[-1] < 1e-9


def test_slide_stats_of_a_written_shot_and_its_command(tmp_path, capsys):
    out = tmp_path / "blink"
    assert synthetic_main(["--preset", "eye-blink-fast", "--out", str(out), "--width", "128",
                           "--height", "96", "--frames", "6", "--renderer", "raycast", "--texture",
                           "procedural", "--fast", "--body-resolution", "40", "30",
                           "--skin-vertices", "150", "--texture-width", "256"]) == 0
    capsys.readouterr()
    with open(out / "truth" / "frames.json") as fh:
        meta = json.load(fh)
    g = meta["generator"]["params"]
    assert (g["lid_slide_mm"], g["view_scale"], g["name"]) == (9.6, 1.33, "eye-blink-fast")
    assert "fast" in meta["description"]
    s = slide_stats_of_folder(str(out / "truth"))
    assert s.step_max_px.shape == (6,) and s.step_max_px[0] == 0.0
    assert s.cycles == 1 and s.slide_max_px.max() > 5.0  # ~100 px at 1024 / 8
    assert main([str(out / "truth")]) == 0
    assert "max per-frame slide step" in capsys.readouterr().out
    assert main([str(tmp_path / "nothing")]) == UsageError.exit_code
    assert "not a truth folder" in capsys.readouterr().err


def test_slide_stats_counts_steps_and_cycles():
    t, n = 9, 2
    uv_body = np.zeros((t, n, 2))
    uv = np.zeros((t, n, 2))
    uv[:, 0, 0] = [0, 3, 6, 3, 0, 4, 8, 4, 0]  # two cycles, steps of 3 then 4 px
    uv[:, 1, 1] = 1.0  # a constant offset is slide, never a step after frame 1
    vis = np.ones((t, n), bool)
    vis[7, 0] = False  # hidden at frame 8: no step into it or out of it
    s = slide_stats(uv + 10.0, uv_body + 10.0, vis)
    np.testing.assert_allclose(s.step_max_px, [0, 3, 3, 3, 3, 4, 4, 0, 0])
    np.testing.assert_allclose(s.slide_max_px, [1, 3, 6, 3, 1, 4, 8, 1, 1])
    assert s.cycles == 2 and count_cycles(np.zeros(4)) == 0


@pytest.mark.slow
def test_a_fast_blink_is_followed_and_the_lid_opens_where_it_was(tmp_path):
    """The tracker on a small fast blink: 384 × 288, the blink in 12 frames, so the lid skin
    slides up to 13.5 px a frame over the still eye (17.6 on the full preset, 1024 px and 24
    frames). A start from the body alone loses it (measured: worst frame 21.7 px against the
    baseline's 24.2); the plate's own motion as a second start (usdskin/tracking/plate_motion.py) and a
    lift that lets the skin slide into the socket follow it down and back up (measured: worst
    frame 0.42 px, last 0.40)."""
    from usdskin.evaluation.scoring import evaluate_layer
    from usdskin.pipeline import track_shot

    out = tmp_path / "blink"
    assert synthetic_main(["--preset", "eye-blink-fast", "--out", str(out), "--width", "384",
                           "--height", "288", "--frames", "12", "--renderer", "raycast", "--texture",
                           "procedural", "--body-resolution", "60", "40", "--skin-vertices", "300",
                           "--texture-width", "512"]) == 0
    s = slide_stats_of_folder(str(out / "truth"))
    assert s.step_max_px.max() > 10.0  # beyond the registration's reach from the body
    track_shot(str(out / "shot" / "shot.usda"), str(tmp_path / "blink.usda"))
    rows = evaluate_layer(str(tmp_path / "blink.usda"), str(out / "truth"))
    px = np.array([r.px_rmse for r in rows])
    base = np.array([r.baseline_px_rmse for r in rows])
    closed = int(np.argmax(base))
    assert base[closed] > 10.0
    assert px.max() < 1.0
    assert px[-1] < 0.6  # open again, the lid skin is back where it started
