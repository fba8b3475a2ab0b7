"""The rasteriser and the atlas warp: coverage, z-buffer, barycentric interpolation."""

import numpy as np

from usdskin.geometry.raster import (
    facing_triangles,
    interpolate,
    mix_corners,
    mix_vertices,
    rasterize,
    rasterize_mesh,
    warp_texture,
)


def grid(n, lo, hi):
    g = np.stack(np.meshgrid(np.linspace(lo, hi, n), np.linspace(lo, hi, n)), -1).reshape(-1, 2)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, 1:].ravel(), i[1:, :-1].ravel()
    return g, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def test_coverage_is_exact_and_each_pixel_drawn_once():
    pts, tris = grid(9, 8.0, 40.0)
    r = rasterize(pts[tris], np.ones(tris.shape), (48, 48))
    assert r.covered.sum() == 32 * 32  # centres 8.5 .. 39.5
    np.testing.assert_allclose(r.barycentric[r.covered].sum(1), 1.0, atol=1e-6)


def test_z_buffer_keeps_the_nearest_triangle():
    pts, tris = grid(2, 4.0, 20.0)
    near = rasterize(np.concatenate([pts[tris], pts[tris]]),
                     np.concatenate([np.full(tris.shape, 2.0), np.full(tris.shape, 1.0)]), (24, 24))
    assert set(np.unique(near.triangle[near.covered])) == {2, 3}


def test_barycentric_interpolation_reproduces_affine_attributes():
    rng = np.random.default_rng(0)
    pts, tris = grid(6, 3.0, 60.0)
    pts = pts + rng.uniform(-2, 2, pts.shape)
    r = rasterize(pts[tris], np.zeros(tris.shape), (64, 64))
    attr = pts @ np.array([[0.5, 2.0], [-1.0, 0.25]]) + [3.0, -4.0]
    vals, pix = interpolate(r, attr[tris])
    rows, cols = np.divmod(pix, 64)
    centres = np.stack([cols + 0.5, rows + 0.5], 1)
    np.testing.assert_allclose(vals, centres @ np.array([[0.5, 2.0], [-1.0, 0.25]]) + [3.0, -4.0], atol=1e-4)


def test_warp_with_identity_atlas_copies_the_texture():
    rng = np.random.default_rng(1)
    tex = rng.random((64, 64)).astype(np.float32)
    pts, tris = grid(5, 0.0, 64.0)
    r = rasterize(pts[tris], np.zeros(tris.shape), (64, 64))
    img = warp_texture(r, pts[tris], tex)
    np.testing.assert_allclose(img[r.covered], tex[r.covered], atol=1e-5)


def test_disabled_and_non_finite_triangles_are_skipped():
    pts, tris = grid(3, 0.0, 16.0)
    xy = pts[tris].copy()
    xy[0, 0, 0] = np.nan
    enabled = np.ones(len(tris), bool)
    enabled[1] = False
    r = rasterize(xy, np.zeros(tris.shape), (16, 16), enabled=enabled)
    assert 0 not in r.triangle and 1 not in r.triangle


def test_mixing_corner_and_vertex_values_is_the_barycentric_sum():
    """The compiled mixes equal ``Σ_k β_k v_k`` for values of any trailing shape."""
    rng = np.random.default_rng(5)
    tris = rng.integers(0, 40, size=(30, 3))
    values = rng.normal(size=(40, 2, 2))
    tri = rng.integers(0, 30, size=200)
    beta = rng.dirichlet(np.ones(3), size=200).astype(np.float32)
    want = np.einsum("mk,mkij->mij", beta.astype(np.float64), values[tris[tri]])
    np.testing.assert_allclose(mix_vertices(tri, beta, tris, values), want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(mix_corners(tri, beta, values[tris]), want, rtol=0, atol=1e-12)
    assert mix_corners(tri, beta, rng.normal(size=(30, 3, 2))).shape == (200, 2)


def test_the_raster_covers_its_window_only_and_crops_like_the_full_image():
    rng = np.random.default_rng(2)
    pts, tris = grid(7, 20.0, 50.0)
    pts = pts + rng.uniform(-1.5, 1.5, pts.shape) + [30.0, 0.0]  # x in ~48..82, y in ~18..52
    depth = rng.uniform(1.0, 2.0, len(pts))
    r = rasterize_mesh(pts, depth, tris, (120, 90))
    assert r.shape == (90, 120)
    assert r.window_triangle.shape[0] < 40 and r.window_triangle.shape[1] < 40  # not the 90 × 120 image
    # the same pixels as the per-corner form of the same mesh
    corners = rasterize(pts[tris], depth[tris], (120, 90))
    np.testing.assert_array_equal(r.triangle, corners.triangle)
    np.testing.assert_allclose(r.barycentric, corners.barycentric, atol=1e-6)
    full_tri, full_bary = r.triangle, r.barycentric
    assert full_tri.shape == (90, 120) and np.all(full_tri[:, :40] == -1)  # nothing outside the window
    # a crop reaching past the window and the image edge reads as the full image would
    tri, bary = r.crop(10, 60, 70, 120)
    np.testing.assert_array_equal(tri, full_tri[10:60, 70:120])
    np.testing.assert_array_equal(bary, full_bary[10:60, 70:120])
    # covered pixels in window coordinates are the full image's, moved by the origin
    _, pix_full = interpolate(r, pts[tris])
    _, pix_win = interpolate(r, pts[tris], window=True)
    rows, cols = np.divmod(pix_win, r.window_triangle.shape[1])
    np.testing.assert_array_equal((rows + r.origin[0]) * 120 + cols + r.origin[1], pix_full)


def test_nothing_drawable_gives_an_empty_window():
    pts, tris = grid(3, 0.0, 16.0)
    r = rasterize_mesh(pts, np.zeros(len(pts)), tris, (32, 32), enabled=np.zeros(len(tris), bool))
    assert r.window_triangle.size == 0 and not r.covered.any() and r.covered.shape == (32, 32)
    assert warp_texture(r, pts[tris], np.ones((16, 16), np.float32)).shape == (32, 32)
    tri, _ = r.crop(0, 8, 0, 8)
    assert np.all(tri == -1)


def test_facing_triangles_are_the_visible_ones_wound_clockwise_on_the_image():
    """Only triangles with three visible vertices that wind clockwise in y-down pixels (a
    y-up world's front face) may paint; a non-finite corner never does."""
    rng = np.random.default_rng(11)
    xy = rng.uniform(0, 50, size=(60, 2))
    xy[7] = np.nan
    tris = rng.integers(0, 60, size=(400, 3))
    ok = rng.random(60) > 0.2
    a, b, c = xy[tris[:, 0]], xy[tris[:, 1]], xy[tris[:, 2]]
    with np.errstate(invalid="ignore"):
        signed = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    want = ok[tris].all(axis=1) & (signed < 0)
    got = facing_triangles(xy, tris, ok)
    np.testing.assert_array_equal(got, want)
    assert 0 < got.sum() < len(tris)
    assert not got[(tris == 7).any(axis=1)].any()
