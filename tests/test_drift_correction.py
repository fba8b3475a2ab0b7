"""The corrective flow w_c: its direction, its coverage mask, and photometric robustness."""

import cv2
import numpy as np
import pytest

from usdskin.drift_correction import corrective_flow, local_normalize, synthesize
from usdskin.flow import get_backend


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
