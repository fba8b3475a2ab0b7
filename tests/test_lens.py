"""Plates shot through a distorting lens (usdskin.geometry.lens, the shot reader's lens, the generator's
distorted plates).

Part one checks the lens maps against OpenCV itself: a point projected by the shot
camera and mapped to the plate lands where ``cv2.projectPoints`` puts it (so the pixel
conventions, y down against y up and the half-pixel between OpenCV's pixel centres and
usdskin's corner origin, are right), the inverse map inverts it, an STMap of the lens
gives the same map, and flow mapped to plate pixels and back is unchanged.

Part two tracks a small generated shot (finger-flexing, 128 x 128, 5 frames, barrel
``k1 = -0.6``: up to about 2.4 px at the skin) three ways, through its STMap, through
the calibration on its camera, and with the lens removed from the shot, and compares
each with the same shot rendered through a pinhole. Part three is the bad input: one
line, the exit code, nothing written.
"""

from __future__ import annotations

import os
import shutil

import cv2
import numpy as np
import OpenImageIO as oiio
import pytest
from conftest import Cli
from pxr import Gf, Sdf, Usd
from test_cli import ShotCopy, assert_one_line_error

from usdskin.errors import EXIT_MEDIA, EXIT_SHOT, ShotError
from usdskin.evaluation.scoring import evaluate
from usdskin.flow.cache import CachedFlow, vectors_path
from usdskin.geometry.camera import PinholeCamera
from usdskin.geometry.lens import COEFFICIENTS, FISHEYE, PINHOLE, Calibration, LensMap, pinhole_matrix
from usdskin.media.image_io import read_channels, read_grey
from usdskin.pipeline import shot_vectors, track_shot
from usdskin.runs.run_record import flow_backend
from usdskin.synthetic import make_shot
from usdskin.usd.shot_reader import ResultReader

PARAMS = dict(scene="finger-flexing", width=128, height=128, frames=5, seed=1, supersample=1)
K1 = -0.6
SKIN = "/World/Finger/Skin"
CAMERA = "/World/Camera"
NS = "omni:lensdistortion:opencvPinhole"
#: The tolerance of "the same as the plain shot": mean 2D RMSE over the frames, pixels.
#: The two shots are two renders (the distorted one resampled on read), not one image.
SAME_PX = 0.15


def _camera(width: int = 320, height: int = 240) -> PinholeCamera:
    return PinholeCamera(np.eye(4), 35.0, 36.0, 27.0, 1.2, -0.8, width, height)


def _calibration(cam: PinholeCamera, model: str = PINHOLE, **coeffs: float) -> Calibration:
    k = pinhole_matrix(cam)
    values = tuple((n, float(coeffs.get(n, 0.0))) for n in COEFFICIENTS[model])
    return Calibration(model, k[0, 0], k[1, 1], k[0, 2], k[1, 2], values, (cam.width, cam.height))


def _points(cam: PinholeCamera, n: int = 400) -> np.ndarray:
    """World points whose pinhole projections cover the inner 80 % of the image."""
    rng = np.random.default_rng(3)
    uv = rng.uniform([0.1 * cam.width, 0.1 * cam.height], [0.9 * cam.width, 0.9 * cam.height], (n, 2))
    o, d = cam.rays(uv)
    return o + d * rng.uniform(5, 50, (n, 1))


# ------------------------------------------------------------------ part one: the maps
@pytest.mark.parametrize("model,coeffs", [
    (PINHOLE, dict(k1=-0.25, k2=0.05, p1=0.002, p2=-0.001, k3=0.01, k4=0.02, s1=0.001, s3=-0.002)),
    (FISHEYE, dict(k1=0.05, k2=-0.01, k3=0.002, k4=-0.001)),
])
def test_points_land_where_opencv_projects_them(model: str, coeffs: dict) -> None:
    cam = _camera()
    cal = _calibration(cam, model, **coeffs)
    lens = LensMap.from_calibration(cal, cam)
    pts = _points(cam)
    uv, _ = cam.project(pts)
    x_cv = pts * np.array([1.0, -1.0, -1.0])  # OpenCV's camera: y down, looking down +z
    if model == FISHEYE:
        want, _ = cv2.fisheye.projectPoints(x_cv.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cal.matrix(),
                                            cal.distortion())
    else:
        want, _ = cv2.projectPoints(x_cv, np.zeros(3), np.zeros(3), cal.matrix(), cal.distortion())
    want = want.reshape(-1, 2) + 0.5  # OpenCV's pixel centres at integers; usdskin's at i + 0.5
    got = lens.to_plate(uv)
    assert np.abs(got - want).max() < 0.01
    assert np.abs(uv - want).max() > 1.0  # the lens does move them
    back = lens.from_plate(got)
    assert np.abs(back - uv).max() < 0.01


def test_an_stmap_of_the_lens_is_the_same_map() -> None:
    cam = _camera(160, 120)
    cal = _calibration(cam, k1=-0.3)
    lens = LensMap.from_calibration(cal, cam)
    st = np.stack([(lens.map_x + 0.5) / 160, 1.0 - (lens.map_y + 0.5) / 120], axis=-1)
    from_st = LensMap.from_stmap(st, (160, 120), {})
    assert np.abs(from_st.map_x - lens.map_x).max() < 1e-3
    assert np.abs(from_st.map_y - lens.map_y).max() < 1e-3
    identity = np.stack(np.meshgrid((np.arange(160) + 0.5) / 160, 1.0 - (np.arange(120) + 0.5) / 120), -1)
    plain = LensMap.from_stmap(identity, (160, 120), {})
    image = np.random.default_rng(0).random((120, 160)).astype(np.float32)
    assert np.abs(plain.undistort(image) - image).max() < 0.02  # Nuke's identity STMap moves nothing


def test_flow_to_plate_pixels_and_back() -> None:
    cam = _camera(160, 120)
    lens = LensMap.from_calibration(_calibration(cam, k1=-0.3), cam)
    gx, gy = np.meshgrid(np.arange(160.0), np.arange(120.0))
    flow = np.stack([1.5 + 0.01 * gx, -0.7 + 0.02 * gy], -1).astype(np.float32)
    plate = lens.flow_to_plate(flow)
    assert np.abs(plate - flow)[20:-20, 20:-20].max() > 0.05  # the lens changes the vectors
    back = lens.flow_from_plate(plate)
    assert np.abs(back - flow)[10:-10, 10:-10].max() < 0.02
    # a plate vector is the plate motion of the point: D(q + w(q)) - D(q), at q's plate pixel
    q = np.array([[40.0, 30.0], [120.5, 90.25]])
    p = lens.to_plate(q)
    w = flow[q[:, 1].astype(int), q[:, 0].astype(int)]
    moved = lens.to_plate(q + w) - p
    pv = np.array([plate[int(y), int(x)] for x, y in p - 0.5])
    assert np.abs(pv - moved).max() < 0.05


# ------------------------------------------------------------------ part two: tracked shots
def _strip_lens(shot: str, *, stmap_too: bool = True, calibration_too: bool = False) -> None:
    layer = Sdf.Layer.FindOrOpen(shot)
    stage = Usd.Stage.Open(layer)
    if stmap_too:
        stage.GetPrimAtPath(SKIN).RemoveProperty("skinTracking:undistortMap")
    if calibration_too:
        cam = stage.GetPrimAtPath(CAMERA)
        for a in cam.GetAttributes():
            if a.GetName().startswith("omni:lensdistortion:"):
                cam.RemoveProperty(a.GetName())
        cam.ClearMetadata("apiSchemas")
    assert layer.Save()


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    return make_shot(tmp_path_factory.mktemp("plain"), **PARAMS)


@pytest.fixture(scope="module")
def barrel(tmp_path_factory):
    return make_shot(tmp_path_factory.mktemp("barrel"), **PARAMS, lens_k1=K1, lens_stmap=True)


def _copy(files, tmp_path) -> str:
    shutil.copytree(files.root, tmp_path / "copy")
    return str(tmp_path / "copy" / "shot" / "shot.usda")


def _px(result: str, truth: str) -> float:
    return evaluate(result, truth).to_json()["summary"]["px_rmse_mean"]


@pytest.fixture(scope="module")
def plain_px(plain) -> float:
    return _px(track_shot(plain.shot, clip_frames=0).output, plain.truth)


def test_generator_writes_the_lens(barrel, plain) -> None:
    stage = Usd.Stage.Open(barrel.shot)
    cam = stage.GetPrimAtPath(CAMERA)
    assert "OmniLensDistortionOpenCvPinholeAPI" in cam.GetMetadata("apiSchemas").GetAddedOrExplicitItems()
    assert cam.GetAttribute("omni:lensdistortion:model").Get() == "opencvPinhole"
    assert cam.GetAttribute(f"{NS}:k1").Get() == pytest.approx(K1)
    assert tuple(cam.GetAttribute(f"{NS}:imageSize").Get()) == (128, 128)
    assert stage.GetPrimAtPath(SKIN).GetAttribute("skinTracking:undistortMap").Get().path == \
        "./lens/finger-flexing_stmap.exr"
    # the distorted plate undistorted by the STMap is the pinhole plate (up to noise and resampling)
    reader = ResultReader(barrel.shot)
    req = reader.read_request(reader.stage.GetPrimAtPath(SKIN))
    assert req.plates.lens is not None
    f = req.frames[2]
    undistorted, original = req.plates.read(f), req.plates.read_original(f)
    pinhole = read_grey(plain.plates[2])

    def blur(image: np.ndarray) -> np.ndarray:  # the noise of the two renders is resampled differently
        return cv2.GaussianBlur(image, (0, 0), 1.5)

    body = blur(pinhole) > 0.2
    after = np.abs(blur(undistorted) - blur(pinhole))[body].mean()
    assert after < 0.5 * np.abs(blur(original) - blur(pinhole))[body].mean()


def test_plain_shots_are_written_as_before(plain) -> None:
    stage = Usd.Stage.Open(plain.shot)
    assert not [a for a in stage.GetPrimAtPath(CAMERA).GetAttributes() if a.GetName().startswith("omni:")]
    assert not os.path.exists(os.path.join(plain.root, "shot", "lens"))
    with open(os.path.join(plain.truth, "frames.json")) as fh:
        assert '"lens_k1"' not in fh.read()


def test_stmap_tracks_like_the_plain_shot(barrel, plain_px, tmp_path) -> None:
    shot = _copy(barrel, tmp_path)
    out = track_shot(shot, clip_frames=0).output
    px = _px(out, barrel.truth)
    assert abs(px - plain_px) < SAME_PX, (px, plain_px)
    stage = Usd.Stage.Open(out)
    prim = stage.GetPrimAtPath(SKIN + "_tracked")
    rec = prim.GetAttribute("skinTracking:lensDistortion")
    assert rec.Get() == "stmap"
    assert rec.GetCustomDataByKey("usdskin:lens")["source"] == "skinTracking:undistortMap"
    assert prim.GetAttribute("skinTracking:undistortMap").Get().path == "./lens/finger-flexing_stmap.exr"


def test_calibration_tracks_like_the_plain_shot_and_ignoring_it_does_not(barrel, plain_px, tmp_path) -> None:
    shot = _copy(barrel, tmp_path)
    _strip_lens(shot)
    out = track_shot(shot, clip_frames=0).output
    px = _px(out, barrel.truth)
    assert abs(px - plain_px) < SAME_PX, (px, plain_px)
    stage = Usd.Stage.Open(out)
    prim = stage.GetPrimAtPath(SKIN + "_tracked")
    rec = prim.GetAttribute("skinTracking:lensDistortion")
    assert rec.Get() == "opencvPinhole"
    values = rec.GetCustomDataByKey("usdskin:lens")
    assert values["source"] == f"{CAMERA} omni:lensdistortion:opencvPinhole"
    assert values["k1"] == pytest.approx(K1) and list(values["imageSize"]) == [128, 128]
    assert not prim.GetAttribute("skinTracking:undistortMap").HasAuthoredValue()

    # the preview's reader maps the tracked points back onto the plate as shot
    tracked = ResultReader(out).tracked()[0]
    assert tracked.plates.lens is not None

    _strip_lens(shot, stmap_too=False, calibration_too=True)  # the lens ignored
    ignored_out = os.path.join(os.path.dirname(shot), "ignored.usda")  # not the open output layer
    ignored = _px(track_shot(shot, ignored_out, clip_frames=0).output, barrel.truth)
    assert ignored > px + 0.1, (ignored, px)


def test_an_stmap_sequence_gives_each_frame_its_map(barrel, tmp_path, cli: Cli) -> None:
    """``skinTracking:undistortMap`` with a frame token: one map per frame (a zoom). Frame
    1003's map is the identity, so that plate reads as the file is; the others read as
    the single map does. A frame of the sequence that is missing is exit 4 naming it."""
    shot = _copy(barrel, tmp_path)
    lens = os.path.join(os.path.dirname(shot), "lens")
    single = os.path.join(lens, "finger-flexing_stmap.exr")
    w, h = PARAMS["width"], PARAMS["height"]
    x, y = np.meshgrid((np.arange(w) + 0.5) / w, 1.0 - (np.arange(h) + 0.5) / h)
    for f in range(1001, 1006):
        path = os.path.join(lens, f"zoom.{f:04d}.exr")
        if f != 1003:
            shutil.copy(single, path)
            continue
        out = oiio.ImageOutput.create(path)
        out.open(path, oiio.ImageSpec(w, h, 2, "float"))
        out.write_image(np.stack([x, y], -1).astype(np.float32))
        out.close()
    c = ShotCopy(os.path.dirname(os.path.dirname(shot)))
    c.edit(lambda stage: stage.GetPrimAtPath(SKIN).GetAttribute("skinTracking:undistortMap").Set(
        Sdf.AssetPath("./lens/zoom.####.exr")))
    reader = ResultReader(shot)
    seq = reader.read_request(reader.stage.GetPrimAtPath(SKIN)).plates
    assert np.abs(seq.read(1003) - seq.read_original(1003)).max() < 1e-5
    assert np.abs(seq.read(1002) - seq.read_original(1002)).max() > 0.05
    os.remove(os.path.join(lens, "zoom.1004.exr"))
    before = c.snapshot()
    run = cli.inproc("track", shot)
    assert run.code == EXIT_MEDIA, run.err
    assert_one_line_error([run], SKIN, "undistortMap of frame 1004", "zoom.1004.exr")
    assert c.snapshot() == before


@pytest.mark.parametrize("factor, refused", [(1.004, False), (0.996, False), (1.006, True), (0.994, True)])
def test_the_calibration_may_be_half_a_percent_off_the_lens(barrel, tmp_path, factor, refused) -> None:
    """fx 0.4 % off the focal length the camera's lens attributes give is read; 0.6 % off
    is exit 3 naming both figures."""
    shot = _copy(barrel, tmp_path)
    _strip_lens(shot)
    c = ShotCopy(os.path.dirname(os.path.dirname(shot)))
    c.edit(lambda s: _set("fx", s.GetPrimAtPath(CAMERA).GetAttribute(f"{NS}:fx").Get() * factor)(s))
    reader = ResultReader(shot)
    if not refused:
        assert reader.read_request(reader.stage.GetPrimAtPath(SKIN)).plates.lens is not None
        return
    with pytest.raises(ShotError, match=r"fx .* px but the camera's focal length and apertures give .* "
                                        r"\(0\.60% apart, at most 0\.5%\)"):
        reader.read_request(reader.stage.GetPrimAtPath(SKIN))


def test_a_scaled_plate_uses_the_scaled_calibration(barrel, tmp_path) -> None:
    """imageSize twice the plates' (same aspect): the calibration is scaled to them."""
    shot = _copy(barrel, tmp_path)
    _strip_lens(shot)
    reader = ResultReader(shot)
    want = reader.read_request(reader.stage.GetPrimAtPath(SKIN)).plates.lens.at(1001).map_x

    def double(stage: Usd.Stage) -> None:
        cam = stage.GetPrimAtPath(CAMERA)
        for n in ("fx", "fy"):
            a = cam.GetAttribute(f"{NS}:{n}")
            a.Set(a.Get() * 2)
        for n in ("cx", "cy"):
            a = cam.GetAttribute(f"{NS}:{n}")
            a.Set((a.Get() + 0.5) * 2 - 0.5)
        cam.GetAttribute(f"{NS}:imageSize").Set(Gf.Vec2i(256, 256))

    ShotCopy(os.path.dirname(os.path.dirname(shot))).edit(double)
    reader = ResultReader(shot)
    got = reader.read_request(reader.stage.GetPrimAtPath(SKIN)).plates.lens.at(1001).map_x
    assert np.abs(got - want).max() < 1e-3


def _lens_of(shot: str):
    reader = ResultReader(shot)
    return reader.read_request(reader.stage.GetPrimAtPath(SKIN)).plates.lens


@pytest.mark.parametrize("variant", ["no apiSchemas", "no model attribute"])
def test_the_calibration_is_read_by_attribute_name(barrel, tmp_path, variant: str) -> None:
    """The OmniLensDistortion schemas need not be registered: the model token or the
    applied API's name is enough."""
    shot = _copy(barrel, tmp_path)
    _strip_lens(shot)
    want = _lens_of(shot).at(1001).map_x

    def change(stage: Usd.Stage) -> None:
        cam = stage.GetPrimAtPath(CAMERA)
        if variant == "no apiSchemas":
            cam.ClearMetadata("apiSchemas")
        else:
            cam.RemoveProperty("omni:lensdistortion:model")

    ShotCopy(os.path.dirname(os.path.dirname(shot))).edit(change)
    assert np.array_equal(_lens_of(shot).at(1001).map_x, want)


def test_a_fisheye_calibration_on_the_camera(barrel, tmp_path) -> None:
    shot = _copy(barrel, tmp_path)
    _strip_lens(shot, calibration_too=True)
    stage = Usd.Stage.Open(shot)
    cam = PinholeCamera(np.eye(4), *(float(stage.GetPrimAtPath(CAMERA).GetAttribute(n).Get()) for n in (
        "focalLength", "horizontalAperture", "verticalAperture", "horizontalApertureOffset",
        "verticalApertureOffset")), 128, 128)
    cal = _calibration(cam, FISHEYE, k1=0.04, k2=-0.01, k3=0.002, k4=0.0005)

    def author(stage: Usd.Stage) -> None:
        prim = stage.GetPrimAtPath(CAMERA)
        prim.AddAppliedSchema("OmniLensDistortionOpenCvFisheyeAPI")
        ns = "omni:lensdistortion:opencvFisheye"
        for name, value in (("fx", cal.fx), ("fy", cal.fy), ("cx", cal.cx), ("cy", cal.cy),
                            *cal.coefficients):
            prim.CreateAttribute(f"{ns}:{name}", Sdf.ValueTypeNames.Float).Set(value)
        prim.CreateAttribute(f"{ns}:imageSize", Sdf.ValueTypeNames.Int2).Set(Gf.Vec2i(128, 128))

    ShotCopy(os.path.dirname(os.path.dirname(shot))).edit(author)
    lens = _lens_of(shot)
    assert lens.record["model"] == FISHEYE and lens.record["k4"] == pytest.approx(0.0005)
    want = LensMap.from_calibration(cal, cam)
    assert np.abs(lens.at(1003).map_x - want.map_x).max() < 1e-3
    assert np.abs(lens.at(1003).map_y - want.map_y).max() < 1e-3


def test_the_preview_draws_on_the_plate_as_shot(barrel, tmp_path) -> None:
    """The preview reads the original plate and re-distorts what it draws: its tracked
    (green) lines lie where the lens puts the tracked points on the plate."""
    from usdskin.evaluation.preview import write_preview

    shot = _copy(barrel, tmp_path)
    out = track_shot(shot, clip_frames=0).output
    write_preview(out, str(tmp_path / "preview"))
    inp = oiio.ImageInput.open(str(tmp_path / "preview" / "Skin_tracked.1003.png".replace(
        "Skin_tracked", "World_Finger_Skin_tracked")))
    img = inp.read_image(0, 0, 0, 3, oiio.UINT8)
    inp.close()
    # a line of the mesh: green (tracked), orange (following the body) or yellow (a slide trail)
    green = (img[..., 1] > 200) & (img[..., 0] < 120) & (img[..., 2] < 140)
    line = green | ((img[..., 0] > 200) & (img[..., 2] < 90))
    reader = ResultReader(out)
    tr = reader.tracked()[0]
    pts, _ = reader.points_world(tr.prim_path, 1003)
    uv, _ = reader.camera(tr.camera_path, 1003, (128, 128)).project(pts)
    on_plate = tr.plates.lens.at(1003).to_plate(uv)

    # distance (preview pixels, drawn at 2x) from each point to the nearest drawn line pixel
    far = cv2.distanceTransform((~line).astype(np.uint8), cv2.DIST_L2, 5)

    def distance(points: np.ndarray) -> float:
        at = np.clip(np.floor(points * 2).astype(int), 0, 255)
        return float(np.mean(far[at[:, 1], at[:, 0]]))

    assert distance(on_plate) < 0.3, (distance(on_plate), distance(uv))
    assert distance(on_plate) < 0.5 * distance(uv)


def test_vectors_are_in_plate_pixels_and_read_back_undistorted(barrel, tmp_path) -> None:
    """``usdskin vectors`` of a distorted shot writes the tracker's flow (between the
    undistorted plates) on the plate's grid in plate pixels, and the flow predictor
    reading the cache gets the undistorted flow back."""
    shot = _copy(barrel, tmp_path)
    folder = str(tmp_path / "vectors")
    shot_vectors(shot, folder)
    reader = ResultReader(shot)
    req = reader.read_request(reader.stage.GetPrimAtPath(SKIN))
    backend = flow_backend(req.config)
    a, b = req.plates.read(1002), req.plates.read(1003)
    flow = backend.compute(a, b)
    ch, _ = read_channels(vectors_path(folder, backend.name, 1002), ("forward.u", "forward.v"))
    written = np.stack([ch["forward.u"], -ch["forward.v"]], -1)
    want = req.plates.lens.at(1002).flow_to_plate(flow, req.plates.lens.at(1003))
    assert np.abs(written - want).max() < 1e-5
    inner = (slice(8, -8), slice(8, -8))
    assert np.abs(written - flow)[inner].max() > 0.3  # plate pixels, not the undistorted image's

    cached = CachedFlow(backend, folder, req.frames, req.plates.identity, req.plates.lens)
    cached.bind(1002, a)
    cached.bind(1003, b)
    back = cached.compute(a, b)
    assert cached.hits == 1
    err = np.abs(back - flow)[inner]
    # resampled twice (bilinear): exact where the flow is smooth, a little off at its edges
    assert np.median(err) < 0.01 and np.percentile(err, 95) < 0.05, (np.median(err), np.percentile(err, 95))


def test_a_changed_lens_or_plate_space_invalidates_the_cached_vectors(barrel, tmp_path) -> None:
    """The cached vectors are the flow between the plates as the tracker reads them: a new
    STMap file, another calibration or another plate colour space computes them again."""
    shot = _copy(barrel, tmp_path)
    folder = str(tmp_path / "vectors")
    n = PARAMS["frames"]
    assert shot_vectors(shot, folder) == (n, 0)
    assert shot_vectors(shot, folder) == (0, n)  # nothing changed: every entry reused
    stmap = os.path.join(os.path.dirname(shot), "lens", "finger-flexing_stmap.exr")
    buf = oiio.ImageBuf(stmap)
    st = buf.get_pixels(oiio.FLOAT)
    out = oiio.ImageOutput.create(stmap)  # the same path, a lens a little stronger towards the edge
    out.open(stmap, buf.spec())
    out.write_image(np.ascontiguousarray((st - 0.5) * 1.002 + 0.5, np.float32))
    out.close()
    assert shot_vectors(shot, folder) == (n, 0)
    _strip_lens(shot)  # the calibration on the camera now gives the lens
    assert shot_vectors(shot, folder) == (n, 0)
    assert shot_vectors(shot, folder) == (0, n)
    c = ShotCopy(os.path.dirname(os.path.dirname(shot)))
    c.edit(_set("k1", K1 * 0.98))
    assert shot_vectors(shot, folder) == (n, 0)
    c.edit(lambda stage: stage.GetPrimAtPath(SKIN).CreateAttribute(
        "skinTracking:platesColorSpace", Sdf.ValueTypeNames.String, False, Sdf.VariabilityUniform
    ).Set("ACEScct"))
    assert shot_vectors(shot, folder) == (n, 0)
    reader = ResultReader(shot)
    req = reader.read_request(reader.stage.GetPrimAtPath(SKIN))
    backend = flow_backend(req.config)
    cached = CachedFlow(backend, folder, req.frames, req.plates.identity, req.plates.lens)
    a, b = req.plates.read(1002), req.plates.read(1003)
    cached.bind(1002, a)
    cached.bind(1003, b)
    cached.compute(a, b)
    assert cached.hits == 1  # the tracker reads what the last run wrote


# ------------------------------------------------------------------ part three: bad input
def _set(name: str, value) -> callable:
    def change(stage: Usd.Stage) -> None:
        stage.GetPrimAtPath(CAMERA).GetAttribute(f"{NS}:{name}").Set(value)
    return change


def _stmap_size(c: ShotCopy) -> None:
    path = os.path.join(c.folder, "lens", "finger-flexing_stmap.exr")
    out = oiio.ImageOutput.create(path)
    out.open(path, oiio.ImageSpec(64, 64, 2, "float"))
    out.write_image(np.zeros((64, 64, 2), np.float32))
    out.close()


def _stmap_nan(c: ShotCopy) -> None:
    path = os.path.join(c.folder, "lens", "finger-flexing_stmap.exr")
    st = np.full((128, 128, 2), np.nan, np.float32)
    out = oiio.ImageOutput.create(path)
    out.open(path, oiio.ImageSpec(128, 128, 2, "float"))
    out.write_image(st)
    out.close()


def _stmap_one_channel(c: ShotCopy) -> None:
    path = os.path.join(c.folder, "lens", "finger-flexing_stmap.exr")
    out = oiio.ImageOutput.create(path)
    out.open(path, oiio.ImageSpec(128, 128, 1, "float"))
    out.write_image(np.zeros((128, 128, 1), np.float32))
    out.close()


BAD = {
    "NaN focal length": (_set("fx", float("nan")), True, EXIT_SHOT,
                         (CAMERA, "fx", "not finite", "frame 1001")),
    "zero focal length": (_set("fy", 0.0), True, EXIT_SHOT, (CAMERA, "focal length", "must be positive")),
    "negative focal length": (_set("fx", -300.0), True, EXIT_SHOT, (CAMERA, "must be positive")),
    "imageSize of another aspect": (_set("imageSize", Gf.Vec2i(200, 100)), True, EXIT_SHOT,
                                    (CAMERA, "imageSize 200 x 100", "contradicts", "128 x 128")),
    "calibration disagrees with the lens": (lambda s: _set("fx", s.GetPrimAtPath(CAMERA).GetAttribute(
        f"{NS}:fx").Get() * 1.01)(s), True, EXIT_SHOT, (CAMERA, "fx", "focal length and apertures", "1.00%")),
    "unknown model": (lambda s: s.GetPrimAtPath(CAMERA).GetAttribute("omni:lensdistortion:model")
                      .Set("ftheta"), True, EXIT_SHOT, (CAMERA, "'ftheta'", "opencvPinhole")),
    "STMap missing": (lambda c: os.remove(os.path.join(c.folder, "lens", "finger-flexing_stmap.exr")), False,
                      EXIT_MEDIA, (SKIN, "undistortMap", "not found")),
    "STMap of another size": (_stmap_size, False, EXIT_MEDIA, (SKIN, "undistortMap", "64 x 64", "128 x 128")),
    "STMap with NaN": (_stmap_nan, False, EXIT_MEDIA, (SKIN, "undistortMap", "NaN")),
    "STMap of one channel": (_stmap_one_channel, False, EXIT_MEDIA,
                             (SKIN, "undistortMap", "1 channel(s), 2")),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_lens(cli: Cli, barrel, tmp_path, case: str) -> None:
    change, on_calibration, code, fragments = BAD[case]
    shutil.copytree(os.path.join(barrel.root, "shot"), tmp_path / "shot")
    c = ShotCopy(str(tmp_path))
    if on_calibration:
        _strip_lens(c.shot)
        c.edit(change)
    else:
        change(c)
    before = c.snapshot()
    run = cli.inproc("track", c.shot)
    assert run.code == code, run.err
    assert_one_line_error([run], *fragments)
    after = c.snapshot()
    assert sorted(after) == sorted(before), "a failed run left or removed files"
    assert not [n for n in after if after[n] != before[n]], "a failed run changed files"
