"""The corrective flow w_c: its direction, its coverage mask, and photometric robustness."""

import cv2
import numpy as np
import pytest

from usdskin.flow import get_backend
from usdskin.tracking.drift_correction import (
    corrective_flow,
    local_normalize,
    mask_weight,
    masked_normalize,
    synthesize,
)


def textured(size=160, seed=0):
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.random((size, size)).astype(np.float32), (0, 0), 1.5)
    img = (img - img.min()) / (img.max() - img.min())
    return img.astype(np.float32)


def grid_mesh(n, lo, hi):
    g = np.stack(np.meshgrid(np.linspace(lo, hi, n), np.linspace(lo, hi, n)), -1).reshape(-1, 2)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, 1:].ravel(), i[1:, :-1].ravel()
    return g, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def shifted(img, s):
    """Content moved by +s: result(x) = img(x - s)."""
    m = np.float32([[1, 0, s[0]], [0, 1, s[1]]])
    return cv2.warpAffine(img, m, img.shape[::-1], flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


@pytest.mark.parametrize("shift", [(1.3, -0.7), (-2.0, 1.5)])
def test_corrective_flow_moves_points_onto_the_skin(shift):
    """I*_t shows vertex i at u*_t[i]; the plate shows it at u*_t[i] + s. The corrective
    flow from I*_t to the plate, sampled at u*_t, must be +s, so u_t = u*_t + w_c."""
    tex = textured()
    pts, tris = grid_mesh(17, 16.0, 144.0)
    corner_texel = pts[tris]  # identity atlas: texel = pixel at the predicted positions
    plate = shifted(tex, shift)
    synth = synthesize(pts, np.ones(len(pts)), tris, corner_texel, tex, (160, 160))
    wc, applied = corrective_flow(get_backend("dis"), synth, plate, pts)
    inner = applied & np.all((pts > 30) & (pts < 130), axis=1)
    assert inner.sum() > 100
    err_before = np.linalg.norm(np.asarray(shift), axis=0)
    err_after = np.linalg.norm(pts[inner] + wc[inner] - (pts[inner] + shift), axis=1)
    err_wrong_sign = np.linalg.norm(pts[inner] - wc[inner] - (pts[inner] + shift), axis=1)
    assert np.sqrt(np.mean(err_after**2)) < 0.1 * err_before
    assert np.sqrt(np.mean(err_wrong_sign**2)) > 1.5 * err_before


def test_points_outside_the_warped_skin_are_not_corrected():
    tex = textured()
    pts, tris = grid_mesh(9, 40.0, 120.0)
    synth = synthesize(pts, np.ones(len(pts)), tris, pts[tris], tex, (160, 160))
    outside = np.array([[10.0, 10.0], [150.0, 80.0]])
    wc, applied = corrective_flow(get_backend("dis"), synth, shifted(tex, (1, 1)), outside)
    assert not applied.any()
    assert np.all(wc == 0)


def test_shading_does_not_bias_the_correction():
    """The atlas is albedo, the plate is lit: a smooth shading ramp must not shift the points."""
    tex = textured(seed=3)
    pts, tris = grid_mesh(17, 16.0, 144.0)
    yy, xx = np.mgrid[0:160, 0:160].astype(np.float32)
    shading = 0.35 + 0.5 * (xx / 160.0) + 0.1 * np.sin(yy / 25.0)
    plate = (tex * shading).astype(np.float32)
    synth = synthesize(pts, np.ones(len(pts)), tris, pts[tris], tex, (160, 160))
    wc, applied = corrective_flow(get_backend("dis"), synth, plate, pts)
    inner = applied & np.all((pts > 30) & (pts < 130), axis=1)
    assert np.sqrt(np.mean(np.sum(wc[inner] ** 2, axis=1))) < 0.1


def test_local_normalize_is_flat_grey_on_a_flat_image():
    out = local_normalize(np.full((32, 32), 0.7, np.float32))
    np.testing.assert_allclose(out, 0.5, atol=1e-3)


def _masked_normalize_full_resolution(image, mask, sigma):
    """The definition: Gaussian-weighted mean and variance over the mask, at full resolution."""
    m = mask.astype(np.float32)
    den = cv2.GaussianBlur(m, (0, 0), sigma) + 1e-6
    mean = cv2.GaussianBlur(image * m, (0, 0), sigma) / den
    d = (image - mean) * m
    var = cv2.GaussianBlur(d * d, (0, 0), sigma) / den
    return np.where(mask, np.clip(0.5 + 0.15 * d / (np.sqrt(var) + 1e-3), 0, 1), 0.5)


@pytest.mark.parametrize("shape", [(160, 160), (121, 143)])  # even, and odd sides (padded)
def test_masked_normalize_at_half_resolution_stays_close_to_its_definition(shape):
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    image = textured(max(shape), 3)[: shape[0], : shape[1]] * (0.3 + 0.6 * xx / shape[1])  # lit: a ramp
    mask = (xx - shape[1] / 2) ** 2 / 0.16 + (yy - shape[0] / 2) ** 2 / 0.1 < shape[0] ** 2
    want = _masked_normalize_full_resolution(image, mask, 8.0)
    got = masked_normalize(image, mask, 8.0)
    assert got.dtype == np.float32 and got.shape == shape
    assert np.all(got[~mask] == 0.5)
    inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    err = np.abs(got - want)[inner]
    assert err.max() < 0.01 and err.mean() < 0.002, (err.max(), err.mean())
    # below the half-resolution threshold it is the definition itself
    np.testing.assert_allclose(masked_normalize(image, mask, 3.0),
                               _masked_normalize_full_resolution(image, mask, 3.0), atol=1e-6)
    # one weight shared by images normalised over one mask changes nothing
    np.testing.assert_array_equal(masked_normalize(image, mask, 8.0, mask_weight(mask, 8.0)), got)


def test_synthesized_crops_equal_the_full_size_images():
    tex = textured(96, 4)
    pts, tris = grid_mesh(9, 30.0, 80.0)
    synth = synthesize(pts, np.ones(len(pts)), tris, (pts - 20.0)[tris], tex, (128, 112))
    assert synth.image.shape == (112, 128) and synth.covered.shape == (112, 128)
    image, tri, bary = synth.crop(20, 100, 5, 128)
    np.testing.assert_array_equal(image, synth.image[20:100, 5:128])
    np.testing.assert_array_equal(tri, synth.raster.triangle[20:100, 5:128])
    np.testing.assert_array_equal(bary, synth.raster.barycentric[20:100, 5:128])
    assert synth.covered.sum() < synth.raster.covered.sum()  # eroded inside the warped skin
