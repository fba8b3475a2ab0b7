"""Plate and texture colour spaces through OpenColorIO (usdskin.media.colour).

Log and ACES shots are the session shot's scene written by the generator in that space
(``plates_color_space``), so that, converted back to linear Rec.709, they must track as
the plain shot does: every point within ``SAME_AS_PLAIN_CM`` (0.05 mm; the session shot has
about 0.6 mm per pixel, so 0.08 px) and their RMS within ``SAME_AS_PLAIN_RMS_CM`` (0.01 mm) of
the plain shot's at every frame. The only difference left is the half float's rounding of the
log values (measured: at most 0.0007 mm for LogC3, 0.030 mm for ACEScct; the same plates read
as linear, unconverted, are off by up to 0.13 and 0.16 mm, RMS 0.04 and 0.05 mm).
"""

from __future__ import annotations

import os
import shutil

import numpy as np
import OpenImageIO as oiio
import pytest
from conftest import REFERENCE, SHOT_PARAMS, TRACKED
from pxr import Sdf, Usd, UsdGeom, UsdShade
from test_cli import ShotCopy

from usdskin.errors import ShotError, UsageError
from usdskin.media import colour
from usdskin.media.image_io import read_grey
from usdskin.pipeline import track_shot
from usdskin.runs.run_record import read_requests
from usdskin.synthetic import make_shot
from usdskin.usd.shot_reader import ResultReader

SAME_AS_PLAIN_CM = 5e-3
SAME_AS_PLAIN_RMS_CM = 1e-3
#: Grey of a converted half-float log plate against the plain plate's (both in [0, 1]).
GREY_ATOL = 2e-3
LOGC3, ACESCCT = "ARRI LogC3 (EI800)", "ACEScct"
TEXTURE_SHADER = "/World/Looks/SkinMaterial/AlbedoTexture"


def _points(layer: str) -> np.ndarray:
    stage = Usd.Stage.Open(layer)
    attr = UsdGeom.Mesh(stage.GetPrimAtPath(TRACKED)).GetPointsAttr()
    return np.array([np.array(attr.Get(t)) for t in attr.GetTimeSamples()], np.float64)


@pytest.fixture(scope="module")
def log_shots(tmp_path_factory):
    """The session shot's scene with LogC3 and with ACEScct plates."""
    root = tmp_path_factory.mktemp("colour")
    return {cs: make_shot(root / cs.split()[0], **SHOT_PARAMS, plates_color_space=cs)
            for cs in (LOGC3, ACESCCT)}


def _copy(shot, tmp_path) -> str:
    """A copy of a generated shot's folder; returns the copy's layer."""
    dst = tmp_path / "shot"
    shutil.copytree(os.path.dirname(shot.shot), dst)
    return str(dst / "shot.usda")


def _author(layer: str, path: str, name: str, value: str | None) -> None:
    """Author (``None``: clear) a string or token property on ``path`` in ``layer``."""
    stage = Usd.Stage.Open(layer)
    prim = stage.GetPrimAtPath(path)
    if value is None:
        prim.RemoveProperty(name)
    else:
        typ = Sdf.ValueTypeNames.Token if name.startswith("inputs:") else Sdf.ValueTypeNames.String
        prim.CreateAttribute(name, typ, False, Sdf.VariabilityUniform).Set(value)
    stage.GetRootLayer().Save()


# ------------------------------------------------------------------ tracking
@pytest.mark.parametrize("space", [LOGC3, ACESCCT])
def test_log_and_acescct_plates_track_as_the_plain_shot(space, log_shots, tracked, tmp_path):
    shot = log_shots[space]
    out = str(tmp_path / "out.usda")
    track_shot(shot.shot, out)
    plain = _points(tracked.output)
    got = _points(out)
    assert got.shape == plain.shape
    assert np.abs(got - plain).max() < SAME_AS_PLAIN_CM
    assert np.sqrt(((got - plain) ** 2).sum(-1).mean()) < SAME_AS_PLAIN_RMS_CM
    stage = Usd.Stage.Open(out)
    prim = stage.GetPrimAtPath(TRACKED)
    rec = prim.GetAttribute("skinTracking:platesColorSpace")
    assert rec.Get() == space
    assert rec.GetCustomDataByKey("usdskin:from") == "skinTracking:platesColorSpace"
    assert rec.GetCustomDataByKey("usdskin:config").startswith("ocio://studio-config-v")
    tex = prim.GetAttribute("skinTracking:textureColorSpace")
    assert tex.Get() == "sRGB" and tex.GetCustomDataByKey("usdskin:from") == "inputs:sourceColorSpace"
    # previews and evaluation read the plates back in the recorded space
    (result,) = ResultReader(out).tracked()
    assert result.plates.space is not None and result.plates.space.name == space


def test_the_plain_shot_reads_as_before_and_records_no_plate_space(tracked):
    """Plain plates keep the format rules (no config, no conversion), bit for bit."""
    _, (req,) = read_requests(tracked.shot.shot)
    assert req.plates.space is None
    stage = Usd.Stage.Open(tracked.output)
    prim = stage.GetPrimAtPath(TRACKED)
    assert not prim.GetAttribute("skinTracking:platesColorSpace").HasAuthoredValue()
    plate = tracked.shot.plates[0]
    named = colour.resolve("lin_rec709", "test", "test")  # naming the plain space: same fast path
    assert not named.convert and named.linear
    assert np.array_equal(read_grey(plate, space=named), read_grey(plate))


def test_the_first_plates_tag_names_the_space(log_shots, tmp_path):
    """Without skinTracking:platesColorSpace, the EXR's oiio:ColorSpace tag (ACEScct's
    interop ID, which the generator writes) names it."""
    layer = _copy(log_shots[ACESCCT], tmp_path)
    _author(layer, REFERENCE, "skinTracking:platesColorSpace", None)
    _, (req,) = read_requests(layer)
    assert req.plates.space is not None
    assert (req.plates.space.name, req.plates.space.origin) == (ACESCCT, "oiio:ColorSpace")


def test_converted_plates_read_as_the_plain_plates(log_shots, shot):
    for space, files in log_shots.items():
        sp = colour.resolve(space, "test", "test")
        assert sp.convert
        for log_plate, plain_plate in zip(files.plates, shot.plates, strict=True):
            np.testing.assert_allclose(read_grey(log_plate, space=sp), read_grey(plain_plate), atol=GREY_ATOL)
        # unconverted, the log plate reads as a different (linear) image
        assert np.abs(read_grey(files.plates[0]) - read_grey(shot.plates[0])).mean() > 0.1


def test_half_plates_convert_as_float_plates_do(log_shots):
    """A half EXR runs OCIO's half-input processor (each channel's curve looked up by the
    half's bits); its grey is the float processor's within 1e-4 (measured 4e-5)."""
    from usdskin.media.image_io import half_rgb, read_image, to_display_grey

    plate = log_shots[LOGC3].plates[2]
    sp = colour.resolve(LOGC3, "test", "test")
    pixels, _ = read_image(plate)
    assert np.array_equal(half_rgb(pixels).astype(np.float32), pixels[..., :3])
    float_path = to_display_grey(*sp.apply(pixels.copy(), half=False))
    np.testing.assert_allclose(read_grey(plate, space=sp), float_path, rtol=0, atol=1e-4)


def test_a_converting_processor_is_built_once_per_run(log_shots, monkeypatch):
    monkeypatch.setattr(colour, "_PROCESSORS", {})
    _, (req,) = read_requests(log_shots[LOGC3].shot)
    built = dict(colour._PROCESSORS)
    assert len(built) == 2  # LogC3 to linear Rec.709, from float and from half pixels
    frames = [f for f, _ in req.plates.iter_read_ahead()]
    assert len(frames) == SHOT_PARAMS["frames"]
    # the same processor object served every frame
    assert list(colour._PROCESSORS) == list(built)
    assert all(colour._PROCESSORS[k] is v for k, v in built.items())


# ------------------------------------------------------------------ texture
def test_the_textures_source_color_space_converts_it(shot, tmp_path):
    """A texture delivered in ACEScct, named by its UsdUVTexture's sourceColorSpace, reads
    as the plain sRGB texture does."""
    layer = _copy(shot, tmp_path)
    folder = os.path.dirname(layer)
    png = os.path.join(folder, "textures", "finger_albedo.png")
    srgb = oiio.ImageBuf(png)
    rgb = np.asarray(srgb.get_pixels(oiio.FLOAT), np.float32)[..., :3]
    linear = np.array(rgb)
    colour.processor(colour.load_config()[0], "sRGB Encoded Rec.709 (sRGB)").applyRGB(linear)
    acescct = colour.from_linear(linear, ACESCCT)
    exr = os.path.join(folder, "textures", "finger_albedo_acescct.exr")
    out = oiio.ImageOutput.create(exr)
    assert out.open(exr, oiio.ImageSpec(acescct.shape[1], acescct.shape[0], 3, oiio.FLOAT))
    assert out.write_image(np.ascontiguousarray(acescct))
    out.close()
    stage = Usd.Stage.Open(layer)
    stage.GetPrimAtPath(REFERENCE).RemoveProperty("skinTracking:texture")  # the material's texture
    tex = UsdShade.Shader(stage.GetPrimAtPath(TEXTURE_SHADER))
    tex.GetInput("file").Set(Sdf.AssetPath("./textures/finger_albedo_acescct.exr"))
    tex.GetInput("sourceColorSpace").Set(ACESCCT)
    stage.GetRootLayer().Save()
    _, (req,) = read_requests(layer)
    assert req.texture_source == "material"
    assert req.texture_space is not None
    assert (req.texture_space.name, req.texture_space.origin) == (ACESCCT, "inputs:sourceColorSpace")
    from usdskin.media.texture import load_texture

    got = load_texture(exr, req.texture_space).image
    want = load_texture(png).image
    np.testing.assert_allclose(got, want, atol=1e-4)
    assert np.abs(load_texture(exr).image - want).mean() > 0.05  # by the format rules: wrong


# ------------------------------------------------------------------ bad input
def _plain_copy_with(shot, tmp_path, **props) -> str:
    layer = _copy(shot, tmp_path)
    for (path, name), value in props.items():
        _author(layer, path, name, value)
    return layer


@pytest.mark.parametrize("where, name", [
    (REFERENCE, "skinTracking:platesColorSpace"),
    (TEXTURE_SHADER, "inputs:sourceColorSpace"),
])
def test_a_space_the_config_lacks_is_one_line_exit_3(where, name, shot, tmp_path, cli):
    layer = _copy(shot, tmp_path)
    _author(layer, where, name, "LogC9 (EI1600)")
    out = tmp_path / "out.usda"
    before = ShotCopy(str(tmp_path)).snapshot()
    for run in cli.both("track", layer, "-o", out):
        assert run.code == 3, (run.how, run.err)
        assert len(run.err_lines) == 1, run.err
        assert where in run.message and name in run.message and "'LogC9 (EI1600)'" in run.message
        assert "ocio://studio-config" in run.message
        assert ShotCopy(str(tmp_path)).snapshot() == before, "a refused shot left or changed files"


@pytest.mark.parametrize("content, word", [(None, "not found"), ("ocio_profile_version: [\n", "unreadable")])
def test_a_missing_or_unreadable_ocio_config_is_one_line(content, word, shot, tmp_path, cli, monkeypatch):
    layer = _copy(shot, tmp_path)
    _author(layer, REFERENCE, "skinTracking:platesColorSpace", ACESCCT)
    config = tmp_path / "studio.ocio"
    if content is not None:
        config.write_text(content)
    monkeypatch.setenv("OCIO", str(config))
    out = tmp_path / "out.usda"
    for run in cli.both("track", layer, "-o", out, env={"OCIO": str(config)}):
        assert run.code == 2, (run.how, run.err)
        assert len(run.err_lines) == 1, run.err
        assert str(config) in run.message and "$OCIO" in run.message and word in run.message
        assert not out.exists()


def test_ocio_env_config_is_used_and_a_tag_it_lacks_names_the_file(log_shots, tmp_path, monkeypatch):
    """$OCIO wins over the built-in config: OCIO's cg config (no camera log spaces) knows
    ACEScct but not LogC3, and a tiny config knows neither, so a plate tagged ACEScct is an
    error naming the file and the tag."""
    import PyOpenColorIO as ocio

    cg = tmp_path / "cg.ocio"
    cg.write_text(ocio.Config.CreateFromFile("ocio://cg-config-latest").serialize())
    monkeypatch.setenv("OCIO", str(cg))
    sp = colour.resolve(ACESCCT, "test", "test")
    assert sp.convert and sp.config == str(cg)
    with pytest.raises(ShotError, match=r"LogC3 \(EI800\)'.*cg\.ocio does not have"):
        read_requests(log_shots[LOGC3].shot)
    tiny = ocio.Config.CreateRaw()
    tiny.addColorSpace(ocio.ColorSpace(name="lin_rec709"))
    path = tmp_path / "tiny.ocio"
    path.write_text(tiny.serialize())
    monkeypatch.setenv("OCIO", str(path))
    layer = _copy(log_shots[ACESCCT], tmp_path)
    _author(layer, REFERENCE, "skinTracking:platesColorSpace", None)
    with pytest.raises(ShotError, match=r"finger\.1001\.exr: oiio:ColorSpace names colour space "
                                        r"'ocio:acescct_ap1_scene'"):
        read_requests(layer)


def test_names_resolve_through_aliases_roles_and_usd_tokens():
    cases = {
        "arri_logc3_ei800": (LOGC3, True, True), "ARRI LogC4": ("ARRI LogC4", True, True),
        "slog3_sgamut3": ("S-Log3 S-Gamut3", True, True), "acescct_ap1": (ACESCCT, True, True),
        "ACEScg": ("ACEScg", True, True), "lin_rec709": ("Linear Rec.709 (sRGB)", False, True),
        "srgb_tx": ("sRGB Encoded Rec.709 (sRGB)", False, False), "data": ("Raw", False, True),
        "sRGB": ("sRGB", False, False), "raw": ("raw", False, True),
    }
    for given, (name, convert, linear) in cases.items():
        sp = colour.resolve(given, "test", "test")
        assert (sp.name, sp.convert, sp.linear) == (name, convert, linear), given


def test_the_generator_refuses_a_bad_plates_color_space(tmp_path):
    with pytest.raises(UsageError, match="'LogC9'"):
        make_shot(tmp_path / "a", **SHOT_PARAMS, plates_color_space="LogC9")
    with pytest.raises(UsageError, match="plate format exr"):
        make_shot(tmp_path / "b", **{**SHOT_PARAMS, "plate_format": "png"}, plates_color_space=LOGC3)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
