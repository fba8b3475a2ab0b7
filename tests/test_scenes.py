"""The accuracy scenes (presets): truth consistent with the body, the camera and the plates.

Each preset is checked on a tiny version (a few frames, small plates and meshes, truth
only unless a plate is needed) and, where a property depends on size (mm per px, slide in
mm), at its full plate size with two frames. Mitsuba and scikit-image tests skip without
those optional packages.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from usdskin.errors import UsageError
from usdskin.synthetic import PRESETS, SceneParams, make_scene, make_shot, preset_params
from usdskin.synthetic.__main__ import main
from usdskin.synthetic.truth import compute_truth, skin_mm_per_px

NEW_SCENES = ("finger-flexing", "hand-grasping", "eye-region")


def tiny(name: str, **extra) -> SceneParams:
    """A preset shrunk for tests: 3 frames, coarse meshes, ray caster, procedural texture."""
    p = preset_params(name)
    p.update(width=p["width"] // 8, height=p["height"] // 8, frames=3, renderer="raycast",
             texture_source="procedural", supersample=1, body_resolution=(40, 48), skin_vertices=300)
    p.update(extra)
    return SceneParams(**p)


def truth_of(params: SceneParams):
    scene = make_scene(params)
    return scene, compute_truth(scene)


def contract_project(x, cam, w, h):
    m = np.linalg.inv(cam.camera_to_world)
    xc = x @ m[:3, :3].T + m[:3, 3]
    x_ndc = (cam.focal_length * xc[:, 0] / -xc[:, 2] - cam.horizontal_aperture_offset) / (
        cam.horizontal_aperture / 2)
    y_ndc = (cam.focal_length * xc[:, 1] / -xc[:, 2] - cam.vertical_aperture_offset) / (
        cam.vertical_aperture / 2)
    return np.stack([(x_ndc + 1) / 2 * w, (1 - y_ndc) / 2 * h], axis=1)


# ------------------------------------------------------------------ every preset, tiny
@pytest.mark.parametrize("name", list(PRESETS))
def test_preset_truth_lies_on_the_body_and_projects_to_uv(name):
    p = tiny(name)
    scene, t = truth_of(p)
    faces = scene.shape.faces()
    for k in range(p.frames):
        tri = scene.body_world(k)[faces]
        for x in (t.skin_world[k], t.body_attached_world[k]):
            _, near = cKDTree(tri.mean(axis=1)).query(x, k=12)
            closest = trimesh.triangles.closest_point(tri[near.ravel()], np.repeat(x, 12, axis=0))
            dist = np.linalg.norm(closest - np.repeat(x, 12, axis=0), axis=1).reshape(-1, 12)
            assert dist.min(axis=1).max() < 1e-6  # cm
        np.testing.assert_allclose(t.uv_px[k], contract_project(t.skin_world[k], scene.camera(k),
                                                                p.width, p.height), atol=1e-9)
    np.testing.assert_array_equal(t.skin_world[0], t.body_attached_world[0])
    # each preset frames its skin facing the camera (an occluder hides some mid-shot)
    assert (t.visibility[0] if p.occluder else t.visibility).mean() > 0.9
    vis = t.visibility
    assert np.all(t.uv_px[vis] >= 0) and np.all(t.uv_px[vis] <= [p.width, p.height])


@pytest.mark.parametrize("name", NEW_SCENES)
def test_preset_is_deterministic_from_its_seed(name):
    a, b, c = (truth_of(tiny(name, seed=s))[1] for s in (4, 4, 5))
    np.testing.assert_array_equal(a.skin_world, b.skin_world)
    np.testing.assert_array_equal(a.uv_px, b.uv_px)
    assert a.skin_world.shape != c.skin_world.shape or not np.allclose(a.skin_world, c.skin_world)


def test_preset_shapes_of_the_issue():
    """Frame counts, plate sizes, camera motion and the long sequence's length."""
    ff, hg, eye, long = (preset_params(n)
                         for n in ("finger-flexing", "hand-grasping", "eye-region", "long"))
    assert (ff["width"], ff["height"], ff["frames"]) == (1024, 1024, 25) and not ff.get("camera_motion")
    assert (hg["width"], hg["height"], hg["frames"], hg["camera_motion"]) == (1024, 1024, 40, True)
    assert eye["width"] != eye["height"] and long["frames"] >= 240
    for p in (ff, hg, eye, long):
        assert p["renderer"] == "mitsuba" and p["texture_source"] == "photo"
    with pytest.raises(UsageError, match="unknown preset"):
        preset_params("elbow")


@pytest.mark.parametrize("name, slide_mm, scale_mm", [
    ("finger-flexing", (2.0, 4.5), (0.08, 0.12)),
    ("hand-grasping", (4.0, 7.0), (0.08, 0.13)),
    ("eye-region", (1.5, 3.5), (0.04, 0.08)),
])
def test_preset_scale_and_slide_at_full_size(name, slide_mm, scale_mm):
    """Two frames at the preset's plate size: the slide at the last frame (its fullest for
    the tubes; the eye's blink is open again at the last frame, so its middle frame) and
    the mm per px on the skin."""
    p = preset_params(name)
    frames = 3 if name == "eye-region" else 2
    params = SceneParams(**dict(p, frames=frames, renderer="raycast", texture_source="procedural"))
    scene, t = truth_of(params)
    k = 1 if name == "eye-region" else frames - 1
    slide = np.linalg.norm(t.skin_world[k] - t.body_attached_world[k], axis=1).max() * 10
    assert slide_mm[0] < slide < slide_mm[1]
    assert scale_mm[0] < np.nanmedian(skin_mm_per_px(scene, t)) < scale_mm[1]


def test_eye_region_body_is_fixed_and_lids_slide_vertically():
    p = tiny("eye-region", frames=5)
    scene, t = truth_of(p)
    np.testing.assert_array_equal(scene.body_local(0), scene.body_local(4))
    move = t.skin_chart[2] - t.skin_chart[0]  # mid-blink against open
    assert np.abs(move[:, 1]).max() > 5 * np.abs(move[:, 0]).max()
    upper = scene.skin_material[:, 1] > 0.2
    assert np.median(move[upper, 1]) < 0 and np.median(move[scene.skin_material[:, 1] < -1.0, 1]) > 0
    np.testing.assert_allclose(t.skin_chart[-1], t.skin_chart[0], atol=1e-12)  # open again
    # the globe stands out of its socket
    assert scene.height(np.array(0.0), np.array(0.0)) > scene.height(np.array(1.3), np.array(0.0))


def test_long_sequence_is_flexed_at_frame_25_and_at_the_end():
    scene = make_scene(SceneParams(**dict(preset_params("long"), renderer="raycast")))
    assert scene.motion(24) > 0.95 and scene.motion(scene.params.frames - 1) > 0.95
    assert min(scene.motion(k) for k in range(30, 80)) < 0.05  # and back in between


def test_skin_density_gives_a_fifty_thousand_vertex_mesh():
    scene = make_scene(SceneParams(scene="finger-flexing", width=1024, height=1024, skin_vertices=50_000))
    n = len(scene.skin_material)
    assert 45_000 < n < 55_000
    counts, idx = scene.skin_face_counts, scene.skin_face_indices
    assert counts.sum() == idx.size and idx.max() == n - 1 and set(np.unique(counts)) == {3, 4}


def test_shot_of_a_preset_records_its_scale_and_original_shots_do_not(tmp_path):
    files = make_shot(tmp_path / "eye", preset="eye-region", width=96, height=58, frames=2,
                      renderer="raycast", texture_source="procedural", supersample=1,
                      body_resolution=(32, 24), skin_vertices=200, texture_width=256)
    with open(os.path.join(files.truth, "frames.json")) as fh:
        meta = json.load(fh)
    assert meta["image_size"] == [96, 58] and meta["skin_prim"] == "/World/Face/Skin"
    assert meta["mm_per_px"] == pytest.approx(files.mm_per_px) and 0.3 < meta["mm_per_px"] < 0.9
    assert meta["generator"]["params"]["scene"] == "eye-region"
    assert "renderer" not in meta["generator"]["params"]  # at its default
    again = SceneParams(**{k: tuple(v) if isinstance(v, list) else v
                           for k, v in meta["generator"]["params"].items()})
    np.testing.assert_array_equal(compute_truth(make_scene(again)).uv_px,
                                  np.load(os.path.join(files.truth, "uv_px.npy")))
    old = make_shot(tmp_path / "old", width=32, height=32, frames=2, supersample=1, body_resolution=(16, 16))
    with open(os.path.join(old.truth, "frames.json")) as fh:
        meta = json.load(fh)
    assert "mm_per_px" not in meta and "skin_vertices" not in meta["generator"]["params"]


def test_command_line_preset_with_overrides(tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["--preset", "hand-grasping", "--out", str(out), "--width", "48", "--height", "48",
                 "--frames", "2", "--renderer", "raycast", "--texture", "procedural", "--fast",
                 "--body-resolution", "24", "24", "--skin-vertices", "100", "--no-camera-motion",
                 "--texture-width", "128"]) == 0
    assert "mm per px" in capsys.readouterr().out
    with open(out / "truth" / "frames.json") as fh:
        meta = json.load(fh)
    g = meta["generator"]["params"]
    assert (g["scene"], g["frames"], g["supersample"], g["camera_motion"]) == ("hand-grasping", 2, 1, False)
    assert main(["--preset", "eye-region", "--out", str(out), "--frames", "1"]) == UsageError.exit_code


# ------------------------------------------------------------------ the photo texture
def test_photo_texture_wraps_around_the_tube():
    pytest.importorskip("skimage")
    from usdskin.synthetic.photo_texture import make_photo_skin_texture, photo_detail
    from usdskin.synthetic.skin_texture import make_skin_texture

    detail = photo_detail(200, 120, 40.0, 0)
    assert detail.shape == (120, 200) and abs(detail.mean()) < 0.01 and 0.05 < detail.std() < 0.2
    seam = np.abs(detail[:, 0] - detail[:, -1]).mean()
    inside = np.abs(np.diff(detail, axis=1)).mean()
    assert seam < 2.0 * inside  # no step where the atlas wraps
    img = make_photo_skin_texture(200, 120, 40.0, 0)
    assert img.dtype == np.uint8 and img.shape == (120, 200, 3)
    assert np.abs(img.astype(int) - make_skin_texture(200, 120, 40.0, 0).astype(int)).mean() > 1.0
    np.testing.assert_array_equal(img, make_photo_skin_texture(200, 120, 40.0, 0))


# ------------------------------------------------------------------ the Mitsuba renderer
def _st_at_uv_errors(scene, truth, k: int, spp: int) -> np.ndarray:
    """Render an st ramp atlas unshaded; around each visible vertex's uv_px, find the
    sub-pixel position whose rendered st is the vertex's own (a local affine fit of st over
    3 x 3 pixel centres, where that fit is exact to 1e-4); return those minus uv_px."""
    from usdskin.synthetic.mitsuba_render import MitsubaRenderer

    tw, th = scene.texture_width, scene.texture_height
    ramp = np.zeros((th, tw, 3), np.float32)
    ramp[..., 0] = ((np.arange(tw) + 0.5) / tw)[None, :]
    ramp[..., 1] = (1.0 - (np.arange(th) + 0.5) / th)[:, None]
    img = MitsubaRenderer(scene, ramp, spp=spp, integrator="albedo").radiance(k)
    h, w = img.shape[:2]
    out = []
    for i in np.flatnonzero(truth.visibility[k]):
        u, v = truth.uv_px[k, i]
        c, r = int(np.floor(u)), int(np.floor(v))
        if not (1 <= c < w - 1 and 1 <= r < h - 1):
            continue
        rr, cc = np.mgrid[r - 1:r + 2, c - 1:c + 2]
        x = np.c_[cc.ravel() + 0.5, rr.ravel() + 0.5, np.ones(9)]
        coef, res, *_ = np.linalg.lstsq(x, img[rr, cc][..., :2].reshape(-1, 2), rcond=None)
        if img[rr, cc].sum(axis=2).min() <= 0 or res.size < 2 or np.sqrt(res.sum() / 9) > 1e-4:
            continue  # off the surface, or st bends within the 3 x 3 (silhouettes)
        out.append(np.linalg.solve(coef[:2].T, scene.skin_st[i] - coef[2]) - [u, v])
    return np.array(out)


@pytest.mark.parametrize("name, extra", [
    ("finger-flexing", dict(width=160, height=128)),
    ("hand-grasping", dict(width=200, height=150, aperture_offset=(2.0, -1.5))),
    ("eye-region", dict(width=200, height=120, body_resolution=(60, 40))),
])
def test_mitsuba_draws_each_vertex_at_its_uv_px(name, extra):
    pytest.importorskip("mitsuba")
    p = tiny(name, **dict(dict(texture_width=256, body_resolution=(48, 72), noise=0.0), **extra))
    scene, t = truth_of(p)
    err = _st_at_uv_errors(scene, t, p.frames - 1, spp=16)
    assert len(err) > 30
    assert np.abs(err.mean(axis=0)).max() < 0.01  # no offset of the whole picture
    assert np.linalg.norm(err, axis=1).max() < 0.05  # px; measured max 0.02-0.04 at 16 spp


def test_mitsuba_plates_are_deterministic_shaded_skin():
    pytest.importorskip("mitsuba")
    from usdskin.synthetic.mitsuba_render import MitsubaRenderer
    from usdskin.synthetic.skin_texture import make_skin_texture

    p = tiny("finger-flexing", width=96, height=96, spp=4)
    scene, t = truth_of(p)
    tex = make_skin_texture(scene.texture_width, scene.texture_height, scene.texels_per_cm, 0,
                            scene.patch_rows, scene.patch_columns)
    a, b = (MitsubaRenderer(scene, tex, spp=4).render(2) for _ in range(2))
    np.testing.assert_array_equal(a, b)
    assert a.dtype == np.float32 and a.shape == (96, 96, 3)
    uv = t.uv_px[2][t.visibility[2]]
    on = a[np.floor(uv[:, 1]).astype(int), np.floor(uv[:, 0]).astype(int)].mean(axis=1)
    assert np.median(on) > 0.08 and a[:4, :4].max() < 0.01  # lit skin, black background
    assert not np.array_equal(a, MitsubaRenderer(scene, tex, spp=4).render(1))


def test_mitsuba_missing_or_present_is_a_clean_usage_error(tmp_path):
    params = dict(preset="finger-flexing", width=32, height=32, frames=2, supersample=1,
                  body_resolution=(16, 16), skin_vertices=50, texture_source="procedural")
    try:
        import mitsuba  # noqa: F401
    except ImportError:
        with pytest.raises(UsageError, match="pip install"):
            make_shot(tmp_path / "m", **params)
        assert not (tmp_path / "m").exists()
    else:
        with pytest.raises(UsageError, match="variant"):
            make_shot(tmp_path / "m", **dict(params, mitsuba_variant="cuda_ad_rgb"))


def test_tracking_never_imports_the_optional_packages():
    """scikit-image, Mitsuba and matplotlib are extras: ``usdskin track`` and ``eval``
    without ``--plots`` work without them."""
    code = ("import sys\nimport usdskin.cli, usdskin.pipeline, usdskin.evaluation.scoring\n"
            "import usdskin.evaluation.report, usdskin.synthetic\n"
            "bad = sorted(m for m in ('skimage', 'mitsuba', 'matplotlib', 'drjit') if m in sys.modules)\n"
            "assert not bad, bad\n")
    subprocess.run([sys.executable, "-c", code], check=True)
