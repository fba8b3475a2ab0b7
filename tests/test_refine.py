"""The tracker's internal refinement of the skin mesh."""

import numpy as np
import pytest
import trimesh

from usdskin.config import TrackingConfig
from usdskin.errors import UsageError
from usdskin.geometry.body_surface import BodySurface
from usdskin.geometry.refine import refine_skin, subdivide


def _sphere_patch():
    """A coarse cap of a unit sphere (the skin) on a fine sphere (the body)."""
    body = trimesh.creation.icosphere(subdivisions=5)
    skin = trimesh.creation.icosphere(subdivisions=1)
    keep = skin.triangles_center[:, 2] > 0.3
    faces = skin.faces[keep]
    used = np.unique(faces)
    remap = np.full(len(skin.vertices), -1)
    remap[used] = np.arange(len(used))
    pts = np.asarray(skin.vertices)[used]
    tris = remap[faces]
    texel = 100.0 * (pts[tris][..., :2] + 1.0)  # an atlas: the x, y of each corner
    return BodySurface(np.asarray(body.vertices), np.asarray(body.faces)), pts, tris, texel


def test_subdivide_keeps_the_old_vertices_first_and_splits_corner_values_per_triangle():
    pts = np.array([[0.0, 0, 0], [2, 0, 0], [0, 2, 0], [2, 2, 0]])
    tris = np.array([[0, 1, 2], [1, 3, 2]])
    corner = np.array([[[0.0, 0], [2, 0], [0, 2]], [[12.0, 0], [12, 2], [10, 2]]])  # a seam between them
    new_pts, new_tris, new_corner = subdivide(pts, tris, corner)
    np.testing.assert_array_equal(new_pts[:4], pts)
    assert len(new_pts) == 4 + 5 and new_tris.shape == (8, 3)  # 5 unique edges
    # every new corner value is the affine map of the parent triangle at that point
    for t in range(8):
        parent = t % 2
        a, b, c = pts[tris[parent]]
        ca, cb, cc = corner[parent]
        for k in range(3):
            p = new_pts[new_tris[t, k]]
            m = np.array([[b[0] - a[0], c[0] - a[0]], [b[1] - a[1], c[1] - a[1]]])
            w1, w2 = np.linalg.solve(m, p[:2] - a[:2])
            np.testing.assert_allclose(new_corner[t, k], ca + w1 * (cb - ca) + w2 * (cc - ca), atol=1e-12)


def test_refine_splits_until_the_edges_are_short_and_puts_new_points_on_the_body():
    body, pts, tris, texel = _sphere_patch()
    uv = 200.0 * pts[:, :2]  # "pixels": edges of the coarse cap are ~100 px
    fine = refine_skin(pts, tris, texel, uv, body, max_edge_px=15.0)
    assert fine.levels == 3 and fine.original == len(pts)
    np.testing.assert_array_equal(fine.points[: len(pts)], pts)
    radius = np.linalg.norm(fine.points[len(pts):], axis=1)
    assert np.abs(radius - 1.0).max() < 2e-3  # on the (fine, faceted) body, not on the chords
    chords = np.linalg.norm(0.5 * (pts[tris[:, 0]] + pts[tris[:, 1]]), axis=1)
    assert chords.min() < 0.99  # the midpoints of the chords were inside


def test_refine_zero_or_short_edges_leave_the_mesh_alone():
    body, pts, tris, texel = _sphere_patch()
    for edge in (0.0, 500.0):
        fine = refine_skin(pts, tris, texel, 200.0 * pts[:, :2], body, max_edge_px=edge)
        assert fine.levels == 0 and len(fine.points) == len(pts)
        np.testing.assert_array_equal(fine.points, pts)
        # the same triangles (each with its atlas corners), in the plate order of _plate_order
        key = {tuple(t): tuple(c.ravel()) for t, c in zip(tris.tolist(), texel, strict=True)}
        got = {tuple(t): tuple(c.ravel()) for t, c in zip(fine.triangles.tolist(), fine.corner_texel,
                                                          strict=True)}
        assert got == key


@pytest.mark.parametrize("edge", [-1.0, 0.5, float("inf"), float("nan")])
def test_refine_edge_must_be_zero_or_at_least_a_pixel(edge):
    with pytest.raises(UsageError, match="refine edge"):
        TrackingConfig(refine_edge=edge)


def test_triangles_come_in_plate_order_and_the_reference_vertices_stay_first():
    """The triangles run in bands of plate rows and the added vertices in the order those
    triangles first use them; it is the same skin (triangles, atlas corners, points)."""
    from usdskin.geometry.refine import _ORDER_BAND_PX, _plate_order

    _, pts, tris, texel = _sphere_patch()
    uv = 200.0 * pts[:, :2]
    both, fine_tris, fine_texel = subdivide(np.concatenate([pts, uv], axis=1), tris, texel)
    both, fine_tris, fine_texel = subdivide(both, fine_tris, fine_texel)
    n = len(pts)
    p, t, c = _plate_order(both[:, :3], fine_tris, fine_texel, both[:, 3:], n)
    np.testing.assert_array_equal(p[:n], pts)  # the reference's vertices first, unchanged
    band = np.floor((200.0 * p[:, :2])[t].mean(axis=1)[:, 1] / _ORDER_BAND_PX)
    assert np.all(np.diff(band) >= 0)
    added = t.ravel()[t.ravel() >= n]
    _, first = np.unique(added, return_index=True)
    assert np.all(np.diff(added[np.sort(first)]) == 1)  # first uses number them n, n+1, ...
    def corners(points, triangles, texels):
        return {tuple(np.round(points[q].ravel(), 12)): tuple(k.ravel())
                for q, k in zip(triangles, texels, strict=True)}

    before, after = corners(both[:, :3], fine_tris, fine_texel), corners(p, t, c)
    assert before == after
