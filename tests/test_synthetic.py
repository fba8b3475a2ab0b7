"""The synthetic ground-truth generator: determinism, truth on the body, contract layer, plates.

Every shot here is tiny (at most 160 x 120 pixels, 5 frames, 2 x 2 rays per pixel) and real:
plates through OpenImageIO, the layer through USD, rays through embree.
"""

import hashlib
import json
import os

import numpy as np
import OpenImageIO as oiio
import pytest
import trimesh
from pxr import Sdf, Usd, UsdGeom, UsdShade
from scipy.spatial import cKDTree

from usdskin.errors import OutputError, UsageError
from usdskin.synthetic import Scene, SceneParams, make_shot
from usdskin.synthetic.__main__ import main
from usdskin.synthetic.render import background, camera_rays
from usdskin.synthetic.truth import compute_truth
from usdskin.synthetic.tube import surface_points

SMALL = dict(scene="finger", width=160, height=120, frames=5, seed=3, supersample=2,
             body_resolution=(40, 56))
VARIANT = dict(scene="forearm", width=64, height=48, frames=3, seed=5, supersample=1,
               body_resolution=(24, 32), plate_format="png", st_interpolation="faceVarying",
               camera_motion=True, aperture_offset=(1.5, -0.8), patch_angle_deg=120.0)
TRUTH_FILES = ("skin_world", "body_attached_world", "uv_px", "visibility", "skin_chart")


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    return make_shot(tmp_path_factory.mktemp("a"), **SMALL)


@pytest.fixture(scope="module")
def small_again(tmp_path_factory):
    return make_shot(tmp_path_factory.mktemp("b"), **SMALL)


@pytest.fixture(scope="module")
def variant(tmp_path_factory):
    return make_shot(tmp_path_factory.mktemp("v"), **VARIANT)


def load_truth(files):
    with open(os.path.join(files.truth, "frames.json")) as fh:
        meta = json.load(fh)
    arrays = {n: np.load(os.path.join(files.truth, f"{n}.npy")) for n in TRUTH_FILES}
    return meta, arrays


def read_plate(path):
    inp = oiio.ImageInput.open(path)
    assert inp is not None, oiio.geterror()
    spec = inp.spec()
    pixels = inp.read_image(0, 0, 0, spec.nchannels, oiio.FLOAT)
    fmt = str(spec.format)
    inp.close()
    return np.asarray(pixels).reshape(spec.height, spec.width, spec.nchannels), fmt


def matrix(gf):
    """Gf.Matrix4d (row vectors) as a column-vector numpy 4 x 4."""
    return np.array(gf).T


def tree_digest(root):
    out = {}
    for folder, _, names in os.walk(root):
        for name in names:
            path = os.path.join(folder, name)
            with open(path, "rb") as fh:
                out[os.path.relpath(path, root)] = hashlib.sha256(fh.read()).hexdigest()
    return out


# ------------------------------------------------------------------ determinism
def test_same_seed_writes_identical_files(small, small_again):
    a, b = tree_digest(small.root), tree_digest(small_again.root)
    assert a == b and len(a) == SMALL["frames"] + 8
    _, ta = load_truth(small)
    _, tb = load_truth(small_again)
    for name in TRUTH_FILES:
        np.testing.assert_array_equal(ta[name], tb[name])
    for pa, pb in zip(small.plates, small_again.plates, strict=True):
        np.testing.assert_array_equal(read_plate(pa)[0], read_plate(pb)[0])


def test_other_seed_changes_the_scene():
    a, b = Scene(SceneParams(seed=1)), Scene(SceneParams(seed=2))
    assert not np.allclose(a.skin_world(3)[0][:5], b.skin_world(3)[0][:5])


def test_still_scene_renders_identical_plates(tmp_path):
    """Zero motion, zero slide, zero noise: every plate is the first, every truth frame too."""
    files = make_shot(tmp_path, width=48, height=40, frames=3, supersample=1, noise=0.0,
                      slide_scale=0.0, body_motion_scale=0.0, body_resolution=(16, 24))
    first, _ = read_plate(files.plates[0])
    for path in files.plates[1:]:
        np.testing.assert_array_equal(read_plate(path)[0], first)
    _, t = load_truth(files)
    np.testing.assert_array_equal(t["skin_world"], t["body_attached_world"])
    np.testing.assert_array_equal(t["uv_px"][-1], t["uv_px"][0])


# ------------------------------------------------------------------ geometry of the truth
def test_slide_inverts_exactly_and_starts_at_zero():
    sc = Scene(SceneParams(frames=6, seed=4))
    rng = np.random.default_rng(0)
    alpha, sigma = rng.uniform(-2, 2, 500), rng.uniform(0.0, sc.shape.length, 500)
    for w in (0.0, 0.4, 1.0):
        a, s = sc.slide.forward(alpha, sigma, w)
        back = sc.slide.inverse(a, s, w)
        np.testing.assert_allclose(back[0], alpha, atol=1e-12)
        np.testing.assert_allclose(back[1], sigma, atol=1e-12)
    np.testing.assert_array_equal(sc.skin_world(0)[0], sc.body_attached_world(0)[0])
    glued = Scene(SceneParams(frames=6, seed=4, slide_scale=0.0))
    np.testing.assert_array_equal(glued.skin_world(5)[0], glued.body_attached_world(5)[0])


def test_surface_lookup_matches_the_renderers_barycentric_parameters():
    """(a, s) -> mesh point -> barycentric on that face's corner parameters -> (a, s)."""
    sc = Scene(SceneParams(body_resolution=(20, 30)))
    rng = np.random.default_rng(1)
    # away from the rounded ends, whose pole rings hold degenerate triangles
    a, s = rng.uniform(-np.pi, np.pi, 400), rng.uniform(1.0, sc.shape.length - 1.0, 400)
    verts = sc.body_local(2)
    pts, face = surface_points(sc.shape, verts, a, s)
    faces = sc.shape.faces()
    bary = trimesh.triangles.points_to_barycentric(verts[faces[face]], pts)
    back = np.einsum("nk,nkd->nd", bary, sc.shape.face_corner_params()[face])
    np.testing.assert_allclose(np.mod(back[:, 0] - a + np.pi, 2 * np.pi) - np.pi, 0, atol=1e-9)
    np.testing.assert_allclose(back[:, 1], s, atol=1e-9)


def test_render_rays_pass_through_their_pixels():
    sc = Scene(SceneParams(width=90, height=50, aperture_offset=(2.0, -1.0), camera_motion=True))
    cam = sc.camera(4)
    uv = np.random.default_rng(2).uniform([0, 0], [90, 50], (100, 2))
    o, d = camera_rays(cam, uv)
    back, depth = cam.project(o + 7.0 * d)
    assert (depth > 0).all()
    np.testing.assert_allclose(back, uv, atol=1e-9)


def test_truth_lies_on_the_body_mesh_of_the_layer(small):
    meta, t = load_truth(small)
    stage = Usd.Stage.Open(small.shot)
    body = UsdGeom.Mesh(stage.GetPrimAtPath(meta["body_prim"]))
    faces = np.array(body.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)
    for k, tc in enumerate(meta["time_codes"]):
        time = Usd.TimeCode(tc)
        m = matrix(body.ComputeLocalToWorldTransform(time))
        pts = np.array(body.GetPointsAttr().Get(time), float) @ m[:3, :3].T + m[:3, 3]
        tri = pts[faces]
        for x in (t["skin_world"][k], t["body_attached_world"][k]):
            _, near = cKDTree(tri.mean(axis=1)).query(x, k=12)
            closest = trimesh.triangles.closest_point(tri[near.ravel()], np.repeat(x, 12, axis=0))
            dist = np.linalg.norm(closest - np.repeat(x, 12, axis=0), axis=1).reshape(-1, 12)
            assert dist.min(axis=1).max() < 1e-6  # cm
    skin = UsdGeom.Mesh(stage.GetPrimAtPath(meta["skin_prim"]))
    m = matrix(skin.ComputeLocalToWorldTransform(Usd.TimeCode.Default()))
    ref = np.array(skin.GetPointsAttr().Get(), float) @ m[:3, :3].T + m[:3, 3]
    np.testing.assert_allclose(ref, t["skin_world"][0], atol=2e-6)  # float32 points
    slide_mm = np.linalg.norm(t["skin_world"][-1] - t["body_attached_world"][-1], axis=1) * 10
    assert 2.0 < slide_mm.max() < 8.0


@pytest.mark.parametrize("which", ["small", "variant"])
def test_uv_px_is_the_contract_projection_of_the_usd_camera(which, request):
    files = request.getfixturevalue(which)
    meta, t = load_truth(files)
    stage = Usd.Stage.Open(files.shot)
    cam = UsdGeom.Camera(stage.GetPrimAtPath(meta["camera_prim"]))
    w, h = meta["image_size"]
    for k, tc in enumerate(meta["time_codes"]):
        time = Usd.TimeCode(tc)
        c2w = matrix(cam.ComputeLocalToWorldTransform(time))
        np.testing.assert_array_equal(c2w, np.array(meta["cameras"][k]["cam_to_world"]))
        lens = [a.Get(time) for a in (cam.GetFocalLengthAttr(), cam.GetHorizontalApertureAttr(),
                                      cam.GetVerticalApertureAttr(),
                                      cam.GetHorizontalApertureOffsetAttr(),
                                      cam.GetVerticalApertureOffsetAttr())]
        f, ah, av, oh, ov = lens
        assert abs((w / h) / (ah / av) - 1) < 1e-3
        xc = np.linalg.inv(c2w) @ np.c_[t["skin_world"][k], np.ones(len(t["skin_world"][k]))].T
        x_ndc = (f * xc[0] / -xc[2] - oh) / (ah / 2)
        y_ndc = (f * xc[1] / -xc[2] - ov) / (av / 2)
        uv = np.stack([(x_ndc + 1) / 2 * w, (1 - y_ndc) / 2 * h], axis=1)
        np.testing.assert_allclose(t["uv_px"][k], uv, atol=1e-9)
    assert {"time_codes", "image_size", "metersPerUnit", "skin_prim", "body_prim", "camera_prim",
            "shot_layer", "cameras"} <= set(meta)
    assert os.path.samefile(os.path.join(files.truth, meta["shot_layer"]), files.shot)


def test_visibility_follows_the_surface_and_the_plate(small, variant):
    meta, t = load_truth(small)
    # the finger's default patch faces the camera; at most its silhouette edge turns away
    alpha = Scene(SceneParams(**SMALL)).skin_material[:, 0]
    assert t["visibility"].mean() > 0.95
    assert t["visibility"][:, np.abs(alpha) < np.radians(55)].all()
    plate, _ = read_plate(small.plates[-1])
    uv = t["uv_px"][-1]
    grey = plate[np.floor(uv[:, 1]).astype(int), np.floor(uv[:, 0]).astype(int)].mean(axis=1)
    # skin, brighter than the background gradient there (ink lines may be as dark)
    bg = background(uv[:, 0], uv[:, 1], *meta["image_size"]).mean(axis=1)
    assert bg.max() < 0.06 and np.mean(grey > bg + 0.02) > 0.9
    meta, t = load_truth(variant)
    sc = Scene(SceneParams(**VARIANT))
    alpha = sc.skin_material[:, 0]
    vis = t["visibility"]
    assert vis[0, np.abs(alpha) < np.radians(30)].all()  # facing the camera before the twist
    assert not vis[:, alpha < -np.radians(100)].any()  # the underside, twisting further away
    assert (vis[-1] != vis[0]).sum() > 10  # the twist turns some skin away, some into view
    assert 0.3 < vis.mean() < 0.95


# ------------------------------------------------------------------ the layer
def test_shot_layer_follows_the_contract(small):
    meta, _ = load_truth(small)
    stage = Usd.Stage.Open(small.shot)
    assert UsdGeom.GetStageMetersPerUnit(stage) == 0.01
    assert UsdGeom.GetStageUpAxis(stage) == "Y"
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (1001, 1000 + SMALL["frames"])
    assert stage.GetFramesPerSecond() == stage.GetTimeCodesPerSecond() == 24
    body, skin = stage.GetPrimAtPath(meta["body_prim"]), stage.GetPrimAtPath(meta["skin_prim"])
    assert body.IsA(UsdGeom.Mesh) and skin.IsA(UsdGeom.Mesh)
    assert stage.GetPrimAtPath(meta["camera_prim"]).IsA(UsdGeom.Camera)
    assert body.GetParent() == skin.GetParent() and body.GetParent().IsA(UsdGeom.Xform)
    assert UsdGeom.Xformable(body.GetParent()).GetOrderedXformOps()
    points = UsdGeom.Mesh(body).GetPointsAttr()
    assert points.GetTimeSamples() == meta["time_codes"]
    assert UsdGeom.Mesh(body).GetExtentAttr().GetTimeSamples() == meta["time_codes"]
    assert "SkinTrackingAPI" in skin.GetMetadata("apiSchemas").GetAddedOrExplicitItems()
    names = Sdf.ValueTypeNames
    for name, type_, value in (("plates", names.Asset, None), ("texture", names.Asset, None),
                               ("flow", names.Token, "dis"), ("lambda", names.Float, 0.1),
                               ("driftCorrection", names.Bool, True),
                               ("bodyMap", names.Token, "raycast")):
        attr = skin.GetAttribute(f"skinTracking:{name}")
        assert attr.GetTypeName() == type_, name
        if value is not None:
            assert attr.Get() == pytest.approx(value)
    assert skin.GetRelationship("skinTracking:body").GetTargets() == [body.GetPath()]
    assert skin.GetRelationship("skinTracking:camera").GetTargets() == [meta["camera_prim"]]
    counts = np.array(UsdGeom.Mesh(skin).GetFaceVertexCountsAttr().Get())
    assert set(counts) == {3, 4}
    st = UsdGeom.PrimvarsAPI(skin).GetPrimvar("st")
    n_points = len(UsdGeom.Mesh(skin).GetPointsAttr().Get())
    assert st.GetInterpolation() == "vertex" and len(st.Get()) == n_points == meta["n_vertices"]
    material, _ = UsdShade.MaterialBindingAPI(skin).ComputeBoundMaterial()
    shaders = {c.GetAttribute("info:id").Get() for c in material.GetPrim().GetChildren()}
    assert shaders == {"UsdPreviewSurface", "UsdPrimvarReader_float2", "UsdUVTexture"}
    tex = skin.GetAttribute("skinTracking:texture").Get()
    assert not os.path.isabs(tex.path) and os.path.isfile(tex.resolvedPath)
    plates = skin.GetAttribute("skinTracking:plates").Get().path
    assert plates.startswith("./plates/") and "####" in plates


@pytest.mark.parametrize("which", ["small", "variant"])
def test_every_plate_exists_and_reads_at_the_plate_size(which, request):
    files = request.getfixturevalue(which)
    meta, _ = load_truth(files)
    stage = Usd.Stage.Open(files.shot)
    skin = stage.GetPrimAtPath(meta["skin_prim"])
    pattern = skin.GetAttribute("skinTracking:plates").Get().path
    folder = os.path.dirname(files.shot)
    w, h = meta["image_size"]
    for tc in meta["time_codes"]:
        path = os.path.join(folder, pattern.replace("####", f"{tc:04d}"))
        pixels, fmt = read_plate(path)
        assert pixels.shape == (h, w, 3)
        assert fmt == ("half" if path.endswith(".exr") else "uint8")
        assert np.isfinite(pixels).all() and pixels.std() > 0.01
    st = UsdGeom.PrimvarsAPI(skin).GetPrimvar("st")
    if which == "variant":
        assert st.GetInterpolation() == "faceVarying" and st.IsIndexed()


# ------------------------------------------------------------------ the plates move with the skin
def _patch(grey, centre, radius=4):
    r = np.arange(-radius, radius + 1)
    xs = centre[0] - 0.5 + r[None, :]
    ys = centre[1] - 0.5 + r[:, None]
    x0, y0 = np.floor(xs).astype(int), np.floor(ys).astype(int)
    fx, fy = xs - x0, ys - y0
    g = grey
    return ((1 - fy) * ((1 - fx) * g[y0, x0] + fx * g[y0, x0 + 1])
            + fy * ((1 - fx) * g[y0 + 1, x0] + fx * g[y0 + 1, x0 + 1]))


def _ncc(a, b):
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def test_plate_texture_moves_with_the_skin_not_with_the_body(small):
    """A 9 x 9 patch around a vertex in the first plate is found again around its true
    position in the last plate, not around the body-attached one. Only vertices before the
    bending joint count: a window compared without warping decorrelates where the image
    turns by tens of degrees."""
    meta, t = load_truth(small)
    first, _ = read_plate(small.plates[0])
    last, _ = read_plate(small.plates[-1])
    g0, g1 = first.mean(axis=2), last.mean(axis=2)
    uv0, uv1 = t["uv_px"][0], t["uv_px"][-1]
    sc = Scene(SceneParams(**SMALL))
    uvg, _ = sc.camera(SMALL["frames"] - 1).project(t["body_attached_world"][-1])
    proximal = sc.skin_material[:, 1] < sc.joint - sc.bend_half_width
    moved = np.linalg.norm(uv1 - uvg, axis=1)
    w, h = meta["image_size"]
    inside = np.all((np.c_[uv0, uv1, uvg] > 7) & (np.c_[uv0, uv1, uvg] < [w - 7, h - 7] * 3),
                    axis=1)
    pick = np.flatnonzero(inside & proximal & t["visibility"][-1] & (moved > 2.0))
    assert len(pick) >= 20
    truth = np.array([_ncc(_patch(g0, uv0[i]), _patch(g1, uv1[i])) for i in pick])
    glued = np.array([_ncc(_patch(g0, uv0[i]), _patch(g1, uvg[i])) for i in pick])
    assert truth.mean() > 0.8  # measured 0.92
    assert truth.mean() > glued.mean() + 0.25  # measured 0.46
    assert np.mean(truth > glued) > 0.9


# ------------------------------------------------------------------ the committed example
EXAMPLE = os.path.join(os.path.dirname(__file__), os.pardir, "studio_examples", "finger")


def test_committed_example_is_what_the_generator_makes():
    """The example's truth is the generator's for the parameters its frames.json records."""
    with open(os.path.join(EXAMPLE, "truth", "frames.json")) as fh:
        meta = json.load(fh)
    params = {k: tuple(v) if isinstance(v, list) else v
              for k, v in meta["generator"]["params"].items()}
    truth = compute_truth(Scene(SceneParams(**params)))
    stale = "stale example: regenerate it with the command in studio_examples/README.md"
    for name in TRUTH_FILES:
        saved, made = np.load(os.path.join(EXAMPLE, "truth", f"{name}.npy")), getattr(truth, name)
        # to rounding: a numpy release can move the last bit of the generator's float64
        # arithmetic (numpy 2.4.6 did, at 3 of 10,560 values); a stale example differs by far more
        if np.issubdtype(saved.dtype, np.floating):
            np.testing.assert_allclose(saved, made, rtol=1e-12, atol=1e-12, err_msg=stale)
        else:
            np.testing.assert_array_equal(saved, made, err_msg=stale)
    w, h = meta["image_size"]
    for tc in meta["time_codes"]:
        inp = oiio.ImageInput.open(os.path.join(EXAMPLE, "shot", "plates", f"finger.{tc}.exr"))
        assert inp is not None and (inp.spec().width, inp.spec().height) == (w, h)
        inp.close()
    assert np.mean(meta["baseline_rmse_px"][-3:]) > 5.0 and min(meta["visible_fraction"]) == 1.0


# ------------------------------------------------------------------ the command
def test_command_line_writes_a_shot_and_rejects_bad_values(tmp_path, capsys):
    out = tmp_path / "cli"
    argv = ["--scene", "finger", "--out", str(out), "--width", "48", "--height", "32",
            "--frames", "2", "--supersample", "1", "--body-resolution", "16", "16",
            "--format", "png"]
    assert main(argv) == 0
    assert (out / "shot" / "shot.usda").is_file() and (out / "truth" / "frames.json").is_file()
    assert len(list((out / "shot" / "plates").glob("finger.*.png"))) == 2
    assert main(argv[:-2] + ["--frames", "1"]) == UsageError.exit_code
    assert "frames must be >= 2" in capsys.readouterr().err
    with pytest.raises(UsageError, match="unknown shot parameter"):
        make_shot(tmp_path / "x", colour="red")
    (tmp_path / "taken").write_text("not a folder")
    with pytest.raises(OutputError, match="taken"):
        make_shot(tmp_path / "taken", width=32, height=32, frames=2)
