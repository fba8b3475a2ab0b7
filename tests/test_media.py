"""Plates and textures through OpenImageIO: frame tokens, colour, read-ahead, UDIMs, baking."""

import numpy as np
import pytest

from usdskin.errors import MediaError
from usdskin.media.image_io import read_grey, read_image, srgb_encode, write_image
from usdskin.media.plates import PlateSequence, frame_path, has_frame_token
from usdskin.media.texture import bake_texture, load_texture


@pytest.mark.parametrize(
    ("pattern", "expected"),
    [("p.####.exr", "p.0042.exr"), ("p.%04d.exr", "p.0042.exr"), ("p.$F4.exr", "p.0042.exr"),
     ("p.$F.exr", "p.42.exr"), ("p.#.exr", "p.42.exr"), ("p.######.exr", "p.000042.exr")],
)
def test_frame_tokens(pattern, expected):
    assert has_frame_token(pattern)
    assert frame_path(pattern, 42) == expected


def test_a_path_without_a_token_is_refused():
    assert not has_frame_token("/plates/p.exr")
    with pytest.raises(MediaError, match="no frame token"):
        PlateSequence("/plates/p.exr", [1, 2])


def _ramp(h=16, w=24):
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([x / w, y / h, np.full((h, w), 0.25)], axis=2).astype(np.float32)


def test_exr_is_scene_linear_and_png_display_encoded(tmp_path):
    img = _ramp()
    write_image(str(tmp_path / "a.exr"), img)
    write_image(str(tmp_path / "a.png"), img)
    lin, is_lin = read_image(str(tmp_path / "a.exr"))
    disp, is_lin_png = read_image(str(tmp_path / "a.png"))
    assert is_lin and not is_lin_png
    np.testing.assert_allclose(lin, img, atol=1e-3)
    luma = np.array([0.2126, 0.7152, 0.0722])
    np.testing.assert_allclose(read_grey(str(tmp_path / "a.exr")), srgb_encode(img) @ luma, atol=2e-3)
    np.testing.assert_allclose(read_grey(str(tmp_path / "a.png")), img @ luma, atol=3e-3)


def test_unreadable_and_truncated_images_name_the_file(tmp_path):
    write_image(str(tmp_path / "ok.exr"), _ramp(64, 64))
    data = (tmp_path / "ok.exr").read_bytes()
    (tmp_path / "cut.exr").write_bytes(data[: len(data) // 2])
    (tmp_path / "junk.exr").write_bytes(b"not an image at all")
    with pytest.raises(MediaError, match="cut.exr"):
        read_image(str(tmp_path / "cut.exr"))
    with pytest.raises(MediaError, match="junk.exr"):
        read_image(str(tmp_path / "junk.exr"))
    with pytest.raises(MediaError, match="not found: .*missing.exr"):
        read_image(str(tmp_path / "missing.exr"))


def test_read_ahead_yields_every_frame_in_order_and_checks_sizes(tmp_path):
    for f in range(1, 6):
        write_image(str(tmp_path / f"p.{f:04d}.png"), np.full((8, 8, 3), f / 10, np.float32))
    seq = PlateSequence(str(tmp_path / "p.####.png"), list(range(1, 6)))
    assert seq.check() == (8, 8)
    got = [(f, round(float(p.mean()), 2)) for f, p in seq.iter_read_ahead(read_ahead=2)]
    assert [f for f, _ in got] == [1, 2, 3, 4, 5]
    assert [v for _, v in got] == [0.1, 0.2, 0.3, 0.4, 0.5]
    write_image(str(tmp_path / "p.0004.png"), np.zeros((9, 8, 3), np.float32))
    with pytest.raises(MediaError, match="frame 4 is 8x9 but frame 1 is 8x8"):
        seq.check()
    (tmp_path / "p.0003.png").unlink()
    with pytest.raises(MediaError, match=r"plate of frame 3 not found: .*p\.0003\.png"):
        seq.check()


def test_udim_tiles_form_one_affine_atlas(tmp_path):
    for tile, value in ((1001, 0.2), (1002, 0.4), (1011, 0.8)):
        write_image(str(tmp_path / f"skin.{tile}.png"), np.full((4, 4, 3), value, np.float32))
    tex = load_texture(str(tmp_path / "skin.<UDIM>.png"))
    assert tex.image.shape == (8, 8)
    for st, value in (((0.5, 0.5), 0.2), ((1.5, 0.5), 0.4), ((0.5, 1.5), 0.8)):
        x, y = tex.st_to_texel(np.array(st))
        assert tex.image[int(y), int(x)] == pytest.approx(value, abs=2e-3)
    with pytest.raises(MediaError, match="no UDIM tiles"):
        load_texture(str(tmp_path / "none.<UDIM>.png"))


def test_baked_texture_reproduces_the_plate_under_the_skin():
    """Bake a plate onto an atlas, then look the atlas up again: the plate comes back."""
    rng = np.random.default_rng(0)
    plate = rng.random((32, 32)).astype(np.float32)
    # one quad covering the plate, st = (x/32, 1 - y/32)
    quad_uv = np.array([[0, 0], [32, 0], [32, 32], [0, 32]], float)
    st = np.stack([quad_uv[:, 0] / 32, 1 - quad_uv[:, 1] / 32], 1)
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    tex = bake_texture(st[tris], quad_uv[tris], np.ones((2, 3)), plate, (32, 32))
    np.testing.assert_allclose(tex.image, plate, atol=1e-5)


def test_display_grey_is_the_srgb_curve_then_luma_per_pixel():
    """The compiled conversion is sRGB per channel (clipped to [0, 1]) then Rec. 709 luma,
    clipped, for 1, 3 and 4 channels; display-encoded input skips the curve."""
    from usdskin.media.image_io import to_display_grey

    rng = np.random.default_rng(8)
    luma = np.array([0.2126, 0.7152, 0.0722], np.float32)
    for c in (1, 3, 4):
        px = (rng.normal(size=(31, 17, c)) * 0.8 + 0.4).astype(np.float32)  # out of range too
        rgb = px[..., :3] if c >= 3 else np.repeat(px, 3, axis=2)
        np.testing.assert_allclose(to_display_grey(px, True), np.clip(srgb_encode(rgb) @ luma, 0, 1),
                                   rtol=0, atol=1e-6)
        np.testing.assert_allclose(to_display_grey(px, False), np.clip(rgb @ luma, 0, 1), rtol=0, atol=1e-6)


def _write_exr(path, pixels, fmt, channel_formats=None, colorspace=None):
    import OpenImageIO as oiio

    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, fmt)
    if channel_formats:
        spec.channelformats = channel_formats
    if colorspace:
        spec.attribute("oiio:ColorSpace", colorspace)
    out = oiio.ImageOutput.create(path)
    assert out.open(path, spec)
    assert out.write_image(pixels)
    out.close()


def test_half_plates_read_to_the_same_grey_bit_for_bit(tmp_path):
    """read_grey's half path (a table of every half value's encoding) gives exactly what
    read_image then to_display_grey give, for every one of the 65,536 half values (NaN,
    ±inf, negatives, subnormals, > 1) in each channel, linear or display-encoded, 1 to 4
    channels; a file with a float channel takes the float path."""
    import OpenImageIO as oiio

    from usdskin.media.image_io import to_display_grey

    every = np.arange(1 << 16, dtype=np.uint32).astype(np.uint16).view(np.float16).reshape(256, 256)
    rng = np.random.default_rng(4)
    rgba = np.stack([every, every.T, every[::-1], rng.permutation(every.ravel()).reshape(256, 256)], axis=2)
    cases = [("rgb.exr", rgba[..., :3], oiio.HALF, None, None),
             ("grey.exr", rgba[..., :1], oiio.HALF, None, None),
             ("rgba.exr", rgba, oiio.HALF, None, None),
             ("srgb.exr", rgba[..., :3], oiio.HALF, None, "sRGB"),
             ("mixed.exr", rgba[..., :3].astype(np.float32), oiio.HALF,
              [oiio.HALF, oiio.FLOAT, oiio.HALF], None)]
    for name, px, fmt, chans, cs in cases:
        path = str(tmp_path / name)
        _write_exr(path, np.ascontiguousarray(px), fmt, chans, cs)
        pixels, linear = read_image(path)
        assert linear == (cs is None)
        want = to_display_grey(pixels, linear)
        got = read_grey(path)
        assert got.dtype == np.float32 and got.shape == (256, 256)
        np.testing.assert_array_equal(got, want, err_msg=name)
